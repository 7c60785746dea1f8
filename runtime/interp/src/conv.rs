//! Convolution kernels: im2col + SGEMM for general convolutions, a direct kernel for
//! depthwise ones, and GEMM + col2im for transposed convolution.

use crate::{KernelError, KernelResult, f32s};
use rayon::prelude::*;
use trellis_ir::{Conv, ConvTranspose, Op, Tensor, TensorType};

/// `Conv`: inputs `x` `[N,C,H,W]`, `w` `[M,C/g,kh,kw]`, optional bias `[M]`.
pub fn conv(c: &Conv, x: &[&Tensor], out: &TensorType) -> KernelResult {
    conv_then(c, x, out, None)
}

/// [`conv`] followed by the element-wise activation `act`, applied with the bias while
/// each output is still in cache instead of as a pass of its own; the same bits as the
/// two ops one after the other. `act` must be an op
/// [`crate::elementwise::apply_inplace`] accepts.
pub fn conv_then(c: &Conv, x: &[&Tensor], out: &TensorType, act: Option<&Op>) -> KernelResult {
    let xd = f32s(x[0])?;
    let wd = f32s(x[1])?;
    let bias = x.get(2).map(|b| f32s(b)).transpose()?;
    let (n, ci, h, w) = dims4(&x[0].shape);
    let (m, cg, kh, kw) = dims4(&x[1].shape);
    let (oh, ow) = (out.shape[2], out.shape[3]);
    let g = c.group;
    let mut y = vec![0f32; n * m * oh * ow];
    if cg == 1 && g == ci && g > 1 {
        depthwise(c, xd, wd, bias, (ci, h, w), m, (oh, ow), act, &mut y)?;
        return Ok(vec![Tensor::from_f32(out.shape.clone(), y)]);
    }
    let pointwise =
        kh == 1 && kw == 1 && c.strides == [1, 1] && c.pads == [0, 0, 0, 0] && oh == h && ow == w;
    let sp = StridePhases::new(Window::of_conv(c), (h, w), (oh, ow));
    let layout = if pointwise { 0 } else { cg * sp.len() };
    crate::gemm::with(&PHASES, 0.0, layout, |phases| {
        conv_groups(
            c,
            xd,
            wd,
            bias,
            (n, ci, h, w),
            (m, cg, kh, kw),
            (oh, ow),
            (!pointwise).then_some(&sp),
            phases,
            act,
            &mut y,
        )
    })?;
    Ok(vec![Tensor::from_f32(out.shape.clone(), y)])
}

