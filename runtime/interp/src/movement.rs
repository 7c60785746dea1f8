//! Data movement: broadcasting, transpose, concat, split, slice, pad, gather, tile and
//! resize. These kernels work on any element type by computing, for every output element,
//! the index of the input element it copies.

use crate::{KernelResult, f32s};
pub use trellis_ir::index::{broadcast_index, multi_index, strided_index};
use trellis_ir::{
    CoordTransform, NearestMode, PadMode, Resize, ResizeMode, Shape, SliceAxis, Tensor, TensorData,
    TensorType, strides,
};

fn with_data(t: &Tensor, shape: Shape, data: TensorData) -> Tensor {
    Tensor {
        dtype: t.dtype,
        shape,
        data,
    }
}

/// Broadcasts `x` to `shape`.
pub fn broadcast_to(x: &Tensor, shape: &[usize]) -> Tensor {
    if x.shape == shape {
        return x.clone();
    }
    with_data(
        x,
        shape.to_vec(),
        x.data.gather(&broadcast_index(&x.shape, shape)),
    )
}

/// Permutes axes.
pub fn transpose(x: &Tensor, perm: &[usize]) -> Tensor {
    let st = strides(&x.shape);
    let out_shape: Shape = perm.iter().map(|&p| x.shape[p]).collect();
    let pst: Vec<usize> = perm.iter().map(|&p| st[p]).collect();
    with_data(
        x,
        out_shape.clone(),
        x.data.gather(&strided_index(&out_shape, &pst, 0)),
    )
}

/// Joins tensors along `axis`.
pub fn concat(xs: &[&Tensor], axis: usize, out: &TensorType) -> KernelResult {
    let outer: usize = out.shape[..axis].iter().product();
    let mut parts = Vec::new();
    for o in 0..outer {
        for x in xs {
            let inner: usize = x.shape[axis..].iter().product();
            let idx: Vec<usize> = (o * inner..(o + 1) * inner).collect();
            parts.push(x.data.gather(&idx));
        }
    }
    let refs: Vec<&TensorData> = parts.iter().collect();
    let data = if refs.is_empty() {
        xs[0].data.gather(&[])
    } else {
        TensorData::concat(&refs).ok_or("inputs have different element types")?
    };
    Ok(vec![with_data(xs[0], out.shape.clone(), data)])
}

/// Splits along `axis` into pieces of the given sizes.
pub fn split(x: &Tensor, axis: usize, sizes: &[usize]) -> Vec<Tensor> {
    let st = strides(&x.shape);
    let mut start = 0;
    sizes
        .iter()
        .map(|&len| {
            let mut shape = x.shape.clone();
            shape[axis] = len;
            let t = with_data(
                x,
                shape.clone(),
                x.data.gather(&strided_index(&shape, &st, start * st[axis])),
            );
            start += len;
            t
        })
        .collect()
}

/// Strided slice with normalised bounds.
pub fn slice(x: &Tensor, axes: &[SliceAxis], out: &TensorType) -> Tensor {
    let st = strides(&x.shape);
    // Per-axis list of source coordinates.
    let mut coords: Vec<Vec<usize>> = x.shape.iter().map(|&d| (0..d).collect()).collect();
    for a in axes {
        coords[a.axis] = (0..a.len())
            .map(|i| (a.start + i as i64 * a.step) as usize)
            .collect();
    }
    let idx = multi_index(&out.shape, &coords, &st);
    with_data(x, out.shape.clone(), x.data.gather(&idx))
}

