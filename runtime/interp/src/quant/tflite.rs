//! TFLite's int8 reference kernels: CONV_2D / DEPTHWISE_CONV_2D / FULLY_CONNECTED with
//! per-channel requantisation, ADD / SUB with the 20-bit left shift, MUL, AVERAGE_POOL_2D,
//! LEAKY_RELU with its two multipliers and LOGISTIC through its float table. Everything
//! else int8 TFLite computes is shared with the DPU (see the parent module).

use super::arith::{Multiplier, rounded_average};
use super::{
    Arg, Numerics, QTensor, accumulate, bias_values, broadcast_pairs, channel_scales, requantize,
    require_8bit, tflite_bias, weight_annotation, weights, window_sums,
};
use crate::KernelError;
use trellis_ir::{BinaryOp, CoordTransform, Op, Quant, ResizeMode, TensorType, UnaryOp};

/// The TFLite kernel for `op`, or `None` when the shared kernel applies.
pub(super) fn kernel(
    op: &Op,
    args: &[Arg],
    oq: &[&Quant],
    out: &[&TensorType],
) -> Option<Result<Vec<QTensor>, KernelError>> {
    Some(match op {
        Op::Conv(_) | Op::Gemm(_) | Op::MatMul => {
            weighted(op, args, oq[0], out[0], oq[0].range(), None).map(|q| vec![q])
        }
        Op::Binary(b @ (BinaryOp::Add | BinaryOp::Sub)) => {
            add_sub(*b, args, oq[0], out[0]).map(|q| vec![q])
        }
        Op::Binary(BinaryOp::Mul) => mul(args, oq[0], out[0]).map(|q| vec![q]),
        Op::AveragePool {
            pool,
            count_include_pad,
        } => {
            if *count_include_pad && pool.pads.iter().any(|&p| p > 0) {
                return Some(Err(
                    "TFLite averages over the taps inside the image; count_include_pad with padding has no TFLite form".into(),
                ));
            }
            avg_pool(
                args,
                oq[0],
                out[0],
                pool.kernel,
                pool.strides,
                [pool.pads[0], pool.pads[1]],
            )
            .map(|q| vec![q])
        }
        Op::GlobalAveragePool => {
            let x = args[0].q()?;
            let k = [x.shape[2], x.shape[3]];
            avg_pool(args, oq[0], out[0], k, [1, 1], [0, 0]).map(|q| vec![q])
        }
        Op::LeakyRelu { alpha } => leaky_relu(*alpha, args, oq[0]).map(|q| vec![q]),
        Op::Resize(r) if r.mode == ResizeMode::Linear => {
            let mode = match r.coord {
                CoordTransform::HalfPixel | CoordTransform::PytorchHalfPixel => {
                    BilinearMode::HalfPixel
                }
                CoordTransform::AlignCorners => BilinearMode::AlignCorners,
                CoordTransform::Asymmetric => BilinearMode::Asymmetric,
                _ => return None,
            };
            let x = args[0].q()?;
            if x.shape.len() != 4 || x.shape[..2] != out[0].shape[..2] {
                return None;
            }
            let y = resize_bilinear(x, &out[0].shape, mode);
            Ok(vec![requantize(&y, oq[0], Numerics::Tflite)])
        }
        Op::Unary(UnaryOp::Sigmoid) => logistic(args, oq[0]).map(|q| vec![q]),
        Op::Unary(UnaryOp::HardSwish) => hard_swish(args, oq[0]).map(|q| vec![q]),
        _ => return None,
    })
}

/// CONV_2D / DEPTHWISE_CONV_2D / FULLY_CONNECTED, the requantised sums clamped to `range`
/// (the output type's range, or within it a fused activation's bounds).
pub(super) fn weighted(
    op: &Op,
    args: &[Arg],
    oq: &Quant,
    out: &TensorType,
    range: (i64, i64),
    cached: Option<&Requant>,
) -> Result<QTensor, KernelError> {
    let x = args[0].q().ok_or("the input must be an activation")?;
    require_8bit(&x.q)?;
    let (w, wt, _) = weights(op, args, Numerics::Tflite)?;
    let made;
    let rq = match cached {
        Some(r) => r,
        None => {
            made = requant(args, oq, w.rows)?;
            &made
        }
    };
    let zp_out = oq.scale_zp(0).1;
    // each channel's sums requantised in place as they are finished
    let requant =
        |c: usize, run: &mut [i32]| super::rescale(run, rq.mult[c], rq.bias[c], zp_out, range);
    let data = accumulate(op, x, &w, &wt.shape, out, &requant)?;
    Ok(QTensor {
        shape: out.shape.clone(),
        data,
        q: oq.clone(),
    })
}

