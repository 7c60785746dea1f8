//! Fixed-point arithmetic of TFLite's reference kernels (gemmlowp's primitives) and the
//! shift-and-round arithmetic of the Vitis AI DPU.
//!
//! TFLite requantises an int32 accumulator by a real multiplier `m` represented as a Q31
//! integer and a power-of-two exponent ([`quantize_multiplier`]). The default build rounds
//! twice: once in the doubling high multiply, once in the final power-of-two division
//! ([`multiply_by_quantized_multiplier`]). Every function here is a transcription of the
//! published formula and is pinned by hand-computed cases in the tests below.

/// `frexp`: `m = f * 2^e` with `f` in [0.5, 1), for finite `m > 0`.
fn frexp(m: f64) -> (f64, i32) {
    let bits = m.to_bits();
    let exp = ((bits >> 52) & 0x7ff) as i32;
    if exp == 0 {
        // Subnormal: scale into the normal range first.
        let (f, e) = frexp(m * f64::from_bits(0x4350_0000_0000_0000)); // 2^54
        return (f, e - 54);
    }
    let f = f64::from_bits((bits & !(0x7ffu64 << 52)) | (1022u64 << 52));
    (f, exp - 1022)
}

/// TFLite's `QuantizeMultiplier`: the Q31 significand and exponent of `m`
/// (`m ≈ q * 2^(shift - 31)`), with the significand rounded half away from zero and
/// multipliers below 2^-32 flushed to zero. A positive shift means a left shift.
pub fn quantize_multiplier(m: f64) -> (i32, i32) {
    if m == 0.0 || !m.is_finite() {
        return (0, 0);
    }
    let (f, mut e) = frexp(m);
    let mut q = (f * (1u64 << 31) as f64).round() as i64;
    if q == 1i64 << 31 {
        q /= 2;
        e += 1;
    }
    if e < -31 {
        return (0, 0);
    }
    (q as i32, e)
}

/// gemmlowp's `SaturatingRoundingDoublingHighMul`: `a * b / 2^31` rounded to nearest,
/// saturating the single overflow case. The negative nudge is one short of a half, so an
/// exact tie rounds toward +∞ (1.5 → 2, −1.5 → −1).
pub fn srdhm(a: i32, b: i32) -> i32 {
    if a == i32::MIN && b == i32::MIN {
        return i32::MAX;
    }
    let ab = a as i64 * b as i64;
    let nudge = if ab >= 0 {
        1i64 << 30
    } else {
        1 - (1i64 << 30)
    };
    ((ab + nudge) / (1i64 << 31)) as i32
}

/// gemmlowp's `RoundingDivideByPOT`: `x / 2^e` rounded half away from zero, 0 ≤ e ≤ 31.
pub fn rdbpot(x: i32, e: i32) -> i32 {
    let mask = ((1i64 << e) - 1) as i32;
    let rem = x & mask;
    let thr = (mask >> 1) + i32::from(x < 0);
    (x >> e) + i32::from(rem > thr)
}

/// TFLite's `MultiplyByQuantizedMultiplier` (double rounding): `x * q * 2^(shift - 31)`.
pub fn multiply_by_quantized_multiplier(x: i32, q: i32, shift: i32) -> i32 {
    let left = shift.max(0);
    let right = (-shift).max(0);
    rdbpot(srdhm(x.wrapping_mul(1i32 << left), q), right)
}

/// A real multiplier in TFLite's representation, applied with double rounding.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Multiplier {
    /// Q31 significand.
    pub q: i32,
    /// Exponent (positive: left shift).
    pub shift: i32,
}

impl Multiplier {
    /// The representation of `m`.
    pub fn new(m: f64) -> Multiplier {
        let (q, shift) = quantize_multiplier(m);
        Multiplier { q, shift }
    }

    /// `x * m`, rounded as TFLite rounds.
    pub fn apply(self, x: i32) -> i32 {
        multiply_by_quantized_multiplier(x, self.q, self.shift)
    }
}

/// TFLite's `Quantize(f)` for activation bounds: `zp + round_f32(f / scale)`.
pub fn quantize_bound(f: f32, scale: f32, zp: i32) -> i32 {
    zp + (f / scale).round() as i32
}

/// Integer average of a window sum as TFLite's AVERAGE_POOL_2D computes it: the count's
/// half added toward the sign of the sum, then C's truncating division.
pub fn rounded_average(sum: i32, count: i32) -> i32 {
    if sum > 0 {
        (sum + count / 2) / count
    } else {
        (sum - count / 2) / count
    }
}

