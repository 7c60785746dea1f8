//! QONNX quantisers and FINN's multi-threshold activation, operation for operation as
//! qonnx's executor computes them (qonnx 1.0.0, `qonnx.custom_op.general`): every step in
//! f32, in qonnx's order (divide by the scale, add the zero point, clamp, then round;
//! rescale), so a value that lands on a rounding boundary lands there here too. The
//! conformance test runs both on the same inputs and compares bit patterns.

use crate::{KernelError, KernelResult, f32s, movement};
use trellis_ir::qonnx::int_range;
use trellis_ir::{
    Im2Col, IntQuant, MultiThreshold, Pool, RoundingMode, Tensor, TensorType, Trunc, TruncVersion,
};

/// NumPy's `sign` on f32: −1, +1, or the zero/NaN itself.
fn sign(x: f32) -> f32 {
    if x > 0.0 {
        1.0
    } else if x < 0.0 {
        -1.0
    } else if x.is_nan() {
        x
    } else {
        0.0
    }
}

/// Rounds `x` as qonnx's `resolve_rounding_mode` does, in f32.
pub fn round(mode: RoundingMode, x: f32) -> f32 {
    match mode {
        RoundingMode::HalfEven => x.round_ties_even(),
        RoundingMode::Ceil => x.ceil(),
        RoundingMode::Floor => x.floor(),
        RoundingMode::Up => sign(x) * x.abs().ceil(),
        RoundingMode::Down => x.trunc(),
        RoundingMode::HalfUp => sign(x) * (x.abs() + 0.5).floor(),
        RoundingMode::HalfDown => sign(x) * (x.abs() - 0.5).ceil(),
    }
}

/// A parameter input broadcast onto the shape of `x`.
fn spread(p: &Tensor, x: &Tensor) -> Result<Vec<f32>, KernelError> {
    Ok(f32s(&movement::broadcast_to(p, &x.shape))?.to_vec())
}

/// The single number of a bit-width input.
fn width(t: &Tensor, what: &str) -> Result<f32, KernelError> {
    match f32s(t)? {
        [w] if w.is_finite() && *w >= 1.0 && *w <= 32.0 && w.fract() == 0.0 => Ok(*w),
        [w] => Err(format!("{what} {w} is not a whole number of bits from 1 to 32").into()),
        _ => Err(format!("{what} must be one number").into()),
    }
}

/// `Quant`: inputs `x`, `scale`, `zeropt`, `bitwidth`.
pub fn int_quant(q: &IntQuant, x: &[&Tensor]) -> KernelResult {
    let (xs, scale, zp) = (f32s(x[0])?, spread(x[1], x[0])?, spread(x[2], x[0])?);
    let bits = width(x[3], "bit width")?;
    let bipolar = bits == 1.0 && q.signed;
    let (lo, hi) = q.range(bits as u32);
    let (lo, hi) = (lo as f32, hi as f32);
    let out = xs
        .iter()
        .zip(scale.iter().zip(&zp))
        .map(|(&v, (&s, &z))| {
            let mut y = v / s + z;
            if bipolar {
                y = if y >= 0.0 { 1.0 } else { -1.0 };
            } else {
                if y > hi {
                    y = hi;
                }
                if y < lo {
                    y = lo;
                }
                y = round(q.rounding, y);
            }
            (y - z) * s
        })
        .collect();
    Ok(vec![Tensor::from_f32(x[0].shape.clone(), out)])
}

/// `BipolarQuant`: inputs `x`, `scale`; `x ≥ 0` gives `+scale`, anything else `−scale`.
pub fn bipolar_quant(x: &[&Tensor]) -> KernelResult {
    let (xs, scale) = (f32s(x[0])?, spread(x[1], x[0])?);
    let out = xs
        .iter()
        .zip(&scale)
        .map(|(&v, &s)| if v >= 0.0 { s } else { -s })
        .collect();
    Ok(vec![Tensor::from_f32(x[0].shape.clone(), out)])
}

/// `Trunc` (v1 or v2, see [`TruncVersion`]).
pub fn trunc(t: &Trunc, x: &[&Tensor]) -> KernelResult {
    let (xs, scale, zp) = (f32s(x[0])?, spread(x[1], x[0])?, spread(x[2], x[0])?);
    // qonnx reads the input width but computes nothing from it; it must still be one
    // whole number of bits
    let in_bits = width(x[3], "input bit width")?;
    let out = match t.version {
        TruncVersion::V1 => {
            let out_bits = width(x[4], "output bit width")?;
            let shift = libm::powf(2.0, in_bits - out_bits);
            xs.iter()
                .zip(scale.iter().zip(&zp))
                .map(|(&v, (&s, &z))| {
                    let y = (v / s + z).round_ties_even() / shift;
                    (round(t.rounding, y) - z) * s
                })
                .collect()
        }
        TruncVersion::V2 { signed, narrow } => {
            let out_scale = spread(x[4], x[0])?;
            let out_bits = width(x[5], "output bit width")?;
            let (lo, hi) = int_range(signed, narrow, out_bits as u32);
            let (lo, hi) = (lo as f32, hi as f32);
            xs.iter()
                .enumerate()
                .map(|(i, &v)| {
                    let (s, z, os) = (scale[i], zp[i], out_scale[i]);
                    let shift = libm::powf(2.0, libm::log2f(os / s).round_ties_even());
                    let mut y = (v / s + z).round_ties_even() / shift;
                    if y > hi {
                        y = hi;
                    }
                    if y < lo {
                        y = lo;
                    }
                    (round(t.rounding, y) - z / shift) * os
                })
                .collect()
        }
    };
    Ok(vec![Tensor::from_f32(x[0].shape.clone(), out)])
}