/// Pads (or crops, for negative amounts) every axis.
pub fn pad(x: &Tensor, pads: &[i64], mode: PadMode, value: f32, out: &TensorType) -> KernelResult {
    let r = x.shape.len();
    let st = strides(&x.shape);
    if mode != PadMode::Constant && x.numel() == 0 {
        return Err("cannot reflect or replicate an empty tensor".into());
    }
    // Per axis, the source coordinate of each output coordinate, or None for fill.
    let mut coords: Vec<Vec<Option<usize>>> = Vec::with_capacity(r);
    for a in 0..r {
        let len = x.shape[a] as i64;
        let v: Vec<Option<usize>> = (0..out.shape[a] as i64)
            .map(|o| {
                let i = o - pads[a];
                if (0..len).contains(&i) {
                    return Some(i as usize);
                }
                match mode {
                    PadMode::Constant => None,
                    PadMode::Edge => Some(i.clamp(0, len - 1) as usize),
                    PadMode::Reflect => {
                        if len == 1 {
                            return Some(0);
                        }
                        let period = 2 * (len - 1);
                        let mut m = i.rem_euclid(period);
                        if m >= len {
                            m = period - m;
                        }
                        Some(m as usize)
                    }
                }
            })
            .collect();
        coords.push(v);
    }
    let n = out.numel();
    let mut idx = Vec::with_capacity(n);
    let mut c = vec![0usize; r];
    for _ in 0..n {
        let mut src = Some(0usize);
        for a in 0..r {
            src = match (src, coords[a][c[a]]) {
                (Some(s), Some(i)) => Some(s + i * st[a]),
                _ => None,
            };
        }
        idx.push(src);
        for a in (0..r).rev() {
            c[a] += 1;
            if c[a] < out.shape[a] {
                break;
            }
            c[a] = 0;
        }
    }
    // Gather from [x, fill] so the fill value takes index numel(x).
    let fill = Tensor::scalar_f32(value).cast(x.dtype);
    let both = TensorData::concat(&[&x.data, &fill.data]).ok_or("pad value type")?;
    let k = x.numel();
    let flat: Vec<usize> = idx.into_iter().map(|s| s.unwrap_or(k)).collect();
    Ok(vec![with_data(x, out.shape.clone(), both.gather(&flat))])
}

/// Takes entries along `axis`.
pub fn gather(x: &Tensor, axis: usize, indices: &[usize], indices_shape: &[usize]) -> Tensor {
    let outer: usize = x.shape[..axis].iter().product();
    let inner: usize = x.shape[axis + 1..].iter().product();
    let len = x.shape[axis];
    let mut idx = Vec::with_capacity(outer * indices.len() * inner);
    for o in 0..outer {
        for &i in indices {
            let base = (o * len + i) * inner;
            idx.extend(base..base + inner);
        }
    }
    let mut shape: Shape = x.shape[..axis].to_vec();
    shape.extend_from_slice(indices_shape);
    shape.extend_from_slice(&x.shape[axis + 1..]);
    with_data(x, shape, x.data.gather(&idx))
}

/// Repeats along every axis.
pub fn tile(x: &Tensor, repeats: &[usize]) -> Tensor {
    let st = strides(&x.shape);
    let shape: Shape = x.shape.iter().zip(repeats).map(|(a, b)| a * b).collect();
    let coords: Vec<Vec<usize>> = x
        .shape
        .iter()
        .zip(&shape)
        .map(|(&d, &o)| (0..o).map(|i| i % d.max(1)).collect())
        .collect();
    with_data(
        x,
        shape.clone(),
        x.data.gather(&multi_index(&shape, &coords, &st)),
    )
}

/// The scale the coordinate transform divides by, in f64: the exact ratio `out / in` when
/// the f32 scale is that ratio (the model gave sizes), otherwise the model's scale.
fn exact_scale(len_in: usize, len_out: usize, scale: f32) -> f64 {
    let ratio = len_out as f64 / len_in as f64;
    if ratio as f32 == scale {
        ratio
    } else {
        scale as f64
    }
}

