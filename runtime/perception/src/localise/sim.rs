//! The bounding-box-camera simulator and the error metrics (eqs. 4.11–4.14).
//!
//! A world holds fruits (spheres), a camera, fixed viewpoints for the histogram filter and,
//! optionally, a best-viewpoint configuration for the BVE + EKF. The bounding-box camera
//! projects each sphere's silhouette exactly: the box edges are the image lines whose planes
//! through the optical centre are tangent to the sphere, the roots t of
//! (Z² − r²) t² − 2XZ t + X² − r² = 0 with t = (u − c_x)/f_x (and likewise for v). Fruits
//! behind the camera or wholly outside the image are not seen; boxes are clipped to the
//! image; fruits do not occlude each other. Noise follows §4.3: Gaussian noise on the box
//! centre and size with σ a fraction of the size (0.05 in the thesis), a detection drop
//! rate (2 %), and Gaussian range noise for the EKF (eq. 4.48).
//!
//! Runs are seeded (ChaCha8), so a world, a method and a seed give the same numbers on every
//! machine and thread count.

use super::bve::{self, Approach, Bve, Constraints, Kinematics, Loss};
use super::camera::{Intrinsics, Pose};
use super::ekf::Ekf;
use super::histogram::{BBox, DEFAULT_REACH, Grid, HistogramFilter, Kernel};
use super::objects::{self, Centre, ExtractOptions, ViewRef};
use super::observation::{CameraSpec, GridSpec, parse_json};
pub use super::scene::Fruit;
use super::scene::{Detection, Leaf, LeafSpec, RenderOptions, SceneSpec};
use super::{LocaliseError, Mat3, Result, Vec3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::Deserialize;

/// A fruit in a world file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FruitSpec {
    /// Centre, base frame, metres.
    pub centre: [f64; 3],
    /// Radius, metres.
    pub radius: f64,
}

/// A fixed viewpoint: a position and either an orientation or a point to look at.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewpointSpec {
    /// Camera position.
    pub position: [f64; 3],
    /// Body orientation (x, y, z, w).
    pub orientation: Option<[f64; 4]>,
    /// A point the optical axis passes through (body y kept horizontal).
    pub look_at: Option<[f64; 3]>,
}

/// The noise model.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct NoiseSpec {
    /// σ of the box centre and size noise as a fraction of the size.
    #[serde(default)]
    pub bbox: f64,
    /// Probability that a detection is dropped.
    #[serde(default)]
    pub drop: f64,
    /// A fruit whose visible fraction is below this gives no box (with occlusion).
    #[serde(default)]
    pub min_visible: f64,
    /// σ of the EKF's range measurement, metres (default: √Σ_c,xx).
    pub range: Option<f64>,
}

/// Histogram-filter settings.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FilterSpec {
    /// `square` or `gaussian`.
    #[serde(default = "default_kernel")]
    pub kernel: String,
    /// Gaussian σ as a fraction of the box size.
    #[serde(default = "default_sigma")]
    pub sigma: f64,
    /// `weighted` or `geometric`.
    #[serde(default = "default_centre")]
    pub centre: String,
    /// Grid resolution, metres.
    #[serde(default = "default_resolution")]
    pub resolution: f64,
}

fn default_true() -> bool {
    true
}
fn default_kernel() -> String {
    "gaussian".into()
}
fn default_sigma() -> f64 {
    0.5
}
fn default_centre() -> String {
    "weighted".into()
}
fn default_resolution() -> f64 {
    0.01
}

impl Default for FilterSpec {
    fn default() -> Self {
        FilterSpec {
            kernel: default_kernel(),
            sigma: default_sigma(),
            centre: default_centre(),
            resolution: default_resolution(),
        }
    }
}

/// The workspace sphere.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SphereSpec {
    /// Centre m.
    pub centre: [f64; 3],
    /// Radius r_m.
    pub radius: f64,
}

/// Constraint settings of the BVE (each optional).
#[derive(Debug, Clone, Copy, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct ConstraintSpec {
    /// [l_min, l_max].
    pub distance: Option<[f64; 2]>,
    /// Workspace sphere.
    pub workspace: Option<SphereSpec>,
    /// Fruit radius r_k.
    pub fruit_radius: Option<f64>,
    /// Field-of-view constraint on (uses the camera's HFOV).
    #[serde(default)]
    pub fov: bool,
    /// Plant-row plane distance d.
    pub plane: Option<f64>,
    /// Step radius r_d.
    pub step: Option<f64>,
    /// Kinematic stand-in.
    pub kinematics: Option<KinematicsSpec>,
}

/// Kinematic stand-in settings.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KinematicsSpec {
    /// Dead-zone radius around the workspace centre.
    pub inner_radius: f64,
    /// Floor height.
    pub min_height: f64,
}

/// Approach-term settings (eq. 4.31).
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ApproachSpec {
    /// α.
    pub alpha: f64,
    /// β.
    pub beta: f64,
    /// a.
    pub a: f64,
    /// b.
    pub b: f64,
}

/// BVE + EKF settings.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BveSpec {
    /// A thesis experiment, `E2.1` … `E2.10`, which sets the loss and the constraints.
    pub experiment: Option<String>,
    /// `dispersion` or `max-eigenvalue` (when no experiment is named).
    pub loss: Option<String>,
    /// Constraints (when no experiment is named).
    #[serde(default)]
    pub constraints: ConstraintSpec,
    /// Approach term.
    pub approach: Option<ApproachSpec>,
    /// Viewpoints to plan (EKF corrections after the first view).
    #[serde(default = "default_iterations")]
    pub iterations: usize,
    /// Starting camera position.
    pub start: [f64; 3],
    /// Size of the initial estimate's error, metres (direction random per run).
    #[serde(default = "default_initial_error")]
    pub initial_error: f64,
    /// σ of Σ_c along the optical axis and across it, metres.
    #[serde(default = "default_camera_sigma")]
    pub camera_sigma: [f64; 3],
}

