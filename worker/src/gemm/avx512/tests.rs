use super::super::gemm_crate;
use super::*;

/// A small deterministic generator (SplitMix64), for shapes and values.
struct Mix(u64);

impl Mix {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
    /// Values of many magnitudes and both signs, some zero, so that
    /// sums cancel and round.
    fn value(&mut self) -> f32 {
        match self.below(8) {
            0 => 0.0,
            1 => -0.0,
            _ => {
                let mantissa = (self.next() >> 40) as f32 / (1u64 << 24) as f32 - 0.5;
                mantissa * 2f32.powi(self.below(20) as i32 - 10)
            }
        }
    }
}

/// Checks one product against `gemm`'s, on one thread and split over
/// three of `pool` (when it is large enough to split).
#[allow(clippy::too_many_arguments)]
fn check(m: usize, n: usize, k: usize, lt: bool, rt: bool, pad: usize, mix: &mut Mix, pool: &rayon::ThreadPool) {
    let a: Vec<f32> = (0..m * k).map(|_| mix.value()).collect();
    let b: Vec<f32> = (0..k * n).map(|_| mix.value()).collect();
    let l = if lt { View::rows(k, m).t() } else { View::rows(m, k) };
    let r = if rt { View::rows(n, k).t() } else { View::rows(k, n) };
    assert!(same_sums(m, n, k, l, r), "{m}x{k} @ {k}x{n}");
    let dst_rs = n + pad;
    let mut want = vec![9.0f32; m * dst_rs];
    gemm_crate(&mut want, dst_rs, &a, l, &b, r, 1);
    // A gate of both signs, zeros and NaNs, rows one wider than the output.
    let gate: Vec<f32> = (0..m * (n + 1)).map(|i| if i % 7 == 3 { f32::NAN } else { mix.value() }).collect();
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    for then in [Then::Store, Then::Relu, Then::Gate(&gate, n + 1)] {
        let mut want = want.clone();
        super::super::after(&mut want, dst_rs, m, n, then);
        for (threads, pool) in [(1, None), (3, Some(pool))] {
            let mut got = vec![9.0f32; m * dst_rs];
            // SAFETY: the views and the gate are their buffers' own.
            let mut run = || unsafe { matmul((&mut got, dst_rs), (&a, l), (&b, r), then, threads) };
            match pool {
                Some(pool) => pool.install(run),
                None => run(),
            }
            let what = format!("{m}x{k} @ {k}x{n}, lhs transposed {lt}, rhs transposed {rt}, rows {dst_rs} apart");
            assert_eq!(bits(&got), bits(&want), "{what}, {then:?}, {threads} threads");
        }
    }
}

#[test]
fn every_element_has_the_bits_gemm_gives_it() {
    if !available() {
        // Read apart from the kernel's own check, so that a check gone
        // wrong cannot skip this test on a CPU that has AVX-512.
        let listed = std::fs::read_to_string("/proc/cpuinfo")
            .is_ok_and(|c| c.lines().any(|l| l.starts_with("flags") && l.split_whitespace().any(|f| f == "avx512f")));
        let under_ci = std::env::var("CI").is_ok_and(|v| v == "true");
        assert!(!(under_ci && listed), "CI=true: /proc/cpuinfo lists avx512f, yet the kernel finds no AVX-512");
        eprintln!("SKIPPED: this CPU has no AVX-512: the kernel is never used here, nothing to compare");
        return;
    }
    let mut mix = Mix(7);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap();
    // The update's own shapes, then the edges of `same_sums` and of
    // the blocking (1 to 6 rows left, 1 to 16 lanes of the last vector,
    // strips past 64 columns, the longest one-pass inner dimension).
    let fixed = [
        (128, 64, 13, false, false),
        (128, 64, 1, false, true),
        (128, 64, 65, false, false),
        (128, 64, 64, false, true),
        (128, 12, 64, false, true),
        (13, 64, 128, true, false),
        (65, 64, 128, true, false),
        (16, 17, 3, false, true),
        (2, 129, 3, false, false),
        (7, 2, 512, true, true),
    ];
    for (m, n, k, lt, rt) in fixed {
        for pad in [0, 3] {
            check(m, n, k, lt, rt, pad, &mut mix, &pool);
        }
    }
    let mut tried = 0;
    while tried < 300 {
        let k = if mix.below(8) == 0 { 1 } else { 3 + mix.below(200) };
        let (m, n) = (2 + mix.below(80), 2 + mix.below(150));
        let (lt, rt) = (mix.below(2) == 1, mix.below(2) == 1);
        let (l, r) = (
            if lt { View::rows(k, m).t() } else { View::rows(m, k) },
            if rt { View::rows(n, k).t() } else { View::rows(k, n) },
        );
        if same_sums(m, n, k, l, r) {
            check(m, n, k, lt, rt, mix.below(2) * 5, &mut mix, &pool);
            tried += 1;
        }
    }
}

#[test]
fn gemms_other_kernels_are_left_to_gemm() {
    let (row, col) = (View::rows(128, 1), View::rows(1, 64));
    assert!(same_sums(128, 64, 1, row, col), "an inner dimension of 1 is gevv's multiply");
    let two = (View::rows(128, 2), View::rows(2, 64));
    assert!(!same_sums(128, 64, 2, two.0, two.1), "an inner dimension of 2 is gevv's two");
    assert!(!same_sums(128, 1, 65, View::rows(128, 65), View::rows(65, 1)), "one column is gemv's");
    assert!(!same_sums(1, 64, 65, View::rows(1, 65), View::rows(65, 64)), "one row is gemv's");
    assert!(
        !same_sums(16, 16, 8, View::rows(16, 8), View::rows(16, 8).t()),
        "256 dot products are the horizontal kernel's"
    );
    assert!(same_sums(16, 16, 8, View::rows(16, 8), View::rows(8, 16)), "a row-major right operand is not");
    assert!(!same_sums(64, 64, 513, View::rows(64, 513), View::rows(513, 64)), "past one pass the sums are split");
}
