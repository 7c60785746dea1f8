//! Quantisation annotations carried by IR values.
//!
//! A value may say how its real numbers map to integers. Three schemes cover every board:
//! affine per-tensor (TFLite, TensorRT), affine per-axis (per-channel weights) and
//! power-of-two fix positions (the Vitis AI DPU). A [`Quant`] pairs those parameters with
//! the integer type the target stores ([`DType::I8`] for the 8-bit schemes, an n-bit
//! [`DType::Int`] or [`DType::Bipolar`] for FINN, [`DType::I32`] for TFLite biases).

use crate::types::DType;
use serde::{Deserialize, Serialize};
use std::fmt;

/// A value's quantisation: the stored integer type and how it maps to real numbers.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Quant {
    /// Integer type of the stored values (its range is the clamp range).
    pub dtype: DType,
    /// Mapping between stored integers and real numbers.
    pub params: QuantParams,
}

impl Quant {
    /// Whether an activation with this annotation is a sum a target keeps inside a fused
    /// op and never stores (int32: the DPU's convolution sum before the LeakyReLU its conv
    /// engine applies). It has no Q/DQ pair; on a constant, int32 is a bias at its
    /// accumulator's scale instead.
    pub fn is_internal_sum(&self) -> bool {
        self.dtype == DType::I32
    }

    /// Whether the annotation only names an integer type: scale 1 and zero point 0 for the
    /// whole tensor (FINN-ONNX data types; the integers a streamlined graph holds).
    pub fn is_unit(&self) -> bool {
        matches!(
            self.params,
            QuantParams::PerTensor {
                scale,
                zero_point: 0
            } if scale.to_bits() == 1f32.to_bits()
        )
    }

    /// An int8 annotation.
    pub fn i8(params: QuantParams) -> Quant {
        Quant {
            dtype: DType::I8,
            params,
        }
    }

    /// Checks the parameters against the value's shape and the stored type: the type is an
    /// integer type and every zero point lies in its range.
    pub fn check(&self, shape: &[usize]) -> Result<(), crate::IrError> {
        self.check_message(shape).map_err(crate::IrError::Quant)
    }

    fn check_message(&self, shape: &[usize]) -> Result<(), String> {
        // an n-bit type read from a file may name any width; only 1 to 32 bits exist
        if let DType::Int { bits, signed } = self.dtype
            && DType::int(bits, signed) != Some(self.dtype)
        {
            return Err(format!(
                "an integer of {bits} bits is not a storage type (n-bit types have 1 to 32 bits, apart from 8 and 32 which are i8/u8/i32)"
            ));
        }
        let Some((lo, hi)) = self.dtype.int_range().filter(|_| self.dtype != DType::Bool) else {
            return Err(format!("{} is not an integer storage type", self.dtype));
        };
        self.params.check_message(shape)?;
        let zps: &[i32] = match &self.params {
            QuantParams::PerTensor { zero_point, .. } => std::slice::from_ref(zero_point),
            QuantParams::PerAxis { zero_points, .. } => zero_points,
            QuantParams::PowerOfTwo { .. } => &[],
        };
        if let Some(z) = zps.iter().find(|&&z| (z as i64) < lo || (z as i64) > hi) {
            return Err(format!(
                "zero point {z} is outside the {} range {lo}..={hi}",
                self.dtype
            ));
        }
        Ok(())
    }
}

impl fmt::Display for Quant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}:{}", self.dtype, self.params)
    }
}

/// How a value's real numbers relate to the integers a target stores.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum QuantParams {
    /// `real = scale * (q - zero_point)` for the whole tensor.
    PerTensor {
        /// Step between adjacent integers, > 0.
        scale: f32,
        /// Integer that represents real zero.
        zero_point: i32,
    },
    /// One `(scale, zero_point)` per index along `axis`.
    PerAxis {
        /// Axis the parameters run along.
        axis: usize,
        /// Scales, one per index along `axis`.
        scales: Vec<f32>,
        /// Zero points, one per index along `axis`.
        zero_points: Vec<i32>,
    },
    /// `real = q * 2^-fix_pos` (DPU fixed point).
    PowerOfTwo {
        /// Number of fractional bits; may be negative.
        fix_pos: i32,
    },
}

