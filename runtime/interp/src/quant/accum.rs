//! Exact integer accumulation for the quantised kernels.
//!
//! Integer convolutions and matrix products accumulate `Σ w·(x − zp)` over integer weights
//! and offset integer inputs, exactly as a target's int32 accumulator holds it. When the
//! operands fit 16 bits and no partial sum can leave int32 (always, for 8-bit schemes and
//! depths below 65,000) the sums run on the 16-bit integer kernels (`igemm.rs`);
//! otherwise on plain 64-bit sums, which are then checked to fit int32. Integer sums do
//! not depend on their order, so both give the same integers at every instruction-set
//! level and thread count.

use crate::KernelError;
use crate::conv::{StridePhases, Window};
use crate::igemm::{self, Finish, PairRows, ROW_ALIGN};
use rayon::prelude::*;
use trellis_ir::{Conv, Op};

/// The integer weights of a weighted op as rows of output channels, made once per
/// prepared graph: a convolution's `[M, C/g, kh, kw]` as `M` rows of `C/g · kh · kw`, a
/// `Gemm`'s `[N, K]` as it is, a `MatMul`'s `[K, N]` transposed to `N` rows of `K`.
#[derive(Clone, Debug)]
pub struct IntWeights {
    /// Output channels.
    pub rows: usize,
    /// Depth of each row.
    pub k: usize,
    /// `rows × k` integers.
    wide: Vec<i32>,
    /// The same as int16 with an even row stride and [`ROW_ALIGN`] zero rows appended,
    /// when every weight fits 16 bits.
    narrow: Option<Vec<i16>>,
    /// For a convolution of more than one tap: the int16 weights tap by tap, each tap's
    /// input channels in pairs (`[rows + ROW_ALIGN][taps][⌈C/2⌉ · 2]`), for the shifted
    /// products of stride-1 convolutions.
    tapwise: Option<Vec<i16>>,
    /// The largest weight magnitude.
    max_abs: i64,
    /// The int16 weights transposed, as the right operand of a product (`k × rows` pair
    /// rows), made on first use: a pointwise convolution over few pixels runs as
    /// `pixels × k` times this, so that the pixels fill the tiles' rows instead of a
    /// panel's columns.
    columns: std::sync::OnceLock<PairRows>,
}

impl IntWeights {
    /// The weights `ints` of `op`, stored in `shape` (the weight tensor's shape).
    pub fn new(op: &Op, ints: &[i32], shape: &[usize]) -> IntWeights {
        let (rows, k, wide) = match op {
            Op::MatMul if shape.len() == 2 => {
                let (k, n) = (shape[0], shape[1]);
                let mut t = vec![0i32; k * n];
                for i in 0..k {
                    for o in 0..n {
                        t[o * k + i] = ints[i * n + o];
                    }
                }
                (n, k, t)
            }
            _ => {
                let rows = shape.first().copied().unwrap_or(1);
                (rows, ints.len() / rows.max(1), ints.to_vec())
            }
        };
        let max_abs = wide.iter().map(|&v| (v as i64).abs()).max().unwrap_or(0);
        let narrow = (max_abs <= igemm::MAX_OPERAND).then(|| {
            let k2 = k.div_ceil(2) * 2;
            let mut a = vec![0i16; (rows + ROW_ALIGN) * k2];
            for (dst, src) in a.chunks_mut(k2).zip(wide.chunks(k.max(1))) {
                for (d, &s) in dst.iter_mut().zip(src) {
                    *d = s as i16;
                }
            }
            a
        });
        let tapwise = match op {
            Op::Conv(c)
                if narrow.is_some() && c.kernel[0] * c.kernel[1] > 1 && shape.len() == 4 =>
            {
                let (cg, taps) = (shape[1], shape[2] * shape[3]);
                let width = taps * cg.div_ceil(2) * 2;
                let mut a = vec![0i16; (rows + ROW_ALIGN) * width];
                for o in 0..rows {
                    for ch in 0..cg {
                        for t in 0..taps {
                            a[o * width + t * cg.div_ceil(2) * 2 + ch] =
                                wide[(o * cg + ch) * taps + t] as i16;
                        }
                    }
                }
                Some(a)
            }
            _ => None,
        };
        IntWeights {
            rows,
            k,
            wide,
            narrow,
            tapwise,
            max_abs,
            columns: std::sync::OnceLock::new(),
        }
    }

