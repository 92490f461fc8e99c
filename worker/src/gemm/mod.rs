//! The one matrix product of training, on buffers the caller owns: the
//! call that candle 0.9's CPU matmul makes into the `gemm` crate, with the
//! strides candle's tensors would have.
//!
//! Why not `Tensor::matmul`: on the update's 64-wide nets candle's per-op
//! cost (a fresh output buffer, a layout check, reading `RAYON_NUM_THREADS`
//! from the environment on every call) is as large as the arithmetic. The
//! kernel `gemm` picks, and so the order in which each output element is
//! summed, depends only on the shapes and the strides it is given, so the
//! same call on the same views gives candle's bits without its overhead.
//!
//! On a CPU with AVX-512 the larger products run on a kernel of our own
//! ([`avx512`]) that sums every element as `gemm` does, twice as wide.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use gemm::Parallelism;

#[cfg(target_arch = "x86_64")]
mod avx512;

/// Whether [`matmul`] times itself, for the training bench's split of an
/// update into its products and the rest; off, it costs one relaxed load.
static PROFILING: AtomicBool = AtomicBool::new(false);
/// Nanoseconds and floating-point operations spent in [`matmul`] while
/// profiling.
static SPENT_NS: AtomicU64 = AtomicU64::new(0);
static FLOPS: AtomicU64 = AtomicU64::new(0);
/// Whether [`matmul`] may use the AVX-512 kernel (on by default; the
/// training bench turns it off to time `gemm` alone on the same machine).
static WIDE: AtomicBool = AtomicBool::new(true);

/// Lets [`matmul`] use its AVX-512 kernel where the CPU has one (`true`,
/// the default), or sends every product to `gemm`. The bits are the same
/// either way.
pub fn wide_kernel(on: bool) {
    WIDE.store(on, Ordering::Relaxed);
}

/// Whether [`matmul`] runs products on its AVX-512 kernel: allowed, and
/// this CPU has AVX-512.
pub fn wide_kernel_runs() -> bool {
    #[cfg(target_arch = "x86_64")]
    return WIDE.load(Ordering::Relaxed) && avx512::available();
    #[cfg(not(target_arch = "x86_64"))]
    return false;
}

/// Turns the timing of [`matmul`] on or off, and zeroes its totals.
pub fn profile(on: bool) {
    SPENT_NS.store(0, Ordering::Relaxed);
    FLOPS.store(0, Ordering::Relaxed);
    PROFILING.store(on, Ordering::Relaxed);
}

/// Time and floating-point operations (`2 m n k` a product) spent in
/// [`matmul`] since [`profile`] was turned on.
pub fn profiled() -> (Duration, u64) {
    (Duration::from_nanos(SPENT_NS.load(Ordering::Relaxed)), FLOPS.load(Ordering::Relaxed))
}

/// A matrix as candle lays it out: `rows × cols` with a row and a column
/// stride, in elements.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct View {
    /// Rows.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
    /// Distance between rows.
    pub rs: usize,
    /// Distance between columns.
    pub cs: usize,
}

impl View {
    /// A contiguous row-major matrix, with the strides candle gives one
    /// (`[cols, 1]`, so a single column has strides `[1, 1]`).
    pub const fn rows(rows: usize, cols: usize) -> Self {
        Self { rows, cols, rs: cols, cs: 1 }
    }

    /// The transpose, a view of the same elements (candle's `t()`).
    pub const fn t(self) -> Self {
        Self { rows: self.cols, cols: self.rows, rs: self.cs, cs: self.rs }
    }

    /// The first `rows` rows (candle's `narrow(0, 0, rows)`).
    pub const fn top(self, rows: usize) -> Self {
        Self { rows, ..self }
    }

    /// One past the largest offset the view reads.
    fn span(self) -> usize {
        if self.rows == 0 || self.cols == 0 {
            0
        } else {
            (self.rows - 1) * self.rs + (self.cols - 1) * self.cs + 1
        }
    }
}

/// The least work (`m n k`) that `gemm`, or the AVX-512 kernel, splits
/// over threads when asked to (our choice). `gemm`'s default,
/// 48 · 48 · 256, is above every product of an update, so it would never
/// split one; at 2^18 the 64-wide hidden layers' products (about 85% of an
/// update's operations) are split, and the small ones, where a split costs
/// more than it saves, are not.
pub const THREADED_MIN_WORK: usize = 1 << 18;

/// What a product does to each element `x` of its output before it is
/// stored; each is the op candle's tensors ran after the product, with the
/// same bits.
#[derive(Debug, Clone, Copy)]
pub enum Then<'a> {
    /// Stores `x`.
    Store,
    /// A ReLU: `max(x, 0)`.
    Relu,
    /// A ReLU's gradient through its output `h`: `x * 1[h > 0]`, with `h`
    /// the element in the same row and column of this matrix, whose rows
    /// are the given distance apart.
    Gate(&'a [f32], usize),
}