/// `MultiThreshold`: inputs `x` and `thresholds` `[C or 1, N]`; each element becomes
/// `out_scale · (number of its channel's thresholds it is ≥ to) + out_bias`.
pub fn multithreshold(m: &MultiThreshold, x: &[&Tensor]) -> KernelResult {
    let (xs, th) = (f32s(x[0])?, f32s(x[1])?);
    let shape = &x[0].shape;
    let (sets, n) = (x[1].shape[0], x[1].shape[1]);
    let c = shape[m.channel_axis];
    let inner: usize = shape[m.channel_axis + 1..].iter().product();
    let out = xs
        .iter()
        .enumerate()
        .map(|(i, &v)| {
            let ch = if sets == 1 { 0 } else { (i / inner) % c };
            let count = th[ch * n..(ch + 1) * n].iter().filter(|&&t| v >= t).count();
            m.out_scale * count as f32 + m.out_bias
        })
        .collect();
    Ok(vec![Tensor::from_f32(shape.clone(), out)])
}

/// `Im2Col` on an NHWC input: row `(n, oh, ow)` holds the receptive field in kernel row,
/// kernel column, channel order; padded pixels are `pad_value`.
pub fn im2col(c: &Im2Col, x: &Tensor, out: &TensorType) -> KernelResult {
    let xs = f32s(x)?;
    let [n, h, w, ch] = [x.shape[0], x.shape[1], x.shape[2], x.shape[3]];
    let [oh, ow] = [out.shape[1], out.shape[2]];
    let pad = c.pad_value as f32;
    let mut v = Vec::with_capacity(out.shape.iter().product());
    for b in 0..n {
        for oy in 0..oh {
            for ox in 0..ow {
                for ky in 0..c.kernel[0] {
                    let y = (oy * c.strides[0] + ky * c.dilations[0]) as isize - c.pads[0] as isize;
                    for kx in 0..c.kernel[1] {
                        let xx =
                            (ox * c.strides[1] + kx * c.dilations[1]) as isize - c.pads[1] as isize;
                        if y < 0 || xx < 0 || y as usize >= h || xx as usize >= w {
                            v.extend(std::iter::repeat_n(pad, ch));
                        } else {
                            let at = ((b * h + y as usize) * w + xx as usize) * ch;
                            v.extend_from_slice(&xs[at..at + ch]);
                        }
                    }
                }
            }
        }
    }
    Ok(vec![Tensor::from_f32(out.shape.clone(), v)])
}

/// `MaxPoolNHWC`: the NCHW max pool of the input transposed to NCHW, transposed back (as
/// qonnx executes it).
pub fn max_pool_nhwc(p: &Pool, x: &Tensor, out: &TensorType) -> KernelResult {
    let nchw = movement::transpose(x, &[0, 3, 1, 2]);
    let s = &out.shape;
    let ty = TensorType::new(out.dtype, vec![s[0], s[3], s[1], s[2]]);
    let y = crate::pool::max_pool(p, &nchw, &ty)?;
    Ok(vec![movement::transpose(&y[0], &[0, 2, 3, 1])])
}

/// `GlobalAccPool`: each channel's sum over the H and W axes of an NHWC input, added in
/// f64 in pixel order (exact for the integers it is given), then rounded to f32 once.
pub fn global_acc_pool(x: &Tensor) -> KernelResult {
    let xs = f32s(x)?;
    let (n, pixels, c) = (x.shape[0], x.shape[1] * x.shape[2], x.shape[3]);
    let mut out = vec![0f32; n * c];
    for b in 0..n {
        let mut acc = vec![0f64; c];
        for p in 0..pixels {
            let row = &xs[(b * pixels + p) * c..(b * pixels + p + 1) * c];
            for (a, &v) in acc.iter_mut().zip(row) {
                *a += f64::from(v);
            }
        }
        for (o, a) in out[b * c..(b + 1) * c].iter_mut().zip(acc) {
            *o = a as f32;
        }
    }
    Ok(vec![Tensor::from_f32(vec![n, 1, 1, c], out)])
}