    /// [`IntWeights::columns`] (the caller has checked that the narrow weights exist).
    fn columns(&self) -> &PairRows {
        self.columns.get_or_init(|| {
            let (k, rows) = (self.k, self.rows);
            PairRows::build(k, rows, true, |pr, line| {
                let at = |o: usize, r: usize| {
                    if r < k {
                        self.wide[o * k + r] as i16
                    } else {
                        0
                    }
                };
                for (o, word) in line.iter_mut().enumerate() {
                    *word = igemm::pair(at(o, 2 * pr), at(o, 2 * pr + 1));
                }
            })
        })
    }

    /// The 16-bit rows, when a product of this depth with inputs of at most `max_x` in
    /// magnitude runs exactly on them.
    fn narrow_for(&self, depth: usize, max_x: i64) -> Option<&[i16]> {
        self.narrow
            .as_deref()
            .filter(|_| igemm::fits(depth, self.max_abs, max_x))
    }
}

/// `x − zp` as int16 and the largest magnitude among them; `None` if one leaves int16.
fn offset(x: &[i32], zp: i64) -> (Option<Vec<i16>>, i64) {
    // With |zp| ≤ 2^16 a difference that wraps in int32 still shows a magnitude past
    // 2^31 − 2^17, far past any 16-bit operand, so one wrapping pass decides.
    if zp.abs() > 1 << 16 {
        let max = x.iter().map(|&v| (v as i64 - zp).abs()).max().unwrap_or(0);
        return (None, max.max(igemm::MAX_OPERAND + 1));
    }
    let mut out = vec![0i16; x.len()];
    let max = narrow(&mut out, x, zp as i32) as i64;
    ((max <= igemm::MAX_OPERAND).then_some(out), max)
}

crate::isa::by_level!(
    /// `out[i] = x[i] − zp` in wrapping int32, truncated to 16 bits, returning the largest
    /// magnitude of those differences (the values are right when it fits 16 bits).
    fn narrow(out: &mut [i16], x: &[i32], zp: i32) -> u32 => narrow_body
);

#[inline(always)]
fn narrow_body(out: &mut [i16], x: &[i32], zp: i32) -> u32 {
    let mut max = 0u32;
    for (o, &v) in out.iter_mut().zip(x) {
        let d = v.wrapping_sub(zp);
        max = max.max(d.unsigned_abs());
        *o = d as i16;
    }
    max
}

/// The checked int32 of an exact 64-bit sum.
fn to_i32(s: i64) -> Result<i32, KernelError> {
    i32::try_from(s).map_err(|_| format!("an accumulator of {s} overflows int32").into())
}

/// The valid output columns `lo..hi` of a kernel tap whose input column is
/// `ox · stride + off`, in an input row of `width`.
fn tap_range(ow: usize, stride: usize, off: isize, width: usize) -> (usize, usize) {
    let s = stride as isize;
    let lo = if off >= 0 { 0 } else { (-off + s - 1) / s };
    let hi = if (width as isize) > off {
        ((width as isize - off + s - 1) / s).min(ow as isize)
    } else {
        0
    };
    (lo.min(ow as isize) as usize, hi.max(lo) as usize)
}