fn default_iterations() -> usize {
    50
}
fn default_initial_error() -> f64 {
    0.1
}
fn default_camera_sigma() -> [f64; 3] {
    [0.05, 0.01, 0.01]
}

/// A world file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorldFile {
    /// Camera.
    pub camera: CameraSpec,
    /// Fruits (may be empty when a `scene` generator draws them).
    #[serde(default)]
    pub fruits: Vec<FruitSpec>,
    /// Leaves: discs that hide what is behind them.
    #[serde(default)]
    pub leaves: Vec<LeafSpec>,
    /// A scene generator: a fresh truss, bunch or wall each run, instead of `fruits`.
    pub scene: Option<SceneSpec>,
    /// Fruits and leaves hide what is behind them (default on).
    #[serde(default = "default_true")]
    pub occlusion: bool,
    /// Fixed viewpoints for the histogram filter.
    #[serde(default)]
    pub views: Vec<ViewpointSpec>,
    /// Grid (default: the domain around the first view).
    pub grid: Option<GridSpec>,
    /// Number of fruits the filter is told (default: the largest count of boxes in a view).
    pub objects: Option<usize>,
    /// Noise model.
    #[serde(default)]
    pub noise: NoiseSpec,
    /// Histogram-filter settings.
    #[serde(default)]
    pub filter: FilterSpec,
    /// BVE + EKF settings.
    pub bve: Option<BveSpec>,
}

/// BVE + EKF scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct BveScenario {
    /// The estimator.
    pub bve: Bve,
    /// Viewpoints planned per run.
    pub iterations: usize,
    /// Starting camera position.
    pub start: Vec3,
    /// Initial estimate error, metres.
    pub initial_error: f64,
    /// Range noise σ.
    pub range_sigma: f64,
}

/// A validated world.
#[derive(Debug, Clone, PartialEq)]
pub struct World {
    /// Camera.
    pub intrinsics: Intrinsics,
    /// Fruits (fixed; empty when `scene` draws them).
    pub fruits: Vec<Fruit>,
    /// Fixed leaves.
    pub leaves: Vec<Leaf>,
    /// The scene generator, if the world draws a new scene each run.
    pub scene: Option<SceneSpec>,
    /// Occlusion and the detector's visibility threshold.
    pub render: RenderOptions,
    /// Fixed views.
    pub views: Vec<Pose>,
    /// Grid.
    pub grid: Grid,
    /// Fruits the filter is told of.
    pub objects: Option<usize>,
    /// Noise.
    pub noise: NoiseSpec,
    /// Kernel.
    pub kernel: Kernel,
    /// Centre.
    pub centre: Centre,
    /// BVE scenario.
    pub bve: Option<BveScenario>,
}

/// Parses a kernel name with its σ.
pub fn parse_kernel(name: &str, sigma: f64, field: &str) -> Result<Kernel> {
    match name {
        "square" => Ok(Kernel::Square),
        "gaussian" => Ok(Kernel::Gaussian { sigma }),
        other => Err(LocaliseError::invalid(
            field,
            format!("unknown kernel {other:?} (square, gaussian)"),
        )),
    }
}

/// Parses a centre name.
pub fn parse_centre(name: &str, field: &str) -> Result<Centre> {
    match name {
        "weighted" => Ok(Centre::Weighted),
        "geometric" => Ok(Centre::Geometric),
        "fit" => Ok(Centre::Fit),
        other => Err(LocaliseError::invalid(
            field,
            format!("unknown centre {other:?} (weighted, geometric, fit)"),
        )),
    }
}

/// The thesis' experiment protocol (§4.2.2.2): loss and constraints of E2.1 … E2.10, with
/// its parameters: band 1.0 ± 0.1 m, workspace m = (0, 0, 0.159), r_m = 0.645 m, plane
/// d = 0.1 m, step 0.02 m, and our kinematic stand-in for E2.5/E2.10.
pub fn experiment(name: &str, hfov: f64, fruit_radius: f64) -> Result<(Loss, Constraints)> {
    let n: usize = name
        .strip_prefix("E2.")
        .and_then(|s| s.parse().ok())
        .filter(|n| (1..=10).contains(n))
        .ok_or_else(|| {
            LocaliseError::invalid(
                "bve.experiment",
                format!("{name:?} is not one of E2.1 … E2.10"),
            )
        })?;
    let loss = if n <= 5 {
        Loss::Dispersion
    } else {
        Loss::MaxEigenvalue
    };
    let level = (n - 1) % 5 + 1;
    let mut c = Constraints {
        step: Some(0.02),
        ..Default::default()
    };
    let workspace = Some((Vec3::new(0.0, 0.0, 0.159), 0.645));
    match level {
        1 => c.distance = Some((0.9, 1.1)),
        2 => {
            c.distance = Some((0.9, 1.1));
            c.workspace = workspace;
        }
        _ => {
            c.workspace = workspace;
            c.fruit_radius = Some(fruit_radius);
            c.fov = Some(hfov);
            if level >= 4 {
                c.plane = Some(0.1);
            }
            if level >= 5 {
                c.kinematics = Some(Kinematics {
                    inner_radius: 0.2,
                    min_height: 0.05,
                });
            }
        }
    }
    Ok((loss, c))
}