/// `XnorPopcountMatMul`: inputs of {0, 1} standing for ±1; the product of the ±1 values
/// plus `K`, halved — the count of agreeing positions. Every step is exact in f32.
pub fn xnor_popcount(a: &Tensor, b: &Tensor) -> KernelResult {
    let (av, bv) = (f32s(a)?, f32s(b)?);
    let (k, n) = (b.shape[0], b.shape[1]);
    let rows = av.len() / k;
    let mut out = Vec::with_capacity(rows * n);
    for r in 0..rows {
        let row = &av[r * k..(r + 1) * k];
        for j in 0..n {
            let dot: f32 = (0..k)
                .map(|i| (2.0 * row[i] - 1.0) * (2.0 * bv[i * n + j] - 1.0))
                .sum();
            out.push((dot + k as f32) * 0.5);
        }
    }
    let mut shape = a.shape.clone();
    *shape.last_mut().expect("rank ≥ 1") = n;
    Ok(vec![Tensor::from_f32(shape, out)])
}

/// `TopK`: the `k` largest (or smallest) values along `axis`, sorted, and their indices
/// (i64); equal values keep the lower index first, as onnxruntime does.
pub fn top_k(x: &Tensor, k: usize, axis: usize, largest: bool) -> KernelResult {
    let xs = f32s(x)?;
    let shape = &x.shape;
    let len = shape[axis];
    let inner: usize = shape[axis + 1..].iter().product();
    let outer: usize = shape[..axis].iter().product();
    let mut out_shape = shape.clone();
    out_shape[axis] = k;
    let (mut vals, mut idx) = (vec![0f32; outer * k * inner], vec![0i64; outer * k * inner]);
    for o in 0..outer {
        for i in 0..inner {
            let at = |j: usize| xs[(o * len + j) * inner + i];
            let mut order: Vec<usize> = (0..len).collect();
            order.sort_by(|&p, &q| {
                let c = at(p).total_cmp(&at(q));
                (if largest { c.reverse() } else { c }).then(p.cmp(&q))
            });
            for (r, &j) in order.iter().take(k).enumerate() {
                vals[(o * k + r) * inner + i] = at(j);
                idx[(o * k + r) * inner + i] = j as i64;
            }
        }
    }
    Ok(vec![
        Tensor::from_f32(out_shape.clone(), vals),
        Tensor::from_i64(out_shape, idx),
    ])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn global_acc_pool_sums_each_channel_over_the_plane() {
        // FINN's GlobalAccPool.execute_node: np.sum over axes 1 and 2 of an NHWC map; two
        // frames of 2 × 2 pixels, 3 channels, x = 0, 1, …, 23
        let x = Tensor::from_f32(vec![2, 2, 2, 3], (0..24).map(|v| v as f32).collect());
        let y = global_acc_pool(&x).unwrap().remove(0);
        assert_eq!(y.shape.to_vec(), vec![2, 1, 1, 3]);
        // channel c of frame b: Σ_p (12b + 3p + c) over p = 0..4
        let want: Vec<f32> = (0..2)
            .flat_map(|b| {
                (0..3).map(move |c| (0..4).map(|p| 12 * b + 3 * p + c).sum::<i32>() as f32)
            })
            .collect();
        assert_eq!(y.as_f32().unwrap(), &want[..]);
    }

    #[test]
    fn rounding_modes_match_numpy_formulas() {
        // values with ties and both signs; expected columns computed by hand from qonnx's
        // NumPy definitions
        let xs = [-2.5f32, -1.5, -0.5, 0.5, 1.5, 2.5, -1.2, 1.7];
        let want: [(RoundingMode, [f32; 8]); 7] = [
            (RoundingMode::HalfEven, [-2., -2., -0., 0., 2., 2., -1., 2.]),
            (RoundingMode::Ceil, [-2., -1., -0., 1., 2., 3., -1., 2.]),
            (RoundingMode::Floor, [-3., -2., -1., 0., 1., 2., -2., 1.]),
            (RoundingMode::Up, [-3., -2., -1., 1., 2., 3., -2., 2.]),
            (RoundingMode::Down, [-2., -1., -0., 0., 1., 2., -1., 1.]),
            (RoundingMode::HalfUp, [-3., -2., -1., 1., 2., 3., -1., 2.]),
            (RoundingMode::HalfDown, [-2., -1., -0., 0., 1., 2., -1., 2.]),
        ];
        for (mode, w) in want {
            let got: Vec<f32> = xs.iter().map(|&x| round(mode, x)).collect();
            assert_eq!(got, w, "{mode}");
        }
    }

    #[test]
    fn quant_clamps_before_rounding() {
        // the notes' executed example: scale 0.5, 4-bit signed, not narrow
        let x = Tensor::from_f32(vec![6], vec![-10.0, -1.25, -0.25, 0.25, 0.75, 10.0]);
        let s = Tensor::scalar_f32(0.5);
        let z = Tensor::scalar_f32(0.0);
        let b = Tensor::scalar_f32(4.0);
        let q = IntQuant {
            signed: true,
            narrow: false,
            rounding: RoundingMode::HalfEven,
        };
        let y = int_quant(&q, &[&x, &s, &z, &b]).unwrap();
        assert_eq!(y[0].as_f32().unwrap(), [-4.0, -1.0, -0.0, 0.0, 1.0, 3.5]);
    }
}