impl QuantParams {
    /// Checks internal consistency against the annotated value's shape.
    pub fn check(&self, shape: &[usize]) -> Result<(), crate::IrError> {
        self.check_message(shape).map_err(crate::IrError::Quant)
    }

    fn check_message(&self, shape: &[usize]) -> Result<(), String> {
        match self {
            QuantParams::PerTensor { scale, .. } => {
                if !(scale.is_finite() && *scale > 0.0) {
                    return Err(format!("scale {scale} is not a positive finite number"));
                }
            }
            QuantParams::PerAxis {
                axis,
                scales,
                zero_points,
            } => {
                let Some(&len) = shape.get(*axis) else {
                    return Err(format!(
                        "axis {axis} is out of range for rank {}",
                        shape.len()
                    ));
                };
                if scales.len() != len || zero_points.len() != len {
                    return Err(format!(
                        "per-axis parameters have {} scales and {} zero points for axis {axis} of length {len}",
                        scales.len(),
                        zero_points.len()
                    ));
                }
                if let Some(s) = scales.iter().find(|s| !(s.is_finite() && **s > 0.0)) {
                    return Err(format!("scale {s} is not a positive finite number"));
                }
            }
            QuantParams::PowerOfTwo { fix_pos } => {
                if !(-32..=32).contains(fix_pos) {
                    return Err(format!("fix position {fix_pos} is outside -32..=32"));
                }
            }
        }
        Ok(())
    }
}

impl fmt::Display for QuantParams {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            QuantParams::PerTensor { scale, zero_point } => {
                write!(f, "q(scale={scale:?}, zp={zero_point})")
            }
            QuantParams::PerAxis {
                axis,
                scales,
                zero_points,
            } => write!(f, "q(axis={axis}, scales={scales:?}, zps={zero_points:?})"),
            QuantParams::PowerOfTwo { fix_pos } => write!(f, "q(fix_pos={fix_pos})"),
        }
    }
}

/// How a real number is rounded to the nearest integer when it is quantised.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Rounding {
    /// Ties away from zero (C's `round`, TFLite's `TfLiteRound`, XIR's `STD_ROUND`).
    HalfAwayFromZero,
    /// Ties to even (`nearbyint`; ONNX QuantizeLinear, TensorRT).
    HalfToEven,
    /// Ties toward +∞ (XIR's `DPU_ROUND`: 2.5 → 3, −2.5 → −2).
    HalfUp,
}

impl Rounding {
    /// Rounds `x` to an integer-valued f64.
    pub fn round(self, x: f64) -> f64 {
        match self {
            Rounding::HalfAwayFromZero => x.round(),
            Rounding::HalfToEven => x.round_ties_even(),
            Rounding::HalfUp => (x + 0.5).floor(),
        }
    }

    /// Rounds `x` in f32 (the precision TFLite and onnxruntime round in).
    pub fn round_f32(self, x: f32) -> f32 {
        match self {
            Rounding::HalfAwayFromZero => x.round(),
            Rounding::HalfToEven => x.round_ties_even(),
            Rounding::HalfUp => {
                let f = x.floor();
                if x - f >= 0.5 { f + 1.0 } else { f }
            }
        }
    }
}

/// `2^e`, exactly (a power of two is exact in f64 from 2^-1074 to 2^1023; beyond, 0 or ∞).
/// Bit arithmetic, not `exp2`: the C library's `exp2` varies by CPU and platform.
pub fn pow2(e: i32) -> f64 {
    match e {
        -1022..=1023 => f64::from_bits(((e + 1023) as u64) << 52),
        -1074..=-1023 => f64::from_bits(1u64 << (e + 1074)),
        i32::MIN..=-1075 => 0.0,
        _ => f64::INFINITY,
    }
}