/// How a weighted node's sums become its output, per output channel: TFLite's int32 bias
/// and the multiplier `input_scale · filter_scale[c] / output_scale` (from the f32 scales,
/// in f64). They depend on the annotations alone, so a [`super::WeightCache`] keeps them.
#[derive(Debug)]
pub(crate) struct Requant {
    mult: Vec<Multiplier>,
    bias: Vec<i32>,
}

/// The [`Requant`] of a weighted node with `channels` outputs, from its arguments and its
/// output annotation `oq`.
pub(super) fn requant(args: &[Arg], oq: &Quant, channels: usize) -> Result<Requant, KernelError> {
    let x = args[0].q().ok_or("the input must be an activation")?;
    let (_, wq) = weight_annotation(args)?;
    let (s_in, _) = x.scale_zp();
    let (s_out, _) = oq.scale_zp(0);
    let ws = channel_scales(wq, channels);
    let bias = match bias_values(args, channels)? {
        Some((b, _)) => tflite_bias(b, s_in as f32, &ws),
        None => vec![0; channels],
    };
    let mult = ws
        .iter()
        .map(|&w| Multiplier::new(s_in * w / s_out))
        .collect();
    Ok(Requant { mult, bias })
}

/// An operand of a binary op: a computed activation or a constant quantised on its own
/// annotation.
fn operand<'a>(a: &Arg<'a>) -> Result<std::borrow::Cow<'a, QTensor>, KernelError> {
    match a {
        Arg::Q(q) => Ok(std::borrow::Cow::Borrowed(q)),
        Arg::Const(t, Some(q)) | Arg::Packed(t, q, _) => {
            super::quantize_activation(t, q, trellis_ir::Rounding::HalfAwayFromZero)
                .map(std::borrow::Cow::Owned)
        }
        Arg::Const(_, None) => Err("a constant operand needs a quantisation annotation".into()),
    }
}

/// ADD / SUB int8 (`reference_integer_ops::Add`): both inputs shifted left by 20 bits,
/// rescaled to twice the larger input scale, summed and rescaled to the output.
fn add_sub(
    b: BinaryOp,
    args: &[Arg],
    oq: &Quant,
    out: &TensorType,
) -> Result<QTensor, KernelError> {
    let (x1, x2) = (operand(&args[0])?, operand(&args[1])?);
    let (s1, z1) = x1.scale_zp();
    let (s2, z2) = x2.scale_zp();
    let (so, zo) = oq.scale_zp(0);
    let twice_max = 2.0 * s1.max(s2);
    let m1 = Multiplier::new(s1 / twice_max);
    let m2 = Multiplier::new(s2 / twice_max);
    let mo = Multiplier::new(twice_max / ((1i64 << AddSub::LEFT_SHIFT) as f64 * so));
    let p = AddSub {
        zps: (z1 as i32, z2 as i32),
        ms: (m1, m2),
        mo,
        zo,
        range: oq.range(),
        sub: b == BinaryOp::Sub,
    };
    let data = if x1.shape == out.shape && x2.shape == out.shape {
        // Each input's rescaled value depends on that input alone: one table per input
        // (every stored integer of its type), then one rescale per element.
        let t1 = super::tabulate(&x1.q, |a| p.ms.0.apply((a - p.zps.0) << AddSub::LEFT_SHIFT));
        let t2 = super::tabulate(&x2.q, |c| p.ms.1.apply((c - p.zps.1) << AddSub::LEFT_SHIFT));
        match (t1, t2) {
            (Some(t1), Some(t2)) => {
                // the rescaled sums, then the output's rescale over all of them at once
                let mut raw: Vec<i32> = x1
                    .data
                    .iter()
                    .zip(&x2.data)
                    .map(|(&a, &c)| p.raw(t1.get(a), t2.get(c)))
                    .collect();
                super::rescale(&mut raw, p.mo, 0, p.zo, p.range);
                raw
            }
            _ => {
                let mut data = vec![0; x1.data.len()];
                add_sub_same(&mut data, &x1.data, &x2.data, &p);
                data
            }
        }
    } else {
        broadcast_pairs(&x1, &x2, &out.shape)
            .map(|(a, c)| p.apply(a, c))
            .collect()
    };
    Ok(QTensor {
        shape: out.shape.clone(),
        data,
        q: oq.clone(),
    })
}

