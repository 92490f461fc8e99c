//! The actor's `tanh`, as glibc 2.36 computes `tanhf`, op for op, with no
//! branch, so that a batch of them vectorizes.
//!
//! Why not `f32::tanh`: it calls the platform's libm, one element at a
//! time, some 20 ns each, 256 times an update (a quarter of what an update
//! spends outside its products); and what it returns depends on that libm
//! (glibc's `tanhf` is fdlibm's on this machine, other releases may
//! differ), which the same-bits-on-any-machine rule cannot allow. This is
//! fdlibm's `tanhf` with its `expm1f`, as glibc 2.36 builds them for
//! x86-64 (checked against its disassembly: no fused multiply-add, the
//! same constants), every path computed and the right one selected. A
//! test compares it with the platform's `tanhf` over every float (ignored:
//! four minutes in release) and a sample of them (always, where the platform
//! is glibc 2.36), and pins some values.

const LN2_HI: f32 = f32::from_bits(0x3f31_7180);
const LN2_LO: f32 = f32::from_bits(0x3717_f7d1);
const INV_LN2: f32 = f32::from_bits(0x3fb8_aa3b);
const Q1: f32 = f32::from_bits(0xbd08_8889);
const Q2: f32 = f32::from_bits(0x3ad0_0d01);
const Q3: f32 = f32::from_bits(0xb8a6_70cd);
const Q4: f32 = f32::from_bits(0x3686_7e54);
const Q5: f32 = f32::from_bits(0xb457_edbb);
/// fdlibm's `tiny`, subtracted from 1 where `tanh` is 1 to within a
/// rounding (the difference rounds to 1).
const TINY: f32 = 1e-30;

/// `tanh(x)`, with the bits of glibc 2.36's `tanhf`.
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    let bits = x.to_bits();
    let ix = bits & 0x7fff_ffff;
    let ax = f32::from_bits(ix);
    let negative = bits >> 31 != 0;
    // |x| in [1, 22): 1 - 2 / (expm1(2|x|) + 2); below 1:
    // -t / (t + 2) with t = expm1(-2|x|).
    let big = ix > 0x3f7f_ffff;
    let t = expm1(if big { ax + ax } else { ax * -2.0 });
    let z = if big { 1.0 - 2.0 / (t + 2.0) } else { -t / (t + 2.0) };
    let z = if ix > 0x41af_ffff { 1.0 - TINY } else { z };
    let signed = if negative { -z } else { z };
    if ix > 0x7f7f_ffff {
        // Infinities and NaNs.
        1.0 / x + if negative { -1.0 } else { 1.0 }
    } else if ix == 0 {
        x
    } else if ix <= 0x23ff_ffff {
        // |x| < 2^-55.
        x * (1.0 + x)
    } else {
        signed
    }
}

/// fdlibm's `expm1f` on the arguments [`tanh`] gives it: finite, in
/// `(-2, 44]`, so that its overflow and `-1` cases never arise.
#[inline(always)]
fn expm1(x: f32) -> f32 {
    let bits = x.to_bits();
    let hx = bits & 0x7fff_ffff;
    let negative = bits >> 31 != 0;
    // Argument reduction: x = k ln2 + r, |r| <= 0.5 ln2, with r's
    // rounding error in c.
    let near = hx < 0x3f85_1592; // |x| < 1.5 ln2
    let general = (INV_LN2 * x + if negative { -0.5 } else { 0.5 }) as i32;
    let k = if near {
        if negative {
            -1
        } else {
            1
        }
    } else {
        general
    };
    let kf = k as f32;
    let (hi, lo) = match (near, negative) {
        (true, true) => (x + LN2_HI, -LN2_LO),
        (true, false) => (x - LN2_HI, LN2_LO),
        (false, _) => (x - kf * LN2_HI, kf * LN2_LO),
    };
    let reduced = hi - lo;
    let c = (hi - reduced) - lo;
    let reduce = hx > 0x3eb1_7218; // |x| > 0.5 ln2
    let (k, x, c) = if reduce { (k, reduced, c) } else { (0, x, 0.0) };
    let hfx = 0.5 * x;
    let hxs = x * hfx;
    let r1 = 1.0 + hxs * (Q1 + hxs * (Q2 + hxs * (Q3 + hxs * (Q4 + hxs * Q5))));
    let t = 3.0 - r1 * hfx;
    let e = hxs * ((r1 - t) / (6.0 - x * t));
    let at_0 = x - (x * e - hxs);
    let e = (x * (e - c) - c) - hxs;
    let at_minus_1 = 0.5 * (x - e) - 0.5;
    let at_1 = if x < -0.25 { -2.0 * (e - (x + 0.5)) } else { 1.0 + 2.0 * (x - e) };
    // 2^k times y, by adding k to y's exponent.
    let scale = |y: f32| f32::from_bits(y.to_bits().wrapping_add((k as u32).wrapping_shl(23)));
    let far = scale(1.0 - (e - x)) - 1.0;
    // 1 - 2^-k, for 2 <= k < 23 (the shift is masked for other k, whose
    // value is not selected).
    let one_less = f32::from_bits(0x3f80_0000u32.wrapping_sub(0x0100_0000u32.wrapping_shr(k as u32)));
    let below_23 = scale(one_less - (e - x));
    let two_to_minus_k = f32::from_bits(((0x7f - k) as u32).wrapping_shl(23));
    let from_23 = scale((x - (e + two_to_minus_k)) + 1.0);
    let y = match k {
        0 => at_0,
        -1 => at_minus_1,
        1 => at_1,
        k if k <= -2 || k > 56 => far,
        k if k < 23 => below_23,
        _ => from_23,
    };
    if hx < 0x3300_0000 {
        // |x| < 2^-25: x itself.
        x
    } else {
        y
    }
}

