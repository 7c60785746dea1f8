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
                    let mut local_max = 0f32;
                    for j in 0..ny {
                        let q0 = q000 + dj * j as f64 + dk * kz as f64;
                        buf.project(q0, di, fx, fy, cx, cy);
                        kern.evaluate(buf);
                        let row = j * nx..(j + 1) * nx;
                        local_max = local_max.max(fold_row(
                            &mut prob[row.clone()],
                            &mut hits[row],
                            buf,
                            scale,
                        ));
                    }
                    local_max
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
    fn evaluate(&self, buf: &mut RowBuffers) {
        let n = buf.u.len();
        let (mix, inside) = (&mut buf.mix[..n], &mut buf.inside[..n]);
        mix.fill(0.0);
        inside.fill(0);
        for b in &self.b {
            let (u, v) = (&buf.u[..n], &buf.v[..n]);
            for i in 0..n {
                let ins = (u[i] >= b[0]) & (u[i] <= b[2]) & (v[i] >= b[1]) & (v[i] <= b[3]);
                inside[i] |= ins as u8;
            }
            if self.square {
                for i in 0..n {
                    let ins = (u[i] >= b[0]) & (u[i] <= b[2]) & (v[i] >= b[1]) & (v[i] <= b[3]);
                    mix[i] += ins as u8 as f32;
                }
            } else {
                for i in 0..n {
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

/// Per-thread buffers for one grid row.
struct RowBuffers {
    u: Vec<f32>,
    v: Vec<f32>,
    valid: Vec<f32>,
    mix: Vec<f32>,
    inside: Vec<u8>,
}

impl RowBuffers {
    fn new(n: usize) -> Self {
        RowBuffers {
            u: vec![0.0; n],
            v: vec![0.0; n],
            valid: vec![0.0; n],
            mix: vec![0.0; n],
            inside: vec![0; n],
        }
    }

    /// Pixel coordinates of the row's cells: optical point q0 + i·d.
    fn project(&mut self, q0: Vec3, d: Vec3, fx: f32, fy: f32, cx: f32, cy: f32) {
        let n = self.u.len();
        // f64 origin per row, f32 increments: errors stay far below a pixel for any sane grid
        let (x0, y0, z0) = (q0.x as f32, q0.y as f32, q0.z as f32);
        let (dx, dy, dz) = (d.x as f32, d.y as f32, d.z as f32);
        for i in 0..n {
            let fi = i as f32;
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

/// state ← state · scale · mix; counts the views a cell was inside a box; returns the row max.
fn fold_row(prob: &mut [f32], hits: &mut [u16], buf: &RowBuffers, scale: f32) -> f32 {
    let n = prob.len();
    let (mix, inside) = (&buf.mix[..n], &buf.inside[..n]);
    let mut m = 0f32;
    for i in 0..n {
        let p = prob[i] * scale * mix[i];
        prob[i] = p;
        m = m.max(p);
        hits[i] += inside[i] as u16;
    }
    m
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
    let n = (x * LOG2E + MAGIC) - MAGIC;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    let bits = ((n as i32 + 127).max(0) as u32) << 23;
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