/// MUL int8: `zp_out + (x1 − zp1)(x2 − zp2) · s1·s2/s_out`.
/// The constants of an int8 ADD / SUB.
struct AddSub {
    zps: (i32, i32),
    ms: (Multiplier, Multiplier),
    mo: Multiplier,
    zo: i64,
    range: (i64, i64),
    sub: bool,
}

impl AddSub {
    /// The headroom both inputs are shifted into before rescaling.
    const LEFT_SHIFT: i32 = 20;

    #[inline(always)]
    fn apply(&self, a: i32, c: i32) -> i32 {
        let v1 = self.ms.0.apply((a - self.zps.0) << Self::LEFT_SHIFT);
        let v2 = self.ms.1.apply((c - self.zps.1) << Self::LEFT_SHIFT);
        self.finish(v1, v2)
    }

    /// The sum (or difference) of the two rescaled inputs, before the output's rescale.
    #[inline(always)]
    fn raw(&self, v1: i32, v2: i32) -> i32 {
        if self.sub { v1 - v2 } else { v1 + v2 }
    }

    /// The output from the two rescaled inputs.
    #[inline(always)]
    fn finish(&self, v1: i32, v2: i32) -> i32 {
        let raw = self.raw(v1, v2);
        (self.mo.apply(raw) as i64 + self.zo).clamp(self.range.0, self.range.1) as i32
    }
}

crate::isa::by_level!(
    /// ADD / SUB of two operands of the output's shape.
    fn add_sub_same(dst: &mut [i32], a: &[i32], c: &[i32], p: &AddSub) => add_sub_same_body
);

#[inline(always)]
fn add_sub_same_body(dst: &mut [i32], a: &[i32], c: &[i32], p: &AddSub) {
    for ((d, &x), &y) in dst.iter_mut().zip(a).zip(c) {
        *d = p.apply(x, y);
    }
}

fn mul(args: &[Arg], oq: &Quant, out: &TensorType) -> Result<QTensor, KernelError> {
    let (x1, x2) = (operand(&args[0])?, operand(&args[1])?);
    let (s1, z1) = x1.scale_zp();
    let (s2, z2) = x2.scale_zp();
    let (so, zo) = oq.scale_zp(0);
    let m = Multiplier::new(s1 * s2 / so);
    let (lo, hi) = oq.range();
    let data = broadcast_pairs(&x1, &x2, &out.shape)
        .map(|(a, c)| {
            let (a, c) = (a - z1 as i32, c - z2 as i32);
            (m.apply(a * c) as i64 + zo).clamp(lo, hi) as i32
        })
        .collect();
    Ok(QTensor {
        shape: out.shape.clone(),
        data,
        q: oq.clone(),
    })
}

/// AVERAGE_POOL_2D int8: the sum of the taps inside the image divided by their count,
/// rounded half away from zero; the output keeps the input's mapping (requantised if the
/// annotation differs, which a TFLite model expresses with a QUANTIZE op).
fn avg_pool(
    args: &[Arg],
    oq: &Quant,
    out: &TensorType,
    kernel: [usize; 2],
    strides: [usize; 2],
    pads: [usize; 2],
) -> Result<QTensor, KernelError> {
    let x = args[0].q().ok_or("the input must be an activation")?;
    let data = window_sums(x, (out.shape[2], out.shape[3]), kernel, strides, pads)
        .into_iter()
        .map(|(sum, count)| rounded_average(sum as i32, count.max(1) as i32).clamp(-128, 127))
        .collect();
    let pooled = QTensor {
        shape: out.shape.clone(),
        data,
        q: x.q.clone(),
    };
    Ok(requantize(&pooled, oq, Numerics::Tflite))
}

/// How RESIZE_BILINEAR maps output to input coordinates.
#[derive(Clone, Copy, PartialEq, Eq)]
pub(super) enum BilinearMode {
    /// `half_pixel_centers`.
    HalfPixel,
    /// `align_corners`.
    AlignCorners,
    /// Neither.
    Asymmetric,
}

