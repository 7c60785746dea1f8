//! The observation file behind `trellis localize`, and the three methods that read it.
//!
//! ```json
//! {
//!   "camera": {"width": 640, "height": 480, "hfov_deg": 69.0},
//!   "views": [
//!     {"position": [x, y, z], "orientation": [qx, qy, qz, qw],
//!      "detections": [{"bbox": [u_min, v_min, u_max, v_max], "score": 0.93, "label": "tomato"}]}
//!   ],
//!   "grid": {"min": [x, y, z], "max": [x, y, z], "resolution": 0.01},
//!   "objects": 3
//! }
//! ```
//!
//! `camera` may give `fx, fy, cx, cy` instead of `hfov_deg`; `grid` and `objects` are
//! optional. Positions are metres in the base frame, orientations the camera body frame's
//! (x, y, z, w) quaternion, pixels from the top-left corner. Unknown fields are refused, and
//! every error names the field by its JSON path.

use super::camera::{Intrinsics, Pose};
use super::ekf::Ekf;
use super::ensemble;
use super::histogram::{BBox, DEFAULT_REACH, Grid, HistogramFilter, Kernel};
use super::objects::{self, Centre, ExtractOptions, Object, ViewRef};
use super::{LocaliseError, Mat3, Result, Vec3};
use serde::Deserialize;

/// The camera as written in a file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSpec {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Horizontal field of view, degrees (eq. 4.8).
    pub hfov_deg: Option<f64>,
    /// Focal length u, pixels.
    pub fx: Option<f64>,
    /// Focal length v, pixels.
    pub fy: Option<f64>,
    /// Principal point u, pixels.
    pub cx: Option<f64>,
    /// Principal point v, pixels.
    pub cy: Option<f64>,
}

impl CameraSpec {
    /// Validated intrinsics: `hfov_deg`, or all four of `fx, fy, cx, cy`.
    pub fn intrinsics(&self) -> Result<Intrinsics> {
        let explicit = [self.fx, self.fy, self.cx, self.cy];
        match (self.hfov_deg, explicit) {
            (Some(h), [None, None, None, None]) => {
                Intrinsics::from_hfov(self.width, self.height, h)
            }
            (None, [Some(fx), Some(fy), Some(cx), Some(cy)]) => {
                Intrinsics::new(self.width, self.height, fx, fy, cx, cy)
            }
            (Some(_), _) => Err(LocaliseError::invalid(
                "camera",
                "give either hfov_deg or fx, fy, cx, cy, not both",
            )),
            (None, _) => Err(LocaliseError::invalid(
                "camera",
                "needs hfov_deg, or all four of fx, fy, cx, cy",
            )),
        }
    }
}

/// An axis-aligned grid as written in a file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GridSpec {
    /// Smallest corner, base frame.
    pub min: [f64; 3],
    /// Largest corner, base frame.
    pub max: [f64; 3],
    /// Cell edge, metres.
    pub resolution: f64,
}

/// One detection.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DetectionSpec {
    /// `[u_min, v_min, u_max, v_max]`, pixels.
    pub bbox: [f64; 4],
    /// Detector score (carried, not used by the estimators).
    pub score: Option<f64>,
    /// Class label (carried, not used by the estimators).
    pub label: Option<String>,
    /// The box covers only the visible part of the fruit (occluded or cut by the image
    /// border): it bounds the fruit's silhouette from inside instead of fixing it.
    #[serde(default)]
    pub truncated: bool,
}

/// One view.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewSpec {
    /// Camera position, base frame, metres.
    pub position: [f64; 3],
    /// Camera body orientation, (x, y, z, w).
    pub orientation: [f64; 4],
    /// Detections in this view.
    #[serde(default)]
    pub detections: Vec<DetectionSpec>,
}

/// The observation file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObservationFile {
    /// The camera.
    pub camera: CameraSpec,
    /// The views, in the order they were taken.
    pub views: Vec<ViewSpec>,
    /// The grid; by default the domain of §4.2.1.2 around the first view.
    pub grid: Option<GridSpec>,
    /// Number of fruits; by default the most detections in one view.
    pub objects: Option<usize>,
}

/// A validated view.
#[derive(Debug, Clone, PartialEq)]
pub struct View {
    /// Camera pose.
    pub pose: Pose,
    /// Detection boxes.
    pub boxes: Vec<BBox>,
    /// Per box, whether it is marked truncated.
    pub truncated: Vec<bool>,
}

