//! The MonoVisual3DFilter: a histogram (discrete Bayes) filter over a voxel grid
//! (§4.2.1.2, eqs. 4.1–4.6, Algorithm 1).
//!
//! Every cell starts at probability one. For each view, each cell centre is taken from the
//! base frame to the optical frame and projected to pixels; the view's likelihood is the
//! mean over the view's detections of a kernel — square (eq. 4.4: one inside the box, zero
//! outside) or Gaussian (eq. 4.5, σ a fraction of the box size) — normalised by its maximum
//! (eq. 4.6). The state is multiplied by it (eq. 4.3) and normalised again.
//!
//! Both normalisations, and the 1/N of eq. 4.2, scale the whole state by one number, and a
//! product of scaled factors is the scaled product: so the update multiplies by the raw
//! kernel sum and applies one pending scale (the last maximum's reciprocal) in the next pass
//! or when the state is read. The state is identical to Algorithm 1's up to f32 rounding and
//! costs one pass over the grid per view.
//!
//! Alongside the probabilities the filter counts, per cell, the views in which the cell
//! projected inside some box: the *support* used by [`super::objects`] is the set of cells
//! inside a box in every view (what the square kernel keeps), whatever the kernel; the kernel
//! decides the weights. The grid is a box with its own axes, so the default domain can follow
//! the first camera (§4.2.1.2) without wasting cells. Rows are processed in parallel (rayon)
//! with per-thread row buffers, and the kernels run on whole rows so the compiler vectorises
//! them, including a polynomial `exp`.

use super::camera::{Intrinsics, Pose};
use super::{LocaliseError, Mat3, Result, Vec3};
use rayon::prelude::*;

/// The most cells a grid may have (a 1 cm grid over a 3.7 m cube).
pub const MAX_CELLS: usize = 50_000_000;

/// The manipulator reach used by the default domain (Robotis Manipulator-H, §4.2.2.2).
pub const DEFAULT_REACH: f64 = 0.645;

/// A detection box in pixels: `[u_min, v_min, u_max, v_max]`.
pub type BBox = [f64; 4];

/// A regular voxel grid: a box with its own orthonormal axes.
#[derive(Debug, Clone, PartialEq)]
pub struct Grid {
    /// The corner of cell (0, 0, 0) with the smallest coordinates, base frame.
    pub origin: Vec3,
    /// Columns: the grid's x, y and z axes in the base frame (orthonormal).
    pub axes: Mat3,
    /// Cells along each axis.
    pub dims: [usize; 3],
    /// Cell edge, metres.
    pub resolution: f64,
}

impl Grid {
    /// An axis-aligned grid covering `[min, max]` with cubic cells of edge `resolution`.
    pub fn axis_aligned(min: [f64; 3], max: [f64; 3], resolution: f64) -> Result<Self> {
        Self::oriented(
            Vec3::from(min),
            Mat3::identity(),
            Vec3::from(max) - Vec3::from(min),
            resolution,
            "grid",
        )
    }

