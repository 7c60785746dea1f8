//! Convolution kernels: im2col + SGEMM for general convolutions, a direct kernel for
//! depthwise ones, and GEMM + col2im for transposed convolution.

use crate::{KernelResult, SharedMut, f32s};
use rayon::prelude::*;
use trellis_ir::{Conv, ConvTranspose, Tensor, TensorType};

/// Columns per im2col chunk: keep a chunk of `k` rows within ~256 KiB, and make enough
/// chunks to feed every thread.
fn chunk_cols(k: usize, n: usize, tasks_outside: usize) -> usize {
    let by_cache = (65536 / k.max(1)).max(16);
    let threads = rayon::current_num_threads().max(1);
    let want_chunks = (4 * threads).div_ceil(tasks_outside.max(1)).max(1);
    by_cache.min(n.div_ceil(want_chunks)).max(1)
}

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
    let mg = m / g;
    let k = cg * kh * kw;
    let np = oh * ow;
    let pointwise =
        kh == 1 && kw == 1 && c.strides == [1, 1] && c.pads == [0, 0, 0, 0] && oh == h && ow == w;
    let cs = chunk_cols(k, np, n * g);
    let chunks = np.div_ceil(cs);
    let yp = SharedMut(y.as_mut_ptr());
    (0..n * g * chunks)
        .into_par_iter()
        .for_each_init(Vec::new, |col: &mut Vec<f32>, task| {
            // Capture the whole wrapper (not its raw-pointer field) so the closure is Send.
            #[allow(clippy::redundant_locals)]
            let yp = yp;
            let (bg, ch) = (task / chunks, task % chunks);
            let (b, gi) = (bg / g, bg % g);
            let j0 = ch * cs;
            let nc = cs.min(np - j0);
            let x_off = (b * ci + gi * cg) * h * w;
            let (bptr, rsb) = if pointwise {
                (xd[x_off + j0..].as_ptr(), np as isize)
            } else {
                col.clear();
                col.resize(k * nc, 0.0);
                im2col(
                    c,
                    &xd[x_off..x_off + cg * h * w],
                    (cg, h, w),
                    (kh, kw),
                    ow,
                    j0,
                    nc,
                    col,
                );
                (col.as_ptr(), nc as isize)
            };
            let y_off = (b * m + gi * mg) * np + j0;
            // SAFETY: each task writes the rows [gi*mg, gi*mg+mg) × columns [j0, j0+nc) of
            // image b, a region no other task touches; all reads are within the slices above.
            unsafe {
                let yc = yp.0.add(y_off);
                let beta = if let Some(bias) = bias {
                    for r in 0..mg {
                        let row = std::slice::from_raw_parts_mut(yc.add(r * np), nc);
                        row.fill(bias[gi * mg + r]);
                    }
                    1.0
                } else {
                    0.0
                };
                matrixmultiply::sgemm(
                    mg,
                    k,
                    nc,
                    1.0,
                    wd[gi * mg * k..].as_ptr(),
                    k as isize,
                    1,
                    bptr,
                    rsb,
                    1,
                    beta,
                    yc,
                    np as isize,
                    1,
                );
            }
        });
    Ok(vec![Tensor::from_f32(out.shape.clone(), y)])
}

fn dims4(s: &[usize]) -> (usize, usize, usize, usize) {
    (s[0], s[1], s[2], s[3])
}