/// A validated observation.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// Intrinsics.
    pub intrinsics: Intrinsics,
    /// Views.
    pub views: Vec<View>,
    /// Grid given in the file, if any.
    pub grid: Option<GridBox>,
    /// Number of fruits, if given.
    pub objects: Option<usize>,
}

/// A grid given in a file: min, max and resolution (kept until the resolution is known).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridBox {
    /// Smallest corner.
    pub min: [f64; 3],
    /// Largest corner.
    pub max: [f64; 3],
    /// Cell edge.
    pub resolution: f64,
}

/// Parses JSON text of type `T`, naming the JSON path of any error.
pub fn parse_json<T: serde::de::DeserializeOwned>(text: &str) -> Result<T> {
    let de = &mut serde_json::Deserializer::from_str(text);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        if path == "." || path.is_empty() {
            LocaliseError::Parse(inner.to_string())
        } else {
            LocaliseError::Parse(format!("{path}: {inner}"))
        }
    })
}

/// Checks a box: finite, `u_min < u_max`, `v_min < v_max`.
pub fn check_box(b: &[f64; 4], field: &str) -> Result<()> {
    if b.iter().any(|v| !v.is_finite()) || b[0] >= b[2] || b[1] >= b[3] {
        return Err(LocaliseError::invalid(
            field,
            format!("{b:?} is not a box: need finite u_min < u_max and v_min < v_max"),
        ));
    }
    Ok(())
}

impl Observation {
    /// Every view as the extractor reads it.
    pub fn view_refs(&self) -> impl Iterator<Item = ViewRef<'_>> {
        self.views.iter().map(|v| ViewRef {
            intrinsics: &self.intrinsics,
            pose: &v.pose,
            boxes: &v.boxes,
            truncated: &v.truncated,
        })
    }

    /// Parses and validates an observation file.
    pub fn parse(text: &str) -> Result<Self> {
        let f: ObservationFile = parse_json(text)?;
        let intrinsics = f.camera.intrinsics()?;
        if f.views.is_empty() {
            return Err(LocaliseError::invalid("views", "needs at least one view"));
        }
        let mut views = Vec::with_capacity(f.views.len());
        for (i, v) in f.views.iter().enumerate() {
            let pose = Pose::from_xyzw(v.position, v.orientation, &format!("views[{i}]"))?;
            let mut boxes = Vec::with_capacity(v.detections.len());
            let truncated = v.detections.iter().map(|d| d.truncated).collect();
            for (j, d) in v.detections.iter().enumerate() {
                check_box(&d.bbox, &format!("views[{i}].detections[{j}].bbox"))?;
                if let Some(s) = d.score
                    && !s.is_finite()
                {
                    return Err(LocaliseError::invalid(
                        format!("views[{i}].detections[{j}].score"),
                        "must be finite",
                    ));
                }
                boxes.push(d.bbox);
            }
            views.push(View {
                pose,
                boxes,
                truncated,
            });
        }
        if !views.iter().any(|v| !v.boxes.is_empty()) {
            return Err(LocaliseError::invalid("views", "no view has a detection"));
        }
        if f.objects == Some(0) {
            return Err(LocaliseError::invalid("objects", "must be at least 1"));
        }
        let grid = f.grid.map(|g| GridBox {
            min: g.min,
            max: g.max,
            resolution: g.resolution,
        });
        if let Some(g) = &grid {
            // validate now so the error names the file's field
            Grid::axis_aligned(g.min, g.max, g.resolution)?;
        }
        Ok(Observation {
            intrinsics,
            views,
            grid,
            objects: f.objects,
        })
    }
}

/// Which estimator `localize` runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    /// The MonoVisual3DFilter.
    Histogram,
    /// One EKF per fruit with range-from-size and pixel measurements.
    Ekf,
    /// Both, fused by their covariances.
    Ensemble,
}

/// Options for [`localize`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalizeOptions {
    /// Method.
    pub method: Method,
    /// Histogram kernel.
    pub kernel: Kernel,
    /// Centre of each cluster.
    pub centre: Centre,
    /// Grid resolution; overrides the file's.
    pub resolution: Option<f64>,
    /// Reject ghost blobs.
    pub reject_ghosts: bool,
    /// Mean fruit diameter for the EKF's range-from-size measurement, metres.
    pub fruit_diameter: f64,
    /// Relative standard deviation of a box's size (and so of the range from size).
    pub size_noise: f64,
    /// Views in which a fruit must explain a box (capped at the views with detections).
    pub min_views: usize,
}