/// [`matmul_then`], storing the product as it is.
pub fn matmul(dst: &mut [f32], dst_rs: usize, lhs: &[f32], l: View, rhs: &[f32], r: View, threads: usize) {
    matmul_then(dst, dst_rs, lhs, l, rhs, r, threads, Then::Store);
}

/// `dst = then(lhs @ rhs)`, with `dst` a contiguous `lhs.rows × rhs.cols` matrix
/// whose rows are `dst_rs` apart (`rhs.cols` for a plain matrix; more to
/// write into a wider buffer, leaving the columns past `rhs.cols` alone).
///
/// With `threads` above 1, the product is split over that many tasks of
/// the current rayon pool: `gemm` splits the output into blocks of rows
/// and columns within each pass over the inner dimension, the AVX-512
/// kernel into bands of rows. Each element's sum runs in the same order
/// whichever thread runs it, so the bits do not depend on the thread
/// count (tests check 1 against 2, 3 and 4).
///
/// The AVX-512 kernel applies `then` to its registers before storing
/// them; after `gemm`, a pass over the output does.
///
/// Panics if the shapes do not chain or a view reaches past its slice:
/// those are bugs of the caller, and the check is what makes the call into
/// `gemm` sound.
#[allow(clippy::too_many_arguments)]
pub fn matmul_then(
    dst: &mut [f32],
    dst_rs: usize,
    lhs: &[f32],
    l: View,
    rhs: &[f32],
    r: View,
    threads: usize,
    then: Then,
) {
    let (m, n, k) = (l.rows, r.cols, l.cols);
    assert_eq!(k, r.rows, "matmul: {m}x{k} @ {}x{n}", r.rows);
    let out = View { rows: m, cols: n, rs: dst_rs, cs: 1 };
    assert!(dst_rs >= n && out.span() <= dst.len(), "matmul: destination too small");
    assert!(l.span() <= lhs.len() && r.span() <= rhs.len(), "matmul: an operand view exceeds its buffer");
    if let Then::Gate(h, h_rs) = then {
        let gate = View { rows: m, cols: n, rs: h_rs, cs: 1 };
        assert!(h_rs >= n && gate.span() <= h.len(), "matmul: the gate is smaller than the output");
    }
    if m == 0 || n == 0 {
        return;
    }
    let started = PROFILING.load(Ordering::Relaxed).then(Instant::now);
    if k == 0 {
        // candle returns zeros here without calling gemm; `then` leaves
        // zeros as they are.
        for row in dst.chunks_mut(dst_rs).take(m) {
            row[..n].fill(0.0);
        }
        return;
    }
    #[cfg(target_arch = "x86_64")]
    let wide = avx512::same_sums(m, n, k, l, r) && wide_kernel_runs();
    #[cfg(not(target_arch = "x86_64"))]
    let wide = false;
    if wide {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU has AVX-512 (`wide_kernel_runs`), and the views
        // and the gate are inside their slices (asserted above).
        unsafe {
            avx512::matmul((dst, dst_rs), (lhs, l), (rhs, r), then, threads)
        };
    } else {
        gemm_crate(dst, dst_rs, lhs, l, rhs, r, threads);
    }
    // The split the bench prints counts a pass after `gemm` as the rest,
    // as it was when the passes ran it.
    if let Some(t) = started {
        SPENT_NS.fetch_add(t.elapsed().as_nanos() as u64, Ordering::Relaxed);
        FLOPS.fetch_add(2 * (m * n * k) as u64, Ordering::Relaxed);
    }
    if !wide {
        after(dst, dst_rs, m, n, then);
    }
}

/// `then` over the `m × n` output in `dst`, after `gemm`: plain zipped
/// loops that vectorize once inlined into [`crate::simd::wide`].
fn after(dst: &mut [f32], dst_rs: usize, m: usize, n: usize, then: Then) {
    match then {
        Then::Store => {}
        Then::Relu => crate::simd::wide(
            #[inline(always)]
            || {
                for row in dst.chunks_mut(dst_rs).take(m) {
                    for v in &mut row[..n] {
                        *v = v.max(0.0);
                    }
                }
            },
        ),
        // A select of 1 or 0, then the multiply: no branch (the mask
        // pattern is random, so a branch mispredicts).
        Then::Gate(h, h_rs) => crate::simd::wide(
            #[inline(always)]
            || {
                for (g, h) in dst.chunks_mut(dst_rs).zip(h.chunks(h_rs)).take(m) {
                    for (g, &h) in g[..n].iter_mut().zip(&h[..n]) {
                        *g *= if h > 0.0 { 1.0 } else { 0.0 };
                    }
                }
            },
        ),
    }
}

