//! Pooling: windowed max/average and global max/average, one rayon task per plane.

use crate::{KernelResult, f32s};
use rayon::prelude::*;
use trellis_ir::{Pool, Tensor, TensorType};

fn windows(
    p: &Pool,
    x: &Tensor,
    out: &TensorType,
    f: impl Fn(&[f32], &[(usize, usize)], usize) -> f32 + Sync,
) -> KernelResult {
    let xd = f32s(x)?;
    let (h, w) = (x.shape[2], x.shape[3]);
    let (oh, ow) = (out.shape[2], out.shape[3]);
    let mut y = vec![0f32; out.numel()];
    y.par_chunks_mut(oh * ow)
        .enumerate()
        .for_each_init(Vec::new, |taps, (plane, o)| {
            let src = &xd[plane * h * w..][..h * w];
            for oy in 0..oh {
                for ox in 0..ow {
                    taps.clear();
                    let mut window = 0;
                    for ki in 0..p.kernel[0] {
                        let iy =
                            (oy * p.strides[0] + ki * p.dilations[0]) as isize - p.pads[0] as isize;
                        for kj in 0..p.kernel[1] {
                            let ix = (ox * p.strides[1] + kj * p.dilations[1]) as isize
                                - p.pads[1] as isize;
                            // Taps inside input + padding count toward the padded window size.
                            let in_padded =
                                iy < (h + p.pads[2]) as isize && ix < (w + p.pads[3]) as isize;
                            if in_padded {
                                window += 1;
                            }
                            if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < w {
                                taps.push((iy as usize, ix as usize));
                            }
                        }
                    }
                    o[oy * ow + ox] = f(src, taps, window);
                }
            }
        });
    Ok(vec![Tensor::from_f32(out.shape.clone(), y)])
}

/// 2-D max pooling; padding never wins (it is −∞).
pub fn max_pool(p: &Pool, x: &Tensor, out: &TensorType) -> KernelResult {
    let w = x.shape[3];
    windows(p, x, out, |src, taps, _| {
        taps.iter()
            .fold(f32::NEG_INFINITY, |m, &(iy, ix)| m.max(src[iy * w + ix]))
    })
}

/// 2-D average pooling. With `count_include_pad` the divisor counts padded taps (but not
/// the extra taps a ceil-mode window hangs past the padding, as ONNX Runtime and PyTorch do).
pub fn avg_pool(p: &Pool, count_include_pad: bool, x: &Tensor, out: &TensorType) -> KernelResult {
    let w = x.shape[3];
    windows(p, x, out, |src, taps, window| {
        let s: f32 = taps.iter().map(|&(iy, ix)| src[iy * w + ix]).sum();
        let d = if count_include_pad {
            window
        } else {
            taps.len()
        };
        if d == 0 { 0.0 } else { s / d as f32 }
    })
}

/// Global max or average over every axis after the first two.
pub fn global(max: bool, x: &Tensor) -> KernelResult {
    let xd = f32s(x)?;
    let planes = x.shape[0] * x.shape[1];
    let len = x.numel() / planes.max(1);
    let y: Vec<f32> = (0..planes)
        .into_par_iter()
        .map(|p| {
            let s = &xd[p * len..(p + 1) * len];
            if max {
                s.iter().copied().fold(f32::NEG_INFINITY, f32::max)
            } else {
                s.iter().sum::<f32>() / len as f32
            }
        })
        .collect();
    let mut shape = x.shape.clone();
    for d in &mut shape[2..] {
        *d = 1;
    }
    Ok(vec![Tensor::from_f32(shape, y)])
}