impl Default for LocalizeOptions {
    fn default() -> Self {
        LocalizeOptions {
            method: Method::Histogram,
            kernel: Kernel::Gaussian { sigma: 0.5 },
            centre: Centre::Fit,
            resolution: None,
            reject_ghosts: true,
            fruit_diameter: 0.07,
            size_noise: 0.05,
            min_views: 3,
        }
    }
}

/// Estimated fruits and diagnostics.
#[derive(Debug, Clone, PartialEq)]
pub struct Localized {
    /// Fruits, sorted by position.
    pub objects: Vec<Object>,
    /// Grid cells (histogram and ensemble).
    pub cells: usize,
    /// Blobs rejected as ghosts or slivers.
    pub rejected_blobs: usize,
    /// Every fruit hypothesis of the histogram filter with its verdict.
    pub hypotheses: Vec<objects::Hypothesis>,
    /// Milliseconds spent in each stage, in order.
    pub stages: Vec<(&'static str, f64)>,
}

/// The grid the histogram filter runs on: the file's box at the chosen resolution, or the
/// default domain around the first view with detections.
pub fn grid_for(obs: &Observation, opts: &LocalizeOptions) -> Result<Grid> {
    let res = opts
        .resolution
        .or(obs.grid.map(|g| g.resolution))
        .unwrap_or(0.01);
    match obs.grid {
        Some(g) => Grid::axis_aligned(g.min, g.max, res),
        None => {
            let first = obs
                .views
                .iter()
                .find(|v| !v.boxes.is_empty())
                .ok_or_else(|| LocaliseError::invalid("views", "no view has a detection"))?;
            Grid::default_domain(&first.pose, DEFAULT_REACH, res)
        }
    }
}

/// Runs the histogram filter over every view and extracts the fruits.
pub fn run_histogram(obs: &Observation, opts: &LocalizeOptions) -> Result<Localized> {
    let grid = grid_for(obs, opts)?;
    run_histogram_on(obs, grid, opts)
}

/// [`run_histogram`] on a given grid.
pub fn run_histogram_on(
    obs: &Observation,
    grid: Grid,
    opts: &LocalizeOptions,
) -> Result<Localized> {
    let t0 = std::time::Instant::now();
    let cells = grid.len();
    let mut filter = HistogramFilter::new(grid, opts.kernel)?;
    for v in &obs.views {
        filter.update(&obs.intrinsics, &v.pose, &v.boxes);
    }
    let filter_ms = t0.elapsed().as_secs_f64() * 1e3;
    let refs: Vec<ViewRef<'_>> = obs.view_refs().filter(|v| !v.boxes.is_empty()).collect();
    let ex = objects::extract(
        &mut filter,
        &refs,
        &ExtractOptions {
            objects: obs.objects,
            centre: opts.centre,
            reject_ghosts: opts.reject_ghosts,
            min_views: opts.min_views,
            box_noise: opts.size_noise,
            ..Default::default()
        },
    );
    let mut stages = vec![("filter", filter_ms)];
    stages.extend(ex.stages.iter().copied());
    Ok(Localized {
        rejected_blobs: ex.rejected(),
        objects: ex.objects,
        hypotheses: ex.hypotheses,
        cells,
        stages,
    })
}

/// Range to a fruit of diameter `d` whose box is `b`: z = d / mean(w/f_x, h/f_y).
pub fn range_from_size(k: &Intrinsics, b: &BBox, d: f64) -> f64 {
    d / (0.5 * ((b[2] - b[0]) / k.fx + (b[3] - b[1]) / k.fy))
}

/// One EKF track per fruit: started from the first view's boxes (ray through the box centre,
/// range from size), then each later view's boxes are associated with the tracks whose
/// projection they contain (nearest centre first, one box per track) and fused as a range
/// (eqs. 4.47–4.54) and a pixel measurement. Confidence: the fraction of views that saw it.
pub fn run_ekf(obs: &Observation, opts: &LocalizeOptions) -> Result<Localized> {
    let k = &obs.intrinsics;
    let mut tracks: Vec<(Ekf, usize)> = Vec::new();
    let mut seen_views = 0usize;
    for v in &obs.views {
        if v.boxes.is_empty() {
            continue;
        }
        seen_views += 1;
        if tracks.is_empty() {
            for b in &v.boxes {
                tracks.push((init_track(k, &v.pose, b, opts), 1));
            }
            continue;
        }
        // associate by the Mahalanobis distance of each box centre from each track's predicted
        // pixel (its uncertainty stretches along the epipolar line), gated at χ²₂ 99 %, the
        // closest pairs first
        let mut pairs = Vec::new();
        for (ti, (t, _)) in tracks.iter().enumerate() {
            for (bi, b) in v.boxes.iter().enumerate() {
                let (u, vv) = (0.5 * (b[0] + b[2]), 0.5 * (b[1] + b[3]));
                let r = pixel_variance(b, opts);
                if let Some(d2) = t.pixel_distance(k, &v.pose, u, vv, r)
                    && d2 <= CHI2_2_99
                {
                    pairs.push((d2, ti, bi));
                }
            }
        }
        pairs.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
        let mut used_t = vec![false; tracks.len()];
        let mut used_b = vec![false; v.boxes.len()];
        for (_, ti, bi) in pairs {
            if used_t[ti] || used_b[bi] {
                continue;
            }
            used_t[ti] = true;
            used_b[bi] = true;
            let b = v.boxes[bi];
            let (t, n) = &mut tracks[ti];
            t.predict();
            let (u, vv) = (0.5 * (b[0] + b[2]), 0.5 * (b[1] + b[3]));
            t.update_pixel(k, &v.pose, u, vv, pixel_variance(&b, opts));
            let z = range_from_size(k, &b, opts.fruit_diameter);
            t.update_range(&v.pose.position, z, (SIZE_SPREAD * z).powi(2));
            *n += 1;
        }
    }
    let mut objects: Vec<Object> = tracks
        .into_iter()
        .map(|(t, n)| Object {
            position: t.x,
            confidence: n as f64 / seen_views.max(1) as f64,
            covariance: t.p,
            spread: t.p,
            cells: 0,
            radius: 0.0,
        })
        .collect();
    if let Some(want) = obs.objects {
        objects.sort_by(|a, b| b.confidence.total_cmp(&a.confidence));
        objects.truncate(want);
    }
    sort_objects(&mut objects);
    Ok(Localized {
        objects,
        cells: 0,
        rejected_blobs: 0,
        hypotheses: vec![],
        stages: vec![],
    })
}

/// χ² with two degrees of freedom at 99 %: the association gate.
const CHI2_2_99: f64 = 9.21;
/// χ² with three degrees of freedom at 99 %: the fusion gate.
const CHI2_3_99: f64 = 11.34;
/// Relative spread of fruit diameters about the mean: the uncertainty of a range from size.
const SIZE_SPREAD: f64 = 0.25;

fn pixel_variance(b: &BBox, opts: &LocalizeOptions) -> f64 {
    let size = 0.5 * ((b[2] - b[0]) + (b[3] - b[1]));
    (opts.size_noise * size).max(0.5).powi(2)
}

fn init_track(k: &Intrinsics, pose: &Pose, b: &BBox, opts: &LocalizeOptions) -> Ekf {
    let (u, v) = (0.5 * (b[0] + b[2]), 0.5 * (b[1] + b[3]));
    let z = range_from_size(k, b, opts.fruit_diameter);
    let (m, t) = pose.world_to_optical();
    let ray_opt = Vec3::new((u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0).normalize();
    let mt = m.transpose();
    let x = mt * (ray_opt * z - t);
    // ±25 % in range (fruit sizes vary), a box-size fraction across the ray
    let lateral = opts.size_noise.max(0.02) * opts.fruit_diameter;
    let d_opt = Mat3::from_diagonal(&Vec3::new(
        lateral * lateral,
        lateral * lateral,
        (0.25 * z).powi(2),
    ));
    // covariance along the ray: rotate the optical diagonal so z lies along the ray
    let basis = super::camera::look_rotation(mt * ray_opt); // columns: ray, horizontal, up
    let d_body = Mat3::from_diagonal(&Vec3::new(d_opt[(2, 2)], d_opt[(0, 0)], d_opt[(1, 1)]));
    let p = basis * d_body * basis.transpose();
    Ekf::new(x, p, Mat3::identity() * 1e-8)
}

fn sort_objects(objects: &mut [Object]) {
    objects.sort_by(|a, b| {
        a.position
            .x
            .total_cmp(&b.position.x)
            .then(a.position.y.total_cmp(&b.position.y))
            .then(a.position.z.total_cmp(&b.position.z))
    });
}

/// Fuses each histogram fruit with the nearest EKF track (each track used once, nearest
/// pairs first) by covariance, when the two agree — their difference within χ²₃ 99 % of
/// P_h + P_e; otherwise, or without a partner, the histogram's estimate stands. Tracks left
/// over (fruits the filter lost) are added, farthest from the others first, until there are
/// `want` fruits.
pub fn fuse_estimates(hist: &[Object], ekf: &[Object], want: usize) -> Vec<Object> {
    let mut pairs = Vec::new();
    for (i, h) in hist.iter().enumerate() {
        for (j, e) in ekf.iter().enumerate() {
            let d = h.position - e.position;
            let agree = (h.covariance + e.covariance)
                .try_inverse()
                .is_some_and(|s| (d.transpose() * s * d)[(0, 0)] <= CHI2_3_99);
            if agree {
                pairs.push((d.norm(), i, j));
            }
        }
    }
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
    let mut partner = vec![None; hist.len()];
    let mut used = vec![false; ekf.len()];
    for (_, i, j) in pairs {
        if partner[i].is_none() && !used[j] {
            partner[i] = Some(j);
            used[j] = true;
        }
    }
    let mut out: Vec<Object> = hist
        .iter()
        .zip(&partner)
        .map(|(h, p)| {
            match p.and_then(|j| {
                ensemble::fuse(&[
                    (h.position, h.covariance),
                    (ekf[j].position, ekf[j].covariance),
                ])
            }) {
                Some((x, cov)) => Object {
                    position: x,
                    covariance: cov,
                    ..h.clone()
                },
                None => h.clone(),
            }
        })
        .collect();
    // fruits the filter lost (missed in some view) are still tracked by the EKF: while the
    // count is short of `want`, add the unmatched tracks farthest from every fused fruit
    let mut rest: Vec<(f64, usize)> = (0..ekf.len())
        .filter(|&j| !used[j])
        .map(|j| {
            let d = out
                .iter()
                .map(|o| (o.position - ekf[j].position).norm())
                .fold(f64::INFINITY, f64::min);
            (d, j)
        })
        .collect();
    rest.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
    for (_, j) in rest {
        if out.len() >= want {
            break;
        }
        out.push(ekf[j].clone());
    }
    sort_objects(&mut out);
    out
}

/// Runs the chosen method.
pub fn localize(obs: &Observation, opts: &LocalizeOptions) -> Result<Localized> {
    let grid = match opts.method {
        Method::Ekf => None,
        _ => Some(grid_for(obs, opts)?),
    };
    localize_on(obs, grid, opts)
}

/// [`localize`] with the histogram filter's grid given (`None` only for the EKF).
pub fn localize_on(
    obs: &Observation,
    grid: Option<Grid>,
    opts: &LocalizeOptions,
) -> Result<Localized> {
    let timed_ekf = || {
        let t0 = std::time::Instant::now();
        let e = run_ekf(obs, opts)?;
        Ok::<_, LocaliseError>((e, t0.elapsed().as_secs_f64() * 1e3))
    };
    let grid = || {
        grid.clone()
            .ok_or_else(|| LocaliseError::invalid("grid", "the histogram filter needs a grid"))
    };
    match opts.method {
        Method::Histogram => run_histogram_on(obs, grid()?, opts),
        Method::Ekf => {
            let (mut e, ms) = timed_ekf()?;
            e.stages = vec![("ekf", ms)];
            Ok(e)
        }
        Method::Ensemble => {
            let mut h = run_histogram_on(obs, grid()?, opts)?;
            let (e, ms) = timed_ekf()?;
            let t0 = std::time::Instant::now();
            let want = obs
                .objects
                .unwrap_or_else(|| obs.views.iter().map(|v| v.boxes.len()).max().unwrap_or(0))
                .max(h.objects.len());
            h.objects = fuse_estimates(&h.objects, &e.objects, want);
            h.stages.push(("ekf", ms));
            h.stages.push(("fusion", t0.elapsed().as_secs_f64() * 1e3));
            Ok(h)
        }
    }
}