/// `⌊log2 x⌋` of a finite `x > 0`, exactly, from the binary exponent (`log2` rounds, and
/// just below a power of two can round up to it); `None` for zero, negative or non-finite.
pub fn floor_log2(x: f64) -> Option<i32> {
    if !(x > 0.0 && x.is_finite()) {
        return None;
    }
    let bits = x.to_bits();
    let biased = (bits >> 52) as i32;
    Some(if biased == 0 {
        // Subnormal: the exponent of the leading set bit of the fraction.
        63 - bits.leading_zeros() as i32 - 1074
    } else {
        biased - 1023
    })
}

impl Quant {
    /// The clamp range of the stored type.
    pub fn range(&self) -> (i64, i64) {
        self.dtype.int_range().unwrap_or((i64::MIN, i64::MAX))
    }

    /// `(scale, zero point)` of index `c` along the parameter axis (per-tensor parameters
    /// ignore `c`; a fix position `p` gives `(2^-p, 0)`).
    pub fn scale_zp(&self, c: usize) -> (f64, i64) {
        match &self.params {
            QuantParams::PerTensor { scale, zero_point } => (*scale as f64, *zero_point as i64),
            QuantParams::PerAxis {
                scales,
                zero_points,
                ..
            } => (scales[c] as f64, zero_points[c] as i64),
            QuantParams::PowerOfTwo { fix_pos } => (pow2(-*fix_pos), 0),
        }
    }

    /// The parameter index of element `i` of a row-major tensor of `shape` (0 unless per
    /// axis): the definition the runs of [`Quant::quantize`] follow.
    #[cfg(test)]
    fn channel_of(&self, shape: &[usize]) -> impl Fn(usize) -> usize {
        let (inner, n) = match &self.params {
            QuantParams::PerAxis { axis, .. } => (
                shape[axis + 1..].iter().product::<usize>().max(1),
                shape[*axis],
            ),
            _ => (1, 1),
        };
        move |i| (i / inner) % n
    }

    /// Quantises a row-major tensor of `shape`: `clamp(round(x / scale) + zp)`, the division
    /// done in f32 as TFLite's and onnxruntime's quantisers do (a power-of-two scale is
    /// exact either way).
    pub fn quantize(&self, x: &[f32], shape: &[usize], rounding: Rounding) -> Vec<i32> {
        if self.dtype == DType::Bipolar {
            // Bipolar values are ±1; zero maps to +1 (FINN's sign convention).
            return x.iter().map(|&v| if v >= 0.0 { 1 } else { -1 }).collect();
        }
        let (lo, hi) = self.range();
        let mut out = Vec::with_capacity(x.len());
        // each run of one parameter index at once, its scale and zero point looked up once
        self.for_each_run(x, shape, |run, (s, zp)| {
            let s = s as f32;
            out.extend(run.iter().map(|&v| {
                // saturating: a value past i64 (an infinity) clamps, it does not wrap
                let q = (rounding.round_f32(v / s) as i64).saturating_add(zp);
                q.clamp(lo, hi) as i32
            }));
        });
        out
    }

    /// `f(run, (scale, zero point))` over the consecutive runs of `x` (row-major, of
    /// `shape`) that share one parameter index: the whole tensor unless per axis.
    fn for_each_run<T>(&self, x: &[T], shape: &[usize], mut f: impl FnMut(&[T], (f64, i64))) {
        match &self.params {
            QuantParams::PerAxis { axis, .. } => {
                let inner = shape[axis + 1..].iter().product::<usize>().max(1);
                let n = shape[*axis].max(1);
                for (j, run) in x.chunks(inner).enumerate() {
                    f(run, self.scale_zp(j % n));
                }
            }
            _ => f(x, self.scale_zp(0)),
        }
    }

