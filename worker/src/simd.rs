//! Running a hot elementwise loop compiled for the widest vector unit the
//! CPU has, decided at run time, while the binary stays built for any
//! x86-64.
//!
//! Only for loops whose operations are exact in every lane width: IEEE
//! add, multiply, divide, square root, comparisons and selects round the
//! same in a 4-, 8- or 16-lane register as in a scalar one, and Rust never
//! fuses a multiply and an add unless told, so the bits do not depend on
//! which version runs.

/// Runs `f`, inlined into a copy compiled for AVX-512 or AVX2 where the
/// CPU has them. Mark the closure `#[inline(always)]`: a closure left to
/// the inliner's judgement may stay a call, compiled for baseline x86-64.
#[inline(always)]
pub fn wide<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f")]
        fn avx512<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        #[target_feature(enable = "avx2")]
        fn avx2<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F, checked just above.
            return unsafe { avx512(f) };
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2, checked just above.
            return unsafe { avx2(f) };
        }
    }
    f()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_version_gives_the_scalar_bits() {
        // Division, square root and a select, as in Adam: the widest
        // version this CPU runs against a loop the compiler may not vectorize.
        let x: Vec<f32> = (0..1000).map(|i| ((i as f32) * 0.37).sin() * 1e-3).collect();
        let op = |a: f32| if a.abs() < 1e-6 { 0.0 } else { a / (a * a).sqrt().max(1e-9) + 0.5 * a };
        let mut wide_out = vec![0f32; x.len()];
        wide(
            #[inline(always)]
            || wide_out.iter_mut().zip(&x).for_each(|(o, &a)| *o = op(a)),
        );
        for (i, &a) in x.iter().enumerate() {
            let scalar = std::hint::black_box(op)(std::hint::black_box(a));
            assert_eq!(wide_out[i].to_bits(), scalar.to_bits(), "element {i}");
        }
    }
}
