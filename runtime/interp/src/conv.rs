//! Convolution kernels: im2col + SGEMM for general convolutions, a direct kernel for
//! depthwise ones, and GEMM + col2im for transposed convolution.

use crate::{KernelResult, f32s};
use rayon::prelude::*;
use trellis_ir::{Conv, ConvTranspose, Tensor, TensorType};

/// `Conv`: inputs `x` `[N,C,H,W]`, `w` `[M,C/g,kh,kw]`, optional bias `[M]`.
pub fn conv(c: &Conv, x: &[&Tensor], out: &TensorType) -> KernelResult {
    let xd = f32s(x[0])?;
    let wd = f32s(x[1])?;
    let bias = x.get(2).map(|b| f32s(b)).transpose()?;
    let (n, ci, h, w) = dims4(&x[0].shape);
    let (m, cg, kh, kw) = dims4(&x[1].shape);
    let (oh, ow) = (out.shape[2], out.shape[3]);
    let g = c.group;
    let mut y = vec![0f32; n * m * oh * ow];
    if cg == 1 && g == ci && g > 1 {
        depthwise(c, xd, wd, bias, (ci, h, w), m, (oh, ow), &mut y);
        return Ok(vec![Tensor::from_f32(out.shape.clone(), y)]);
    }
    let k = cg * kh * kw;
    let np = oh * ow;
    let pointwise =
        kh == 1 && kw == 1 && c.strides == [1, 1] && c.pads == [0, 0, 0, 0] && oh == h && ow == w;
    let cols = if pointwise { 0 } else { k * np };
    crate::gemm::with(&SCRATCH, 0.0, cols, |col| {
        conv_groups(
            c,
            xd,
            wd,
            bias,
            (n, ci, h, w),
            (m, cg, kh, kw),
            (oh, ow),
            pointwise,
            col,
            &mut y,
        );
    });
    Ok(vec![Tensor::from_f32(out.shape.clone(), y)])
}