    /// Real value of stored integers (`scale * (q - zp)`, in f64 then rounded to f32).
    pub fn dequantize(&self, q: &[i32], shape: &[usize]) -> Vec<f32> {
        let mut out = Vec::with_capacity(q.len());
        self.for_each_run(q, shape, |run, (s, zp)| {
            out.extend(run.iter().map(|&v| (s * (v as i64 - zp) as f64) as f32));
        });
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Quantising and dequantising by runs of one parameter index gives, element for
    /// element, the definition that looks each element's parameters up: per tensor, per
    /// axis on the first, a middle and the last axis, a fix position, int8, uint8 and
    /// bipolar values, every rounding.
    #[test]
    fn runs_of_parameters_are_the_element_wise_definition() {
        let shape = [2, 3, 4, 5];
        let n: usize = shape.iter().product();
        let x: Vec<f32> = (0..n)
            .map(|i| ((i * 7919) % 601) as f32 * 0.37 - 111.0 + if i % 5 == 0 { 0.5 } else { 0.0 })
            .collect();
        let per_axis = |axis: usize| QuantParams::PerAxis {
            axis,
            scales: (0..shape[axis]).map(|c| 0.25 + c as f32 * 0.5).collect(),
            zero_points: (0..shape[axis]).map(|c| c as i32 - 1).collect(),
        };
        let annotations = [
            Quant::i8(QuantParams::PerTensor {
                scale: 0.5,
                zero_point: -3,
            }),
            Quant::i8(per_axis(0)),
            Quant::i8(per_axis(2)),
            Quant::i8(per_axis(3)),
            Quant::i8(QuantParams::PowerOfTwo { fix_pos: 2 }),
            Quant {
                dtype: DType::U8,
                params: QuantParams::PerTensor {
                    scale: 0.75,
                    zero_point: 128,
                },
            },
            Quant {
                dtype: DType::Bipolar,
                params: QuantParams::PerTensor {
                    scale: 1.0,
                    zero_point: 0,
                },
            },
        ];
        for q in &annotations {
            let channel = q.channel_of(&shape);
            let (lo, hi) = q.range();
            for rounding in [
                Rounding::HalfAwayFromZero,
                Rounding::HalfToEven,
                Rounding::HalfUp,
            ] {
                let want: Vec<i32> = x
                    .iter()
                    .enumerate()
                    .map(|(i, &v)| {
                        if q.dtype == DType::Bipolar {
                            return if v >= 0.0 { 1 } else { -1 };
                        }
                        let (s, zp) = q.scale_zp(channel(i));
                        (rounding.round_f32(v / s as f32) as i64 + zp).clamp(lo, hi) as i32
                    })
                    .collect();
                let got = q.quantize(&x, &shape, rounding);
                assert_eq!(got, want, "{q:?} {rounding:?}");
                let back: Vec<u32> = want
                    .iter()
                    .enumerate()
                    .map(|(i, &v)| {
                        let (s, zp) = q.scale_zp(channel(i));
                        ((s * (v as i64 - zp) as f64) as f32).to_bits()
                    })
                    .collect();
                let got: Vec<u32> = q
                    .dequantize(&want, &shape)
                    .iter()
                    .map(|v| v.to_bits())
                    .collect();
                assert_eq!(got, back, "{q:?}");
            }
        }
    }

    #[test]
    fn powers_of_two_and_their_logarithms_are_exact() {
        for e in -1074..=1023 {
            let x = pow2(e);
            // (subnormals in two steps: powi's 1/2^1074 would overflow first)
            let want = if e < -1000 {
                2f64.powi(e + 100) * 2f64.powi(-100)
            } else {
                2f64.powi(e)
            };
            assert_eq!(x, want, "2^{e}");
            assert_eq!(floor_log2(x), Some(e), "log2 2^{e}");
            // Just below and above a power of two (above 2^-1074 is 2^-1073 itself).
            if e > -1074 {
                assert_eq!(floor_log2(f64::from_bits(x.to_bits() + 1)), Some(e));
                assert_eq!(floor_log2(f64::from_bits(x.to_bits() - 1)), Some(e - 1));
            }
        }
        assert_eq!(pow2(-1075), 0.0);
        assert_eq!(pow2(1024), f64::INFINITY);
        assert_eq!(floor_log2(3.0), Some(1));
        assert_eq!(floor_log2(0.75), Some(-1));
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert_eq!(floor_log2(bad), None);
        }
    }