/// The product on the `gemm` crate, as candle calls it; the views are
/// checked by [`matmul`], and `k` is not 0.
fn gemm_crate(dst: &mut [f32], dst_rs: usize, lhs: &[f32], l: View, rhs: &[f32], r: View, threads: usize) {
    let (m, n, k) = (l.rows, r.cols, l.cols);
    let parallelism = if threads > 1 {
        static THRESHOLD: std::sync::Once = std::sync::Once::new();
        THRESHOLD.call_once(|| gemm::set_threading_threshold(THREADED_MIN_WORK));
        Parallelism::Rayon(threads)
    } else {
        Parallelism::None
    };
    // SAFETY: every offset gemm reads or writes is inside the views, which
    // the asserts of `matmul` keep inside their slices; `dst` is borrowed
    // mutably, so it aliases neither operand. The arguments are candle's:
    // alpha 0 with read_dst false (dst is overwritten, never read), beta 1.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            false,
            lhs.as_ptr(),
            l.cs as isize,
            l.rs as isize,
            rhs.as_ptr(),
            r.cs as isize,
            r.rs as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor};

    /// A deterministic, irregular fill.
    fn fill(n: usize, salt: f32) -> Vec<f32> {
        (0..n).map(|i| ((i as f32 + salt) * 0.731).sin() * 1.7).collect()
    }

    fn bits(a: &[f32]) -> Vec<u32> {
        a.iter().map(|x| x.to_bits()).collect()
    }

    fn pool(threads: usize) -> rayon::ThreadPool {
        rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap()
    }

    fn candle(a: &Tensor) -> Vec<f32> {
        a.flatten_all().unwrap().to_vec1().unwrap()
    }

    #[test]
    fn the_products_of_an_update_have_candles_bits() {
        // Every shape and transpose the update uses, at its real sizes:
        // forward (B x in+1 @ in+1 x h), the output layer (a single
        // column), the hidden gradients through a transposed weight, the
        // parameter gradients (x^T @ dz) and the input gradient.
        let dev = Device::Cpu;
        let b = 128;
        for (m, k, n, lt, rt) in [
            (b, 13, 64, false, false),
            (b, 65, 64, false, false),
            (b, 65, 1, false, false),
            (b, 1, 64, false, true),
            (b, 64, 64, false, true),
            (b, 64, 12, false, true),
            (13, b, 64, true, false),
            (65, b, 64, true, false),
            (65, b, 1, true, false),
        ] {
            let (a, c) = (fill(m * k, 1.0), fill(k * n, 2.0));
            let ta = if lt {
                Tensor::from_slice(&a, (k, m), &dev).unwrap().t().unwrap()
            } else {
                Tensor::from_slice(&a, (m, k), &dev).unwrap()
            };
            let tc = if rt {
                Tensor::from_slice(&c, (n, k), &dev).unwrap().t().unwrap()
            } else {
                Tensor::from_slice(&c, (k, n), &dev).unwrap()
            };
            let want = candle(&ta.matmul(&tc).unwrap());
            let l = if lt { View::rows(k, m).t() } else { View::rows(m, k) };
            let r = if rt { View::rows(n, k).t() } else { View::rows(k, n) };
            let mut got = vec![f32::NAN; m * n];
            matmul(&mut got, n, &a, l, &c, r, 1);
            assert!(got.iter().zip(&want).all(|(g, w)| g.to_bits() == w.to_bits()), "{m}x{k} @ {k}x{n}");
            // Into a wider buffer: the same bits, the extra column untouched.
            let mut wide = vec![7.0f32; m * (n + 1)];
            matmul(&mut wide, n + 1, &a, l, &c, r, 1);
            // Split over threads: the same bits.
            for threads in [2, 4] {
                let mut split = vec![f32::NAN; m * n];
                pool(threads).install(|| matmul(&mut split, n, &a, l, &c, r, threads));
                assert_eq!(bits(&split), bits(&got), "{m}x{k} @ {k}x{n} on {threads} threads");
            }
            for (row, want) in wide.chunks(n + 1).zip(want.chunks(n)) {
                assert!(row[..n].iter().zip(want).all(|(g, w)| g.to_bits() == w.to_bits()));
                assert_eq!(row[n], 7.0);
            }
        }
    }

    #[test]
    fn views_and_the_empty_inner_dimension() {
        let v = View::rows(3, 4);
        assert_eq!((v.rs, v.cs, v.span()), (4, 1, 12));
        assert_eq!(v.t(), View { rows: 4, cols: 3, rs: 1, cs: 4 });
        assert_eq!(View::rows(5, 1), View { rows: 5, cols: 1, rs: 1, cs: 1 });
        assert_eq!(v.top(2).span(), 8);
        let mut d = [3.0f32; 6];
        matmul(&mut d, 2, &[], View::rows(3, 0), &[], View::rows(0, 2), 1);
        assert_eq!(d, [0.0; 6]);
    }

    #[test]
    #[should_panic(expected = "exceeds its buffer")]
    fn a_view_past_its_buffer_is_refused() {
        let mut d = [0.0f32; 4];
        matmul(&mut d, 2, &[1.0; 3], View::rows(2, 2), &[1.0; 4], View::rows(2, 2), 1);
    }
}