fn vec3(a: [f64; 3], field: &str) -> Result<Vec3> {
    if a.iter().any(|v| !v.is_finite()) {
        return Err(LocaliseError::invalid(
            field,
            "must be three finite numbers",
        ));
    }
    Ok(Vec3::from(a))
}

impl World {
    /// Parses and validates a world file.
    pub fn parse(text: &str) -> Result<Self> {
        let f: WorldFile = parse_json(text)?;
        let intrinsics = f.camera.intrinsics()?;
        match (&f.scene, f.fruits.is_empty()) {
            (None, true) => {
                return Err(LocaliseError::invalid(
                    "fruits",
                    "needs at least one fruit, or a scene generator",
                ));
            }
            (Some(_), false) => {
                return Err(LocaliseError::invalid(
                    "scene",
                    "give either fruits or a scene generator, not both",
                ));
            }
            (Some(sc), true) => sc.validate("scene")?,
            _ => {}
        }
        let leaves = f
            .leaves
            .iter()
            .enumerate()
            .map(|(i, l)| l.leaf(&format!("leaves[{i}]")))
            .collect::<Result<Vec<_>>>()?;
        let mut fruits = Vec::new();
        for (i, fr) in f.fruits.iter().enumerate() {
            if !(fr.radius.is_finite() && fr.radius > 0.0) {
                return Err(LocaliseError::invalid(
                    format!("fruits[{i}].radius"),
                    "must be positive",
                ));
            }
            fruits.push(Fruit {
                centre: vec3(fr.centre, &format!("fruits[{i}].centre"))?,
                radius: fr.radius,
            });
        }
        let mut views = Vec::new();
        for (i, v) in f.views.iter().enumerate() {
            let field = format!("views[{i}]");
            let pose = match (v.orientation, v.look_at) {
                (Some(q), None) => Pose::from_xyzw(v.position, q, &field)?,
                (None, Some(t)) => {
                    let p = vec3(v.position, &format!("{field}.position"))?;
                    let t = vec3(t, &format!("{field}.look_at"))?;
                    if (t - p).norm() < 1e-9 {
                        return Err(LocaliseError::invalid(
                            format!("{field}.look_at"),
                            "equals the position",
                        ));
                    }
                    Pose::look_at(p, t)
                }
                _ => {
                    return Err(LocaliseError::invalid(
                        &field,
                        "give exactly one of orientation and look_at",
                    ));
                }
            };
            views.push(pose);
        }
        for (name, v) in [
            ("noise.bbox", f.noise.bbox),
            ("noise.drop", f.noise.drop),
            ("noise.min_visible", f.noise.min_visible),
        ] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return Err(LocaliseError::invalid(
                    name,
                    format!("must be in [0, 1], got {v}"),
                ));
            }
        }
        if let Some(r) = f.noise.range
            && !(r.is_finite() && r >= 0.0)
        {
            return Err(LocaliseError::invalid(
                "noise.range",
                "must be a non-negative length",
            ));
        }
        let kernel = parse_kernel(&f.filter.kernel, f.filter.sigma, "filter.kernel")?;
        if !(f.filter.sigma.is_finite() && f.filter.sigma > 0.0) {
            return Err(LocaliseError::invalid("filter.sigma", "must be positive"));
        }
        let centre = parse_centre(&f.filter.centre, "filter.centre")?;
        let res = f.filter.resolution;
        let grid = match (&f.grid, views.first()) {
            (Some(g), _) => Grid::axis_aligned(g.min, g.max, g.resolution)?,
            (None, Some(first)) => Grid::default_domain(first, DEFAULT_REACH, res)?,
            (None, None) => Grid::axis_aligned([0.0; 3], [0.01; 3], 0.01)?,
        };
        if f.objects == Some(0) {
            return Err(LocaliseError::invalid("objects", "must be at least 1"));
        }
        let bve = match (&f.bve, f.scene.is_some()) {
            (None, _) => None,
            (Some(_), true) => {
                return Err(LocaliseError::invalid(
                    "bve",
                    "a world with a scene generator has no single fruit to plan for",
                ));
            }
            (Some(b), false) => Some(parse_bve(b, &intrinsics, &fruits, f.noise.range)?),
        };
        if views.is_empty() && bve.is_none() {
            return Err(LocaliseError::invalid(
                "views",
                "a world needs fixed views, a bve section, or both",
            ));
        }
        Ok(World {
            intrinsics,
            fruits,
            leaves,
            scene: f.scene,
            render: RenderOptions {
                occlusion: f.occlusion,
                min_visible: f.noise.min_visible,
            },
            views,
            grid,
            objects: f.objects,
            noise: f.noise,
            kernel,
            centre,
            bve,
        })
    }
}

impl World {
    /// Replaces the BVE scenario's loss and constraints by those of a thesis experiment
    /// (`E2.1` … `E2.10`, see [`experiment`]).
    pub fn set_experiment(&mut self, name: &str) -> Result<()> {
        let hfov = self.intrinsics.hfov();
        let mean_radius =
            self.fruits.iter().map(|f| f.radius).sum::<f64>() / self.fruits.len() as f64;
        let s = self
            .bve
            .as_mut()
            .ok_or_else(|| LocaliseError::invalid("bve", "an experiment needs a bve section"))?;
        let (loss, constraints) = experiment(name, hfov, mean_radius)?;
        s.bve.loss = loss;
        s.bve.constraints = constraints;
        Ok(())
    }
}