    #[test]
    fn rounding_modes_break_ties_as_named() {
        let cases = [
            (2.5, 3.0, 2.0, 3.0),
            (-2.5, -3.0, -2.0, -2.0),
            (0.5, 1.0, 0.0, 1.0),
        ];
        for (x, away, even, up) in cases {
            assert_eq!(Rounding::HalfAwayFromZero.round(x), away);
            assert_eq!(Rounding::HalfToEven.round(x), even);
            assert_eq!(Rounding::HalfUp.round(x), up);
            assert_eq!(Rounding::HalfAwayFromZero.round_f32(x as f32), away as f32);
            assert_eq!(Rounding::HalfToEven.round_f32(x as f32), even as f32);
            assert_eq!(Rounding::HalfUp.round_f32(x as f32), up as f32);
        }
        assert_eq!(Rounding::HalfUp.round(-2.4), -2.0);
        assert_eq!(Rounding::HalfUp.round(-2.6), -3.0);
    }

    #[test]
    fn per_axis_quantisation_uses_each_channels_scale() {
        let q = Quant::i8(QuantParams::PerAxis {
            axis: 0,
            scales: vec![0.5, 0.25],
            zero_points: vec![0, 0],
        });
        let x = [1.0, -1.26, 100.0, 1.0, -0.125, -100.0];
        let v = q.quantize(&x, &[2, 3], Rounding::HalfAwayFromZero);
        assert_eq!(v, vec![2, -3, 127, 4, -1, -128]);
        assert_eq!(
            q.dequantize(&v, &[2, 3]),
            vec![1.0, -1.5, 63.5, 1.0, -0.25, -32.0]
        );
        let b = Quant {
            dtype: DType::Bipolar,
            params: QuantParams::PerTensor {
                scale: 0.5,
                zero_point: 0,
            },
        };
        assert_eq!(
            b.quantize(&[0.3, 0.0, -0.01], &[3], Rounding::HalfToEven),
            vec![1, 1, -1]
        );
        assert_eq!(b.dequantize(&[1, -1], &[2]), vec![0.5, -0.5]);
        let p = Quant::i8(QuantParams::PowerOfTwo { fix_pos: 3 });
        assert_eq!(
            p.quantize(&[0.1875, -0.1875], &[2], Rounding::HalfUp),
            vec![2, -1]
        );
    }
}

/// Properties of quantisation over random tensors and parameters: the round trip through
/// the integers lands on the grid, within half a step of the input inside the type's range
/// and at the nearer bound outside it, with ties broken as each rounding mode says.
#[cfg(test)]
mod properties {
    use super::*;
    use proptest::prelude::*;

    fn dtypes() -> impl Strategy<Value = DType> {
        prop_oneof![
            Just(DType::I8),
            Just(DType::U8),
            (2u8..=8, any::<bool>()).prop_map(|(bits, signed)| DType::Int { bits, signed }),
        ]
    }

    fn params() -> impl Strategy<Value = QuantParams> {
        prop_oneof![
            (1e-4f32..10.0, -20i32..20)
                .prop_map(|(scale, zero_point)| QuantParams::PerTensor { scale, zero_point }),
            (-6i32..12).prop_map(|fix_pos| QuantParams::PowerOfTwo { fix_pos }),
        ]
    }

    fn roundings() -> impl Strategy<Value = Rounding> {
        prop_oneof![
            Just(Rounding::HalfAwayFromZero),
            Just(Rounding::HalfToEven),
            Just(Rounding::HalfUp),
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(512))]