/// Input coordinate of output coordinate `o` along an axis of `len_in` → `len_out`.
/// Computed in f64 with the exact `out / in` ratio, so nearest-neighbour ties (an exact .5)
/// resolve as onnxruntime and the ONNX reference do rather than by f32 rounding noise;
/// `half_pixel_symmetric` is evaluated in f32, which is what onnxruntime matches.
fn source_coord(coord: CoordTransform, o: usize, len_in: usize, len_out: usize, scale: f32) -> f64 {
    let o = o as f64;
    let s = exact_scale(len_in, len_out, scale);
    match coord {
        CoordTransform::HalfPixel => (o + 0.5) / s - 0.5,
        CoordTransform::PytorchHalfPixel => {
            if len_out > 1 {
                (o + 0.5) / s - 0.5
            } else {
                0.0
            }
        }
        CoordTransform::AlignCorners => {
            if len_out == 1 {
                0.0
            } else {
                o * (len_in as f64 - 1.0) / (len_out as f64 - 1.0)
            }
        }
        CoordTransform::Asymmetric => o / s,
        CoordTransform::TfHalfPixelForNn => (o + 0.5) / s,
        CoordTransform::HalfPixelSymmetric => {
            // In f32, as onnxruntime evaluates it.
            let (o, scale) = (o as f32, scale);
            let adjustment = len_out as f32 / (scale * len_in as f32);
            let center = len_in as f32 / 2.0;
            let offset = center * (1.0 - adjustment);
            (offset + (o + 0.5) / scale - 0.5) as f64
        }
    }
}

/// `Resize` in nearest or (multi)linear mode. Linear interpolation is applied axis by
/// axis, which equals ONNX's multilinear rule.
pub fn resize(r: &Resize, x: &Tensor) -> KernelResult {
    match r.mode {
        ResizeMode::Nearest => {
            let st = strides(&x.shape);
            let coords: Vec<Vec<usize>> = (0..x.shape.len())
                .map(|a| {
                    let (li, lo) = (x.shape[a], r.out_shape[a]);
                    (0..lo)
                        .map(|o| {
                            if li == lo && r.scales[a] == 1.0 {
                                return o;
                            }
                            let c = source_coord(r.coord, o, li, lo, r.scales[a]);
                            let i = match r.nearest {
                                NearestMode::RoundPreferFloor => {
                                    if c.fract() == 0.5 {
                                        c.floor()
                                    } else {
                                        c.round()
                                    }
                                }
                                NearestMode::RoundPreferCeil => c.round(),
                                NearestMode::Floor => c.floor(),
                                NearestMode::Ceil => c.ceil(),
                            };
                            (i.max(0.0) as usize).min(li - 1)
                        })
                        .collect()
                })
                .collect();
            let idx = multi_index(&r.out_shape, &coords, &st);
            Ok(vec![with_data(x, r.out_shape.clone(), x.data.gather(&idx))])
        }
        ResizeMode::Linear => {
            let mut cur = Tensor::from_f32(x.shape.clone(), f32s(x)?.to_vec());
            for a in 0..x.shape.len() {
                let (li, lo) = (x.shape[a], r.out_shape[a]);
                if li == lo && r.scales[a] == 1.0 {
                    continue;
                }
                cur = linear_axis(&cur, a, lo, |o| {
                    source_coord(r.coord, o, li, lo, r.scales[a]).clamp(0.0, li as f64 - 1.0)
                });
            }
            Ok(vec![cur])
        }
    }
}

fn linear_axis(x: &Tensor, axis: usize, len_out: usize, src: impl Fn(usize) -> f64) -> Tensor {
    let xd = x.as_f32().expect("f32 checked by caller");
    let outer: usize = x.shape[..axis].iter().product();
    let inner: usize = x.shape[axis + 1..].iter().product();
    let li = x.shape[axis];
    let taps: Vec<(usize, usize, f32)> = (0..len_out)
        .map(|o| {
            let c = src(o);
            let i0 = c.floor() as usize;
            let i1 = (i0 + 1).min(li - 1);
            (i0, i1, (c - i0 as f64) as f32)
        })
        .collect();
    let mut y = vec![0f32; outer * len_out * inner];
    for ob in 0..outer {
        for (o, &(i0, i1, w)) in taps.iter().enumerate() {
            let a = &xd[(ob * li + i0) * inner..][..inner];
            let b = &xd[(ob * li + i1) * inner..][..inner];
            let dst = &mut y[(ob * len_out + o) * inner..][..inner];
            for k in 0..inner {
                dst[k] = a[k] * (1.0 - w) + b[k] * w;
            }
        }
    }
    let mut shape = x.shape.clone();
    shape[axis] = len_out;
    Tensor::from_f32(shape, y)
}