fn parse_bve(
    b: &BveSpec,
    k: &Intrinsics,
    fruits: &[Fruit],
    range: Option<f64>,
) -> Result<BveScenario> {
    let mean_radius = fruits.iter().map(|f| f.radius).sum::<f64>() / fruits.len() as f64;
    let (loss, constraints) = match &b.experiment {
        Some(e) => experiment(e, k.hfov(), mean_radius)?,
        None => {
            let loss = match b.loss.as_deref().unwrap_or("dispersion") {
                "dispersion" => Loss::Dispersion,
                "max-eigenvalue" => Loss::MaxEigenvalue,
                other => {
                    return Err(LocaliseError::invalid(
                        "bve.loss",
                        format!("unknown loss {other:?} (dispersion, max-eigenvalue)"),
                    ));
                }
            };
            let c = &b.constraints;
            let cons = Constraints {
                distance: c.distance.map(|d| (d[0], d[1])),
                workspace: c.workspace.map(|w| (Vec3::from(w.centre), w.radius)),
                fruit_radius: c.fruit_radius,
                fov: c.fov.then(|| k.hfov()),
                plane: c.plane,
                step: c.step,
                kinematics: c.kinematics.map(|k| Kinematics {
                    inner_radius: k.inner_radius,
                    min_height: k.min_height,
                }),
            };
            if let Some((lo, hi)) = cons.distance
                && !(lo.is_finite() && hi.is_finite() && 0.0 <= lo && lo < hi)
            {
                return Err(LocaliseError::invalid(
                    "bve.constraints.distance",
                    "need 0 ≤ l_min < l_max",
                ));
            }
            (loss, cons)
        }
    };
    if b.iterations == 0 || b.iterations > 100_000 {
        return Err(LocaliseError::invalid(
            "bve.iterations",
            "must be between 1 and 100000",
        ));
    }
    if b.camera_sigma.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
        return Err(LocaliseError::invalid(
            "bve.camera_sigma",
            "must be three positive lengths",
        ));
    }
    if !(b.initial_error.is_finite() && b.initial_error >= 0.0) {
        return Err(LocaliseError::invalid(
            "bve.initial_error",
            "must be a non-negative length",
        ));
    }
    let s = b.camera_sigma;
    Ok(BveScenario {
        bve: Bve {
            loss,
            camera_cov: Mat3::from_diagonal(&Vec3::new(s[0] * s[0], s[1] * s[1], s[2] * s[2])),
            constraints,
            approach: b.approach.map(|a| Approach {
                alpha: a.alpha,
                beta: a.beta,
                a: a.a,
                b: a.b,
            }),
        },
        iterations: b.iterations,
        start: vec3(b.start, "bve.start")?,
        initial_error: b.initial_error,
        range_sigma: range.unwrap_or(s[0]),
    })
}

/// The exact bounding box of a sphere's silhouette, clipped to the image; `None` when the
/// sphere is behind the camera, contains it, or falls wholly outside the image.
pub fn sphere_box(k: &Intrinsics, pose: &Pose, centre: &Vec3, radius: f64) -> Option<BBox> {
    let b = super::scene::sphere_box_unclipped(k, pose, centre, radius)?;
    super::scene::clip_to_image(k, &b)
}

/// Simulated detections of the world's fixed fruits from `pose`, with noise.
pub fn detect(world: &World, pose: &Pose, rng: &mut ChaCha8Rng) -> Vec<BBox> {
    detect_in(world, &world.fruits, &world.leaves, pose, rng)
        .into_iter()
        .map(|d| d.bbox)
        .collect()
}

/// Simulated detections of `fruits` among `leaves` from `pose`: the occlusion-aware boxes of
/// [`super::scene::render`], then the noise model (drops, then centre and size noise), in
/// fruit order.
pub fn detect_in(
    world: &World,
    fruits: &[Fruit],
    leaves: &[Leaf],
    pose: &Pose,
    rng: &mut ChaCha8Rng,
) -> Vec<Detection> {
    let mut out = Vec::new();
    for mut d in super::scene::render(&world.intrinsics, pose, fruits, leaves, &world.render) {
        if world.noise.drop > 0.0 && rng.random::<f64>() < world.noise.drop {
            continue;
        }
        let b = d.bbox;
        let s = world.noise.bbox;
        let (mut cu, mut cv) = (0.5 * (b[0] + b[2]), 0.5 * (b[1] + b[3]));
        let (mut w, mut h) = (b[2] - b[0], b[3] - b[1]);
        if s > 0.0 {
            let n: [f64; 4] = std::array::from_fn(|_| StandardNormal.sample(rng));
            cu += n[0] * s * w;
            cv += n[1] * s * h;
            w = (w * (1.0 + n[2] * s)).max(1.0);
            h = (h * (1.0 + n[3] * s)).max(1.0);
        }
        d.bbox = [cu - 0.5 * w, cv - 0.5 * h, cu + 0.5 * w, cv + 0.5 * h];
        out.push(d);
    }
    out
}

/// Errors of one estimate set against the truth.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Errors {
    /// Σ |μ − μ̂| over coordinates.
    pub abs: f64,
    /// Σ (μ − μ̂)² over coordinates.
    pub sq: f64,
    /// Σ |(μ − μ̂)/μ| over coordinates with μ ≠ 0.
    pub rel: f64,
    /// Coordinates counted in `rel`.
    pub rel_n: usize,
    /// Σ ‖μ − μ̂‖ over fruits.
    pub euclid: f64,
    /// Largest ‖μ − μ̂‖.
    pub max_euclid: f64,
    /// Matched fruits.
    pub matched: usize,
    /// Fruits without an estimate.
    pub lost: usize,
    /// Estimates without a fruit.
    pub spurious: usize,
    /// Fruits that could be found (seen in enough views; scenes only, else matched + lost).
    pub findable: usize,
}

