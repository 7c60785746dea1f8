//! Reductions and normalisations: ReduceMean/Sum/Max/Min/Prod, ArgMax, Softmax and
//! LogSoftmax along an axis, inference BatchNormalization.

use crate::{KernelResult, f32s};
use rayon::prelude::*;
use trellis_ir::{DType, ReduceOp, Tensor, TensorData, TensorType, strides};

/// `(x - mean) / sqrt(var + eps) * scale + bias` per channel (axis 1).
pub fn batch_norm(eps: f32, x: &[&Tensor]) -> KernelResult {
    let xd = f32s(x[0])?;
    let [scale, bias, mean, var] = [1, 2, 3, 4].map(|i| f32s(x[i]));
    let (scale, bias, mean, var) = (scale?, bias?, mean?, var?);
    let c = x[0].shape[1];
    let inner: usize = x[0].shape[2..].iter().product();
    let mut y = vec![0f32; xd.len()];
    y.par_chunks_mut(inner.max(1))
        .enumerate()
        .for_each(|(p, o)| {
            let ch = p % c;
            let k = scale[ch] / (var[ch] + eps).sqrt();
            let b = bias[ch] - mean[ch] * k;
            let src = &xd[p * inner..][..inner];
            for i in 0..inner {
                o[i] = src[i] * k + b;
            }
        });
    Ok(vec![Tensor::from_f32(x[0].shape.clone(), y)])
}

/// Softmax (or log-softmax) along `axis`, max-subtracted.
pub fn softmax(x: &Tensor, axis: usize, log: bool) -> KernelResult {
    let xd = f32s(x)?;
    let len = x.shape[axis];
    let inner: usize = x.shape[axis + 1..].iter().product();
    let mut y = vec![0f32; xd.len()];
    if len == 0 || xd.is_empty() {
        return Ok(vec![Tensor::from_f32(x.shape.clone(), y)]);
    }
    y.par_chunks_mut(len * inner)
        .enumerate()
        .for_each(|(ob, o)| {
            let src = &xd[ob * len * inner..][..len * inner];
            for i in 0..inner {
                let m = (0..len)
                    .map(|k| src[k * inner + i])
                    .fold(f32::NEG_INFINITY, f32::max);
                let s: f32 = (0..len).map(|k| libm::expf(src[k * inner + i] - m)).sum();
                for k in 0..len {
                    let v = src[k * inner + i] - m;
                    o[k * inner + i] = if log {
                        v - libm::logf(s)
                    } else {
                        libm::expf(v) / s
                    };
                }
            }
        });
    Ok(vec![Tensor::from_f32(x.shape.clone(), y)])
}

/// Output index of every input element when `axes` are reduced (kept as length 1).
fn reduce_map(shape: &[usize], axes: &[usize]) -> (Vec<usize>, usize) {
    let kept: Vec<usize> = shape
        .iter()
        .enumerate()
        .map(|(i, &d)| if axes.contains(&i) { 1 } else { d })
        .collect();
    let ost = strides(&kept);
    let st: Vec<usize> = (0..shape.len())
        .map(|i| if axes.contains(&i) { 0 } else { ost[i] })
        .collect();
    (
        crate::movement::strided_index(shape, &st, 0),
        kept.iter().product(),
    )
}

/// Reduction over `axes`.
pub fn reduce(op: ReduceOp, x: &Tensor, axes: &[usize], out: &TensorType) -> KernelResult {
    let xd = f32s(x)?;
    let (map, n_out) = reduce_map(&x.shape, axes);
    let init = match op {
        ReduceOp::Mean | ReduceOp::Sum | ReduceOp::L2 | ReduceOp::L1 | ReduceOp::SumSquare => 0.0,
        ReduceOp::Max => f32::NEG_INFINITY,
        ReduceOp::Min => f32::INFINITY,
        ReduceOp::Prod => 1.0,
    };
    let mut acc = vec![init; n_out];
    for (i, &v) in xd.iter().enumerate() {
        let a = &mut acc[map[i]];
        *a = match op {
            ReduceOp::Mean | ReduceOp::Sum => *a + v,
            ReduceOp::Max => a.max(v),
            ReduceOp::Min => a.min(v),
            ReduceOp::Prod => *a * v,
            ReduceOp::L1 => *a + v.abs(),
            ReduceOp::L2 | ReduceOp::SumSquare => *a + v * v,
        };
    }
    if op == ReduceOp::L2 {
        acc.iter_mut().for_each(|a| *a = a.sqrt());
    }
    if op == ReduceOp::Mean {
        let count = (xd.len() / n_out.max(1)).max(1) as f32;
        acc.iter_mut().for_each(|a| *a /= count);
    }
    Ok(vec![Tensor::from_f32(out.shape.clone(), acc)])
}

/// Index of the first maximum along `axis`.
pub fn argmax(x: &Tensor, axis: usize, out: &TensorType) -> KernelResult {
    let xd = f32s(x)?;
    let len = x.shape[axis];
    let inner: usize = x.shape[axis + 1..].iter().product();
    let outer: usize = x.shape[..axis].iter().product();
    let mut y = Vec::with_capacity(outer * inner);
    for ob in 0..outer {
        for i in 0..inner {
            let mut best = 0;
            for k in 1..len {
                if xd[(ob * len + k) * inner + i] > xd[(ob * len + best) * inner + i] {
                    best = k;
                }
            }
            y.push(best as i64);
        }
    }
    Ok(vec![Tensor {
        dtype: DType::I64,
        shape: out.shape.clone(),
        data: TensorData::I64(y),
    }])
}