/// TFLite's `ComputeInterpolationValuesInteger`: the 10-bit fixed-point source coordinate
/// and its two neighbours (C++ division truncates toward zero).
fn interpolation(v: i32, scale_10: i32, mode: BilinearMode, size: i32) -> (i32, i32, i32) {
    let scaled = if mode == BilinearMode::HalfPixel {
        v * scale_10 + scale_10 / 2 - (1 << 9)
    } else {
        v * scale_10
    };
    let lower = (scaled / (1 << 10)).max(0);
    let upper = ((scaled + (1 << 10) - 1) / (1 << 10)).min(size - 1);
    (scaled, lower, upper)
}

/// RESIZE_BILINEAR int8 (`ResizeBilinearInteger`): a 10-bit fixed-point scale per axis
/// (`((1 << 10)·in + out/2) / out`, or `(in − 1)/(out − 1)` for align_corners), four int64
/// products of raw int8 values summed in 2^20 units and rounded half away from zero. The
/// output keeps the input's mapping.
pub(super) fn resize_bilinear(x: &QTensor, out_shape: &[usize], mode: BilinearMode) -> QTensor {
    let (n, c, h, w) = (x.shape[0], x.shape[1], x.shape[2] as i32, x.shape[3] as i32);
    let (oh, ow) = (out_shape[2] as i32, out_shape[3] as i32);
    let scale = |i: i32, o: i32| {
        if mode == BilinearMode::AlignCorners && o > 1 {
            ((1 << 10) * (i - 1) + (o - 1) / 2) / (o - 1)
        } else {
            ((1 << 10) * i + o / 2) / o
        }
    };
    let (sh, sw) = (scale(h, oh), scale(w, ow));
    let mut data = vec![0i32; n * c * (oh * ow) as usize];
    for p in 0..n * c {
        let plane = &x.data[p * (h * w) as usize..][..(h * w) as usize];
        for oy in 0..oh {
            let (iy, y0, y1) = interpolation(oy, sh, mode, h);
            let dy = (iy - (1 << 10) * y0) as i64;
            for ox in 0..ow {
                let (ix, x0, x1) = interpolation(ox, sw, mode, w);
                let dx = (ix - (1 << 10) * x0) as i64;
                let at = |y: i32, x: i32| plane[(y * w + x) as usize] as i64;
                let o20 = at(y0, x0) * ((1 << 10) - dy) * ((1 << 10) - dx)
                    + at(y1, x0) * dy * ((1 << 10) - dx)
                    + at(y0, x1) * ((1 << 10) - dy) * dx
                    + at(y1, x1) * dy * dx;
                let round = if o20 > 0 { 1i64 << 19 } else { -(1i64 << 19) };
                data[p * (oh * ow) as usize + (oy * ow + ox) as usize] =
                    ((o20 + round) / (1 << 20)) as i32;
            }
        }
    }
    QTensor {
        shape: out_shape.to_vec(),
        data,
        q: x.q.clone(),
    }
}

/// LEAKY_RELU int8: an identity multiplier `s_in/s_out` for x ≥ zp and `α·s_in/s_out` below,
/// each formed in f32 as TFLite's Prepare does.
fn leaky_relu(alpha: f32, args: &[Arg], oq: &Quant) -> Result<QTensor, KernelError> {
    let x = args[0].q().ok_or("the input must be an activation")?;
    let (si, zi) = x.scale_zp();
    let (so, zo) = oq.scale_zp(0);
    let identity = Multiplier::new((si as f32 / so as f32) as f64);
    let scaled = Multiplier::new((si as f32 * alpha / so as f32) as f64);
    let (lo, hi) = oq.range();
    let f = |v: i32| {
        let d = v - zi as i32;
        let m = if d >= 0 { identity } else { scaled };
        (m.apply(d) as i64 + zo).clamp(lo, hi) as i32
    };
    let data = super::map_by_table(&x.data, &x.q, f);
    Ok(QTensor {
        shape: x.shape.clone(),
        data,
        q: oq.clone(),
    })
}