    /// A grid from `origin` spanning `extent` along the columns of `axes`.
    pub fn oriented(
        origin: Vec3,
        axes: Mat3,
        extent: Vec3,
        resolution: f64,
        field: &str,
    ) -> Result<Self> {
        if !(resolution.is_finite() && resolution > 0.0) {
            return Err(LocaliseError::invalid(
                format!("{field}.resolution"),
                format!("must be a positive length in metres, got {resolution}"),
            ));
        }
        if origin.iter().chain(extent.iter()).any(|v| !v.is_finite()) {
            return Err(LocaliseError::invalid(
                format!("{field}.min/max"),
                "must be finite",
            ));
        }
        let mut dims = [0usize; 3];
        for a in 0..3 {
            if extent[a] <= 0.0 {
                return Err(LocaliseError::invalid(
                    format!("{field}.max"),
                    format!(
                        "must exceed min on every axis (axis {a}: extent {} m)",
                        extent[a]
                    ),
                ));
            }
            let n = (extent[a] / resolution - 1e-9).ceil();
            if n > MAX_CELLS as f64 {
                return Err(LocaliseError::invalid(
                    format!("{field}.resolution"),
                    format!("{resolution} m gives more than {MAX_CELLS} cells"),
                ));
            }
            dims[a] = (n as usize).max(1);
        }
        let cells = dims.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d));
        match cells {
            Some(c) if c <= MAX_CELLS => {}
            _ => {
                return Err(LocaliseError::invalid(
                    format!("{field}.resolution"),
                    format!(
                        "{}×{}×{} cells exceed the limit of {MAX_CELLS}; use a coarser resolution or a smaller box",
                        dims[0], dims[1], dims[2]
                    ),
                ));
            }
        }
        Ok(Grid {
            origin,
            axes,
            dims,
            resolution,
        })
    }

    /// The default domain of §4.2.1.2 around the first view: in that camera's body frame,
    /// from the camera out to twice the reach along the optical axis and ±reach across it.
    pub fn default_domain(first: &Pose, reach: f64, resolution: f64) -> Result<Self> {
        let axes = first.orientation.to_rotation_matrix().into_inner();
        let origin = first.position + axes * Vec3::new(0.0, -reach, -reach);
        Self::oriented(
            origin,
            axes,
            Vec3::new(2.0 * reach, 2.0 * reach, 2.0 * reach),
            resolution,
            "grid",
        )
    }

    /// Number of cells.
    pub fn len(&self) -> usize {
        self.dims[0] * self.dims[1] * self.dims[2]
    }

    /// True when the grid has no cells (never, for a validated grid).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Flat index of cell (i, j, k); x varies fastest.
    pub fn index(&self, i: usize, j: usize, k: usize) -> usize {
        (k * self.dims[1] + j) * self.dims[0] + i
    }

    /// (i, j, k) of a flat index.
    pub fn coords(&self, idx: usize) -> [usize; 3] {
        let i = idx % self.dims[0];
        let j = (idx / self.dims[0]) % self.dims[1];
        [i, j, idx / (self.dims[0] * self.dims[1])]
    }

    /// Centre of the cell with flat index `idx`, base frame.
    pub fn cell_centre(&self, idx: usize) -> Vec3 {
        let [i, j, k] = self.coords(idx);
        self.centre(i, j, k)
    }

    /// Centre of cell (i, j, k) in the base frame.
    pub fn centre(&self, i: usize, j: usize, k: usize) -> Vec3 {
        let r = self.resolution;
        self.origin
            + self.axes
                * Vec3::new(
                    (i as f64 + 0.5) * r,
                    (j as f64 + 0.5) * r,
                    (k as f64 + 0.5) * r,
                )
    }
}

/// The per-box likelihood of eqs. 4.4 and 4.5.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Kernel {
    /// One inside the box, zero outside (eq. 4.4).
    Square,
    /// exp(−Δu²/2σu² − Δv²/2σv²) about the box centre with σ = `sigma` × the box's width
    /// and height (eq. 4.5; the thesis uses 1/2 noise-free and 1/3 with noise).
    Gaussian {
        /// σ as a fraction of the box size.
        sigma: f64,
    },
}

/// The filter state: probabilities and support counts over a grid.
#[derive(Debug, Clone)]
pub struct HistogramFilter {
    grid: Grid,
    kernel: Kernel,
    prob: Vec<f32>,
    hits: Vec<u16>,
    views: u16,
    pending_scale: f32,
}

impl HistogramFilter {
    /// A filter with every cell at probability one (dom(X₀) = [1 … 1]).
    pub fn new(grid: Grid, kernel: Kernel) -> Result<Self> {
        if let Kernel::Gaussian { sigma } = kernel
            && !(sigma.is_finite() && sigma > 0.0)
        {
            return Err(LocaliseError::invalid(
                "kernel.sigma",
                format!("must be positive, got {sigma}"),
            ));
        }
        let n = grid.len();
        Ok(HistogramFilter {
            grid,
            kernel,
            prob: vec![1.0; n],
            hits: vec![0; n],
            views: 0,
            pending_scale: 1.0,
        })
    }

    /// The grid.
    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// The kernel.
    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// Views folded in so far (views without detections are not counted).
    pub fn views(&self) -> usize {
        self.views as usize
    }