        #[test]
        fn the_round_trip_is_the_nearest_grid_point_clamped(
            dtype in dtypes(),
            params in params(),
            rounding in roundings(),
            x in prop::collection::vec(-3000.0f32..3000.0, 1..64),
        ) {
            let q = Quant { dtype, params };
            let (lo, hi) = q.range();
            let (s, zp) = q.scale_zp(0);
            let ints = q.quantize(&x, &[x.len()], rounding);
            let back = q.dequantize(&ints, &[x.len()]);
            for ((&v, &i), &b) in x.iter().zip(&ints).zip(&back) {
                prop_assert!((lo..=hi).contains(&(i as i64)), "{i} outside [{lo}, {hi}]");
                prop_assert_eq!(b, (s * (i as i64 - zp) as f64) as f32, "on the grid");
                // the exact quotient (f32 division as the quantiser does), against the
                // nearest integers below and above
                let t = (v / s as f32) as f64 + zp as f64;
                let (below, above) = (t.floor(), t.ceil());
                let want = if (below as i64) >= hi {
                    hi
                } else if (above as i64) <= lo {
                    lo
                } else {
                    let nearest = if t - below < above - t {
                        below
                    } else if t - below > above - t {
                        above
                    } else {
                        // a tie, exactly halfway, in the quotient's units
                        let k = t - zp as f64;
                        let r = match rounding {
                            Rounding::HalfAwayFromZero => k.signum() * k.abs().ceil(),
                            Rounding::HalfToEven => {
                                if k.floor() % 2.0 == 0.0 { k.floor() } else { k.ceil() }
                            }
                            Rounding::HalfUp => k.ceil(),
                        };
                        r + zp as f64
                    };
                    (nearest as i64).clamp(lo, hi)
                };
                prop_assert_eq!(i as i64, want, "x = {}, quotient {}", v, t);
            }
        }

        #[test]
        fn ties_round_as_each_mode_says(k in -300i64..300, fix_pos in -3i32..8) {
            // (k + 1/2) steps exactly: a tie under every fix position
            let q = Quant { dtype: DType::I32, params: QuantParams::PowerOfTwo { fix_pos } };
            let x = (k as f64 + 0.5) * 2f64.powi(-fix_pos);
            prop_assume!((x as f32) as f64 == x);
            let even = if k % 2 == 0 { k } else { k + 1 };
            for (rounding, want) in [
                (Rounding::HalfAwayFromZero, if k >= 0 { k + 1 } else { k }),
                (Rounding::HalfToEven, even),
                (Rounding::HalfUp, k + 1),
            ] {
                prop_assert_eq!(q.quantize(&[x as f32], &[1], rounding)[0] as i64, want, "{:?}", rounding);
            }
        }

        #[test]
        fn per_axis_parameters_apply_to_their_channel(
            scales in prop::collection::vec(1e-3f32..4.0, 1..6),
            inner in 1usize..5,
            seed in any::<u64>(),
        ) {
            let c = scales.len();
            let zero_points: Vec<i32> = (0..c).map(|k| (k as i32 * 7) % 11 - 5).collect();
            let q = Quant::i8(QuantParams::PerAxis { axis: 1, scales: scales.clone(), zero_points: zero_points.clone() });
            let shape = [2, c, inner];
            let n = 2 * c * inner;
            let x: Vec<f32> = (0..n)
                .map(|i| ((seed.wrapping_mul(i as u64 + 1) >> 40) as f32 / 65536.0) - 128.0)
                .collect();
            let ints = q.quantize(&x, &shape, Rounding::HalfToEven);
            for (i, (&v, &k)) in x.iter().zip(&ints).enumerate() {
                let ch = (i / inner) % c;
                let one = Quant::i8(QuantParams::PerTensor { scale: scales[ch], zero_point: zero_points[ch] });
                prop_assert_eq!(k, one.quantize(&[v], &[1], Rounding::HalfToEven)[0], "element {}", i);
            }
        }
    }
}