thread_local! {
    /// The stride-phase layout of a convolution's input (the source of its implicit
    /// im2col), kept across calls: a fresh buffer per convolution costs page faults that
    /// outweigh the copy itself.
    static PHASES: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    /// A convolution's product at the phase width, before its padding columns are dropped.
    static WIDE: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    /// The written-out im2col matrix of a convolution over small planes.
    static COLS: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Every group's product `W_g · im2col(x_g)` plus the bias, the im2col matrix never
/// written out.
///
/// With `sp`, each group's input goes into its [`StridePhases`] layout. There, at the
/// phase width `qw`, output `(oy, ox)` of tap `(ki, kj)` reads element
/// `tap(ki, kj) + oy·qw + ox`: the row of the im2col matrix for depth `(ch, ki, kj)` is a
/// contiguous run of the layout, so the GEMM packs its panels straight from there
/// ([`crate::sgemm_rows`]). The product is computed over `(oh − 1)·qw + ow` columns (the
/// `qw − ow` past each output row are the padding's, computed and dropped) and the valid
/// ones are copied out with the bias. On small planes, where those columns would cost
/// whole register tiles, the im2col matrix is written out instead. Every kept element is
/// the same sequence of multiply-adds either way. Without `sp` (a pointwise convolution),
/// `x_g` is `B`.
fn conv_groups(
    c: &Conv,
    xd: &[f32],
    wd: &[f32],
    bias: Option<&[f32]>,
    (n, ci, h, w): (usize, usize, usize, usize),
    (m, cg, kh, kw): (usize, usize, usize, usize),
    (oh, ow): (usize, usize),
    sp: Option<&StridePhases>,
    phases: &mut [f32],
    act: Option<&Op>,
    y: &mut [f32],
) -> Result<(), KernelError> {
    let g = c.group;
    let mg = m / g;
    let k = cg * kh * kw;
    let np = oh * ow;
    let offsets: Vec<usize> = sp.map_or_else(Vec::new, |sp| {
        (0..k)
            .map(|p| {
                let (ch, kk) = (p / (kh * kw), p % (kh * kw));
                ch * sp.len() + sp.tap(kk / kw, kk % kw)
            })
            .collect()
    });
    let wide = sp.map_or(0, |sp| (oh - 1) * sp.qw + ow);
    let unfusable = || KernelError::from("the activation cannot follow a convolution");
    // The bias joins the finished sum, as onnxruntime's and cuDNN's epilogues add it; then
    // the activation, if one was fused.
    let add_bias = |gi: usize, yg: &mut [f32]| -> Result<(), KernelError> {
        if bias.is_none() && act.is_none() {
            return Ok(());
        }
        for (r, row) in yg.chunks_mut(np).enumerate() {
            let bv = bias.map(|bb| bb[gi * mg + r]);
            crate::elementwise::bias_act(act, bv, None, row).ok_or_else(unfusable)?;
        }
        Ok(())
    };
    for b in 0..n {
        for gi in 0..g {
            let x_off = (b * ci + gi * cg) * h * w;
            let xg = &xd[x_off..x_off + cg * h * w];
            let yg = &mut y[(b * m + gi * mg) * np..][..mg * np];
            let a = (wd[gi * mg * k..].as_ptr(), k as isize, 1);
            // W_g · B for a B written out as a k×np row-major matrix, plus the bias.
            let from_matrix = |b: &[f32], yg: &mut [f32]| {
                debug_assert_eq!(b.len(), k * np);
                // SAFETY: W_g is mg×k row-major inside wd, b is k×np row-major, yg is
                // mg×np row-major; none alias.
                unsafe {
                    crate::sgemm(
                        (mg, k, np),
                        a,
                        (b.as_ptr(), np as isize, 1),
                        (yg.as_mut_ptr(), np as isize, 1),
                        false,
                        true,
                    )
                };
                add_bias(gi, yg)
            };
            let Some(sp) = sp else {
                from_matrix(xg, yg)?;
                continue;
            };
            sp.fill(xg, (h, w), 0.0, phases);
            let nr = crate::gemm::f32_tile_width();
            if 4 * wide.div_ceil(nr) > 5 * np.div_ceil(nr) {
                // Small planes (a few pixels a row): the padding columns would cost a
                // quarter more register tiles or worse, so the im2col matrix is written out
                // compactly (it is small).
                crate::gemm::with(&COLS, 0.0, k * np, |col| {
                    for (row, &off) in col.chunks_mut(np).zip(&offsets) {
                        for (oy, dst) in row.chunks_mut(ow).enumerate() {
                            dst.copy_from_slice(&phases[off + oy * sp.qw..][..ow]);
                        }
                    }
                    from_matrix(col, yg)
                })?;
                continue;
            }
            // W_g · B over `cols` columns, B's rows the runs of `phases` at `offsets`, into
            // an mg×cols row-major `out`.
            let from_rows = |cols: usize, out: *mut f32| {
                // SAFETY: W_g is mg×k row-major inside wd; each row of B is `cols` ≤ `wide`
                // elements of `phases`; `out` (yg or the WIDE scratch) holds mg×cols and
                // aliases neither.
                unsafe {
                    crate::sgemm_rows(
                        (mg, k, cols),
                        a,
                        (phases.as_ptr(), &offsets[..]),
                        (out, cols as isize, 1),
                        false,
                        true,
                    )
                }
            };
            if sp.qw == ow {
                // No padding columns: the product is the output.
                from_rows(np, yg.as_mut_ptr());
                add_bias(gi, yg)?;
                continue;
            }
            crate::gemm::with(&WIDE, 0.0, mg * wide, |prod| -> Result<(), KernelError> {
                from_rows(wide, prod.as_mut_ptr());
                for (r, (out, full)) in yg.chunks_mut(np).zip(prod.chunks(wide)).enumerate() {
                    let bv = bias.map(|bb| bb[gi * mg + r]);
                    for (o, s) in out.chunks_mut(ow).zip(full.chunks(sp.qw)) {
                        crate::elementwise::bias_act(act, bv, Some(&s[..ow]), o)
                            .ok_or_else(unfusable)?;
                    }
                }
                Ok(())
            })?;
        }
    }
    Ok(())
}

fn dims4(s: &[usize]) -> (usize, usize, usize, usize) {
    (s[0], s[1], s[2], s[3])
}

/// Work (elements laid out, or taps times elements) one parallel task takes at least:
/// smaller tasks cost more in waking a thread than they save.
pub(crate) const PLANES_GRAIN: usize = 1 << 16;

/// A sliding window's geometry: a convolution's or a pooling's.
#[derive(Clone, Copy)]
pub(crate) struct Window {
    /// Height and width.
    pub kernel: [usize; 2],
    /// Strides along H and W.
    pub strides: [usize; 2],
    /// Dilations along H and W.
    pub dilations: [usize; 2],
    /// Top and left padding (the bottom and right follow from the output size).
    pub pads: [usize; 2],
}

impl Window {
    pub(crate) fn of_conv(c: &Conv) -> Self {
        Window {
            kernel: c.kernel,
            strides: c.strides,
            dilations: c.dilations,
            pads: [c.pads[0], c.pads[1]],
        }
    }
}

/// The zero-padded, stride-phase layout of one input plane, the source of the implicit
/// im2col and of the float and integer depthwise kernels.
///
/// The padded plane (input shifted by the top/left padding, zeros around) is split into
/// `sh × sw` phases: phase `(p, q)` holds padded rows `p, p + sh, …` and columns
/// `q, q + sw, …`, each a `qh × qw` block. In phase coordinates a window tap moves by one
/// element per output element, so reading a tap for a whole output row (or, at phase width,
/// for all rows) is one contiguous slice.
pub(crate) struct StridePhases {
    kernel: [usize; 2],
    strides: [usize; 2],
    dilations: [usize; 2],
    pub(crate) qh: usize,
    pub(crate) qw: usize,
    /// Offset of each input row's padded row within the layout, if the windows read it.
    row_off: Vec<Option<usize>>,
    /// Offset of each input column's padded column within a phase row, for the columns
    /// the windows read (a prefix of the row).
    col_off: Vec<usize>,
    /// Input row length.
    w: usize,
}

impl StridePhases {
    pub(crate) fn new(c: Window, (h, w): (usize, usize), (oh, ow): (usize, usize)) -> Self {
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
            .map(|ix| ix + c.pads[1])
            .take_while(|&col| col < pw)
            .map(|col| (col % sw) * qh * qw + col / sw)
            .collect();
        StridePhases {
            kernel: c.kernel,
            strides: [sh, sw],
            dilations: [dh, dw],
            qh,
            qw,
            row_off,
            col_off,
            w,
        }
    }

    /// Elements of one plane's layout.
    pub(crate) fn len(&self) -> usize {
        self.strides[0] * self.strides[1] * self.qh * self.qw
    }

    /// Writes `plane` (`h × w`, row-major) into `dst` (`len()` elements whose padding
    /// positions are zeros; every other position is overwritten).
    pub(crate) fn scatter<T: Copy>(&self, plane: &[T], dst: &mut [T]) {
        let (sw, valid) = (self.strides[1], self.col_off.len());
        for (srow, ro) in plane.chunks_exact(self.w).zip(&self.row_off) {
            let Some(ro) = *ro else { continue };
            let d = &mut dst[ro..];
            if sw == 1 {
                let start = self.col_off.first().copied().unwrap_or(0);
                d[start..start + valid].copy_from_slice(&srow[..valid]);
                continue;
            }
            if sw == 2 && valid >= 2 {
                // Columns 2t and 2t + 1 land at t of their phases' rows.
                let (lo, hi) = (self.col_off[0], self.col_off[1]);
                let (d0, d1) = if lo < hi {
                    let (a, b) = d.split_at_mut(hi);
                    (&mut a[lo..], b)
                } else {
                    let (a, b) = d.split_at_mut(lo);
                    (b, &mut a[hi..])
                };
                let pairs = srow[..valid].chunks_exact(2);
                if let [last] = pairs.remainder() {
                    d0[valid / 2] = *last;
                }
                for ((e, o), pair) in d0.iter_mut().zip(d1.iter_mut()).zip(pairs) {
                    *e = pair[0];
                    *o = pair[1];
                }
                continue;
            }
            for (&v, &co) in srow.iter().zip(&self.col_off) {
                d[co] = v;
            }
        }
    }

    /// Writes the `c` planes of `x` (`c × h × w`) into `dst`, one layout per plane, back
    /// to back (`c · len()` elements), planes in parallel, `pad` in the padding.
    pub(crate) fn fill(&self, x: &[f32], (h, w): (usize, usize), pad: f32, dst: &mut [f32]) {
        // Planes are split over threads only in loads worth waking a thread for.
        let min_planes = (PLANES_GRAIN / self.len().max(1)).max(1);
        dst.par_chunks_mut(self.len())
            .zip(x.par_chunks(h * w))
            .with_min_len(min_planes)
            .for_each(|(d, plane)| {
                d.fill(pad);
                self.scatter(plane, d);
            });
    }

    /// Offset of tap `(ki, kj)` for output `(0, 0)`; output `(oy, ox)` is `+ oy·qw + ox`.
    pub(crate) fn tap(&self, ki: usize, kj: usize) -> usize {
        let (r, col) = (ki * self.dilations[0], kj * self.dilations[1]);
        let (sh, sw) = (self.strides[0], self.strides[1]);
        ((r % sh) * sw + col % sw) * self.qh * self.qw + (r / sh) * self.qw + col / sw
    }
}

/// Direct depthwise convolution (group == C, one input channel per group), with a depth
/// multiplier `m / c`: channels-last on short rows ([`depthwise_channels_last`]), plane by
/// plane otherwise ([`depthwise_planar`]). Each output accumulates its taps in row-major
/// kernel order with fused multiply-adds ([`crate::mac`]) from zero, at every
/// instruction-set level, either way; the bias joins the finished sum, as in the GEMM
/// path, and a fused activation follows.
fn depthwise(
    c: &Conv,
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    (ci, h, wd): (usize, usize, usize),
    m: usize,
    (oh, ow): (usize, usize),
    act: Option<&Op>,
    y: &mut [f32],
) -> Result<(), KernelError> {
    let mult = m / ci;
    if mult == 1 && ow < CHANNELS_LAST_BELOW {
        let n = y.len() / (m * oh * ow);
        for b in 0..n {
            let geometry = ChannelsLast {
                c,
                channels: ci,
                input: (h, wd),
                output: (oh, ow),
            };
            let (xb, yb) = (
                &x[b * ci * h * wd..][..ci * h * wd],
                &mut y[b * m * oh * ow..][..m * oh * ow],
            );
            depthwise_channels_last(&geometry, xb, w, bias, yb);
            if let Some(op) = act {
                crate::elementwise::bias_act(Some(op), None, None, yb)
                    .ok_or("the activation cannot follow a convolution")?;
            }
        }
        return Ok(());
    }
    depthwise_planar(c, x, w, bias, (ci, h, wd), m, (oh, ow), act, y)
}

/// [`depthwise`] plane by plane. Each plane goes into its [`StridePhases`] layout; with the
/// output kept at the phase width, each tap is then one long contiguous multiply-add over
/// all output rows — a loop the compiler vectorises — and the valid columns are copied out.
fn depthwise_planar(
    c: &Conv,
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    (ci, h, wd): (usize, usize, usize),
    m: usize,
    (oh, ow): (usize, usize),
    act: Option<&Op>,
    y: &mut [f32],
) -> Result<(), KernelError> {
    let mult = m / ci;
    let sp = StridePhases::new(Window::of_conv(c), (h, wd), (oh, ow));
    // Planes go to other threads only in loads worth waking a thread for.
    let min_planes = (PLANES_GRAIN / (sp.len() * c.kernel[0] * c.kernel[1]).max(1)).max(1);
    y.par_chunks_mut(oh * ow)
        .enumerate()
        .with_min_len(min_planes)
        .try_for_each_init(
            || (Vec::new(), Vec::new()),
            |(phases, acc): &mut (Vec<f32>, Vec<f32>), (plane, out)| {
                let (b, mo) = (plane / m, plane % m);
                let cin = mo / mult;
                // Within one call every plane has the same layout: the padding positions a
                // previous plane left are zeros still, and scatter overwrites the rest.
                if phases.len() != sp.len() {
                    phases.clear();
                    phases.resize(sp.len(), 0.0);
                }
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
                // The bias was added (0 without one); the activation follows, if fused.
                match act {
                    Some(op) => crate::elementwise::bias_act(Some(op), None, None, out)
                        .ok_or_else(|| "the activation cannot follow a convolution".into()),
                    None => Ok(()),
                }
            },
        )
}

/// Output rows shorter than this run channels-last: along a row of a few pixels the
/// planar kernel's vectors are mostly empty and its per-plane set-up dominates.
pub(crate) const CHANNELS_LAST_BELOW: usize = 12;

/// The shape of a channels-last depthwise convolution (depth multiplier 1, one sample).
struct ChannelsLast<'a> {
    c: &'a Conv,
    channels: usize,
    input: (usize, usize),
    output: (usize, usize),
}