/// The DPU's right shift of an exact value: `x * 2^-shift` rounded half up (toward +∞),
/// for any sign of `shift` (a negative shift is a left shift, exact).
pub fn shift_round_half_up(x: i64, shift: i32) -> i64 {
    if shift <= 0 {
        return x << (-shift).min(62);
    }
    if shift >= 63 {
        return 0;
    }
    (x + (1i64 << (shift - 1))) >> shift
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantize_multiplier_matches_hand_computed_values() {
        // 0.5 = 0.5 * 2^0 → q = 2^30, shift 0.
        assert_eq!(quantize_multiplier(0.5), (1 << 30, 0));
        // 1.0 = 0.5 * 2^1.
        assert_eq!(quantize_multiplier(1.0), (1 << 30, 1));
        // 0.75 = 0.75 * 2^0 → 0.75 * 2^31 = 1610612736.
        assert_eq!(quantize_multiplier(0.75), (1_610_612_736, 0));
        // 0.1 = 0.8 * 2^-3 → round(0.8 * 2^31) = 1717986918 (0.8*2^31 = 1717986918.4).
        assert_eq!(quantize_multiplier(0.1), (1_717_986_918, -3));
        // A significand that rounds up to 2^31 is renormalised: 1 - 2^-40.
        assert_eq!(quantize_multiplier(1.0 - 2f64.powi(-40)), (1 << 30, 1));
        // Below 2^-32 the multiplier is flushed.
        assert_eq!(quantize_multiplier(2f64.powi(-33)), (0, 0));
        assert_eq!(quantize_multiplier(0.0), (0, 0));
        // Subnormal input.
        assert_eq!(quantize_multiplier(f64::MIN_POSITIVE / 4.0), (0, 0));
    }

    #[test]
    fn doubling_high_mul_rounds_half_away_and_saturates() {
        assert_eq!(srdhm(i32::MIN, i32::MIN), i32::MAX);
        // 3 * 2^30 / 2^31 = 1.5 → 2; -1.5 → -1 (ties toward +∞).
        assert_eq!(srdhm(3, 1 << 30), 2);
        assert_eq!(srdhm(-3, 1 << 30), -1);
        // Just past a negative tie rounds away: -(1.5 + 2^-30) → -2.
        assert_eq!(srdhm(-3, (1 << 30) + 1), -2);
        // 5 * 2^29 / 2^31 = 1.25 → 1.
        assert_eq!(srdhm(5, 1 << 29), 1);
        assert_eq!(srdhm(-5, 1 << 29), -1);
    }

    #[test]
    fn rounding_divide_by_pot_rounds_half_away() {
        assert_eq!(rdbpot(5, 1), 3); // 2.5 → 3
        assert_eq!(rdbpot(-5, 1), -3); // -2.5 → -3
        assert_eq!(rdbpot(7, 2), 2); // 1.75 → 2
        assert_eq!(rdbpot(-7, 2), -2);
        assert_eq!(rdbpot(6, 2), 2); // 1.5 → 2
        assert_eq!(rdbpot(-6, 2), -2); // -1.5 → -2
        assert_eq!(rdbpot(-5, 2), -1); // -1.25 → -1
        assert_eq!(rdbpot(9, 0), 9);
    }

    #[test]
    fn multipliers_round_twice() {
        // m = 0.25 + 2^-31 → significand 0.5 + 2^-30, q = 2^30 + 2, shift -1.
        // srdhm(3, q) = round(1.5000000028) = 2, then 2 / 2 = 1.
        let m = Multiplier::new(0.25 + 2f64.powi(-31));
        assert_eq!(
            m,
            Multiplier {
                q: (1 << 30) + 2,
                shift: -1
            }
        );
        assert_eq!(m.apply(3), 1);
        // m = 0.375: q = 0.75*2^31, shift -1. x = 1: srdhm = round(0.75) = 1, rdbpot(1,1) = 1
        // (0.5 → 1) while the exact product 0.375 rounds to 0: the double rounding.
        let m = Multiplier::new(0.375);
        assert_eq!(m.apply(1), 1);
        assert_eq!(m.apply(-1), -1);
        assert_eq!(m.apply(8), 3);
        // Left shifts: m = 3.0 = 0.75 * 2^2.
        assert_eq!(Multiplier::new(3.0).apply(-7), -21);
    }

    #[test]
    fn average_and_dpu_shift_round_as_specified() {
        assert_eq!(rounded_average(7, 2), 4); // 3.5 → 4
        assert_eq!(rounded_average(-7, 2), -4); // -3.5 → -4
        assert_eq!(rounded_average(10, 4), 3); // 2.5 → 3
        assert_eq!(rounded_average(-10, 4), -3);
        assert_eq!(rounded_average(9, 4), 2); // 2.25 → 2
        assert_eq!(shift_round_half_up(5, 1), 3); // 2.5 → 3
        assert_eq!(shift_round_half_up(-5, 1), -2); // -2.5 → -2
        assert_eq!(shift_round_half_up(-7, 2), -2); // -1.75 → -2
        assert_eq!(shift_round_half_up(3, -2), 12);
        assert_eq!(quantize_bound(6.0, 0.05, -128), -8);
        assert_eq!(quantize_bound(0.0, 0.05, -3), -3);
    }
}