thread_local! {
    /// im2col scratch, kept across calls: a fresh buffer per convolution costs page faults
    /// that outweigh the copy itself.
    static SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

fn conv_groups(
    c: &Conv,
    xd: &[f32],
    wd: &[f32],
    bias: Option<&[f32]>,
    (n, ci, h, w): (usize, usize, usize, usize),
    (m, cg, kh, kw): (usize, usize, usize, usize),
    (oh, ow): (usize, usize),
    pointwise: bool,
    col: &mut [f32],
    y: &mut [f32],
) {
    let g = c.group;
    let mg = m / g;
    let k = cg * kh * kw;
    let np = oh * ow;
    for b in 0..n {
        for gi in 0..g {
            let x_off = (b * ci + gi * cg) * h * w;
            let xg = &xd[x_off..x_off + cg * h * w];
            let bptr = if pointwise {
                xg.as_ptr()
            } else {
                im2col(c, xg, (cg, h, w), (kh, kw), (oh, ow), col);
                col.as_ptr()
            };
            let yg = &mut y[(b * m + gi * mg) * np..][..mg * np];
            // SAFETY: W_g is mg×k row-major inside wd, B is k×np row-major (x or col),
            // yg is mg×np row-major; none alias.
            unsafe {
                crate::sgemm(
                    (mg, k, np),
                    (wd[gi * mg * k..].as_ptr(), k as isize, 1),
                    (bptr, np as isize, 1),
                    (yg.as_mut_ptr(), np as isize, 1),
                    false,
                    true,
                );
            }
            // The bias joins the finished sum, as onnxruntime's and cuDNN's epilogues add it.
            if let Some(bias) = bias {
                for (r, row) in yg.chunks_mut(np).enumerate() {
                    let bv = bias[gi * mg + r];
                    row.iter_mut().for_each(|v| *v += bv);
                }
            }
        }
    }
}

fn dims4(s: &[usize]) -> (usize, usize, usize, usize) {
    (s[0], s[1], s[2], s[3])
}

/// Fills the im2col matrix of one group: row `(ch, ki, kj)` holds, for every output
/// position, the input tap it multiplies (0 in the padding). Rows are filled in parallel.
fn im2col(
    c: &Conv,
    x: &[f32],
    (cg, h, w): (usize, usize, usize),
    (kh, kw): (usize, usize),
    (oh, ow): (usize, usize),
    col: &mut [f32],
) {
    if c.strides != [1, 1] {
        return im2col_strided(c, x, (cg, h, w), (kh, kw), (oh, ow), col);
    }
    let (sh, sw) = (c.strides[0] as isize, c.strides[1] as isize);
    let (pt, pl) = (c.pads[0] as isize, c.pads[1] as isize);
    let (dh, dw) = (c.dilations[0] as isize, c.dilations[1] as isize);
    col[..cg * kh * kw * oh * ow]
        .par_chunks_mut(oh * ow)
        .enumerate()
        .for_each(|(r, row)| {
            let (ch, kk) = (r / (kh * kw), r % (kh * kw));
            let (ki, kj) = ((kk / kw) as isize, (kk % kw) as isize);
            let plane = &x[ch * h * w..(ch + 1) * h * w];
            // Valid output columns: 0 <= ox*sw - pl + kj*dw < w.
            let off = kj * dw - pl;
            let lo = if off >= 0 {
                0
            } else {
                ((-off) as usize).div_ceil(sw as usize)
            };
            let hi = if (w as isize) - off <= 0 {
                0
            } else {
                ((w as isize - off) as usize).div_ceil(sw as usize).min(ow)
            };
            for oy in 0..oh {
                let dst = &mut row[oy * ow..(oy + 1) * ow];
                let iy = oy as isize * sh - pt + ki * dh;
                if iy < 0 || iy >= h as isize || lo >= hi {
                    dst.fill(0.0);
                    continue;
                }
                let src = &plane[iy as usize * w..(iy as usize + 1) * w];
                dst[..lo].fill(0.0);
                dst[hi..].fill(0.0);
                if sw == 1 {
                    let start = (lo as isize + off) as usize;
                    dst[lo..hi].copy_from_slice(&src[start..start + (hi - lo)]);
                } else {
                    let start = (lo as isize * sw + off) as usize;
                    for (d, &v) in dst[lo..hi]
                        .iter_mut()
                        .zip(src[start..].iter().step_by(sw as usize))
                    {
                        *d = v;
                    }
                }
            }
        });
}

thread_local! {
    /// Stride-phase scratch of strided im2col.
    static PHASES: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// The zero-padded, stride-phase layout of one input plane, shared by strided im2col and
/// the depthwise kernel.
///
/// The padded plane (input shifted by the top/left padding, zeros around) is split into
/// `sh × sw` phases: phase `(p, q)` holds padded rows `p, p + sh, …` and columns
/// `q, q + sw, …`, each a `qh × qw` block. In phase coordinates a window tap moves by one
/// element per output element, so reading a tap for a whole output row (or, at phase width,
/// for all rows) is one contiguous slice.
struct StridePhases {
    kernel: [usize; 2],
    strides: [usize; 2],
    dilations: [usize; 2],
    qh: usize,
    qw: usize,
    /// Offset of each input row's padded row within the layout, if the windows read it.
    row_off: Vec<Option<usize>>,
    /// Offset of each input column's padded column within a phase row, if read.
    col_off: Vec<Option<usize>>,
}

impl StridePhases {
    fn new(c: &Conv, (h, w): (usize, usize), (oh, ow): (usize, usize)) -> Self {
        let (sh, sw) = (c.strides[0], c.strides[1]);
        let (dh, dw) = (c.dilations[0], c.dilations[1]);
        // Padded extent the windows read.
        let ph = (oh - 1) * sh + (c.kernel[0] - 1) * dh + 1;
        let pw = (ow - 1) * sw + (c.kernel[1] - 1) * dw + 1;
        let (qh, qw) = (ph.div_ceil(sh), pw.div_ceil(sw));
        let row_off = (0..h)
            .map(|iy| {
                let r = iy + c.pads[0];
                (r < ph).then(|| (r % sh) * sw * qh * qw + (r / sh) * qw)
            })
            .collect();
        let col_off = (0..w)
            .map(|ix| {
                let col = ix + c.pads[1];
                (col < pw).then(|| (col % sw) * qh * qw + col / sw)
            })
            .collect();
        StridePhases {
            kernel: c.kernel,
            strides: [sh, sw],
            dilations: [dh, dw],
            qh,
            qw,
            row_off,
            col_off,
        }
    }

    /// Elements of one plane's layout.
    fn len(&self) -> usize {
        self.strides[0] * self.strides[1] * self.qh * self.qw
    }

    /// Writes `plane` (`h × w`, row-major) into `dst` (`len()` zeros).
    fn scatter(&self, plane: &[f32], dst: &mut [f32]) {
        let w = self.col_off.len();
        for (srow, ro) in plane.chunks_exact(w).zip(&self.row_off) {
            let Some(ro) = *ro else { continue };
            let d = &mut dst[ro..];
            for (&v, co) in srow.iter().zip(&self.col_off) {
                if let Some(co) = *co {
                    d[co] = v;
                }
            }
        }
    }

    /// Offset of tap `(ki, kj)` for output `(0, 0)`; output `(oy, ox)` is `+ oy·qw + ox`.
    fn tap(&self, ki: usize, kj: usize) -> usize {
        let (r, col) = (ki * self.dilations[0], kj * self.dilations[1]);
        let (sh, sw) = (self.strides[0], self.strides[1]);
        ((r % sh) * sw + col % sw) * self.qh * self.qw + (r / sh) * self.qw + col / sw
    }
}

/// im2col for strides > 1: each channel goes into its [`StridePhases`] layout first, after
/// which every row of the matrix is a run of contiguous copies, one per output row.
fn im2col_strided(
    c: &Conv,
    x: &[f32],
    (cg, h, w): (usize, usize, usize),
    (kh, kw): (usize, usize),
    (oh, ow): (usize, usize),
    col: &mut [f32],
) {
    let sp = StridePhases::new(c, (h, w), (oh, ow));
    let per_channel = sp.len();
    crate::gemm::with(&PHASES, 0.0, cg * per_channel, |phases| {
        phases.fill(0.0);
        phases
            .par_chunks_mut(per_channel)
            .zip(x.par_chunks(h * w))
            .for_each(|(dst, plane)| sp.scatter(plane, dst));
        let phases = &*phases;
        col[..cg * kh * kw * oh * ow]
            .par_chunks_mut(oh * ow)
            .enumerate()
            .for_each(|(r, row)| {
                let (ch, kk) = (r / (kh * kw), r % (kh * kw));
                let base = ch * per_channel + sp.tap(kk / kw, kk % kw);
                for oy in 0..oh {
                    let src = base + oy * sp.qw;
                    row[oy * ow..(oy + 1) * ow].copy_from_slice(&phases[src..src + ow]);
                }
            });
    });
}

/// Direct depthwise convolution (group == C, one input channel per group), with a depth
/// multiplier `m / c`. Each plane goes into its [`StridePhases`] layout; with the output
/// kept at the phase width, each tap is then one long contiguous multiply-add over all
/// output rows — a loop the compiler vectorises — and the valid columns are copied out.
/// Each output accumulates its taps in row-major kernel order with fused multiply-adds
/// ([`crate::mac`]) from zero, at every instruction-set level; the bias joins the finished
/// sum, as in the im2col path.
fn depthwise(
    c: &Conv,
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    (ci, h, wd): (usize, usize, usize),
    m: usize,
    (oh, ow): (usize, usize),
    y: &mut [f32],
) {
    let mult = m / ci;
    let sp = StridePhases::new(c, (h, wd), (oh, ow));
    y.par_chunks_mut(oh * ow).enumerate().for_each_init(
        || (Vec::new(), Vec::new()),
        |(phases, acc): &mut (Vec<f32>, Vec<f32>), (plane, out)| {
            let (b, mo) = (plane / m, plane % m);
            let cin = mo / mult;
            phases.clear();
            phases.resize(sp.len(), 0.0);
            sp.scatter(&x[(b * ci + cin) * h * wd..][..h * wd], phases);
            let kk = c.kernel[0] * c.kernel[1];
            let plane = DepthwisePlane {
                sp: &sp,
                phases,
                weights: &w[mo * kk..][..kk],
                bias: bias.map_or(0.0, |bb| bb[mo]),
                out_size: (oh, ow),
            };
            depthwise_plane(&plane, acc, out);
        },
    );
}

/// One output plane of a depthwise convolution, its input already in phase layout.
struct DepthwisePlane<'a> {
    sp: &'a StridePhases,
    phases: &'a [f32],
    /// The plane's `kh × kw` weights.
    weights: &'a [f32],
    bias: f32,
    out_size: (usize, usize),
}

crate::mac::per_level! {
    /// [`depthwise_plane_with`] at the active instruction-set level.
    fn depthwise_plane(p: &DepthwisePlane, acc: &mut Vec<f32>, out: &mut [f32]) => depthwise_plane_with
}

#[inline(always)]
fn depthwise_plane_with<M: crate::mac::Mac>(
    p: &DepthwisePlane,
    acc: &mut Vec<f32>,
    out: &mut [f32],
) {
    let (oh, ow) = p.out_size;
    let (kh, kw) = (p.sp.kernel[0], p.sp.kernel[1]);
    let qw = p.sp.qw;
    let span = (oh - 1) * qw + ow; // output elements touched at phase width
    acc.clear();
    acc.resize(span, 0.0);
    for ki in 0..kh {
        for kj in 0..kw {
            let start = p.sp.tap(ki, kj);
            let wv = p.weights[ki * kw + kj];
            for (o, &v) in acc.iter_mut().zip(&p.phases[start..start + span]) {
                *o = M::mac(*o, wv, v);
            }
        }
    }
    for oy in 0..oh {
        let (dst, src) = (
            &mut out[oy * ow..(oy + 1) * ow],
            &acc[oy * qw..oy * qw + ow],
        );
        for (d, &s) in dst.iter_mut().zip(src) {
            *d = s + p.bias;
        }
    }
}

/// `ConvTranspose`: inputs `x` `[N,C,H,W]`, `w` `[C,M/g,kh,kw]`, optional bias `[M]`.
pub fn conv_transpose(c: &ConvTranspose, x: &[&Tensor], out: &TensorType) -> KernelResult {
    let xd = f32s(x[0])?;
    let wd = f32s(x[1])?;
    let bias = x.get(2).map(|b| f32s(b)).transpose()?;
    let (n, ci, h, w) = dims4(&x[0].shape);
    let (_, mg, kh, kw) = dims4(&x[1].shape);
    let g = c.group;
    let cg = ci / g;
    let m = mg * g;
    let (oh, ow) = (out.shape[2], out.shape[3]);
    let rows = mg * kh * kw;
    let np = h * w;
    let mut y = vec![0f32; n * m * oh * ow];
    for b in 0..n {
        for gi in 0..g {
            let mut cols = vec![0f32; rows * np];
            // SAFETY: W_g^T is read from the cg×rows block of wd with swapped strides, X_g is
            // cg×np, `cols` is rows×np; none alias.
            unsafe {
                crate::sgemm(
                    (rows, cg, np),
                    (wd[gi * cg * rows..].as_ptr(), 1, rows as isize),
                    (xd[(b * ci + gi * cg) * np..].as_ptr(), np as isize, 1),
                    (cols.as_mut_ptr(), np as isize, 1),
                    false,
                    true,
                );
            }
            let planes = &mut y[(b * m + gi * mg) * oh * ow..][..mg * oh * ow];
            planes
                .par_chunks_mut(oh * ow)
                .enumerate()
                .for_each(|(mo, plane)| {
                    plane.fill(bias.map_or(0.0, |bb| bb[gi * mg + mo]));
                    for ki in 0..kh {
                        for kj in 0..kw {
                            let src = &cols[((mo * kh + ki) * kw + kj) * np..][..np];
                            for iy in 0..h {
                                let oy = (iy * c.strides[0] + ki * c.dilations[0]) as isize
                                    - c.pads[0] as isize;
                                if oy < 0 || oy >= oh as isize {
                                    continue;
                                }
                                for ix in 0..w {
                                    let ox = (ix * c.strides[1] + kj * c.dilations[1]) as isize
                                        - c.pads[1] as isize;
                                    if ox >= 0 && ox < ow as isize {
                                        plane[oy as usize * ow + ox as usize] += src[iy * w + ix];
                                    }
                                }
                            }
                        }
                    }
                });
        }
    }
    Ok(vec![Tensor::from_f32(out.shape.clone(), y)])
}