impl Errors {
    /// Adds one matched pair.
    fn add_pair(&mut self, truth: &Vec3, estimate: &Vec3) {
        let diff = truth - estimate;
        for a in 0..3 {
            self.abs += diff[a].abs();
            self.sq += diff[a] * diff[a];
            if truth[a].abs() > 1e-12 {
                self.rel += (diff[a] / truth[a]).abs();
                self.rel_n += 1;
            }
        }
        let d = diff.norm();
        self.euclid += d;
        self.max_euclid = self.max_euclid.max(d);
        self.matched += 1;
    }

    /// Adds the errors of a scene: an estimate matches a fruit only when it lies inside it
    /// (nearest pairs first, each used once); errors and recall count the findable fruits,
    /// and an estimate inside no fruit is spurious.
    pub fn add_scene(&mut self, fruits: &[Fruit], findable: &[bool], estimates: &[Vec3]) {
        let mut pairs = Vec::new();
        for (i, f) in fruits.iter().enumerate() {
            for (j, e) in estimates.iter().enumerate() {
                let d = (f.centre - e).norm();
                if d <= f.radius {
                    pairs.push((d, i, j));
                }
            }
        }
        let (ut, ue) = nearest_pairs(pairs, fruits.len(), estimates.len(), |i, j| {
            if findable[i] {
                self.add_pair(&fruits[i].centre, &estimates[j]);
            }
        });
        self.findable += findable.iter().filter(|f| **f).count();
        self.lost += (0..fruits.len()).filter(|&i| findable[i] && !ut[i]).count();
        self.spurious += ue.iter().filter(|u| !**u).count();
    }

    /// Adds the errors of `estimates` against `truth`, matching nearest pairs first (each
    /// used once).
    pub fn add(&mut self, truth: &[Vec3], estimates: &[Vec3]) -> Vec<bool> {
        self.add_where(truth, estimates, None)
    }

    /// Like [`Errors::add`], but only fruits with `only[i]` count (the matching still sees
    /// every fruit). Returns which fruits were matched.
    pub fn add_where(
        &mut self,
        truth: &[Vec3],
        estimates: &[Vec3],
        only: Option<&[bool]>,
    ) -> Vec<bool> {
        let counts = |i: usize| only.is_none_or(|o| o[i]);
        let mut pairs = Vec::new();
        for (i, t) in truth.iter().enumerate() {
            for (j, e) in estimates.iter().enumerate() {
                pairs.push(((t - e).norm(), i, j));
            }
        }
        let (ut, ue) = nearest_pairs(pairs, truth.len(), estimates.len(), |i, j| {
            if counts(i) {
                self.add_pair(&truth[i], &estimates[j]);
            }
        });
        self.lost += (0..truth.len()).filter(|&i| !ut[i] && counts(i)).count();
        if only.is_none() {
            self.spurious += ue.iter().filter(|u| !**u).count();
        }
        ut
    }

    /// The summary metrics.
    pub fn metrics(&self) -> Metrics {
        let n = (3 * self.matched).max(1) as f64;
        Metrics {
            mae: self.abs / n,
            mse: self.sq / n,
            rmse: (self.sq / n).sqrt(),
            mape: 100.0 * self.rel / self.rel_n.max(1) as f64,
            euclidean: self.euclid / self.matched.max(1) as f64,
            findable: if self.findable > 0 {
                self.findable
            } else {
                self.matched + self.lost
            },
            recall: {
                let f = if self.findable > 0 {
                    self.findable
                } else {
                    self.matched + self.lost
                };
                if f == 0 {
                    1.0
                } else {
                    self.matched as f64 / f as f64
                }
            },
            max_euclidean: self.max_euclid,
            matched: self.matched,
            lost: self.lost,
            spurious: self.spurious,
        }
    }
}

/// Matches candidate pairs `(distance, truth, estimate)` nearest first, each side used once,
/// calling `matched` on each match (ties broken by index, so the result is deterministic);
/// returns which truths and which estimates were used.
fn nearest_pairs(
    mut pairs: Vec<(f64, usize, usize)>,
    n_truth: usize,
    n_est: usize,
    mut matched: impl FnMut(usize, usize),
) -> (Vec<bool>, Vec<bool>) {
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
    let (mut ut, mut ue) = (vec![false; n_truth], vec![false; n_est]);
    for (_, i, j) in pairs {
        if ut[i] || ue[j] {
            continue;
        }
        ut[i] = true;
        ue[j] = true;
        matched(i, j);
    }
    (ut, ue)
}

/// MAE (4.11), MSE (4.12), RMSE (4.13), MAPE (4.14) and the mean Euclidean error, over
/// every coordinate of every matched fruit of every run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Metrics {
    /// Mean absolute error per coordinate, metres.
    pub mae: f64,
    /// Mean squared error per coordinate, m².
    pub mse: f64,
    /// Root of the MSE, metres.
    pub rmse: f64,
    /// Mean absolute percentage error per coordinate, %.
    pub mape: f64,
    /// Mean Euclidean distance, metres.
    pub euclidean: f64,
    /// Largest Euclidean distance, metres.
    pub max_euclidean: f64,
    /// Fruit estimates matched.
    pub matched: usize,
    /// Fruits missed.
    pub lost: usize,
    /// Estimates matching no fruit.
    pub spurious: usize,
    /// Fruits that could be found.
    pub findable: usize,
    /// Matched / findable.
    pub recall: f64,
}

/// What the histogram filter did in one run.
#[derive(Debug, Clone, PartialEq)]
pub struct HistogramRun {
    /// Estimates with covariances.
    pub objects: Vec<objects::Object>,
    /// Blobs rejected.
    pub rejected: usize,
}