/// `out[i] = tanh(z[i])`, for the widest vector unit the CPU has.
pub fn tanh_into(out: &mut [f32], z: &[f32]) {
    crate::simd::wide(
        #[inline(always)]
        || {
            // A `for` loop, not `for_each`: the fold it calls was left out
            // of line, compiled for baseline x86-64.
            for (o, &z) in out.iter_mut().zip(z) {
                *o = tanh(z);
            }
        },
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    fn under_ci() -> bool {
        std::env::var("CI").is_ok_and(|v| v == "true")
    }

    /// Whether the platform's `tanhf` is glibc 2.36's, the one ported.
    fn libm_is_the_ported_one() -> bool {
        // SAFETY: gnu_get_libc_version returns a static C string.
        let version = unsafe { std::ffi::CStr::from_ptr(libc::gnu_get_libc_version()) };
        version.to_bytes() == b"2.36"
    }

    #[test]
    fn pinned_values() {
        // glibc 2.36's tanhf on this machine (through Python's ctypes),
        // inputs along its paths and expm1f's.
        for (x, want) in [
            (0.0f32, 0x0000_0000u32),
            (-0.0, 0x8000_0000),
            (1e-20, 0x1e3c_e508), // x (1 + x)
            (1e-9, 0x3089_705f),  // expm1(a) = a
            (1e-5, 0x3727_c5ac),  // expm1's k = 0
            (0.1, 0x3dcc_1ebc),
            (0.3, 0x3e95_26ed), // k = -1
            (-0.45, 0xbed8_0325),
            (-0.7, 0xbf1a_b7d8), // k = -2
            (0.9, 0x3f37_5f4c),
            (1.0, 0x3f42_f7d6),  // k = 3
            (3.5, 0x3f7f_8896),  // k = 10
            (-9.0, 0xbf7f_ffff), // k = 26
            (15.0, 0x3f80_0000), // k = 43
            (21.0, 0x3f80_0000), // k = 61
            (30.0, 0x3f80_0000), // |x| >= 22
            (f32::INFINITY, 0x3f80_0000),
            (f32::NEG_INFINITY, 0xbf80_0000),
        ] {
            assert_eq!(tanh(x).to_bits(), want, "tanh({x:e}) = {:e}", tanh(x));
        }
        assert!(tanh(f32::NAN).is_nan());
    }

    /// Every `step`-th float (as bits), against the platform's `tanhf`.
    fn against_libm(step: usize) {
        let mut z = Vec::with_capacity(1 << 16);
        let mut out = vec![0.0; 1 << 16];
        let mut bits = 0u64;
        while bits <= u64::from(u32::MAX) {
            z.clear();
            while z.len() < 1 << 16 && bits <= u64::from(u32::MAX) {
                z.push(f32::from_bits(bits as u32));
                bits += step as u64;
            }
            tanh_into(&mut out[..z.len()], &z);
            for (&x, &got) in z.iter().zip(&out) {
                let want = x.tanh();
                assert!(
                    got.to_bits() == want.to_bits() || (got.is_nan() && want.is_nan()),
                    "tanh({x:e}): {got:e}, libm {want:e}"
                );
            }
        }
    }

    #[test]
    fn a_sample_of_floats_has_libms_bits() {
        if !libm_is_the_ported_one() {
            // CI's machines run Debian 12, whose libc is glibc 2.36: there
            // the comparison must run, or the port is unchecked.
            assert!(!under_ci(), "CI=true: the platform's tanhf is not glibc 2.36's, so the port goes unchecked");
            eprintln!("SKIPPED: the platform's tanhf is not glibc 2.36's: nothing to compare with");
            return;
        }
        // About 1M floats, spread over every exponent and both signs.
        against_libm(4093);
    }

    #[test]
    #[ignore = "every float: about 4 minutes in release (cargo test --release -p worker --lib tanh -- --ignored)"]
    fn every_float_has_libms_bits() {
        assert!(libm_is_the_ported_one(), "the platform's tanhf is not the one ported");
        against_libm(1);
    }
}