/// The fixed-point helpers against exact arithmetic (`i128` and rationals as quotient and
/// remainder) over their whole input space.
#[cfg(test)]
mod properties {
    use super::*;
    use proptest::prelude::*;

    /// `n / 2^e` rounded to nearest, ties toward +∞, exactly.
    fn round_half_up(n: i128, e: u32) -> i128 {
        let d = 1i128 << e;
        let (q, r) = (n.div_euclid(d), n.rem_euclid(d));
        q + i128::from(2 * r >= d)
    }

    /// `n / 2^e` rounded to nearest, ties away from zero, exactly.
    fn round_half_away(n: i128, e: u32) -> i128 {
        let d = 1i128 << e;
        let (q, r) = (n.abs() / d, n.abs() % d);
        let m = q + i128::from(2 * r >= d);
        if n < 0 { -m } else { m }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(4096))]

        #[test]
        fn doubling_high_mul_is_the_nearest_integer_ties_up(a in any::<i32>(), b in any::<i32>()) {
            let want = if a == i32::MIN && b == i32::MIN {
                i32::MAX as i128
            } else {
                round_half_up(a as i128 * b as i128, 31)
            };
            prop_assert_eq!(srdhm(a, b) as i128, want);
        }

        #[test]
        fn divide_by_pot_is_the_nearest_integer_ties_away(x in any::<i32>(), e in 0i32..=31) {
            prop_assert_eq!(rdbpot(x, e) as i128, round_half_away(x as i128, e as u32));
        }

        #[test]
        fn the_multiplier_is_the_nearest_q31_significand(m in 1e-9f64..1e6) {
            let (q, shift) = quantize_multiplier(m);
            prop_assert!((1i64 << 30..1i64 << 31).contains(&(q as i64)), "q = {q}");
            // q · 2^(shift − 31) is within half a unit of q's last place of m
            let approx = q as f64 * 2f64.powi(shift - 31);
            let half_ulp = 2f64.powi(shift - 32);
            prop_assert!((approx - m).abs() <= half_ulp, "{m}: {approx} (q {q}, shift {shift})");
        }

        #[test]
        fn requantisation_rounds_twice_as_tflite_specifies(
            x in -(1i32 << 24)..(1i32 << 24),
            m in 1e-6f64..0.999,
        ) {
            // the accumulators requantisation meets, multipliers below one (a right shift)
            let (q, shift) = quantize_multiplier(m);
            let high = round_half_up(x as i128 * q as i128, 31);
            let want = round_half_away(high, (-shift) as u32);
            prop_assert_eq!(multiply_by_quantized_multiplier(x, q, shift) as i128, want);
            // and the result is within one unit of the exact product x · q · 2^(shift − 31)
            let exact = x as f64 * q as f64 * 2f64.powi(shift - 31);
            prop_assert!((want as f64 - exact).abs() <= 1.0);
        }

        #[test]
        fn the_dpu_shift_rounds_half_up(x in -(1i64 << 40)..(1i64 << 40), shift in -20i32..40) {
            let want = if shift <= 0 {
                (x as i128) << (-shift)
            } else {
                round_half_up(x as i128, shift as u32)
            };
            prop_assert_eq!(shift_round_half_up(x, shift) as i128, want);
        }

        #[test]
        fn the_window_average_rounds_half_away(sum in -(1i32 << 24)..(1i32 << 24), count in 1i32..=256) {
            // the exact quotient sum / count, rounded half away from zero
            let (n, d) = (sum.abs() as i64, count as i64);
            let m = n / d + i64::from(2 * (n % d) >= d);
            let want = if sum < 0 { -m } else { m };
            prop_assert_eq!(rounded_average(sum, count) as i64, want);
        }
    }
}