    /// Folds in one view (one iteration of Algorithm 1). A view without detections carries
    /// no likelihood (eq. 4.2 has N = 0) and is skipped; the return value says whether the
    /// view was used. Boxes must have `u_min < u_max` and `v_min < v_max` (checked by the
    /// callers that parse files).
    pub fn update(&mut self, k: &Intrinsics, pose: &Pose, boxes: &[BBox]) -> bool {
        if boxes.is_empty() || self.views == u16::MAX {
            return false;
        }
        let (m, t) = pose.world_to_optical();
        let g = &self.grid;
        let r = g.resolution;
        // optical coordinates of cell (0, 0, 0) and the steps along the grid axes
        let q000 = m * g.centre(0, 0, 0) + t;
        let step = (m * g.axes) * r;
        let (di, dj, dk) = (
            step.column(0).into_owned(),
            step.column(1).into_owned(),
            step.column(2).into_owned(),
        );
        let kern = KernelBoxes::new(self.kernel, boxes);
        let [nx, ny, _] = g.dims;
        let (fx, fy, cx, cy) = (k.fx as f32, k.fy as f32, k.cx as f32, k.cy as f32);
        let scale = self.pending_scale;
        let max = self
            .prob
            .par_chunks_mut(nx * ny)
            .zip(self.hits.par_chunks_mut(nx * ny))
            .enumerate()
            .map_init(
                || RowBuffers::new(nx),
                |buf, (kz, (prob, hits))| {
                    let slice = Slice {
                        q0: q000 + dk * kz as f64,
                        dj,
                        di,
                        cam: [fx, fy, cx, cy],
                        scale,
                    };
                    slice.run(&kern, buf, prob, hits)
                },
            )
            .reduce(|| 0f32, f32::max);
        self.pending_scale = if max > 0.0 { 1.0 / max } else { 1.0 };
        self.views += 1;
        true
    }

    /// Applies the pending normalisation, so the largest probability is one (or all are zero).
    pub fn normalise(&mut self) {
        let s = self.pending_scale;
        if s != 1.0 {
            self.prob.par_iter_mut().for_each(|p| *p *= s);
            self.pending_scale = 1.0;
        }
    }

    /// The probabilities, normalised to a maximum of one.
    pub fn probabilities(&mut self) -> &[f32] {
        self.normalise();
        &self.prob
    }

    /// Per cell, the number of views in which it projected inside a box.
    pub fn hits(&self) -> &[u16] {
        &self.hits
    }

    /// The probabilities as they stand (call [`HistogramFilter::normalise`] first for a
    /// maximum of one) and the hit counts.
    pub fn state(&self) -> (&[f32], &[u16]) {
        (&self.prob, &self.hits)
    }
}

/// One z-slice of the grid in one view.
struct Slice {
    q0: Vec3,
    dj: Vec3,
    di: Vec3,
    cam: [f32; 4],
    scale: f32,
}

impl Slice {
    /// Folds the view into the slice's rows; returns the largest new probability. Dispatches
    /// once to a copy compiled for AVX2 + FMA when the CPU has them (the kernels are the
    /// same source; only the vector width differs).
    fn run(
        &self,
        kern: &KernelBoxes,
        buf: &mut RowBuffers,
        prob: &mut [f32],
        hits: &mut [u16],
    ) -> f32 {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU has the features the function was compiled for.
            return unsafe { self.run_avx2(kern, buf, prob, hits) };
        }
        self.run_portable(kern, buf, prob, hits)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn run_avx2(
        &self,
        kern: &KernelBoxes,
        buf: &mut RowBuffers,
        prob: &mut [f32],
        hits: &mut [u16],
    ) -> f32 {
        self.run_portable(kern, buf, prob, hits)
    }

    #[inline(always)]
    fn run_portable(
        &self,
        kern: &KernelBoxes,
        buf: &mut RowBuffers,
        prob: &mut [f32],
        hits: &mut [u16],
    ) -> f32 {
        let nx = buf.u.len();
        let [fx, fy, cx, cy] = self.cam;
        let mut local_max = 0f32;
        for (j, (prow, hrow)) in prob
            .chunks_exact_mut(nx)
            .zip(hits.chunks_exact_mut(nx))
            .enumerate()
        {
            buf.project(self.q0 + self.dj * j as f64, self.di, fx, fy, cx, cy);
            kern.evaluate(buf);
            local_max = local_max.max(fold_row(prow, hrow, buf, self.scale));
        }
        local_max
    }
}

/// Boxes preprocessed for the kernel loop.
struct KernelBoxes {
    square: bool,
    /// per box: u_min, v_min, u_max, v_max, u0, v0, a = 1/2σu², b = 1/2σv²
    b: Vec<[f32; 8]>,
}