/// One histogram-filter run: detect from every fixed view, filter, extract.
pub fn run_histogram(
    world: &World,
    reject_ghosts: bool,
    rng: &mut ChaCha8Rng,
) -> Result<HistogramRun> {
    let mut filter = HistogramFilter::new(world.grid.clone(), world.kernel)?;
    let boxes: Vec<Vec<BBox>> = world.views.iter().map(|p| detect(world, p, rng)).collect();
    for (p, b) in world.views.iter().zip(&boxes) {
        filter.update(&world.intrinsics, p, b);
    }
    let refs: Vec<ViewRef<'_>> = world
        .views
        .iter()
        .zip(&boxes)
        .filter(|(_, b)| !b.is_empty())
        .map(|(p, b)| ViewRef {
            intrinsics: &world.intrinsics,
            pose: p,
            boxes: b,
            truncated: &[],
        })
        .collect();
    let ex = objects::extract(
        &mut filter,
        &refs,
        &ExtractOptions {
            objects: world.objects,
            centre: world.centre,
            reject_ghosts,
            box_noise: world.noise.bbox.max(0.01),
            ..Default::default()
        },
    );
    Ok(HistogramRun {
        rejected: ex.rejected(),
        objects: ex.objects,
    })
}

/// The trace of one BVE + EKF run.
#[derive(Debug, Clone, PartialEq)]
pub struct BveRun {
    /// Final estimate.
    pub estimate: Vec3,
    /// Final EKF covariance.
    pub covariance: Mat3,
    /// Camera positions, the start first.
    pub path: Vec<Vec3>,
    /// Seconds spent in the viewpoint optimiser.
    pub optimiser_seconds: f64,
}

/// A random unit vector.
fn unit(rng: &mut ChaCha8Rng) -> Vec3 {
    loop {
        let v = Vec3::new(
            StandardNormal.sample(rng),
            StandardNormal.sample(rng),
            StandardNormal.sample(rng),
        );
        if v.norm() > 1e-9 {
            return v.normalize();
        }
    }
}

/// One BVE + EKF run for `fruit`: start from an estimate `initial_error` away in a random
/// direction, observe from the start, then plan, move, measure the range and correct, as
/// many times as the scenario says. Σ_o follows the product of Gaussians (4.25); the
/// estimate the BVE plans around is the EKF's.
pub fn run_bve(s: &BveScenario, fruit: &Fruit, initial_error: f64, rng: &mut ChaCha8Rng) -> BveRun {
    let truth = fruit.centre;
    let mut c = s.start;
    let x0 = truth + unit(rng) * initial_error;
    let p0 = Mat3::identity() * initial_error.max(0.01).powi(2);
    let mut ekf = Ekf::new(x0, p0, Mat3::identity() * 1e-8);
    let r = s.range_sigma * s.range_sigma;
    let measure = |c: &Vec3, rng: &mut ChaCha8Rng| {
        let e: f64 = StandardNormal.sample(rng);
        (truth - c).norm() + e * s.range_sigma
    };
    let z = measure(&c, rng);
    ekf.update_range(&c, z, r);
    let mut sigma_o = bve::observation_cov(&s.bve.camera_cov, &ekf.x, &c);
    let mut path = vec![c];
    let mut secs = 0.0;
    for i in 1..=s.iterations {
        let t0 = std::time::Instant::now();
        let vp = s.bve.next_viewpoint(&c, &ekf.x, &sigma_o, i);
        secs += t0.elapsed().as_secs_f64();
        c = vp.position;
        sigma_o = bve::fused_cov(&sigma_o, &s.bve.camera_cov, &ekf.x, &c);
        ekf.predict();
        let z = measure(&c, rng);
        ekf.update_range(&c, z, r);
        path.push(c);
    }
    BveRun {
        estimate: ekf.x,
        covariance: ekf.p,
        path,
        optimiser_seconds: secs,
    }
}

/// Which estimator a simulation runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SimMethod {
    /// The histogram filter over the fixed views.
    Histogram,
    /// BVE + EKF per fruit.
    Ekf,
    /// Both and their fusion.
    Ensemble,
}

/// The metrics of a simulation.
#[derive(Debug, Clone, PartialEq)]
pub struct SimReport {
    /// Histogram filter (histogram and ensemble methods).
    pub histogram: Option<Metrics>,
    /// BVE + EKF (ekf and ensemble methods).
    pub ekf: Option<Metrics>,
    /// The fusion (ensemble method), over every fruit.
    pub ensemble: Option<Metrics>,
    /// The fusion over the fruits the histogram filter also located: the like-for-like
    /// comparison with `histogram`.
    pub ensemble_common: Option<Metrics>,
    /// Blobs rejected by the histogram extractor, over all runs.
    pub rejected_blobs: usize,
    /// Mean seconds per BVE step.
    pub bve_step_seconds: Option<f64>,
    /// Runs.
    pub runs: usize,
}

/// Options for [`simulate`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimOptions {
    /// Method.
    pub method: SimMethod,
    /// Runs.
    pub runs: usize,
    /// Seed.
    pub seed: u64,
    /// Reject ghosts in the histogram extractor.
    pub reject_ghosts: bool,
    /// Override of the BVE initial error.
    pub initial_error: Option<f64>,
}

/// Runs a simulation; `progress` is called after each run with the number done.
pub fn simulate(
    world: &World,
    opts: &SimOptions,
    progress: &mut dyn FnMut(usize),
) -> Result<SimReport> {
    let need_views = matches!(opts.method, SimMethod::Histogram | SimMethod::Ensemble);
    let need_bve = matches!(opts.method, SimMethod::Ekf | SimMethod::Ensemble);
    if need_views && world.views.is_empty() {
        return Err(LocaliseError::invalid(
            "views",
            "this method needs fixed views",
        ));
    }
    let bve = if need_bve && world.scene.is_none() {
        Some(
            world
                .bve
                .as_ref()
                .ok_or_else(|| LocaliseError::invalid("bve", "this method needs a bve section"))?,
        )
    } else {
        None
    };
    match &world.scene {
        Some(spec) => simulate_scenes(world, spec, opts, progress),
        None => simulate_inner(world, opts, bve, progress),
    }
}