/// Writes columns `[j0, j0+nc)` of the im2col matrix of one group (`cg` channels).
fn im2col(
    c: &Conv,
    x: &[f32],
    (cg, h, w): (usize, usize, usize),
    (kh, kw): (usize, usize),
    ow: usize,
    j0: usize,
    nc: usize,
    col: &mut [f32],
) {
    let (sh, sw) = (c.strides[0] as isize, c.strides[1] as isize);
    let (pt, pl) = (c.pads[0] as isize, c.pads[1] as isize);
    let (dh, dw) = (c.dilations[0] as isize, c.dilations[1] as isize);
    for ch in 0..cg {
        let plane = &x[ch * h * w..(ch + 1) * h * w];
        for ki in 0..kh {
            for kj in 0..kw {
                let row = &mut col[((ch * kh + ki) * kw + kj) * nc..][..nc];
                let mut j = j0;
                let mut t = 0;
                while t < nc {
                    let (oy, ox0) = (j / ow, j % ow);
                    let run = (ow - ox0).min(nc - t);
                    let iy = oy as isize * sh - pt + ki as isize * dh;
                    if iy < 0 || iy >= h as isize {
                        row[t..t + run].fill(0.0);
                    } else {
                        let src = &plane[iy as usize * w..(iy as usize + 1) * w];
                        for r in 0..run {
                            let ix = (ox0 + r) as isize * sw - pl + kj as isize * dw;
                            row[t + r] = if ix < 0 || ix >= w as isize {
                                0.0
                            } else {
                                src[ix as usize]
                            };
                        }
                    }
                    t += run;
                    j += run;
                }
            }
        }
    }
}

/// Direct depthwise convolution (group == C, one input channel per group), with a depth
/// multiplier `m / c`. Accumulates tap by tap along output rows so the inner loop is a
/// contiguous multiply-add when the stride is 1.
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
    let (kh, kw) = (c.kernel[0], c.kernel[1]);
    let mult = m / ci;
    let (sh, sw) = (c.strides[0], c.strides[1]);
    let (pt, pl) = (c.pads[0] as isize, c.pads[1] as isize);
    let (dh, dw) = (c.dilations[0], c.dilations[1]);
    y.par_chunks_mut(oh * ow)
        .enumerate()
        .for_each(|(plane, out)| {
            let (b, mo) = (plane / m, plane % m);
            let cin = mo / mult;
            let src = &x[(b * ci + cin) * h * wd..][..h * wd];
            let wk = &w[mo * kh * kw..][..kh * kw];
            out.fill(bias.map_or(0.0, |bb| bb[mo]));
            for oy in 0..oh {
                let orow = &mut out[oy * ow..(oy + 1) * ow];
                for ki in 0..kh {
                    let iy = (oy * sh) as isize - pt + (ki * dh) as isize;
                    if iy < 0 || iy >= h as isize {
                        continue;
                    }
                    let irow = &src[iy as usize * wd..][..wd];
                    for kj in 0..kw {
                        let wv = wk[ki * kw + kj];
                        let off = (kj * dw) as isize - pl;
                        // Valid ox: 0 <= ox*sw + off < wd.
                        let lo = if off >= 0 {
                            0
                        } else {
                            ((-off) as usize).div_ceil(sw)
                        };
                        let hi_excl = if (wd as isize) - off <= 0 {
                            0
                        } else {
                            ((wd as isize - off) as usize).div_ceil(sw)
                        };
                        let hi = hi_excl.min(ow);
                        if lo >= hi {
                            continue;
                        }
                        if sw == 1 {
                            let start = (lo as isize + off) as usize;
                            let ir = &irow[start..start + (hi - lo)];
                            for (o, &v) in orow[lo..hi].iter_mut().zip(ir) {
                                *o += wv * v;
                            }
                        } else {
                            for ox in lo..hi {
                                orow[ox] += wv * irow[(ox as isize * sw as isize + off) as usize];
                            }
                        }
                    }
                }
            }
        });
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
            // SAFETY: operands are the in-bounds slices named; `cols` is rows × np.
            unsafe {
                matrixmultiply::sgemm(
                    rows,
                    cg,
                    np,
                    1.0,
                    wd[gi * cg * rows..].as_ptr(),
                    1,
                    rows as isize,
                    xd[(b * ci + gi * cg) * np..].as_ptr(),
                    np as isize,
                    1,
                    0.0,
                    cols.as_mut_ptr(),
                    np as isize,
                    1,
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
