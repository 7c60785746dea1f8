//! Multiply-accumulate: the one fused operation of the interpreter's kernels.
//!
//! Every dot product of the float kernels (matrix products, convolutions, depthwise
//! convolutions) accumulates with a fused multiply-add, `acc = fma(a, b, acc)`, rounded
//! once — on every CPU. That is what the boards' own kernels do (TensorRT's FFMA, XNNPACK
//! and onnxruntime's MLAS with FMA on ARM and x86), and it is an exactly specified IEEE
//! operation, so every implementation gives the same bits:
//!
//! * [`Fused`]: the CPU's FMA instruction, for the AVX2 and AVX-512 levels (and every
//!   AArch64 CPU);
//! * [`Portable`]: the same instruction where the baseline has one, otherwise
//!   [`soft_fma`], an exact software FMA in f64 arithmetic that vectorises on SSE2.
//!
//! Element-wise formulas (`x·k + b` of a batch norm, the blend of a linear resize) are not
//! dot products: they are evaluated as written, a rounded product then a rounded sum, at
//! every level.

/// Defines `fn $name(args)`, which runs `$generic::<M>(args)` compiled for the active
/// instruction-set level with that level's multiply-accumulate `M`: one source, a copy per
/// level ([`crate::isa`]).
macro_rules! per_level {
    ($(#[$m:meta])* fn $name:ident($($a:ident: $t:ty),* $(,)?) => $generic:ident) => {
        $(#[$m])*
        fn $name($($a: $t),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512bw,avx512cd,avx512dq,avx512vl,avx2,fma")]
                fn v4($($a: $t),*) {
                    $generic::<$crate::mac::Fused>($($a),*)
                }
                #[target_feature(enable = "avx2,fma")]
                fn v3($($a: $t),*) {
                    $generic::<$crate::mac::Fused>($($a),*)
                }
                match $crate::isa::active() {
                    // SAFETY: `active` never exceeds the level the CPU was detected to run.
                    $crate::isa::Isa::Avx512 => return unsafe { v4($($a),*) },
                    // SAFETY: as above.
                    $crate::isa::Isa::Avx2 => return unsafe { v3($($a),*) },
                    $crate::isa::Isa::Portable => {}
                }
            }
            $generic::<$crate::mac::Portable>($($a),*)
        }
    };
}
pub(crate) use per_level;

/// How a kernel multiplies and accumulates in f32.
pub(crate) trait Mac {
    /// `a · b + acc`, rounded once.
    fn mac(acc: f32, a: f32, b: f32) -> f32;
}

/// The CPU's FMA instruction: only inside code compiled for a level that has it.
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
pub(crate) struct Fused;

impl Mac for Fused {
    #[inline(always)]
    fn mac(acc: f32, a: f32, b: f32) -> f32 {
        a.mul_add(b, acc)
    }
}

/// The baseline's multiply-accumulate: the FMA instruction where the baseline has one, the
/// exact software FMA otherwise. Same bits either way.
pub(crate) struct Portable;

impl Mac for Portable {
    #[inline(always)]
    fn mac(acc: f32, a: f32, b: f32) -> f32 {
        #[cfg(any(target_arch = "aarch64", target_feature = "fma"))]
        {
            a.mul_add(b, acc)
        }
        #[cfg(not(any(target_arch = "aarch64", target_feature = "fma")))]
        {
            soft_fma(a, b, acc)
        }
    }
}

/// `a · b + c` rounded once to f32, in f64 arithmetic without an FMA instruction.
///
/// The product of two f32 is exact in f64; the f64 sum `s` is then re-rounded *to odd*
/// (the exact error `e` of the sum comes from TwoSum; when `e ≠ 0` the result is truncated
/// toward zero and its last bit set), and rounding a round-to-odd value of 53 bits to 24
/// bits gives the correctly rounded result (Boldo & Melquiond, 2008). Infinities and NaNs
/// pass through the plain sum. NaN results are NaN here as on the FMA instruction, though
/// a NaN's payload may differ.
#[inline(always)]
pub(crate) fn soft_fma(a: f32, b: f32, c: f32) -> f32 {
    let p = a as f64 * b as f64;
    let c = c as f64;
    let s = p + c;
    let bb = s - p;
    let e = (p - (s - bb)) + (c - bb);
    let bits = s.to_bits();
    // RN rounded away from zero when the error points back toward zero.
    let away = (e < 0.0) != (s < 0.0);
    let odd = (if away { bits.wrapping_sub(1) } else { bits }) | 1;
    let r = if e != 0.0 && s.is_finite() {
        f64::from_bits(odd)
    } else {
        s
    };
    r as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The FMA instruction, where the CPU has one.
    #[cfg(target_arch = "x86_64")]
    fn hardware(a: f32, b: f32, c: f32) -> Option<f32> {
        #[target_feature(enable = "fma")]
        fn fused(a: f32, b: f32, c: f32) -> f32 {
            a.mul_add(b, c)
        }
        // SAFETY: called only when the CPU has FMA.
        std::arch::is_x86_feature_detected!("fma").then(|| unsafe { fused(a, b, c) })
    }

    #[cfg(not(target_arch = "x86_64"))]
    fn hardware(a: f32, b: f32, c: f32) -> Option<f32> {
        Some(a.mul_add(b, c))
    }

    fn check(a: f32, b: f32, c: f32) {
        let want = libm::fmaf(a, b, c);
        let got = soft_fma(a, b, c);
        let same = |x: f32, y: f32| x.to_bits() == y.to_bits() || (x.is_nan() && y.is_nan());
        assert!(
            same(got, want),
            "fma({a:e}, {b:e}, {c:e}): {got:e} vs libm {want:e}"
        );
        if let Some(h) = hardware(a, b, c) {
            assert!(
                same(got, h),
                "fma({a:e}, {b:e}, {c:e}): {got:e} vs FMA {h:e}"
            );
        }
        assert!(same(Portable::mac(c, a, b), want));
    }

    #[test]
    fn software_fma_is_exact() {
        // Rounding ties and near-ties: a·b lands half an ulp of c away from c's grid.
        let h = f32::EPSILON / 2.0;
        for &(a, b, c) in &[
            (1.0 + h, 1.0 - h, -1.0),
            (1.0 + 2.0 * h, 1.0 + 2.0 * h, -1.0),
            (3.0, 1.0 / 3.0, -1.0),
            (1.0, h, 1.0),
            (1.0, h * (1.0 + 2.0 * h), 1.0),
            (-1.0, h, -1.0),
            (1e-20, 1e-20, 1e-38),
            (1e-30, 1e-10, -1.1754942e-38),
            (1.5e-45, 0.5, 0.0),
            (3e38, 3.0, -3e38),
            (3e38, 3.0, 0.0),
            (-0.0, 1.0, 0.0),
            (-0.0, 1.0, -0.0),
            (0.0, -1.0, -0.0),
            (f32::INFINITY, 0.0, 1.0),
            (f32::INFINITY, 1.0, f32::NEG_INFINITY),
            (f32::NAN, 1.0, 1.0),
            (f32::MAX, f32::MAX, f32::NEG_INFINITY),
        ] {
            check(a, b, c);
        }
        // Random operands over every exponent, and products that nearly cancel c.
        let mut s = 0x9E37_79B9_7F4A_7C15u64;
        let mut next = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            s
        };
        for _ in 0..300_000 {
            let r = next();
            let (a, b) = (f32::from_bits(r as u32), f32::from_bits((r >> 32) as u32));
            let c = f32::from_bits(next() as u32);
            check(a, b, c);
            let ab = a * b;
            if ab.is_finite() {
                check(a, b, -ab);
                check(a, b, f32::from_bits((-ab).to_bits() ^ 1));
            }
            let (x, y) = (
                1.0 + (r & 0xFFFF) as f32 * f32::EPSILON,
                1.0 - ((r >> 16) & 0xFFFF) as f32 * f32::EPSILON,
            );
            check(x, y, -1.0);
            check(x, y, -x);
        }
    }
}