/// LOGISTIC int8 through the 256-entry float table of `LUTPopulateInt8`:
/// `x = s_in·(q − zp_in)`, `y = 1/(1 + e^−x)`, `q_out = clamp(round(y · (1/s_out)) + zp_out)`,
/// all in f32.
fn logistic(args: &[Arg], oq: &Quant) -> Result<QTensor, KernelError> {
    let x = args[0].q().ok_or("the input must be an activation")?;
    require_8bit(&x.q)?;
    let (si, zi) = x.scale_zp();
    let (so, zo) = oq.scale_zp(0);
    let (lo, hi) = oq.range();
    let inv = 1.0f32 / so as f32;
    let lut: Vec<i32> = (-128i32..=127)
        .map(|q| {
            let xv = si as f32 * (q - zi as i32) as f32;
            let y = 1.0f32 / (1.0f32 + libm::expf(-xv));
            let r = (y * inv).round();
            ((r as i64) + zo).clamp(lo, hi) as i32
        })
        .collect();
    let data = x.data.iter().map(|&v| lut[(v + 128) as usize]).collect();
    Ok(QTensor {
        shape: x.shape.clone(),
        data,
        q: oq.clone(),
    })
}

/// gemmlowp's rounding doubling high multiply on int16 (ties toward +∞).
fn srdhm16(a: i16, b: i16) -> i16 {
    if a == i16::MIN && b == i16::MIN {
        return i16::MAX;
    }
    let ab = a as i32 * b as i32;
    let nudge = if ab >= 0 { 1 << 14 } else { 1 - (1 << 14) };
    ((ab + nudge) / (1 << 15)) as i16
}

/// The doubling high multiply on int16 that truncates toward zero (ARM's SQDMULH).
fn sdhm16(a: i16, b: i16) -> i16 {
    if a == i16::MIN && b == i16::MIN {
        return i16::MAX;
    }
    ((a as i32 * b as i32) / (1 << 15)) as i16
}

/// Rounding right shift on int16, ties away from zero.
fn rdbpot16(x: i16, e: i32) -> i16 {
    let (x, mask) = (x as i32, (1i32 << e) - 1);
    let rem = x & mask;
    let thr = (mask >> 1) + i32::from(x < 0);
    ((x >> e) + i32::from(rem > thr)) as i16
}

/// `x · 2^amount`, saturated to int16.
fn saturating_shl16(x: i16, amount: i32) -> i16 {
    (x as i64 * (1i64 << amount)).clamp(i16::MIN as i64, i16::MAX as i64) as i16
}

/// A Q31 multiplier reduced to Q15 as TFLite rounds it (saturating near the top).
fn q15(m: i32) -> i16 {
    if m >= i32::MAX - (1 << 15) {
        i16::MAX
    } else {
        ((m + (1 << 15)) >> 16) as i16
    }
}