crate::mac::per_level! {
    /// [`depthwise_channels_last_with`] at the active instruction-set level.
    fn depthwise_channels_last(
        g: &ChannelsLast,
        x: &[f32],
        w: &[f32],
        bias: Option<&[f32]>,
        y: &mut [f32],
    ) => depthwise_channels_last_with
}

/// A depthwise convolution over small planes, vectors across channels: the input is laid
/// out zero-padded with channels innermost, and each output pixel accumulates its taps
/// for every channel at once. Each output is the planar kernel's sequence — every tap of
/// the window in row-major kernel order, padding taps included (multiplying a zero), by
/// fused multiply-adds from zero, then the bias (0 without one) — so the bits are the same.
#[inline(always)]
fn depthwise_channels_last_with<M: crate::mac::Mac>(
    g: &ChannelsLast,
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    y: &mut [f32],
) {
    let (c, ch) = (g.c, g.channels);
    let ((h, wd), (oh, ow)) = (g.input, g.output);
    let (kh, kw) = (c.kernel[0], c.kernel[1]);
    let (sh, sw, dh, dw) = (c.strides[0], c.strides[1], c.dilations[0], c.dilations[1]);
    let ph = (oh - 1) * sh + (kh - 1) * dh + 1;
    let pw = (ow - 1) * sw + (kw - 1) * dw + 1;
    let mut padded = vec![0f32; ph * pw * ch];
    for (k, plane) in x.chunks_exact(h * wd).enumerate() {
        for (iy, row) in plane.chunks_exact(wd).enumerate() {
            let py = iy + c.pads[0];
            if py >= ph {
                break;
            }
            for (ix, &v) in row.iter().enumerate() {
                let px = ix + c.pads[1];
                if px >= pw {
                    break;
                }
                padded[(py * pw + px) * ch + k] = v;
            }
        }
    }
    // Weights tap-major: tap t of every channel contiguous.
    let kk = kh * kw;
    let mut taps = vec![0f32; kk * ch];
    for (k, wk) in w.chunks_exact(kk).enumerate() {
        for (t, &v) in wk.iter().enumerate() {
            taps[t * ch + k] = v;
        }
    }
    let mut acc = vec![0f32; ch];
    for oy in 0..oh {
        for ox in 0..ow {
            acc.fill(0.0);
            for ki in 0..kh {
                for kj in 0..kw {
                    let at = ((oy * sh + ki * dh) * pw + ox * sw + kj * dw) * ch;
                    let (src, wt) = (&padded[at..at + ch], &taps[(ki * kw + kj) * ch..][..ch]);
                    for ((a, &v), &wv) in acc.iter_mut().zip(src).zip(wt) {
                        *a = M::mac(*a, wv, v);
                    }
                }
            }
            for (k, &a) in acc.iter().enumerate() {
                y[k * oh * ow + oy * ow + ox] = a + bias.map_or(0.0, |bb| bb[k]);
            }
        }
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Small planes run channels-last; the result must be the planar kernel's, bit for
    /// bit, at every instruction-set level (strided, dilated, padded, with and without
    /// bias; inputs with zeros, where a changed order would flip a zero's sign).
    #[test]
    fn channels_last_depthwise_is_the_planar_kernel() {
        let values = |len: usize, seed: usize| -> Vec<f32> {
            (0..len)
                .map(|i| match (i * 7 + seed * 13) % 11 {
                    0 => 0.0,
                    3 => -0.0,
                    r => (r as f32 - 5.0) * 0.37,
                })
                .collect()
        };
        for (k, s, p, d, with_bias) in [
            (3, 1, 1, 1, true),
            (3, 2, 1, 1, false),
            (5, 1, 2, 1, true),
            (3, 1, 2, 2, false),
            (3, 2, 0, 1, true),
        ] {
            let (ch, h) = (6, 9);
            let conv = Conv {
                kernel: [k, k],
                strides: [s, s],
                pads: [p; 4],
                dilations: [d, d],
                group: ch,
            };
            let o = (h + 2 * p - d * (k - 1) - 1) / s + 1;
            assert!(o < CHANNELS_LAST_BELOW);
            let (x, w, b) = (values(ch * h * h, 1), values(ch * k * k, 2), values(ch, 3));
            let bias = with_bias.then_some(&b[..]);
            for level in crate::isa::available() {
                crate::isa::with_cap(level, || {
                    let (mut fast, mut planar) = (vec![0f32; ch * o * o], vec![0f32; ch * o * o]);
                    let geo = (ch, h, h);
                    depthwise(&conv, &x, &w, bias, geo, ch, (o, o), None, &mut fast).unwrap();
                    depthwise_planar(&conv, &x, &w, bias, geo, ch, (o, o), None, &mut planar)
                        .unwrap();
                    let same = fast
                        .iter()
                        .zip(&planar)
                        .all(|(a, b)| a.to_bits() == b.to_bits());
                    assert!(same, "{level}: k{k} s{s} p{p} d{d} differs");
                });
            }
        }
    }
}