/// One pass over a scene from the fixed views: each view's detections (noise applied) and,
/// per fruit, in how many views it gave a box.
pub fn observe_scene(
    world: &World,
    scene: &super::scene::Scene,
    rng: &mut ChaCha8Rng,
) -> (Vec<Vec<Detection>>, Vec<usize>) {
    let mut seen = vec![0usize; scene.fruits.len()];
    let dets: Vec<Vec<Detection>> = world
        .views
        .iter()
        .map(|p| detect_in(world, &scene.fruits, &scene.leaves, p, rng))
        .collect();
    for d in dets.iter().flatten() {
        seen[d.fruit] += 1;
    }
    (dets, seen)
}

/// The observation of one pass, as `trellis localize` would read it.
pub fn scene_observation(
    world: &World,
    dets: &[Vec<Detection>],
) -> super::observation::Observation {
    super::observation::Observation {
        intrinsics: world.intrinsics,
        views: world
            .views
            .iter()
            .zip(dets)
            .map(|(pose, d)| super::observation::View {
                pose: *pose,
                boxes: d.iter().map(|x| x.bbox).collect(),
                truncated: d.iter().map(|x| x.truncated).collect(),
            })
            .collect(),
        grid: None,
        objects: world.objects,
    }
}

/// A scene drawn from `rng` by the world's generator, with the world's fixed leaves added;
/// `rng` is left where the run's detections start.
pub fn draw_scene(world: &World, spec: &SceneSpec, rng: &mut ChaCha8Rng) -> super::scene::Scene {
    let mut scene = spec.generate(rng);
    scene.leaves.extend(world.leaves.iter().copied());
    scene
}

/// The random generator of run `run` of `seed`: every run of a simulation starts from its
/// own, so runs are reproducible alone.
pub fn run_rng(seed: u64, run: usize) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(
        seed.wrapping_mul(0x9E37_79B9_7F4A_7C15)
            .wrapping_add(run as u64),
    )
}

/// Fruits seen in at least this many views count as findable.
pub const FINDABLE_VIEWS: usize = 3;

/// Simulation over freshly drawn scenes: each run draws a scene, observes it from the fixed
/// views and runs `trellis localize`'s methods on the observation (the histogram filter with
/// its ghost handling, the EKF from boxes, and their ensemble), scored against the scene's
/// fruits that gave boxes in at least [`FINDABLE_VIEWS`] views (all views when fewer).
fn simulate_scenes(
    world: &World,
    spec: &SceneSpec,
    opts: &SimOptions,
    progress: &mut dyn FnMut(usize),
) -> Result<SimReport> {
    use super::observation::{LocalizeOptions, Method, localize_on};
    let methods: &[Method] = match opts.method {
        SimMethod::Histogram => &[Method::Histogram],
        SimMethod::Ekf => &[Method::Ekf],
        SimMethod::Ensemble => &[Method::Histogram, Method::Ekf, Method::Ensemble],
    };
    let mut errs = vec![Errors::default(); methods.len()];
    let mut rejected = 0;
    let need = FINDABLE_VIEWS.min(world.views.len());
    for run in 0..opts.runs {
        let mut rng = run_rng(opts.seed, run);
        let scene = draw_scene(world, spec, &mut rng);
        let (dets, seen) = observe_scene(world, &scene, &mut rng);
        let findable: Vec<bool> = seen.iter().map(|&n| n >= need).collect();
        let obs = scene_observation(world, &dets);
        if obs.views.iter().all(|v| v.boxes.is_empty()) {
            for e in &mut errs {
                e.add_scene(&scene.fruits, &findable, &[]);
            }
            progress(run + 1);
            continue;
        }
        for (m, e) in methods.iter().zip(&mut errs) {
            let lopts = LocalizeOptions {
                method: *m,
                kernel: world.kernel,
                centre: world.centre,
                reject_ghosts: opts.reject_ghosts,
                size_noise: world.noise.bbox.max(0.01),
                ..Default::default()
            };
            let grid = (*m != Method::Ekf).then(|| world.grid.clone());
            let out = localize_on(&obs, grid, &lopts)?;
            if *m == Method::Histogram {
                rejected += out.rejected_blobs;
            }
            let est: Vec<Vec3> = out.objects.iter().map(|o| o.position).collect();
            e.add_scene(&scene.fruits, &findable, &est);
        }
        progress(run + 1);
    }
    let metric = |m: Method| {
        methods
            .iter()
            .position(|x| *x == m)
            .map(|i| errs[i].metrics())
    };
    Ok(SimReport {
        histogram: metric(Method::Histogram),
        ekf: metric(Method::Ekf),
        ensemble: metric(Method::Ensemble),
        ensemble_common: None,
        rejected_blobs: rejected,
        bve_step_seconds: None,
        runs: opts.runs,
    })
}