impl KernelBoxes {
    fn new(kernel: Kernel, boxes: &[BBox]) -> Self {
        let sigma = match kernel {
            Kernel::Square => 0.5,
            Kernel::Gaussian { sigma } => sigma,
        };
        let b = boxes
            .iter()
            .map(|bb| {
                let (w, h) = ((bb[2] - bb[0]).max(1e-6), (bb[3] - bb[1]).max(1e-6));
                let (su, sv) = (sigma * w, sigma * h);
                [
                    bb[0] as f32,
                    bb[1] as f32,
                    bb[2] as f32,
                    bb[3] as f32,
                    (0.5 * (bb[0] + bb[2])) as f32,
                    (0.5 * (bb[1] + bb[3])) as f32,
                    (1.0 / (2.0 * su * su)) as f32,
                    (1.0 / (2.0 * sv * sv)) as f32,
                ]
            })
            .collect();
        KernelBoxes {
            square: matches!(kernel, Kernel::Square),
            b,
        }
    }

    /// Fills `buf.mix` with the kernel sum and `buf.inside` with whether any box holds the cell.
    ///
    /// A row of cells is a 3D segment; when it is wholly in front of the camera it projects
    /// to the 2D segment between its end points. A box whose kernel cannot reach that segment
    /// — the square kernel's box misses it, or the Gaussian's exponent exceeds
    /// [`CULL_EXPONENT`] everywhere on it — is skipped for the row. Most rows of a large
    /// grid see no box at all.
    #[inline(always)]
    fn evaluate(&self, buf: &mut RowBuffers) {
        let n = buf.u.len();
        let (mix, inside) = (&mut buf.mix[..n], &mut buf.inside[..n]);
        mix.fill(0.0);
        inside.fill(0);
        let (u, v) = (&buf.u[..n], &buf.v[..n]);
        let in_front = buf.valid[0] > 0.0 && buf.valid[n - 1] > 0.0;
        let segment = ([u[0], v[0]], [u[n - 1], v[n - 1]]);
        for b in &self.b {
            // the cells of the row the box's kernel can reach
            let (lo, hi) = if in_front {
                let t = if self.square {
                    segment_box_interval(segment.0, segment.1, b)
                } else {
                    segment_gaussian_interval(segment.0, segment.1, b)
                };
                match t {
                    None => continue,
                    Some((t0, t1)) => (
                        cell_at(t0, buf.z_ends, n).saturating_sub(1),
                        (cell_at(t1, buf.z_ends, n) + 2).min(n),
                    ),
                }
            } else {
                (0, n)
            };
            let (u, v) = (&u[lo..hi], &v[lo..hi]);
            let (mix, inside) = (&mut mix[lo..hi], &mut inside[lo..hi]);
            if self.square {
                for i in 0..u.len() {
                    let ins = (u[i] >= b[0]) & (u[i] <= b[2]) & (v[i] >= b[1]) & (v[i] <= b[3]);
                    inside[i] |= ins as u8;
                    mix[i] += ins as u8 as f32;
                }
            } else {
                for i in 0..u.len() {
                    let ins = (u[i] >= b[0]) & (u[i] <= b[2]) & (v[i] >= b[1]) & (v[i] <= b[3]);
                    inside[i] |= ins as u8;
                    let du = u[i] - b[4];
                    let dv = v[i] - b[5];
                    mix[i] += exp_neg(du * du * b[6] + dv * dv * b[7]);
                }
            }
        }
        let valid = &buf.valid[..n];
        for i in 0..n {
            mix[i] *= valid[i];
            inside[i] &= (valid[i] > 0.0) as u8;
        }
    }
}

/// Gaussian contributions below e^−25 (1.4·10⁻¹¹ of a box centre's) are left out.
pub const CULL_EXPONENT: f32 = 25.0;