/// Convolution sums of `x` (`[N,C,H,W]` stored integers with zero point `zp`; padding
/// contributes nothing) with the weights `w` (of shape `ws = [M,C/g,kh,kw]`); returns
/// `[N,M,oh,ow]`: the exact sums, each run of output channel `o` passed through
/// `finish(o, run)` as soon as it is complete (while it is in cache).
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv(
    c: &Conv,
    x: &[i32],
    zp: i64,
    xs: &[usize],
    w: &IntWeights,
    ws: &[usize],
    (oh, ow): (usize, usize),
    finish: Finish,
) -> Result<Vec<i32>, KernelError> {
    let (n, ci, h, wd) = (xs[0], xs[1], xs[2], xs[3]);
    let (m, cg, kh, kw) = (ws[0], ws[1], ws[2], ws[3]);
    let g = c.group;
    let mg = m / g;
    let k = cg * kh * kw;
    let np = oh * ow;
    let (xo, max_x) = offset(x, zp);
    let (Some(xo), Some(a)) = (xo, w.narrow_for(k, max_x)) else {
        let mut y = conv_exact(c, x, zp, xs, w, ws, (oh, ow))?;
        for (run, plane) in y.chunks_mut((oh * ow).max(1)).enumerate() {
            finish(run % m, plane);
        }
        return Ok(y);
    };
    let mut y = vec![0i32; n * m * np];
    let (s, d, p) = (c.strides, c.dilations, c.pads);
    if cg == 1 && g == ci && g > 1 && ow < HWC_BELOW {
        // Depthwise on short rows: vectors across channels instead.
        for (b, yb) in y.chunks_mut(m * np).enumerate() {
            let xb = &xo[b * ci * h * wd..][..ci * h * wd];
            depthwise_hwc(xb, (ci, h, wd), w, c, m, (oh, ow), yb);
            for (o, plane) in yb.chunks_mut(np).enumerate() {
                finish(o, plane);
            }
        }
        return Ok(y);
    }
    if cg == 1 && g == ci && g > 1 {
        // Depthwise: one plane per output channel, each tap added over all output rows
        // at once in the plane's stride-phase layout.
        let sp = StridePhases::new(Window::of_conv(c), (h, wd), (oh, ow));
        y.par_chunks_mut(np).enumerate().for_each_init(
            || (Vec::new(), Vec::new()),
            |(phases, acc): &mut (Vec<i16>, Vec<i32>), (bo, out)| {
                let (b, o) = (bo / m, bo % m);
                // every plane of one call has the same layout: the padding a previous
                // plane left is zeros still, and the scatter overwrites the rest
                if phases.len() != sp.len() {
                    phases.clear();
                    phases.resize(sp.len(), 0);
                }
                sp.scatter(&xo[(b * ci + o / mg) * h * wd..][..h * wd], phases);
                let taps = &w.wide[o * kh * kw..][..kh * kw];
                depthwise_plane(&sp, [kh, kw], taps, phases, acc, (oh, ow), out);
                finish(o, out);
            },
        );
        return Ok(y);
    }
    if let (Some(tw), [1, 1], true) = (&w.tapwise, s, kh * kw > 1) {
        // Stride 1: each tap is the padded input shifted, so the product runs on the
        // padded input itself, over output rows as wide as the padded ones.
        let (ph, pw) = (h + p[0] + p[2], wd + p[1] + p[3]);
        let wide_n = oh * pw;
        let offs: Vec<usize> = (0..kh * kw)
            .map(|t| (t / kw) * d[0] * pw + (t % kw) * d[1])
            .collect();
        let stride = wide_n.div_ceil(32) * 32 + offs.iter().max().copied().unwrap_or(0);
        let (pairs, width) = (cg.div_ceil(2), kh * kw * cg.div_ceil(2) * 2);
        let zeros = vec![0i16; wd];
        let mut words = vec![0i32; pairs * stride];
        let mut wide_y = vec![0i32; mg * wide_n];
        for b in 0..n {
            for gi in 0..g {
                let xg = &xo[(b * ci + gi * cg) * h * wd..][..cg * h * wd];
                words
                    .par_chunks_mut(stride)
                    .enumerate()
                    .for_each(|(pr, row)| {
                        for iy in 0..h {
                            let src = |ch: usize| &xg[(ch * h + iy) * wd..][..wd];
                            let hi = if 2 * pr + 1 < cg {
                                src(2 * pr + 1)
                            } else {
                                &zeros
                            };
                            let at = (iy + p[0]) * pw + p[1];
                            igemm::interleave(&mut row[at..at + wd], src(2 * pr), hi);
                        }
                    });
                debug_assert!(stride >= ph * pw);
                let a = &tw[gi * mg * width..];
                let f = |i: usize, run: &mut [i32]| finish(gi * mg + i, run);
                igemm::gemm_shifted(
                    mg,
                    a,
                    pairs,
                    &offs,
                    &words,
                    stride,
                    wide_n,
                    &mut wide_y,
                    Some(&f),
                );
                let yg = &mut y[(b * m + gi * mg) * np..][..mg * np];
                for (out, src) in yg.chunks_mut(np).zip(wide_y.chunks(wide_n)) {
                    for (o, s) in out.chunks_mut(ow).zip(src.chunks(pw)) {
                        o.copy_from_slice(&s[..ow]);
                    }
                }
            }
        }
        return Ok(y);
    }
    let k2 = k.div_ceil(2) * 2;
    let geo = Geometry { h, wd, ow, s, d, p };
    let pointwise = kh == 1 && kw == 1 && s == [1, 1] && p == [0; 4] && (oh, ow) == (h, wd);
    if pointwise && g == 1 && pixels_as_rows(np, m) {
        // Few pixels: `yᵀ = xᵀ · wᵀ`, the pixels as the tiles' rows.
        let cols = w.columns();
        let rows = np.div_ceil(ROW_ALIGN) * ROW_ALIGN;
        let mut xt = vec![0i16; rows * k2];
        let mut yt = vec![0i32; np * m];
        for b in 0..n {
            let xb = &xo[b * ci * np..][..ci * np];
            for (ch, plane) in xb.chunks(np).enumerate() {
                for (j, &v) in plane.iter().enumerate() {
                    xt[j * k2 + ch] = v;
                }
            }
            igemm::gemm(np, &xt, cols, &mut yt, true, None);
            let yb = &mut y[b * m * np..][..m * np];
            for (o, plane) in yb.chunks_mut(np).enumerate() {
                for (j, v) in plane.iter_mut().enumerate() {
                    *v = yt[j * m + o];
                }
                finish(o, plane);
            }
        }
        return Ok(y);
    }
    for b in 0..n {
        for gi in 0..g {
            let xg = &xo[(b * ci + gi * cg) * h * wd..][..cg * h * wd];
            let cols = PairRows::build(k, np, true, |pr, line| {
                let (r0, r1) = (2 * pr, 2 * pr + 1);
                let plane = |r: usize| &xg[(r / (kh * kw)) * h * wd..][..h * wd];
                if pointwise {
                    if r1 < k {
                        igemm::interleave(line, plane(r0), plane(r1));
                    } else {
                        igemm::interleave(line, plane(r0), &vec![0; np]);
                    }
                    return;
                }
                let tap = |r: usize| Tap {
                    plane: plane(r),
                    ky: (r / kw) % kh,
                    kx: r % kw,
                };
                im2col_line(line, &geo, tap(r0), (r1 < k).then(|| tap(r1)));
            });
            let yg = &mut y[(b * m + gi * mg) * np..][..mg * np];
            let f = |i: usize, run: &mut [i32]| finish(gi * mg + i, run);
            igemm::gemm(mg, &a[gi * mg * k2..], &cols, yg, true, Some(&f));
        }
    }
    Ok(y)
}

