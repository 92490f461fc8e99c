//! The update's larger matrix products on AVX-512, with the bits of the
//! `gemm` crate's kernel.
//!
//! Why a kernel of our own: `gemm` 0.19 uses AVX-512 only on nightly Rust,
//! so on stable it runs AVX2, half the width a core like this machine's
//! has. Why the same bits: on the products that `gemm` sends to its main
//! kernel with the inner dimension in one pass (see [`same_sums`]), it
//! sums every output element as one chain of fused multiply-adds over the
//! inner index, in increasing order, from +0, and stores the chain times
//! one; with an inner dimension of 1 it multiplies once (`gevv`). This
//! kernel runs the same ops in each lane of a 16-wide vector. A multiply
//! or a fused multiply-add rounds once whatever the vector width, so every
//! element gets the same bits (a test compares the two on random shapes
//! and strides). Everything else goes to `gemm` as before.

use std::arch::x86_64::*;
use std::cell::RefCell;

use super::{Then, View};

/// f32 lanes of a 512-bit vector.
const LANES: usize = 16;
/// Rows of the output a block sums at once.
const ROWS: usize = 6;
/// Vectors of columns a block sums at once: 6 × 4 accumulators, 4 right
/// operands and a broadcast fill 29 of the 32 vector registers.
const VECTORS: usize = 4;
/// The inner dimension `gemm` sums in one pass for any shape: its
/// blocking takes the whole of it up to 512 (`kernel_params`).
const ONE_PASS: usize = 512;