/// HARD_SWISH int8 (`reference_ops::HardSwish`): the input on a "high-resolution" scale
/// (×2⁷) times a Q15 output multiplier, and a "relu-ish" factor in [0, 1] (the input
/// rescaled so that 3.0 is 2¹⁵, saturated, mapped from [−1, 1] to [0, 1]); their
/// truncating doubling product is shifted onto the output. The multipliers come from
/// f32 ratios (`in_scale/128 / out_scale` and `in_scale/128 / (3/32768)`).
fn hard_swish(args: &[Arg], oq: &Quant) -> Result<QTensor, KernelError> {
    let x = args[0].q().ok_or("the input must be an activation")?;
    require_8bit(&x.q)?;
    let (si, zi) = x.scale_zp();
    let (so, zo) = oq.scale_zp(0);
    let hires = (1.0f32 / 128.0) * si as f32;
    let out_m = hires / so as f32;
    let relu_m = hires / (3.0f32 / 32768.0);
    let (oq32, oexp) = super::arith::quantize_multiplier(out_m as f64);
    let (rq32, rexp) = super::arith::quantize_multiplier(relu_m as f64);
    if oexp > 0 {
        return Err(format!(
            "HARD_SWISH needs an output scale of at least the input's / 128 (multiplier exponent {oexp})"
        ).into());
    }
    let (om, rm) = (q15(oq32), q15(rq32));
    let (lo, hi) = oq.range();
    let data = x
        .data
        .iter()
        .map(|&v| {
            let input = (v - zi as i32) as i16;
            let hi_res = input.wrapping_mul(1 << 7);
            let pre_out = srdhm16(hi_res, om);
            let mut relu = hi_res;
            if rexp > 0 {
                relu = saturating_shl16(relu, rexp - 1);
            }
            relu = srdhm16(relu, rm);
            if rexp > 0 {
                relu = saturating_shl16(relu, 1);
            }
            if rexp < 0 {
                relu = rdbpot16(relu, -rexp);
            }
            let relu = ((relu as i32 + (1 << 15)) >> 1) as i16;
            let out = rdbpot16(sdhm16(relu, pre_out), -oexp) as i64 + zo;
            out.clamp(lo, hi) as i32
        })
        .collect();
    Ok(QTensor {
        shape: x.shape.clone(),
        data,
        q: oq.clone(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use trellis_ir::{Conv, QuantParams, Tensor};

    fn q(scale: f32, zp: i32) -> Quant {
        Quant::i8(QuantParams::PerTensor {
            scale,
            zero_point: zp,
        })
    }

    fn qt(shape: Vec<usize>, data: Vec<i32>, quant: Quant) -> QTensor {
        QTensor {
            shape,
            data,
            q: quant,
        }
    }

    #[test]
    fn conv_requantises_per_channel_with_bias() {
        // One input channel, two output channels, 1×1 kernel, 2 pixels.
        // x: scale 0.5, zp -10; q = [-10, 0] → real [0, 5].
        // w channel 0: 1.0 (scale 1/127 → q 127); channel 1: -0.5 (scale 0.5/127 → q -127).
        // bias [0.25, 1.0] → int32 round(0.25 / (0.5 · 1/127)) = round(63.5) = 64,
        // round(1.0 / (0.5 · 0.5/127)) = 508.
        // acc ch0 = 127·[0, 10] + 64 = [64, 1334]; eff = 0.5·(1/127)/0.1 = 0.03937…
        // out = round(acc · eff) + zp_out(3) = [round(2.5197), round(52.52)] + 3 = [6, 56].
        // ch1: acc = -127·[0, 10] + 508 = [508, -762]; eff = 0.5·(0.5/127)/0.1 = 0.019685…
        // out = [round(10.0), round(-15.0)] + 3 = [13, -12].
        let x = qt(vec![1, 1, 1, 2], vec![-10, 0], q(0.5, -10));
        let w = Tensor::from_f32(vec![2, 1, 1, 1], vec![1.0, -0.5]);
        let wq = Quant::i8(QuantParams::PerAxis {
            axis: 0,
            scales: vec![1.0 / 127.0, 0.5 / 127.0],
            zero_points: vec![0, 0],
        });
        let b = Tensor::from_f32(vec![2], vec![0.25, 1.0]);
        let op = Op::Conv(Conv {
            kernel: [1, 1],
            strides: [1, 1],
            pads: [0; 4],
            dilations: [1, 1],
            group: 1,
        });
        let out = TensorType::f32(vec![1, 2, 1, 2]);
        let args = [Arg::Q(&x), Arg::Const(&w, Some(&wq)), Arg::Const(&b, None)];
        let y = kernel(&op, &args, &[&q(0.1, 3)], &[&out]).unwrap().unwrap();
        assert_eq!(y[0].data, vec![6, 56, 13, -12]);
    }

    #[test]
    fn add_follows_the_twenty_bit_recipe() {
        // s1 = 0.1, s2 = 0.2, s_out = 0.3: twice_max = 0.4; m1 = 0.25, m2 = 0.5,
        // mo = 0.4 / (2^20 · 0.3). x1 = 7 (0.7), x2 = 4 (0.8): exact sum 1.5 / 0.3 = 5.
        // v1 = 7·2^20·0.25 = 1835008, v2 = 4·2^20·0.5 = 2097152, sum 3932160,
        // · 0.4/(2^20·0.3) = 5.0 → 5 + zp 1 = 6.
        let x1 = qt(vec![1], vec![7], q(0.1, 0));
        let x2 = qt(vec![1], vec![4], q(0.2, 0));
        let out = TensorType::f32(vec![1]);
        let y = kernel(
            &Op::Binary(BinaryOp::Add),
            &[Arg::Q(&x1), Arg::Q(&x2)],
            &[&q(0.3, 1)],
            &[&out],
        )
        .unwrap()
        .unwrap();
        assert_eq!(y[0].data, vec![6]);
        // Broadcasting a [1] operand over [3]; SUB.
        let x3 = qt(vec![3], vec![10, 0, -10], q(0.1, 0));
        let out3 = TensorType::f32(vec![3]);
        let y = kernel(
            &Op::Binary(BinaryOp::Sub),
            &[Arg::Q(&x3), Arg::Q(&x2)],
            &[&q(0.1, 0)],
            &[&out3],
        )
        .unwrap()
        .unwrap();
        // 1.0 - 0.8 = 0.2 → 2; 0 - 0.8 → -8; -1.0 - 0.8 → -18.
        assert_eq!(y[0].data, vec![2, -8, -18]);
    }

    #[test]
    fn average_pool_rounds_half_away_over_in_image_taps() {
        // 2×2 plane [1, 2; 3, 5] with a 2×2 window, stride 1, pad 1 (top/left): the first
        // output sees only 1 → 1; the centre sees all: 11/4 = 2.75 → 3.
        let x = qt(vec![1, 1, 2, 2], vec![1, 2, 3, 5], q(0.5, 0));
        let out = TensorType::f32(vec![1, 1, 2, 2]);
        let y = avg_pool(&[Arg::Q(&x)], &q(0.5, 0), &out, [2, 2], [1, 1], [1, 1]).unwrap();
        // Windows: (−1,−1): {1} → 1; (−1,0): {1,2} → 1.5 → 2; (0,−1): {1,3} → 2;
        // (0,0): {1,2,3,5} → 2.75 → 3.
        assert_eq!(y.data, vec![1, 2, 2, 3]);
        let neg = qt(vec![1, 1, 1, 2], vec![-1, -2], q(0.5, 0));
        let out = TensorType::f32(vec![1, 1, 1, 1]);
        let y = avg_pool(&[Arg::Q(&neg)], &q(0.5, 0), &out, [1, 2], [1, 1], [0, 0]).unwrap();
        assert_eq!(y.data, vec![-2]); // −1.5 → −2
    }

    #[test]
    fn bilinear_resize_follows_the_ten_bit_recipe() {
        // 1×2 → 1×4, half-pixel: scale_10 = (1024·2 + 2)/4 = 512; source x = 512·x − 256.
        // x = 0: −256 → x0 = max(−256/1024, 0) = 0 (truncation), x1 = 0, dx = −256:
        // weights 1280 and −256 on the same pixel → the pixel itself. x = 1: 256 → x0 0,
        // x1 1, dx 256: (10·768 + 30·256)·1024 / 2^20 = 15. x = 2: 768 → 25.
        // x = 3: 1280 → x0 1, x1 min(2, 1) = 1 → 30.
        let x = qt(vec![1, 1, 1, 2], vec![10, 30], q(0.1, 0));
        let y = resize_bilinear(&x, &[1, 1, 1, 4], BilinearMode::HalfPixel);
        assert_eq!(y.data, vec![10, 15, 25, 30]);
        // Asymmetric: scale 512, x = 1 → 512 → x0 0, x1 1, dx 512 → 20; x = 3 → 1536 →
        // x0 1, x1 1 → 30. Rounding half away from zero on a negative sum: −11 and −12
        // at dx 512 give −11.5 → −12.
        let y = resize_bilinear(&x, &[1, 1, 1, 4], BilinearMode::Asymmetric);
        assert_eq!(y.data, vec![10, 20, 30, 30]);
        let neg = qt(vec![1, 1, 1, 2], vec![-11, -12], q(0.1, 0));
        let y = resize_bilinear(&neg, &[1, 1, 1, 4], BilinearMode::Asymmetric);
        assert_eq!(y.data[1], -12);
        // Align corners 2 → 3: scale (1024 + 1)/2 = 512; x = 1 → 512 → 20.
        let y = resize_bilinear(&x, &[1, 1, 1, 3], BilinearMode::AlignCorners);
        assert_eq!(y.data, vec![10, 20, 30]);
    }

    #[test]
    fn logistic_table_and_leaky_relu() {
        let x = qt(vec![3], vec![-128, 0, 127], q(0.0625, 0));
        let y = logistic(&[Arg::Q(&x)], &q(1.0 / 256.0, -128)).unwrap();
        // x = −8: σ = 0.000335 → round(0.0859) = 0 → −128; x = 0: 0.5 → 128 − 128 = 0;
        // x = 7.9375: σ = 0.999643 → round(255.9) = 256 → 128, clamped to 127.
        assert_eq!(y.data, vec![-128, 0, 127]);
        let x = qt(vec![2], vec![-20, 20], q(0.1, 0));
        let y = leaky_relu(0.1, &[Arg::Q(&x)], &q(0.1, 0)).unwrap();
        assert_eq!(y.data, vec![-2, 20]);
    }
}