/// Whether a product over `np` pixels and `m` output channels wastes less of the tiles with
/// the pixels as rows (padded to [`ROW_ALIGN`]) than as columns (padded to a panel of 32),
/// by a margin that pays for the transpositions.
fn pixels_as_rows(np: usize, m: usize) -> bool {
    let as_columns = np.div_ceil(32) * 32 * m.div_ceil(ROW_ALIGN) * ROW_ALIGN;
    let as_rows = np.div_ceil(ROW_ALIGN) * ROW_ALIGN * m.div_ceil(32) * 32;
    4 * as_rows < 3 * as_columns
}

/// The spatial shape of a convolution: input `h × wd`, output rows of `ow`, strides,
/// dilations and pads.
#[derive(Clone, Copy)]
struct Geometry {
    h: usize,
    wd: usize,
    ow: usize,
    s: [usize; 2],
    d: [usize; 2],
    p: [usize; 4],
}

/// One row of the im2col matrix: an input plane read at kernel tap `(ky, kx)`.
#[derive(Clone, Copy)]
struct Tap<'a> {
    plane: &'a [i16],
    ky: usize,
    kx: usize,
}

crate::isa::by_level!(
    /// One pair row of the im2col matrix of a convolution: for every output pixel `j`, the
    /// word of tap `lo`'s input and tap `hi`'s (0 outside the image, or without `hi`).
    fn im2col_line(line: &mut [i32], g: &Geometry, lo: Tap, hi: Option<Tap>) => im2col_line_body
);