/// The image-segment parameters t ∈ [0, 1] of p0 + t(p1 − p0) where the Gaussian exponent
/// a(u−u0)² + b(v−v0)² is at most [`CULL_EXPONENT`] (a disc in coordinates scaled by √a, √b).
#[inline(always)]
fn segment_gaussian_interval(p0: [f32; 2], p1: [f32; 2], b: &[f32; 8]) -> Option<(f32, f32)> {
    let (sa, sb) = (b[6].sqrt(), b[7].sqrt());
    let (x0, y0) = ((p0[0] - b[4]) * sa, (p0[1] - b[5]) * sb);
    let (dx, dy) = ((p1[0] - p0[0]) * sa, (p1[1] - p0[1]) * sb);
    // |(x0, y0) + t (dx, dy)|² ≤ T
    let a = dx * dx + dy * dy;
    let bb = x0 * dx + y0 * dy;
    let c = x0 * x0 + y0 * y0 - CULL_EXPONENT;
    if a <= 1e-12 {
        return (c <= 0.0).then_some((0.0, 1.0));
    }
    let disc = bb * bb - a * c;
    if disc < 0.0 {
        return None;
    }
    let r = disc.sqrt();
    let (t0, t1) = ((-bb - r) / a, (-bb + r) / a);
    (t1 >= 0.0 && t0 <= 1.0).then_some((t0.max(0.0), t1.min(1.0)))
}

/// The parameters t ∈ [0, 1] where the segment p0–p1 is inside the box widened by a pixel
/// (Liang–Barsky clipping).
#[inline(always)]
fn segment_box_interval(p0: [f32; 2], p1: [f32; 2], b: &[f32; 8]) -> Option<(f32, f32)> {
    let (dx, dy) = (p1[0] - p0[0], p1[1] - p0[1]);
    let (mut t0, mut t1) = (0f32, 1f32);
    for (p, q) in [
        (-dx, p0[0] - (b[0] - 1.0)),
        (dx, (b[2] + 1.0) - p0[0]),
        (-dy, p0[1] - (b[1] - 1.0)),
        (dy, (b[3] + 1.0) - p0[1]),
    ] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let r = q / p;
            if p < 0.0 {
                t0 = t0.max(r);
            } else {
                t1 = t1.min(r);
            }
        }
    }
    (t0 <= t1).then_some((t0, t1))
}

/// The cell index of image-segment parameter t on a row whose end cells lie at depths
/// `z_ends`: perspective maps the 3D parameter λ to t = λ z₁ / ((1 − λ) z₀ + λ z₁), so
/// λ = t z₀ / ((1 − t) z₁ + t z₀).
#[inline(always)]
fn cell_at(t: f32, z_ends: [f32; 2], n: usize) -> usize {
    let [z0, z1] = z_ends;
    let den = (1.0 - t) * z1 + t * z0;
    let lambda = if den > 0.0 {
        (t * z0 / den).clamp(0.0, 1.0)
    } else {
        t
    };
    (lambda * (n - 1) as f32) as usize
}

/// Per-thread buffers for one grid row.
struct RowBuffers {
    u: Vec<f32>,
    v: Vec<f32>,
    valid: Vec<f32>,
    mix: Vec<f32>,
    inside: Vec<u8>,
    /// Depths of the row's first and last cells.
    z_ends: [f32; 2],
}

impl RowBuffers {
    fn new(n: usize) -> Self {
        RowBuffers {
            z_ends: [1.0, 1.0],
            u: vec![0.0; n],
            v: vec![0.0; n],
            valid: vec![0.0; n],
            mix: vec![0.0; n],
            inside: vec![0; n],
        }
    }

    /// Pixel coordinates of the row's cells: optical point q0 + i·d.
    #[inline(always)]
    fn project(&mut self, q0: Vec3, d: Vec3, fx: f32, fy: f32, cx: f32, cy: f32) {
        let n = self.u.len();
        // f64 origin per row, f32 increments: errors stay far below a pixel for any sane grid
        let (x0, y0, z0) = (q0.x as f32, q0.y as f32, q0.z as f32);
        let (dx, dy, dz) = (d.x as f32, d.y as f32, d.z as f32);
        self.z_ends = [z0, z0 + dz * (n - 1) as f32];
        for i in 0..n {
            let fi = i as i32 as f32; // i32 → f32 converts in vector registers, usize does not
            let x = x0 + dx * fi;
            let y = y0 + dy * fi;
            let z = z0 + dz * fi;
            let ok = z > 1e-6;
            let inv = 1.0 / if ok { z } else { 1.0 };
            self.u[i] = fx * x * inv + cx;
            self.v[i] = fy * y * inv + cy;
            self.valid[i] = ok as u8 as f32;
        }
    }
}