thread_local! {
    /// A right operand whose columns are not contiguous, copied row-major;
    /// kept, so that a warm product allocates nothing.
    static PACKED: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Whether `gemm` computes each output element of `m × k @ k × n` as
/// this kernel does: one multiply for an inner dimension of 1 (`gevv`),
/// or one fused chain for 3 up to one pass (its main kernel). It does
/// otherwise for an inner dimension of 2 (`gevv` again), a single row or
/// column (its matrix-vector kernels), a contiguous dot-product layout
/// with at most 256 outputs (its horizontal kernel, which it tries
/// first), or an inner dimension past one pass.
pub(super) fn same_sums(m: usize, n: usize, k: usize, l: View, r: View) -> bool {
    let horizontal = l.cs == 1 && r.rs == 1 && m * n <= 256;
    (k == 1 || (3..=ONE_PASS).contains(&k)) && m > 1 && n > 1 && !horizontal
}

/// Whether this CPU has AVX-512 (std caches the answer).
pub(super) fn available() -> bool {
    std::arch::is_x86_feature_detected!("avx512f")
}

/// `dst = then(lhs @ rhs)` as [`super::matmul_then`] says, on a product
/// for which [`same_sums`] holds, split over `threads` tasks of the
/// current rayon pool when it is large enough (see [`split`]).
///
/// # Safety
/// [`available`] must hold, and the views and the gate must lie inside
/// their slices, as `super::matmul_then` asserts.
pub(super) unsafe fn matmul(
    (dst, dst_rs): (&mut [f32], usize),
    (lhs, l): (&[f32], View),
    (rhs, r): (&[f32], View),
    then: Then,
    threads: usize,
) {
    let (m, n, k) = (l.rows, r.cols, l.cols);
    let lhs = Operand { at: lhs.as_ptr(), rs: l.rs, cs: l.cs };
    let out = Out { at: dst.as_mut_ptr(), rs: dst_rs, then: Epilogue::of(then) };
    let tasks = if m * n * k >= super::THREADED_MIN_WORK { threads.max(1) } else { 1 };
    if r.cs == 1 {
        // SAFETY: as the caller promises.
        unsafe { split(Product { m, n, k, lhs, rhs: rhs.as_ptr(), rhs_rs: r.rs, out }, tasks) };
        return;
    }
    // Taken out, not borrowed, across the product: a thread that waits for
    // its bands may run another task meanwhile, which may pack too.
    let mut packed = PACKED.take();
    if packed.len() < k * n {
        packed.resize(k * n, 0.0);
    }
    // SAFETY: as the caller promises; `packed` holds k rows of n.
    unsafe {
        pack(packed.as_mut_ptr(), rhs, r);
        split(Product { m, n, k, lhs, rhs: packed.as_ptr(), rhs_rs: n, out }, tasks);
    }
    PACKED.set(packed);
}

/// A product on raw pointers, as the blocks read it.
#[derive(Clone, Copy)]
struct Product {
    m: usize,
    n: usize,
    k: usize,
    lhs: Operand,
    rhs: *const f32,
    rhs_rs: usize,
    out: Out,
}

// SAFETY: the tasks of [`split`] read the operands and write disjoint rows
// of the output, and the scope ends before the borrows they came from.
unsafe impl Send for Product {}
unsafe impl Sync for Product {}

/// Runs the product as `tasks` bands of whole blocks of rows, each on a
/// task of the current rayon pool; one band runs here. Each element's sum
/// is the same whichever band holds it, so the bits do not depend on the
/// count.
///
/// # Safety
/// As [`matmul`].
unsafe fn split(p: Product, tasks: usize) {
    let band = p.m.div_ceil(tasks).div_ceil(ROWS) * ROWS;
    if tasks <= 1 || band >= p.m {
        // SAFETY: the caller's, and the CPU has AVX-512.
        unsafe { products(p.m, p.n, p.k, p.lhs, p.rhs, p.rhs_rs, p.out) };
        return;
    }
    rayon::scope(|s| {
        for i in (band..p.m).step_by(band) {
            // SAFETY: the caller's.
            s.spawn(move |_| unsafe { rows(p, i, band) });
        }
        // SAFETY: the caller's.
        unsafe { rows(p, 0, band) };
    });
}

/// Rows `i..i + band` of the product (fewer at its end), which no other
/// band writes.
///
/// # Safety
/// As [`matmul`].
unsafe fn rows(p: Product, i: usize, band: usize) {
    let lhs = Operand { at: p.lhs.at.wrapping_add(i * p.lhs.rs), ..p.lhs };
    let out = Out { at: p.out.at.wrapping_add(i * p.out.rs), rs: p.out.rs, then: p.out.then.at(i, 0) };
    // SAFETY: the caller's, and the CPU has AVX-512.
    unsafe { products(band.min(p.m - i), p.n, p.k, lhs, p.rhs, p.rhs_rs, out) };
}

/// Copies the matrix `r` of `rhs` row-major into `packed`. A transposed
/// matrix (`r.rs == 1`, the update's case) goes in 8 × 8 blocks
/// transposed in registers, the edges element by element.
///
/// Why not gathers: on this machine's CPU a 16-lane gather cost more
/// than the product it fed (the mitigation of Intel's gather data
/// sampling flaw makes them slow), and a copy that writes across the rows
/// of its destination stalls on its stores.
///
/// # Safety
/// As [`matmul`]; `packed` holds `r.rows × r.cols` elements.
#[target_feature(enable = "avx512f")]
unsafe fn pack(packed: *mut f32, rhs: &[f32], r: View) {
    let (k, n) = (r.rows, r.cols);
    let (k8, n8) = if r.rs == 1 { (k / 8 * 8, n / 8 * 8) } else { (0, 0) };
    for j in (0..n8).step_by(8) {
        for p in (0..k8).step_by(8) {
            // SAFETY: rows j..j+8 of the transposed matrix, columns
            // p..p+8, are inside the view; the block of packed is inside k × n.
            unsafe { transpose8(rhs.as_ptr().add(j * r.cs + p), r.cs, packed.add(p * n + j), n) };
        }
    }
    for p in 0..k {
        // The columns the blocks left, then the rows they left.
        let from = if p < k8 { n8 } else { 0 };
        for j in from..n {
            // SAFETY: row p of packed; the caller checked the view.
            unsafe { *packed.add(p * n + j) = rhs[p * r.rs + j * r.cs] };
        }
    }
}

/// Writes the transpose of the 8 × 8 block at `src` (rows `src_rs`
/// apart) to `dst` (rows `dst_rs` apart): the classic unpack, shuffle
/// and lane-swap sequence.
///
/// # Safety
/// Both blocks must be inside their buffers.
#[target_feature(enable = "avx512f")]
unsafe fn transpose8(src: *const f32, src_rs: usize, dst: *mut f32, dst_rs: usize) {
    // SAFETY: the caller's.
    let row = |i: usize| unsafe { _mm256_loadu_ps(src.add(i * src_rs)) };
    let (r0, r1, r2, r3, r4, r5, r6, r7) = (row(0), row(1), row(2), row(3), row(4), row(5), row(6), row(7));
    let (t0, t1) = (_mm256_unpacklo_ps(r0, r1), _mm256_unpackhi_ps(r0, r1));
    let (t2, t3) = (_mm256_unpacklo_ps(r2, r3), _mm256_unpackhi_ps(r2, r3));
    let (t4, t5) = (_mm256_unpacklo_ps(r4, r5), _mm256_unpackhi_ps(r4, r5));
    let (t6, t7) = (_mm256_unpacklo_ps(r6, r7), _mm256_unpackhi_ps(r6, r7));
    let (u0, u1) = (_mm256_shuffle_ps::<0x44>(t0, t2), _mm256_shuffle_ps::<0xee>(t0, t2));
    let (u2, u3) = (_mm256_shuffle_ps::<0x44>(t1, t3), _mm256_shuffle_ps::<0xee>(t1, t3));
    let (u4, u5) = (_mm256_shuffle_ps::<0x44>(t4, t6), _mm256_shuffle_ps::<0xee>(t4, t6));
    let (u6, u7) = (_mm256_shuffle_ps::<0x44>(t5, t7), _mm256_shuffle_ps::<0xee>(t5, t7));
    let out = [
        _mm256_permute2f128_ps::<0x20>(u0, u4),
        _mm256_permute2f128_ps::<0x20>(u1, u5),
        _mm256_permute2f128_ps::<0x20>(u2, u6),
        _mm256_permute2f128_ps::<0x20>(u3, u7),
        _mm256_permute2f128_ps::<0x31>(u0, u4),
        _mm256_permute2f128_ps::<0x31>(u1, u5),
        _mm256_permute2f128_ps::<0x31>(u2, u6),
        _mm256_permute2f128_ps::<0x31>(u3, u7),
    ];
    for (i, v) in out.into_iter().enumerate() {
        // SAFETY: the caller's.
        unsafe { _mm256_storeu_ps(dst.add(i * dst_rs), v) };
    }
}

/// A left operand: where it starts, and its row and column strides.
#[derive(Clone, Copy)]
struct Operand {
    at: *const f32,
    rs: usize,
    cs: usize,
}

/// The output: where it starts, its row stride, and what is done to it.
#[derive(Clone, Copy)]
struct Out {
    at: *mut f32,
    rs: usize,
    then: Epilogue,
}

/// [`Then`] as the kernel reads it.
#[derive(Clone, Copy)]
enum Epilogue {
    Store,
    Relu,
    /// The gate's element for the output's first one, and its row stride.
    Gate(*const f32, usize),
}

impl Epilogue {
    fn of(then: Then) -> Self {
        match then {
            Then::Store => Self::Store,
            Then::Relu => Self::Relu,
            Then::Gate(h, rs) => Self::Gate(h.as_ptr(), rs),
        }
    }

    /// The same for the block whose first element is at row `i`, column `j`.
    fn at(self, i: usize, j: usize) -> Self {
        match self {
            Self::Gate(h, rs) => Self::Gate(h.wrapping_add(i * rs + j), rs),
            other => other,
        }
    }
}

/// Every block of the output: column strips up to 64 wide, each cut into
/// blocks of up to six rows.
///
/// # Safety
/// The CPU must have AVX-512F ([`available`]). `lhs` must point at an
/// `m` x `k` operand with its strides, `rhs` at `k` rows of at least `n`
/// columns `rhs_rs` apart, and `out` at an `m` x `n` output (its gate
/// likewise), all readable (`out` writable) for the whole product.
#[target_feature(enable = "avx512f")]
unsafe fn products(m: usize, n: usize, k: usize, lhs: Operand, rhs: *const f32, rhs_rs: usize, out: Out) {
    let mut j = 0;
    while j < n {
        let width = (n - j).min(VECTORS * LANES);
        let vectors = width.div_ceil(LANES);
        let last = width - (vectors - 1) * LANES;
        let mask: __mmask16 = if last == LANES { u16::MAX } else { (1u16 << last) - 1 };
        let mut i = 0;
        while i < m {
            let rows = (m - i).min(ROWS);
            let at = Operand { at: lhs.at.wrapping_add(i * lhs.rs), ..lhs };
            let b = Block {
                k,
                lhs: at,
                rhs: rhs.wrapping_add(j),
                rhs_rs,
                dst: Out { at: out.at.wrapping_add(i * out.rs + j), rs: out.rs, then: out.then.at(i, j) },
                mask,
            };
            // SAFETY: the block's rows and columns are inside the product.
            unsafe {
                match rows {
                    6 => b.run_rows::<6>(vectors),
                    5 => b.run_rows::<5>(vectors),
                    4 => b.run_rows::<4>(vectors),
                    3 => b.run_rows::<3>(vectors),
                    2 => b.run_rows::<2>(vectors),
                    _ => b.run_rows::<1>(vectors),
                }
            }
            i += rows;
        }
        j += width;
    }
}

/// One block of the output, `R` rows by `V` vectors of columns, the last
/// vector's lanes past the output masked off.
struct Block {
    k: usize,
    lhs: Operand,
    rhs: *const f32,
    rhs_rs: usize,
    dst: Out,
    mask: __mmask16,
}

impl Block {
    /// Row `p` of the right operand's block, the last vector's lanes past
    /// the output zero.
    ///
    /// # Safety
    /// Row `p` must be inside the product.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn rhs_row<const V: usize>(&self, p: usize) -> [__m512; V] {
        let row = self.rhs.wrapping_add(p * self.rhs_rs);
        std::array::from_fn(|v| {
            let mask = if v + 1 == V { self.mask } else { u16::MAX };
            // SAFETY: the unmasked lanes are inside row p's columns;
            // masked lanes are not read.
            unsafe { _mm512_maskz_loadu_ps(mask, row.add(v * LANES)) }
        })
    }

    /// The left operand's element at row `r` of the block, column `p`, in
    /// every lane.
    ///
    /// # Safety
    /// It must be inside the product.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn lhs_at(&self, r: usize, p: usize) -> __m512 {
        // SAFETY: the caller's.
        _mm512_set1_ps(unsafe { *self.lhs.at.add(r * self.lhs.rs + p * self.lhs.cs) })
    }

    /// [`Self::run`] with `R` rows and the vectors given (1 to 4).
    ///
    /// # Safety
    /// As [`Self::run`]'s, with `vectors` for `V`.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn run_rows<const R: usize>(&self, vectors: usize) {
        // SAFETY: the caller's.
        unsafe {
            match vectors {
                4 => self.run::<R, 4>(),
                3 => self.run::<R, 3>(),
                2 => self.run::<R, 2>(),
                _ => self.run::<R, 1>(),
            }
        }
    }

    /// Sums the block: for each inner index in order, each accumulator
    /// takes one fused multiply-add, as `gemm`'s do.
    ///
    /// # Safety
    /// The CPU must have AVX-512F, and the block's `R` rows and `V`
    /// vectors of columns (the last one's lanes up to `mask`), over all `k`
    /// inner indices, must lie inside the operands and the output.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn run<const R: usize, const V: usize>(&self) {
        let mut acc = [[_mm512_setzero_ps(); V]; R];
        if self.k == 1 {
            // `gevv`'s one multiply (a fused one from +0 would turn a
            // product of -0 into +0).
            // SAFETY: the block is inside the product.
            let b = unsafe { self.rhs_row::<V>(0) };
            for (r, acc) in acc.iter_mut().enumerate() {
                // SAFETY: as above.
                let a = unsafe { self.lhs_at(r, 0) };
                for (acc, b) in acc.iter_mut().zip(&b) {
                    *acc = _mm512_mul_ps(a, *b);
                }
            }
        } else {
            for p in 0..self.k {
                // SAFETY: the block is inside the product.
                let b = unsafe { self.rhs_row::<V>(p) };
                for (r, acc) in acc.iter_mut().enumerate() {
                    // SAFETY: as above.
                    let a = unsafe { self.lhs_at(r, p) };
                    for (acc, b) in acc.iter_mut().zip(&b) {
                        *acc = _mm512_fmadd_ps(a, *b, *acc);
                    }
                }
            }
        }
        let zero = _mm512_setzero_ps();
        for (r, acc) in acc.iter().enumerate() {
            let row = self.dst.at.wrapping_add(r * self.dst.rs);
            for (v, &acc) in acc.iter().enumerate() {
                let mask = if v + 1 == V { self.mask } else { u16::MAX };
                // The ops of `super::after`, lane by lane: `max(x, 0)` keeps
                // its second operand, 0, where x is NaN, as `f32::max`
                // does; the gate is a select of 1 or 0, then a multiply.
                let x = match self.dst.then {
                    Epilogue::Store => acc,
                    Epilogue::Relu => _mm512_max_ps(acc, zero),
                    Epilogue::Gate(h, rs) => {
                        // SAFETY: the unmasked lanes are inside the gate's
                        // row r, as the caller asserted.
                        let h = unsafe { _mm512_maskz_loadu_ps(mask, h.add(r * rs + v * LANES)) };
                        let open = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(h, zero);
                        _mm512_mul_ps(acc, _mm512_mask_blend_ps(open, zero, _mm512_set1_ps(1.0)))
                    }
                };
                // SAFETY: the unmasked lanes are inside the output's row r.
                unsafe { _mm512_mask_storeu_ps(row.add(v * LANES), mask, x) };
            }
        }
    }
}

#[cfg(test)]
mod tests;