fn simulate_inner(
    world: &World,
    opts: &SimOptions,
    bve: Option<&BveScenario>,
    progress: &mut dyn FnMut(usize),
) -> Result<SimReport> {
    let truth: Vec<Vec3> = world.fruits.iter().map(|f| f.centre).collect();
    let (mut eh, mut ee, mut ef) = (Errors::default(), Errors::default(), Errors::default());
    let mut efc = Errors::default();
    let mut rejected = 0;
    let (mut bve_secs, mut bve_steps) = (0.0, 0usize);
    for run in 0..opts.runs {
        let mut rng = run_rng(opts.seed, run);
        let hist = if opts.method != SimMethod::Ekf {
            let h = run_histogram(world, opts.reject_ghosts, &mut rng)?;
            rejected += h.rejected;
            let found = eh.add(
                &truth,
                &h.objects.iter().map(|o| o.position).collect::<Vec<_>>(),
            );
            Some((h, found))
        } else {
            None
        };
        if let Some(s) = bve {
            let err = opts.initial_error.unwrap_or(s.initial_error);
            let runs: Vec<BveRun> = world
                .fruits
                .iter()
                .map(|f| run_bve(s, f, err, &mut rng))
                .collect();
            bve_secs += runs.iter().map(|r| r.optimiser_seconds).sum::<f64>();
            bve_steps += runs.len() * s.iterations;
            ee.add(&truth, &runs.iter().map(|r| r.estimate).collect::<Vec<_>>());
            if let Some((h, found)) = &hist {
                // fuse each fruit's EKF estimate with the histogram object nearest to it
                let ekf_objects: Vec<objects::Object> = runs
                    .iter()
                    .map(|r| objects::Object {
                        position: r.estimate,
                        confidence: 1.0,
                        covariance: r.covariance,
                        spread: r.covariance,
                        cells: 0,
                        radius: 0.0,
                    })
                    .collect();
                let fused = super::observation::fuse_estimates(
                    &h.objects,
                    &ekf_objects,
                    world.fruits.len(),
                );
                let fused: Vec<Vec3> = fused.iter().map(|o| o.position).collect();
                ef.add(&truth, &fused);
                efc.add_where(&truth, &fused, Some(found));
            }
        }
        progress(run + 1);
    }
    Ok(SimReport {
        histogram: (opts.method != SimMethod::Ekf).then(|| eh.metrics()),
        ekf: bve.map(|_| ee.metrics()),
        ensemble: (opts.method == SimMethod::Ensemble).then(|| ef.metrics()),
        ensemble_common: (opts.method == SimMethod::Ensemble).then(|| efc.metrics()),
        rejected_blobs: rejected,
        bve_step_seconds: (bve_steps > 0).then(|| bve_secs / bve_steps as f64),
        runs: opts.runs,
    })
}

/// The detections of one simulated pass over the fixed views, written as an observation
/// file (the `trellis localize` contract), with `objects` set to the number of fruits. A
/// world with a scene generator draws the scene of run 0 of `seed` (the scene `simulate
/// --seed` scores first); truncated boxes carry `"truncated": true`.
pub fn observation_json(world: &World, seed: u64) -> serde_json::Value {
    let mut rng = run_rng(seed, 0);
    let scene = match &world.scene {
        Some(spec) => draw_scene(world, spec, &mut rng),
        None => super::scene::Scene {
            fruits: world.fruits.clone(),
            leaves: world.leaves.clone(),
        },
    };
    let (dets, _) = observe_scene(world, &scene, &mut rng);
    let k = &world.intrinsics;
    let views: Vec<serde_json::Value> = world
        .views
        .iter()
        .zip(&dets)
        .map(|(pose, d)| {
            let (position, orientation) = pose.to_arrays();
            let detections: Vec<serde_json::Value> = d
                .iter()
                .map(|x| {
                    let mut j = serde_json::json!({"bbox": x.bbox, "score": 1.0, "label": "tomato"});
                    if x.truncated {
                        j["truncated"] = serde_json::Value::Bool(true);
                    }
                    j
                })
                .collect();
            serde_json::json!({"position": position, "orientation": orientation, "detections": detections})
        })
        .collect();
    let mut out = serde_json::json!({
        "camera": {"width": k.width, "height": k.height, "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy},
        "views": views,
    });
    if world.scene.is_none() {
        out["objects"] = serde_json::json!(world.objects.unwrap_or(scene.fruits.len()));
    }
    // a scene is small: give its grid rather than the default 2-million-cell domain, and
    // leave the count to the filter (some fruits may be hidden in every view). Only an
    // axis-aligned grid can be written in the file's min/max form.
    if world.scene.is_some() && world.grid.axes == Mat3::identity() {
        let g = &world.grid;
        let max = g.origin
            + g.axes
                * Vec3::new(
                    g.dims[0] as f64 * g.resolution,
                    g.dims[1] as f64 * g.resolution,
                    g.dims[2] as f64 * g.resolution,
                );
        out["grid"] = serde_json::json!({"min": [g.origin.x, g.origin.y, g.origin.z], "max": [max.x, max.y, max.z], "resolution": g.resolution});
    }
    out
}

/// The fruits and leaves of run 0 of `seed` (drawn, for a world with a scene generator), in
/// the world file's form.
pub fn scene_json(world: &World, seed: u64) -> serde_json::Value {
    let scene = match &world.scene {
        Some(spec) => draw_scene(world, spec, &mut run_rng(seed, 0)),
        None => super::scene::Scene {
            fruits: world.fruits.clone(),
            leaves: world.leaves.clone(),
        },
    };
    let v = |p: &Vec3| [p.x, p.y, p.z];
    serde_json::json!({
        "fruits": scene.fruits.iter().map(|f| serde_json::json!({"centre": v(&f.centre), "radius": f.radius})).collect::<Vec<_>>(),
        "leaves": scene.leaves.iter().map(|l| serde_json::json!({"centre": v(&l.centre), "normal": v(&l.normal), "radius": l.radius})).collect::<Vec<_>>(),
    })
}