#[inline(always)]
fn im2col_line_body(line: &mut [i32], g: &Geometry, lo: Tap, hi: Option<Tap>) {
    line.fill(0);
    for (t, shift) in [(Some(lo), 0u32), (hi, 16)] {
        let Some(t) = t else { continue };
        let off = (t.kx * g.d[1]) as isize - g.p[1] as isize;
        let (c0, c1) = tap_range(g.ow, g.s[1], off, g.wd);
        if c0 >= c1 {
            continue;
        }
        let first = ((c0 * g.s[1]) as isize + off) as usize;
        for (oy, out) in line.chunks_mut(g.ow).enumerate() {
            let iy = (oy * g.s[0] + t.ky * g.d[0]) as isize - g.p[0] as isize;
            if iy < 0 || iy >= g.h as isize {
                continue;
            }
            let src = &t.plane[iy as usize * g.wd + first..];
            let dst = &mut out[c0..c1];
            if g.s[1] == 1 {
                for (o, &v) in dst.iter_mut().zip(src) {
                    *o |= ((v as u16 as u32) << shift) as i32;
                }
            } else {
                for (o, &v) in dst.iter_mut().zip(src.iter().step_by(g.s[1])) {
                    *o |= ((v as u16 as u32) << shift) as i32;
                }
            }
        }
    }
}

/// Output rows shorter than this take the channels-last depthwise kernel (a row of a few
/// pixels is too short for vectors along it).
const HWC_BELOW: usize = 12;

/// A depthwise convolution of one image (`[ci, h, w]` offset inputs) with `m` output
/// channels (output channel `o` reads input channel `o / (m / ci)`), run channels-last:
/// the zero-padded input is transposed to `[row][column][channel]`, each output pixel
/// sums its taps as vectors across the channels, and the result is transposed back into
/// `y` (`[m, oh, ow]`). The same sums as the planar kernel, in the same integers.
fn depthwise_hwc(
    x: &[i16],
    (ci, h, wd): (usize, usize, usize),
    w: &IntWeights,
    c: &Conv,
    m: usize,
    (oh, ow): (usize, usize),
    y: &mut [i32],
) {
    let (kh, kw) = (c.kernel[0], c.kernel[1]);
    let (s, d, p) = (c.strides, c.dilations, c.pads);
    let mg = m / ci;
    let ph = (oh - 1) * s[0] + (kh - 1) * d[0] + 1;
    let pw = (ow - 1) * s[1] + (kw - 1) * d[1] + 1;
    let mut xp = vec![0i16; ph * pw * m];
    // the padded columns that hold input columns
    let (px0, px1) = (p[1].min(pw), (p[1] + wd).min(pw));
    for py in 0..ph {
        let iy = py as isize - p[0] as isize;
        if iy < 0 || iy >= h as isize {
            continue;
        }
        // one padded row (in cache) filled channel by channel from the contiguous input rows
        let dst = &mut xp[(py * pw + px0) * m..(py * pw + px1) * m];
        let at = iy as usize * wd + px0 - p[1];
        for o in 0..m {
            let src = &x[(o / mg) * h * wd + at..][..px1 - px0];
            for (d, &v) in dst[o..].iter_mut().step_by(m).zip(src) {
                *d = v;
            }
        }
    }
    // taps as `[tap][channel]`, and each tap's offset from its pixel's first tap
    let taps = kh * kw;
    let mut wt = vec![0i32; taps * m];
    for o in 0..m {
        for t in 0..taps {
            wt[t * m + o] = w.wide[o * taps + t];
        }
    }
    let offsets: Vec<usize> = (0..taps)
        .map(|t| ((t / kw) * d[0] * pw + (t % kw) * d[1]) * m)
        .collect();
    let mut out = vec![0i32; oh * ow * m];
    out.par_chunks_mut(ow * m)
        .enumerate()
        .for_each(|(oy, row)| {
            for (ox, acc) in row.chunks_mut(m).enumerate() {
                let base = (oy * s[0] * pw + ox * s[1]) * m;
                depthwise_pixel(acc, &xp[base..], &wt, &offsets);
            }
        });
    for (i, px) in out.chunks(m).enumerate() {
        for (o, &v) in px.iter().enumerate() {
            y[o * oh * ow + i] = v;
        }
    }
}

crate::isa::by_level!(
    /// One channels-last depthwise pixel: `acc[c] = Σ_t wt[t][c] · x[offsets[t] + c]`.
    fn depthwise_pixel(acc: &mut [i32], x: &[i16], wt: &[i32], offsets: &[usize]) => depthwise_pixel_body
);

