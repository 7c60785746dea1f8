//! Pooling: windowed max/average and global max/average, one rayon task per plane.

use crate::conv::{StridePhases, Window};
use crate::{KernelResult, f32s};
use rayon::prelude::*;
use trellis_ir::{Pool, Tensor, TensorType};

/// Runs `f(plane, window rows, window cols, padded-window size)` for every output position;
/// the window is given as the clipped ranges of input rows and columns with their dilation.
fn windows(
    p: &Pool,
    x: &Tensor,
    out: &TensorType,
    f: impl Fn(&[f32], Taps, usize) -> f32 + Sync,
) -> KernelResult {
    let xd = f32s(x)?;
    let (h, w) = (x.shape[2], x.shape[3]);
    let (oh, ow) = (out.shape[2], out.shape[3]);
    let mut y = vec![0f32; out.numel()];
    let axis = |o: usize, a: usize, len: usize| -> (usize, usize, usize) {
        // Taps i = o*s - pad + k*d for k in 0..kernel; keep those inside [0, len); count
        // those inside the padded extent [-pad_begin, len + pad_end).
        let (s, d, kn) = (p.strides[a], p.dilations[a], p.kernel[a]);
        let (pb, pe) = (p.pads[a] as isize, p.pads[a + 2] as isize);
        let base = (o * s) as isize - pb;
        let (mut first, mut count, mut padded) = (usize::MAX, 0, 0);
        for k in 0..kn {
            let i = base + (k * d) as isize;
            if i < len as isize + pe {
                padded += 1;
            }
            if i >= 0 && i < len as isize {
                if first == usize::MAX {
                    first = i as usize;
                }
                count += 1;
            }
        }
        (first, count, padded)
    };
    let rows: Vec<_> = (0..oh).map(|o| axis(o, 0, h)).collect();
    let cols: Vec<_> = (0..ow).map(|o| axis(o, 1, w)).collect();
    y.par_chunks_mut(oh * ow)
        .enumerate()
        .for_each(|(plane, o)| {
            let src = &xd[plane * h * w..][..h * w];
            for (oy, &(r0, nr, pr)) in rows.iter().enumerate() {
                for (ox, &(c0, nc, pc)) in cols.iter().enumerate() {
                    let taps = Taps {
                        w,
                        r0,
                        nr,
                        dr: p.dilations[0],
                        c0,
                        nc,
                        dc: p.dilations[1],
                    };
                    o[oy * ow + ox] = f(src, taps, pr * pc);
                }
            }
        });
    Ok(vec![Tensor::from_f32(out.shape.clone(), y)])
}

/// The in-bounds taps of one pooling window.
#[derive(Clone, Copy)]
struct Taps {
    w: usize,
    r0: usize,
    nr: usize,
    dr: usize,
    c0: usize,
    nc: usize,
    dc: usize,
}

impl Taps {
    fn fold(self, src: &[f32], init: f32, f: impl Fn(f32, f32) -> f32) -> f32 {
        let mut acc = init;
        for r in 0..self.nr {
            let row = &src[(self.r0 + r * self.dr) * self.w..];
            for c in 0..self.nc {
                acc = f(acc, row[self.c0 + c * self.dc]);
            }
        }
        acc
    }

    fn count(self) -> usize {
        self.nr * self.nc
    }
}

/// 2-D max pooling; padding never wins (it is −∞).
///
/// Each plane goes into its stride-phase layout with −∞ in the padding (the convolutions'
/// `StridePhases`); there every tap of every output row is a contiguous run, so the
/// maximum is taken tap by tap over whole rows, a loop that vectorises. Each output takes
/// `max(acc, v)` over its taps in row-major kernel order from −∞, as a window-by-window
/// fold over the in-bounds taps does: a padded tap is −∞ and leaves `acc` unchanged.
pub fn max_pool(p: &Pool, x: &Tensor, out: &TensorType) -> KernelResult {
    let xd = f32s(x)?;
    let (h, w) = (x.shape[2], x.shape[3]);
    let (oh, ow) = (out.shape[2], out.shape[3]);
    let mut y = vec![0f32; out.numel()];
    if y.is_empty() || h * w == 0 {
        y.fill(f32::NEG_INFINITY);
        return Ok(vec![Tensor::from_f32(out.shape.clone(), y)]);
    }
    let win = Window {
        kernel: p.kernel,
        strides: p.strides,
        dilations: p.dilations,
        pads: [p.pads[0], p.pads[1]],
    };
    let sp = StridePhases::new(win, (h, w), (oh, ow));
    let span = (oh - 1) * sp.qw + ow;
    let min_planes =
        (crate::conv::PLANES_GRAIN / (sp.len() * p.kernel[0] * p.kernel[1]).max(1)).max(1);
    y.par_chunks_mut(oh * ow)
        .zip(xd.par_chunks(h * w))
        .with_min_len(min_planes)
        .for_each_init(
            || (Vec::new(), Vec::new()),
            |(phases, acc): &mut (Vec<f32>, Vec<f32>), (o, plane)| {
                // The padding positions stay −∞ from plane to plane; scatter writes the rest.
                if phases.len() != sp.len() {
                    phases.clear();
                    phases.resize(sp.len(), f32::NEG_INFINITY);
                }
                sp.scatter(plane, phases);
                acc.clear();
                acc.resize(span, f32::NEG_INFINITY);
                for ki in 0..p.kernel[0] {
                    for kj in 0..p.kernel[1] {
                        let start = sp.tap(ki, kj);
                        for (a, &v) in acc.iter_mut().zip(&phases[start..start + span]) {
                            *a = a.max(v);
                        }
                    }
                }
                for (row, full) in o.chunks_mut(ow).zip(acc.chunks(sp.qw)) {
                    row.copy_from_slice(&full[..ow]);
                }
            },
        );
    Ok(vec![Tensor::from_f32(out.shape.clone(), y)])
}

/// 2-D average pooling. With `count_include_pad` the divisor counts padded taps (but not
/// the extra taps a ceil-mode window hangs past the padding, as ONNX Runtime and PyTorch do).
pub fn avg_pool(p: &Pool, count_include_pad: bool, x: &Tensor, out: &TensorType) -> KernelResult {
    windows(p, x, out, |src, taps, window| {
        let s = taps.fold(src, 0.0, |a, v| a + v);
        let d = if count_include_pad {
            window
        } else {
            taps.count()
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