/// Probabilities below this (relative to the last maximum, which is one) are flushed to
/// zero, so repeated products never reach subnormal floats, which are a hundred times
/// slower on x86.
pub const FLUSH_BELOW: f32 = 1e-30;

/// state ← state · scale · mix (flushed below [`FLUSH_BELOW`]); counts the views a cell was
/// inside a box; returns the row max.
#[inline(always)]
fn fold_row(prob: &mut [f32], hits: &mut [u16], buf: &RowBuffers, scale: f32) -> f32 {
    let n = prob.len();
    let (mix, inside) = (&buf.mix[..n], &buf.inside[..n]);
    // eight running maxima written as compare-and-select, so the loop vectorises
    let mut lanes = [0f32; 8];
    let step = |p: f32, m: f32| {
        let p = if p < FLUSH_BELOW { 0.0 } else { p };
        (p, if p > m { p } else { m })
    };
    let whole = n / 8 * 8;
    for c in (0..whole).step_by(8) {
        for l in 0..8 {
            let (p, m) = step(prob[c + l] * scale * mix[c + l], lanes[l]);
            prob[c + l] = p;
            lanes[l] = m;
        }
    }
    for i in whole..n {
        let (p, m) = step(prob[i] * scale * mix[i], lanes[0]);
        prob[i] = p;
        lanes[0] = m;
    }
    for i in 0..n {
        hits[i] += inside[i] as u16;
    }
    lanes.iter().fold(0f32, |a, &b| if b > a { b } else { a })
}

/// e^(−x) for x ≥ 0 in f32, branch-free so whole rows vectorise: Cody–Waite reduction and a
/// degree-6 polynomial; relative error below 2e-7, exactly zero beyond x = 87.
#[inline(always)]
pub fn exp_neg(x: f32) -> f32 {
    let x = -x.min(87.0);
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    const MAGIC: f32 = 12_582_912.0; // 1.5 · 2^23: adding it rounds to an integer
    let k = x * LOG2E + MAGIC;
    let n = k - MAGIC;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    // k = MAGIC + n exactly, so its bits are MAGIC's plus n: 2^n without a float-to-int
    // conversion (which would stop the loop from vectorising). x ≥ −87 keeps n ≥ −126.
    let n_bits = k.to_bits().wrapping_sub(MAGIC.to_bits());
    let bits = n_bits.wrapping_add(127) << 23;
    let v = p * f32::from_bits(bits);
    if x <= -87.0 { 0.0 } else { v }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_exp_is_accurate() {
        let mut worst = 0f64;
        for i in 0..200_000 {
            let x = i as f32 * 86.0 / 200_000.0;
            let e = (-(x as f64)).exp();
            let rel = ((exp_neg(x) as f64 - e) / e).abs();
            worst = worst.max(rel);
        }
        assert!(worst < 3e-7, "worst relative error {worst}");
        assert_eq!(exp_neg(90.0), 0.0);
        assert_eq!(exp_neg(0.0), 1.0);
    }

    #[test]
    fn grid_validation_names_the_field() {
        let e = Grid::axis_aligned([0.0; 3], [1.0; 3], 0.0)
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("grid.resolution"), "{e}");
        let e = Grid::axis_aligned([0.0; 3], [10.0; 3], 0.001)
            .unwrap_err()
            .to_string();
        assert!(e.contains("exceed the limit"), "{e}");
        let e = Grid::axis_aligned([0.0; 3], [1.0, -1.0, 1.0], 0.1)
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("grid.max"), "{e}");
        let g = Grid::axis_aligned([0.0; 3], [1.0, 0.5, 0.25], 0.1).unwrap();
        assert_eq!(g.dims, [10, 5, 3]);
        assert_eq!(g.coords(g.index(3, 4, 2)), [3, 4, 2]);
    }

    #[test]
    fn default_domain_is_about_two_million_cells_at_one_centimetre() {
        let pose = Pose::from_xyzw([0.0; 3], [0.0, 0.0, 0.0, 1.0], "v").unwrap();
        let g = Grid::default_domain(&pose, DEFAULT_REACH, 0.01).unwrap();
        assert_eq!(g.dims, [129, 129, 129]);
        // the first cell sits in front of the camera, to its right and below
        let c = g.centre(0, 0, 0);
        assert!(c.x > 0.0 && c.y < 0.0 && c.z < 0.0);
    }
}