#[inline(always)]
fn depthwise_pixel_body(acc: &mut [i32], x: &[i16], wt: &[i32], offsets: &[usize]) {
    let m = acc.len();
    acc.fill(0);
    for (t, &off) in offsets.iter().enumerate() {
        let (src, wv) = (&x[off..][..m], &wt[t * m..][..m]);
        for ((a, &v), &k) in acc.iter_mut().zip(src).zip(wv) {
            *a += k * v as i32;
        }
    }
}

crate::isa::by_level!(
    /// One depthwise output plane, its input already in [`StridePhases`] layout: the taps,
    /// in row-major kernel order, each added over all output rows at once at the phase
    /// width into `acc`, then the valid columns copied into `out` (`oh × ow`).
    fn depthwise_plane(
        sp: &StridePhases,
        kernel: [usize; 2],
        taps: &[i32],
        phases: &[i16],
        acc: &mut Vec<i32>,
        ohw: (usize, usize),
        out: &mut [i32],
    ) => depthwise_plane_body
);

#[inline(always)]
fn depthwise_plane_body(
    sp: &StridePhases,
    [kh, kw]: [usize; 2],
    taps: &[i32],
    phases: &[i16],
    acc: &mut Vec<i32>,
    (oh, ow): (usize, usize),
    out: &mut [i32],
) {
    let qw = sp.qw;
    let span = (oh - 1) * qw + ow; // output elements touched at phase width
    acc.clear();
    acc.resize(span, 0);
    for ki in 0..kh {
        for kj in 0..kw {
            let start = sp.tap(ki, kj);
            let wv = taps[ki * kw + kj];
            for (a, &v) in acc.iter_mut().zip(&phases[start..start + span]) {
                *a += wv * v as i32;
            }
        }
    }
    for (oy, o) in out.chunks_exact_mut(ow).enumerate() {
        o.copy_from_slice(&acc[oy * qw..][..ow]);
    }
}

/// Sums of a matrix product `x (rows×k) · Wᵀ` (the weights' rows are output channels);
/// returns `rows × n`, each sum of output channel `o` passed through `finish(o, ·)`.
pub(crate) fn matmul(
    x: &[i32],
    zp: i64,
    rows: usize,
    w: &IntWeights,
    finish: Finish,
) -> Result<Vec<i32>, KernelError> {
    let (k, n) = (w.k, w.rows);
    let (xo, max_x) = offset(x, zp);
    let mut y = vec![0i32; rows * n];
    match (xo, w.narrow_for(k, max_x)) {
        (Some(xo), Some(a)) => igemm::dots(&xo, rows, k, a, k.div_ceil(2) * 2, n, &mut y),
        _ => {
            for (r, out) in y.chunks_mut(n.max(1)).enumerate().take(rows) {
                for (o, v) in out.iter_mut().enumerate() {
                    let s = (0..k)
                        .map(|i| (x[r * k + i] as i64 - zp) * w.wide[o * k + i] as i64)
                        .sum();
                    *v = to_i32(s)?;
                }
            }
        }
    }
    for row in y.chunks_mut(n.max(1)) {
        for (o, v) in row.iter_mut().enumerate() {
            finish(o, std::slice::from_mut(v));
        }
    }
    Ok(y)
}

/// The convolution in plain 64-bit sums, each checked to fit int32: for operands the
/// 16-bit kernels cannot take.
fn conv_exact(
    c: &Conv,
    x: &[i32],
    zp: i64,
    xs: &[usize],
    w: &IntWeights,
    ws: &[usize],
    (oh, ow): (usize, usize),
) -> Result<Vec<i32>, KernelError> {
    let (n, ci, h, wd) = (xs[0], xs[1], xs[2], xs[3]);
    let (m, cg, kh, kw) = (ws[0], ws[1], ws[2], ws[3]);
    let mg = m / c.group;
    let mut y = Vec::with_capacity(n * m * oh * ow);
    for b in 0..n {
        for o in 0..m {
            let c0 = (o / mg) * cg;
            for oy in 0..oh {
                for ox in 0..ow {
                    let mut s = 0i64;
                    for ch in 0..cg {
                        for ky in 0..kh {
                            let iy = (oy * c.strides[0] + ky * c.dilations[0]) as isize
                                - c.pads[0] as isize;
                            for kx in 0..kw {
                                let ix = (ox * c.strides[1] + kx * c.dilations[1]) as isize
                                    - c.pads[1] as isize;
                                if iy < 0 || iy >= h as isize || ix < 0 || ix >= wd as isize {
                                    continue;
                                }
                                let xv = x
                                    [((b * ci + c0 + ch) * h + iy as usize) * wd + ix as usize]
                                    as i64
                                    - zp;
                                s += xv * w.wide[((o * cg + ch) * kh + ky) * kw + kx] as i64;
                            }
                        }
                    }
                    y.push(to_i32(s)?);
                }
            }
        }
    }
    Ok(y)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::isa;

    fn conv_op(
        kernel: [usize; 2],
        strides: [usize; 2],
        pads: [usize; 4],
        dil: [usize; 2],
        group: usize,
    ) -> Conv {
        Conv {
            kernel,
            strides,
            pads,
            dilations: dil,
            group,
        }
    }

    fn out_size(c: &Conv, h: usize, w: usize) -> (usize, usize) {
        let o = |i: usize, k: usize, s: usize, d: usize, p0: usize, p1: usize| {
            (i + p0 + p1 - d * (k - 1) - 1) / s + 1
        };
        (
            o(
                h,
                c.kernel[0],
                c.strides[0],
                c.dilations[0],
                c.pads[0],
                c.pads[2],
            ),
            o(
                w,
                c.kernel[1],
                c.strides[1],
                c.dilations[1],
                c.pads[1],
                c.pads[3],
            ),
        )
    }

    #[test]
    fn integer_convolution_sums_are_exact() {
        // A 3×3 kernel of 127s over a 4×4 plane of 255s with one pixel of padding: the
        // corner output sums 4 taps, the edge 6, the centre 9.
        let c = conv_op([3, 3], [1, 1], [1, 1, 1, 1], [1, 1], 1);
        let w = IntWeights::new(&Op::Conv(c.clone()), &[127; 9], &[1, 1, 3, 3]);
        let y = conv(
            &c,
            &[127; 16],
            -128,
            &[1, 1, 4, 4],
            &w,
            &[1, 1, 3, 3],
            (4, 4),
            &|_, _| {},
        )
        .unwrap();
        assert_eq!(y[0], 4 * 127 * 255);
        assert_eq!(y[1], 6 * 127 * 255);
        assert_eq!(y[5], 9 * 127 * 255);
        // x · Wᵀ with a MatMul's W = [[1, 2], [0, 2], [-1, 2]] (k = 3 rows of n = 2)
        let mm = IntWeights::new(&Op::MatMul, &[1, 2, 0, 2, -1, 2], &[3, 2]);
        assert_eq!(
            matmul(&[1, 2, 3], 0, 1, &mm, &|_, _| {}).unwrap(),
            vec![-2, 12]
        );
        // Operands past 16 bits take the 64-bit sums, and a sum past int32 is an error.
        let big = IntWeights::new(&Op::MatMul, &[40_000, 1], &[2, 1]);
        assert_eq!(
            matmul(&[3, 5], 0, 1, &big, &|_, _| {}).unwrap(),
            vec![120_005]
        );
        let e = matmul(&[60_000, 0], 0, 1, &big, &|_, _| {}).unwrap_err();
        assert!(e.0.contains("overflows int32"), "{}", e.0);
        // An offset that wraps int32 is seen as the large operand it is.
        let ones = IntWeights::new(&Op::MatMul, &[1, 1], &[2, 1]);
        assert_eq!(
            matmul(&[i32::MAX - 200, -128], -128, 1, &ones, &|_, _| {}).unwrap(),
            vec![i32::MAX - 72]
        );
        assert!(matmul(&[i32::MAX, -128], -128, 1, &ones, &|_, _| {}).is_err());
    }

    /// The 16-bit kernels against the 64-bit sums on convolutions of every kind (strides,
    /// dilations, asymmetric padding, groups, depthwise, pointwise), at every level.
    #[test]
    fn fast_convolutions_match_the_plain_sums() {
        let mut seed = 11u64;
        let mut next = |m: u64| {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 33) % m
        };
        #[rustfmt::skip]
        let cases = [
            (conv_op([3, 3], [1, 1], [1, 1, 1, 1], [1, 1], 1), 5, 7, 9, 6),
            (conv_op([1, 1], [1, 1], [0; 4], [1, 1], 1), 16, 9, 11, 24),
            (conv_op([3, 3], [2, 2], [0, 1, 1, 0], [1, 1], 1), 3, 13, 12, 10),
            (conv_op([3, 3], [1, 2], [2, 2, 2, 2], [2, 2], 2), 4, 10, 9, 6),
            (conv_op([3, 3], [1, 1], [1, 1, 1, 1], [1, 1], 8), 8, 12, 17, 8),
            (conv_op([3, 3], [2, 2], [1, 1, 1, 1], [1, 1], 6), 6, 11, 10, 12),
            (conv_op([5, 5], [1, 1], [2, 2, 2, 2], [1, 1], 4), 4, 6, 40, 4),
            (conv_op([7, 7], [2, 2], [3, 3, 3, 3], [1, 1], 1), 3, 20, 21, 9),
            // depthwise on rows long enough for the planar kernel and short enough for
            // the channels-last one, with a channel multiplier of 2
            (conv_op([3, 3], [1, 1], [1, 1, 1, 1], [1, 1], 5), 5, 30, 33, 10),
            (conv_op([3, 3], [2, 2], [1, 0, 1, 2], [1, 1], 5), 5, 30, 60, 10),
            (conv_op([3, 3], [2, 1], [1, 1, 0, 1], [2, 1], 40), 40, 9, 7, 40),
            (conv_op([3, 3], [1, 1], [1, 1, 1, 1], [1, 1], 3), 3, 5, 6, 6),
            (conv_op([3, 3], [3, 3], [1, 1, 1, 1], [1, 1], 4), 4, 40, 80, 4),
            (conv_op([5, 5], [2, 2], [2, 1, 3, 2], [2, 2], 3), 3, 41, 47, 3),
            (conv_op([3, 5], [1, 2], [0, 2, 1, 0], [3, 1], 2), 2, 19, 52, 2),
            // stride 1 on shifted products: groups, odd channel counts, dilation,
            // asymmetric and missing padding
            (conv_op([3, 3], [1, 1], [2, 0, 1, 2], [2, 1], 2), 6, 9, 10, 4),
            (conv_op([5, 5], [1, 1], [2, 2, 2, 2], [1, 1], 1), 3, 7, 40, 17),
            (conv_op([2, 3], [1, 1], [0, 0, 0, 0], [1, 1], 1), 16, 6, 5, 9),
            // pointwise over few pixels, the pixels as the tiles' rows: an odd depth, and
            // pixels that fill two tiles
            (conv_op([1, 1], [1, 1], [0; 4], [1, 1], 1), 37, 2, 3, 40),
            (conv_op([1, 1], [1, 1], [0; 4], [1, 1], 1), 64, 4, 4, 70),
        ];
        for (c, ci, h, wd, m) in cases {
            let cg = ci / c.group;
            let ws = [m, cg, c.kernel[0], c.kernel[1]];
            let wi: Vec<i32> = (0..ws.iter().product::<usize>())
                .map(|_| next(256) as i32 - 128)
                .collect();
            let zp = next(256) as i64 - 128;
            let x: Vec<i32> = (0..2 * ci * h * wd)
                .map(|_| next(256) as i32 - 128)
                .collect();
            let (oh, ow) = out_size(&c, h, wd);
            let w = IntWeights::new(&Op::Conv(c.clone()), &wi, &ws);
            let sums = conv_exact(&c, &x, zp, &[2, ci, h, wd], &w, &ws, (oh, ow)).unwrap();
            // every sum finished exactly once, with its own channel
            let finish = |o: usize, run: &mut [i32]| {
                for v in run {
                    *v = v.wrapping_mul(3).wrapping_add(o as i32);
                }
            };
            let want: Vec<i32> = sums
                .iter()
                .enumerate()
                .map(|(i, &v)| v.wrapping_mul(3).wrapping_add(((i / (oh * ow)) % m) as i32))
                .collect();
            for level in isa::available() {
                let got = isa::with_cap(level, || {
                    conv(&c, &x, zp, &[2, ci, h, wd], &w, &ws, (oh, ow), &finish).unwrap()
                });
                assert_eq!(got, want, "{level}: {c:?}");
            }
        }
    }
}
