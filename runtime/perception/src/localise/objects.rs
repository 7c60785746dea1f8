//! From a filtered grid to fruits (§4.2.1.4): support, candidates, ghost handling by box
//! assignment, and the fitted, geometric or weighted centre (eqs. 4.9–4.10).
//!
//! **Support.** A cell can hold a fruit only if it projected inside a detection box in every
//! view: the intersection of the back-projected cones, the visual hull. Its connected blobs
//! (26-neighbourhood) and the local maxima of the filter's probability inside it are the
//! *seeds*.
//!
//! **Hypotheses.** Each seed is grown into a sphere hypothesis by [`super::fit::fit`]: the
//! sphere whose predicted boxes best agree with the observed ones, and the box it explains in
//! each view. Seeds that converge to one sphere are one hypothesis.
//!
//! **Sizes.** Nothing fixes one diameter. After a first cover, the radii of the chosen
//! fruits that a whole box sizes give the scene's size distribution (log-normal, at least
//! [`PRIOR_FRUITS`] fruits): a prior that decides the size only where the boxes leave it free
//! (a fruit seen only truncated), and the radii at which boxes the first cover explains less
//! than [`WELL_EXPLAINED`] seed pairs ([`super::fit::pair_seeds`]: a box with three exact
//! edges fixes its fruit up to depth, a box of another view fixes the depth).
//!
//! **Ghosts.** With several fruits and few views, cones of *different* fruits cross and the
//! crossing is inside a box in every view too: a ghost that the thesis' k-means takes for a
//! fruit. A ghost explains no box of its own: every box it claims was made by a real fruit.
//! So fruits are chosen as a cover of the boxes (see `select`): each box counts as explained
//! by the nearest chosen fruit that explains it (of two fruits on one line of sight, the one
//! in front is seen); repeatedly the hypothesis that raises the total explanation quality
//! most is chosen, while it raises it by at least [`MIN_GAIN`]; then, because every box was
//! made by some fruit, hypotheses that fit boxes no chosen fruit fits, in `min_views` views,
//! are chosen however little of them those boxes show (a berry seen as slivers between its
//! neighbours); last, a chosen fruit whose removal costs less than half of [`MIN_GAIN`] and
//! leaves its boxes fitted by others is dropped, because the views explain its boxes as well
//! without it. A hypothesis must explain boxes in [`ExtractOptions::min_views`] views.
//! Nothing compares the sizes of fruits: a small fruit beside a large one is as good a fruit
//! as any. Every rejected hypothesis keeps its reason ([`Hypothesis::reason`]).
//!
//! Boxes the first cover explains poorly (a fruit outside the hull because a leaf or a
//! dropped detection hid it in some view, or heavily truncated boxes) seed a second round: the
//! crossings of the rays through the centres of two such boxes in different views, with the
//! radius the two boxes imply there, fitted and covered again with every hypothesis.
//!
//! **Hidden behind a neighbour.** A fruit hidden in one view behind a fruit in front of it
//! projects inside that fruit's box, and its fit takes that box for its own: dragged, it
//! fits none of its boxes well and loses them to ghosts. So two more rounds fit fruits only
//! to boxes that are free for them: the third among the boxes no chosen fruit fits (seeded
//! by the rejected hypotheses that claim two of them and by the ray crossings of such
//! boxes); then, up to `REFIT_ROUNDS` (4) times, every rejected hypothesis that claims a box a
//! chosen fruit *in front of it* fits is refitted without the boxes of the chosen fruits in
//! front of it, and the cover is chosen again.
//!
//! **Render and compare.** Last, the chosen fruits are judged as a set by
//! the `verify` module: every view rendered with their mutual occlusion, the observed boxes
//! assigned one to one to the visible parts, and single removals, additions and swaps made
//! while they lower the cost; the boxes the search leaves unexplained seed one more round of
//! ray crossings fitted among them. A fruit of the final set is reported when boxes are
//! matched to it in `min_views` views.
//!
//! **Centres.** [`Centre::Fit`] reports the fitted sphere's centre. [`Centre::Weighted`] and
//! [`Centre::Geometric`] follow the thesis: k-means (eq. 4.9) over the support cells of the
//! blobs that hold a fruit, seeded at the fruits, and the weighted centre of eq. 4.10 (the
//! weights divided by their sum — the printed 1/N is a typo) or the k-means centre. A fruit
//! with no support cell (hidden in some view) keeps its fitted centre.
//!
//! **Never invent a fruit.** When a fruit was missed in so many views that it explains boxes
//! in fewer than `min_views`, fewer fruits are reported. With ghost handling off
//! ([`ExtractOptions::reject_ghosts`]) the thesis' plain k-means runs over every blob, seeded
//! at the farthest points, with as many clusters as fruits.

use super::camera::{Intrinsics, Pose};
use super::fit::{self, FitOptions, FitView, SphereFit};
use super::histogram::{BBox, HistogramFilter};
use super::verify;
use super::{Mat3, Vec3};
use rayon::prelude::*;

/// Which centre of a cluster to report.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Centre {
    /// The k-means centre μ_j (eq. 4.9).
    Geometric,
    /// The probability-weighted centre (eq. 4.10).
    Weighted,
    /// The centre of the sphere fitted to the boxes the fruit explains.
    Fit,
}

/// Options for [`extract`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExtractOptions {
    /// Number of fruits, or `None` for the largest number of detections in one view.
    pub objects: Option<usize>,
    /// Centre to report.
    pub centre: Centre,
    /// Reject ghosts (on by default); off reproduces the thesis' plain k-means.
    pub reject_ghosts: bool,
    /// Probability maxima below this fraction of the most probable cell are not tried as
    /// seeds.
    pub min_mass: f64,
    /// σ of a box edge or centre as a fraction of the box size: for the sphere fit and the
    /// covariance of each centre.
    pub box_noise: f64,
    /// Views in which a fruit must explain a box (capped at the views with detections).
    pub min_views: usize,
}

impl Default for ExtractOptions {
    fn default() -> Self {
        ExtractOptions {
            objects: None,
            centre: Centre::Weighted,
            reject_ghosts: true,
            min_mass: 0.01,
            box_noise: 0.05,
            min_views: 3,
        }
    }
}

/// One view as the extractor needs it.
#[derive(Debug, Clone, Copy)]
pub struct ViewRef<'a> {
    /// Camera intrinsics.
    pub intrinsics: &'a Intrinsics,
    /// Camera pose.
    pub pose: &'a Pose,
    /// The view's detection boxes.
    pub boxes: &'a [BBox],
    /// Per box, whether it is marked truncated (may be empty: none are).
    pub truncated: &'a [bool],
}

/// A located fruit.
#[derive(Debug, Clone, PartialEq)]
pub struct Object {
    /// Estimated centre, base frame.
    pub position: Vec3,
    /// The highest normalised probability in the cluster, in (0, 1].
    pub confidence: f64,
    /// Uncertainty of `position`: the triangulation covariance of the box centres that hold it
    /// (see [`triangulation_cov`]) plus the cell's own r²/12 per axis.
    pub covariance: Mat3,
    /// Weighted spatial covariance of the cluster's cells: the extent of the blob, not the
    /// uncertainty of its centre.
    pub spread: Mat3,
    /// Cells in the cluster.
    pub cells: usize,
    /// Fitted radius, metres (0 when no sphere was fitted).
    pub radius: f64,
}

/// A connected blob of support cells.
#[derive(Debug, Clone, PartialEq)]
pub struct Blob {
    /// Cells in the blob.
    pub cells: usize,
    /// Sum of the normalised probabilities.
    pub mass: f64,
    /// Weighted centre.
    pub centre: Vec3,
    /// Whether its cells went into a fruit.
    pub kept: bool,
}

/// A fruit hypothesis and its verdict.
#[derive(Debug, Clone, PartialEq)]
pub struct Hypothesis {
    /// Fitted centre.
    pub centre: Vec3,
    /// Fitted radius.
    pub radius: f64,
    /// Views in which it explains a box.
    pub views: usize,
    /// Sum of squared edge residuals per explained box, in σ².
    pub cost: f64,
    /// `None` for a fruit; otherwise why it was rejected.
    pub reason: Option<String>,
}

/// What [`extract`] found.
#[derive(Debug, Clone, PartialEq)]
pub struct Extraction {
    /// The fruits, sorted by x, then y, then z of their position.
    pub objects: Vec<Object>,
    /// Every blob of the support, and whether it went into a fruit.
    pub blobs: Vec<Blob>,
    /// Every distinct hypothesis with its verdict (empty with ghosts kept).
    pub hypotheses: Vec<Hypothesis>,
    /// Milliseconds per stage: `clustering` (support and blobs), `hypotheses` (seeds and
    /// fits), `cover` (ghost handling, with the later rounds), `verify` (render and compare,
    /// with its round of hypotheses), `centres`.
    pub stages: Vec<(&'static str, f64)>,
}

impl Extraction {
    /// Rejected: blobs of the support that hold no fruit, plus hypotheses rejected as
    /// ghosts (with ghosts kept: blobs dropped as slivers).
    pub fn rejected(&self) -> usize {
        self.blobs.iter().filter(|b| !b.kept).count()
            + self
                .hypotheses
                .iter()
                .filter(|h| h.reason.is_some())
                .count()
    }
}

/// Extracts the fruits from a filter that has seen `views`.
pub fn extract(
    filter: &mut HistogramFilter,
    views: &[ViewRef<'_>],
    opts: &ExtractOptions,
) -> Extraction {
    let n_views = filter.views() as u16;
    let grid = filter.grid().clone();
    let empty = Extraction {
        objects: vec![],
        blobs: vec![],
        hypotheses: vec![],
        stages: vec![],
    };
    let mut clock = Clock::new();
    if n_views == 0 || views.iter().all(|v| v.boxes.is_empty()) {
        return empty;
    }
    filter.normalise();
    let (prob, hits) = filter.state();
    let support = |c: usize| hits[c] == n_views && prob[c] > 0.0;

    // connected blobs (26-neighbourhood), labelled in scan order
    let [nx, ny, nz] = grid.dims;
    let mut label = vec![u32::MAX; grid.len()];
    let mut blob_cells: Vec<Vec<usize>> = Vec::new();
    let mut stack = Vec::new();
    for start in 0..grid.len() {
        if label[start] != u32::MAX || !support(start) {
            continue;
        }
        let id = blob_cells.len() as u32;
        let mut cells = Vec::new();
        label[start] = id;
        stack.push(start);
        while let Some(c) = stack.pop() {
            cells.push(c);
            for nb in neighbours(c, [nx, ny, nz]) {
                if label[nb] == u32::MAX && support(nb) {
                    label[nb] = id;
                    stack.push(nb);
                }
            }
        }
        blob_cells.push(cells);
    }
    let mut blobs: Vec<Blob> = blob_cells
        .iter()
        .map(|cells| {
            let mass: f64 = cells.iter().map(|&c| prob[c] as f64).sum();
            let centre = cells.iter().fold(Vec3::zeros(), |acc, &c| {
                acc + grid.cell_centre(c) * prob[c] as f64
            }) / mass;
            Blob {
                cells: cells.len(),
                mass,
                centre,
                kept: false,
            }
        })
        .collect();

    clock.lap("clustering");
    if !opts.reject_ghosts {
        let mut ex = thesis_kmeans(&grid, prob, views, opts, blobs, &blob_cells);
        clock.lap("centres");
        ex.stages = clock.stages;
        return ex;
    }

    // seeds: blob centres, then the local maxima of the probability inside the support
    let fviews: Vec<FitView<'_>> = views.iter().map(FitView::new).collect();
    let top = blob_cells
        .iter()
        .flatten()
        .map(|&c| prob[c])
        .fold(0f32, f32::max);
    let mut seeds: Vec<(f32, Vec3)> = Vec::new();
    for cells in &blob_cells {
        for &c in cells {
            let p = prob[c];
            if p < opts.min_mass as f32 * top {
                continue;
            }
            let is_max = neighbours(c, [nx, ny, nz]).all(|nb| {
                let q = if label[nb] == u32::MAX { 0.0 } else { prob[nb] };
                p > q || (p == q && c < nb)
            });
            if is_max {
                seeds.push((p, grid.cell_centre(c)));
            }
        }
    }
    seeds.sort_by(|a, b| b.0.total_cmp(&a.0));
    let total_boxes: usize = views.iter().map(|v| v.boxes.len()).sum();
    seeds.truncate(8 * total_boxes + 8);
    let mut starts: Vec<(Vec3, Option<f64>)> = blobs.iter().map(|b| (b.centre, None)).collect();
    starts.extend(seeds.iter().map(|s| (s.1, None)));

    let min_views = opts.min_views.clamp(
        2,
        2.max(views.iter().filter(|v| !v.boxes.is_empty()).count()),
    );
    let fopts = FitOptions {
        box_noise: opts.box_noise,
        ..FitOptions::default()
    };
    let mut hyps: Vec<SphereFit> = Vec::new();
    grow(&fviews, &starts, &fopts, None, &mut hyps);
    let mut cover = select(&hyps, &fviews, min_views);
    // the scene's sizes, from the fruits whose whole boxes fix them, become the prior of the
    // later rounds (fruits seen only truncated take a typical size instead of any size)
    let fopts = FitOptions {
        radius_prior: size_prior(&hyps, &cover.chosen, &fviews),
        ..fopts
    };
    clock.lap("hypotheses");
    if let Some((mean, sd)) = fopts.radius_prior {
        // boxes the cover explains less than well seed spheres, at the scene's sizes, that
        // explain them and a box of another view
        let wanted: Vec<Vec<bool>> = cover
            .quality
            .iter()
            .map(|v| v.iter().map(|&q| q < WELL_EXPLAINED).collect())
            .collect();
        if wanted.iter().flatten().any(|&w| w) {
            let spread = (3.0 * sd).exp();
            let radii = (mean.exp() / spread, mean.exp() * spread);
            let seeds = fit::pair_seeds(&fviews, radii, &wanted);
            grow_round(
                &fviews, &seeds, &fopts, None, min_views, &mut hyps, &mut cover,
            );
        }
    }

    // second round: boxes no fruit explains well seed ray crossings
    let unexplained: Vec<(usize, usize)> = fviews
        .iter()
        .enumerate()
        .flat_map(|(v, fv)| (0..fv.boxes.len()).map(move |b| (v, b)))
        .filter(|&(v, b)| cover.quality[v][b] < 0.5)
        .collect();
    if !unexplained.is_empty() {
        let crossings = ray_crossings(&fviews, &unexplained);
        grow_round(
            &fviews, &crossings, &fopts, None, min_views, &mut hyps, &mut cover,
        );
    }

    // third round: a fruit hidden in some views, seen there as the box of the fruit in front
    // of it, is sought among the boxes no chosen fruit fits, from the rejected hypotheses
    // that claim two of them and the ray crossings of such boxes
    let unfitted: Vec<Vec<bool>> = cover
        .fitted
        .iter()
        .map(|v| v.iter().map(|&f| !f).collect())
        .collect();
    let open = flagged(&unfitted);
    if open.len() >= min_views {
        let mut starts: Vec<(Vec3, Option<f64>)> = hyps
            .iter()
            .enumerate()
            .filter(|&(h, f)| {
                cover.reason[h].is_some()
                    && f.matches
                        .iter()
                        .enumerate()
                        .filter(|&(v, m)| m.is_some_and(|(b, _)| unfitted[v][b]))
                        .count()
                        >= 2
            })
            .map(|(_, f)| (f.centre, Some(f.radius)))
            .collect();
        starts.extend(ray_crossings(&fviews, &open));
        let among = Some(&unfitted[..]);
        grow_round(
            &fviews, &starts, &fopts, among, min_views, &mut hyps, &mut cover,
        );
    }

    // a rejected hypothesis may have been dragged by the box of a chosen fruit in front of
    // it, in a view where the fruit in front hides it: refitted without those boxes
    for _ in 0..REFIT_ROUNDS {
        let before = hyps.len();
        for f in refit_behind(&hyps, &cover, &fviews, &fopts) {
            add_new(&mut hyps, f);
        }
        if hyps.len() == before {
            break;
        }
        cover = select(&hyps, &fviews, min_views);
    }

    clock.lap("cover");
    // render and compare: the set of fruits the views explain best, then one more round of
    // hypotheses for the boxes it leaves unexplained
    let mut verdict = verify::improve(
        views,
        &fviews,
        &hyps,
        &cover.chosen,
        opts.box_noise,
        min_views,
    );
    let open = flagged(&verdict.regrow);
    if open.len() >= min_views {
        let before = hyps.len();
        let starts = ray_crossings(&fviews, &open);
        grow(
            &fviews,
            &starts,
            &fopts,
            Some(&verdict.regrow[..]),
            &mut hyps,
        );
        if hyps.len() > before {
            verdict = verify::improve(
                views,
                &fviews,
                &hyps,
                &verdict.set,
                opts.box_noise,
                min_views,
            );
        }
    }
    cover.reason.resize(hyps.len(), None);
    cover.chosen.clear();
    for &h in &verdict.set {
        if verdict.matched[h].max(hyps[h].views()) >= min_views {
            cover.chosen.push(h);
            cover.reason[h] = None;
        } else {
            cover.reason[h] = Some(Rejection::TooFewViews {
                views: verdict.matched[h].max(hyps[h].views()),
                need: min_views,
            });
        }
    }
    // a fruit of the cover the search dropped, or a hypothesis of its last round it left out
    for (h, r) in cover.reason.iter_mut().enumerate() {
        if r.is_none() && !cover.chosen.contains(&h) {
            *r = Some(Rejection::Rendered);
        }
    }
    clock.lap("verify");
    // fruits, capped at the number the caller gave, in the order they were chosen
    let mut chosen = cover.chosen.clone();
    if let Some(k) = opts.objects {
        chosen.truncate(k);
    }
    let mut objects: Vec<(usize, Object)> = chosen
        .iter()
        .map(|&h| {
            let f = &hyps[h];
            let confidence = f.views() as f64 / fviews.len() as f64;
            (
                h,
                Object {
                    position: f.centre,
                    confidence,
                    covariance: Mat3::identity(),
                    spread: Mat3::identity() * (f.radius * f.radius / 5.0),
                    cells: 0,
                    radius: f.radius,
                },
            )
        })
        .collect();
    let kept_cells = mark_blobs(&grid, &blob_cells, &mut blobs, &objects);
    if opts.centre != Centre::Fit && !objects.is_empty() {
        thesis_centres(&grid, prob, &kept_cells, &mut objects, opts.centre);
    }
    // a grid centre is uncertain by its cell too
    let extra = if opts.centre == Centre::Fit {
        Mat3::zeros()
    } else {
        Mat3::identity() * (grid.resolution * grid.resolution / 12.0)
    };
    for (h, o) in &mut objects {
        let owners = hyps[*h]
            .matches
            .iter()
            .map(|m| m.map(|x| x.0))
            .collect::<Vec<_>>();
        o.covariance = triangulation_cov_from(&o.position, views, &owners, opts.box_noise)
            .map_or(o.spread, |t| t + extra);
    }
    objects.sort_by(|a, b| cmp_position(&a.1.position, &b.1.position));
    clock.lap("centres");
    let index_of: Vec<Option<usize>> = {
        let mut m = vec![None; hyps.len()];
        for (i, (h, _)) in objects.iter().enumerate() {
            m[*h] = Some(i);
        }
        m
    };
    let hypotheses = hyps
        .iter()
        .enumerate()
        .map(|(h, f)| Hypothesis {
            centre: f.centre,
            radius: f.radius,
            views: f.views(),
            cost: f.cost,
            reason: match (index_of[h], &cover.reason[h]) {
                (Some(_), _) => None,
                (None, Some(r)) => Some(r.describe(&index_of)),
                (None, None) => Some(format!(
                    "beyond the {} fruit(s) the observation asks for",
                    chosen.len()
                )),
            },
        })
        .collect();
    Extraction {
        objects: objects.into_iter().map(|(_, o)| o).collect(),
        blobs,
        hypotheses,
        stages: clock.stages,
    }
}

/// The (view, box) pairs a per-view mask flags.
fn flagged(mask: &[Vec<bool>]) -> Vec<(usize, usize)> {
    mask.iter()
        .enumerate()
        .flat_map(|(v, bs)| (0..bs.len()).filter(move |&b| bs[b]).map(move |b| (v, b)))
        .collect()
}

/// Stage timings.
struct Clock {
    last: std::time::Instant,
    stages: Vec<(&'static str, f64)>,
}

impl Clock {
    fn new() -> Self {
        Clock {
            last: std::time::Instant::now(),
            stages: Vec::new(),
        }
    }

    fn lap(&mut self, name: &'static str) {
        let now = std::time::Instant::now();
        self.stages
            .push((name, (now - self.last).as_secs_f64() * 1e3));
        self.last = now;
    }
}

/// The 26 neighbours of cell `c` inside a grid of `dims`.
fn neighbours(c: usize, dims: [usize; 3]) -> impl Iterator<Item = usize> {
    let [nx, ny, nz] = dims;
    let (i, j, k) = (c % nx, (c / nx) % ny, c / (nx * ny));
    (0..27usize).filter_map(move |d| {
        if d == 13 {
            return None;
        }
        let (di, dj, dk) = (d % 3, (d / 3) % 3, d / 9);
        let (a, b, cc) = (
            (i + di).checked_sub(1)?,
            (j + dj).checked_sub(1)?,
            (k + dk).checked_sub(1)?,
        );
        (a < nx && b < ny && cc < nz).then(|| (cc * ny + b) * nx + a)
    })
}

fn cmp_position(a: &Vec3, b: &Vec3) -> std::cmp::Ordering {
    a.x.total_cmp(&b.x)
        .then(a.y.total_cmp(&b.y))
        .then(a.z.total_cmp(&b.z))
}

/// One round of hypotheses: [`grow`] from `starts`, and the cover chosen again when it added
/// any.
fn grow_round(
    views: &[FitView<'_>],
    starts: &[(Vec3, Option<f64>)],
    opts: &FitOptions,
    among: Option<&[Vec<bool>]>,
    min_views: usize,
    hyps: &mut Vec<SphereFit>,
    cover: &mut Cover,
) {
    let before = hyps.len();
    grow(views, starts, opts, among, hyps);
    if hyps.len() > before {
        *cover = select(hyps, views, min_views);
    }
}

/// Fits a hypothesis from every start not already inside a known one, and keeps the fits
/// that are new spheres (a fit whose centre lies within half the smaller radius of a known
/// hypothesis with the same boxes is the same hypothesis).
fn grow(
    views: &[FitView<'_>],
    starts: &[(Vec3, Option<f64>)],
    opts: &FitOptions,
    among: Option<&[Vec<bool>]>,
    hyps: &mut Vec<SphereFit>,
) {
    let within = |h: &SphereFit| {
        among.is_none_or(|a| {
            h.matches
                .iter()
                .enumerate()
                .all(|(v, m)| m.is_none_or(|(b, _)| a[v][b]))
        })
    };
    // starts already tried (a start near one tried before converges the same way)
    let mut tried: Vec<(Vec3, f64)> = Vec::new();
    for (p, r) in starts {
        // a start inside a known hypothesis (of about its size, when the start has one)
        let known = |h: &SphereFit| {
            (h.centre - p).norm() < 0.3 * h.radius
                && r.is_none_or(|r| (h.radius - r).abs() < 0.15 * r)
                && within(h)
        };
        if hyps.iter().any(known) {
            continue;
        }
        let Some(r0) = r.or_else(|| start_radius(views, p)) else {
            continue;
        };
        if tried
            .iter()
            .any(|(q, rq)| (q - p).norm() < 0.4 * rq.min(r0) && (rq - r0).abs() < 0.15 * r0)
        {
            continue;
        }
        tried.push((*p, r0));
        if let Some(f) = fit::fit_among(views, *p, r0, opts, among) {
            add_new(hyps, f);
        }
    }
}

/// The rejected hypotheses that claim a box a chosen fruit in front of them fits, refitted
/// without the boxes of the chosen fruits in front of them (nearer the camera of the view).
fn refit_behind(
    hyps: &[SphereFit],
    cover: &Cover,
    views: &[FitView<'_>],
    opts: &FitOptions,
) -> Vec<SphereFit> {
    let depth = |h: usize, v: usize| views[v].depth(&hyps[h].centre);
    // per view and box, the chosen fruits that fit it
    let mut holders: Vec<Vec<Vec<usize>>> = views
        .iter()
        .map(|v| vec![Vec::new(); v.boxes.len()])
        .collect();
    for &g in &cover.chosen {
        for (v, m) in hyps[g].matches.iter().enumerate() {
            if let Some((b, _)) = m
                && hyps[g].errors[v] <= COVER_ERROR
            {
                holders[v][*b].push(g);
            }
        }
    }
    // the refits are independent: in parallel, collected in hypothesis order
    hyps.par_iter()
        .enumerate()
        .filter_map(|(h, f)| {
            cover.reason[h].as_ref()?;
            // box b of view v is free for h unless a chosen fruit in front of h fits it
            let free =
                |v: usize, b: usize| holders[v][b].iter().all(|&g| depth(g, v) >= depth(h, v));
            let dragged = f
                .matches
                .iter()
                .enumerate()
                .any(|(v, m)| m.is_some_and(|(b, _)| !free(v, b)));
            if !dragged {
                return None;
            }
            let mask: Vec<Vec<bool>> = holders
                .iter()
                .enumerate()
                .map(|(v, bs)| (0..bs.len()).map(|b| free(v, b)).collect())
                .collect();
            fit::fit_among(views, f.centre, f.radius, opts, Some(&mask))
        })
        .collect()
}

/// Rounds of [`refit_behind`] at most.
const REFIT_ROUNDS: usize = 4;

/// Appends `f` unless it is a known sphere: a fit whose centre lies within half the smaller
/// radius of a known hypothesis with the same boxes is the same hypothesis.
fn add_new(hyps: &mut Vec<SphereFit>, f: SphereFit) {
    let same = hyps.iter().any(|h| {
        (h.centre - f.centre).norm() < 0.5 * h.radius.min(f.radius)
            && h.matches
                .iter()
                .zip(&f.matches)
                .all(|(a, b)| a.map(|x| x.0) == b.map(|x| x.0))
    });
    if !same {
        hyps.push(f);
    }
}

/// A box explained at least this well by the first cover seeds no pair of boxes.
pub const WELL_EXPLAINED: f64 = 0.9;

/// Fewest fruits with sizes fixed by whole boxes for a size prior.
pub const PRIOR_FRUITS: usize = 3;

/// The size distribution of the chosen fruits whose size a whole box fixes (an untruncated
/// box in some view fixes the ratio of radius to depth, the other views the depth): mean and
/// standard deviation of ln r, the deviation at least 0.05 (a 5 % spread). `None` with fewer
/// than [`PRIOR_FRUITS`] such fruits.
fn size_prior(hyps: &[SphereFit], chosen: &[usize], views: &[FitView<'_>]) -> Option<(f64, f64)> {
    let logs: Vec<f64> = chosen
        .iter()
        .map(|&h| &hyps[h])
        .filter(|f| {
            f.matches
                .iter()
                .zip(views)
                .any(|(m, v)| m.is_some_and(|(b, _)| !v.truncated[b]))
        })
        .map(|f| f.radius.ln())
        .collect();
    if logs.len() < PRIOR_FRUITS {
        return None;
    }
    let n = logs.len() as f64;
    let mean = logs.iter().sum::<f64>() / n;
    let var = logs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    Some((mean, var.sqrt().max(0.05)))
}

/// The median over views of the radius implied by the box (nearest centre) holding `p`.
fn start_radius(views: &[FitView<'_>], p: &Vec3) -> Option<f64> {
    let mut r: Vec<f64> = views
        .iter()
        .filter_map(|v| {
            let q = v.m * p + v.t;
            if q.z <= 1e-6 {
                return None;
            }
            let (u, vv) = (v.k.fx * q.x / q.z + v.k.cx, v.k.fy * q.y / q.z + v.k.cy);
            let i = nearest_box_holding(v.boxes, u, vv)?;
            fit::implied_radius(v, p, i)
        })
        .collect();
    if r.is_empty() {
        return None;
    }
    r.sort_by(f64::total_cmp);
    Some(r[r.len() / 2])
}

/// Seeds from pairs of rays through box centres: for each pair of poorly explained boxes in
/// two views, the midpoint of the rays' closest approach, when they pass within the implied
/// fruit radius of each other, with the radius the two boxes imply there (the mean).
fn ray_crossings(
    views: &[FitView<'_>],
    unexplained: &[(usize, usize)],
) -> Vec<(Vec3, Option<f64>)> {
    // each box's ray: origin and unit direction, base frame
    let rays: Vec<(Vec3, Vec3)> = unexplained
        .iter()
        .map(|&(v, b)| {
            let (view, bb) = (&views[v], &views[v].boxes[b]);
            let (u, vv) = (0.5 * (bb[0] + bb[2]), 0.5 * (bb[1] + bb[3]));
            let d = Vec3::new(
                (u - view.k.cx) / view.k.fx,
                (vv - view.k.cy) / view.k.fy,
                1.0,
            );
            let mt = view.m.transpose();
            (-(mt * view.t), (mt * d).normalize())
        })
        .collect();
    let mut out: Vec<(f64, Vec3, f64)> = Vec::new();
    for (n, &(va, ba)) in unexplained.iter().enumerate() {
        let (oa, da) = rays[n];
        for (m, &(vb, bb)) in unexplained.iter().enumerate().skip(n + 1) {
            if vb == va {
                continue;
            }
            // closest points oa + s·da, ob + t·db of two unit-direction lines
            let (ob, db) = rays[m];
            let w = oa - ob;
            let (b, d, e) = (da.dot(&db), da.dot(&w), db.dot(&w));
            let den = 1.0 - b * b;
            if den < 1e-6 {
                continue;
            }
            let (s, t) = ((b * e - d) / den, (e - b * d) / den);
            if s <= 0.0 || t <= 0.0 {
                continue;
            }
            let (pa, pb) = (oa + da * s, ob + db * t);
            let mid = 0.5 * (pa + pb);
            let (Some(ra), Some(rb)) = (
                fit::implied_radius(&views[va], &mid, ba),
                fit::implied_radius(&views[vb], &mid, bb),
            ) else {
                continue;
            };
            let gap = (pa - pb).norm() / ra.min(rb);
            if gap <= 1.0 {
                out.push((gap, mid, 0.5 * (ra + rb)));
            }
        }
    }
    // the closest crossings first, a few per box
    out.sort_by(|a, b| a.0.total_cmp(&b.0));
    out.truncate(4 * unexplained.len());
    out.into_iter().map(|x| (x.1, Some(x.2))).collect()
}

/// Why a hypothesis is not a fruit.
#[derive(Debug, Clone)]
enum Rejection {
    TooFewViews {
        views: usize,
        need: usize,
    },
    ExplainedBy(Vec<usize>),
    /// dropped (or never taken) by the render-and-compare search
    Rendered,
}

impl Rejection {
    fn describe(&self, index_of: &[Option<usize>]) -> String {
        match self {
            Rejection::TooFewViews { views, need } => {
                format!("explains boxes in {views} view(s); a fruit needs {need}")
            }
            Rejection::ExplainedBy(hs) => {
                let mut names: Vec<usize> = hs.iter().filter_map(|&h| index_of[h]).collect();
                names.sort();
                names.dedup();
                let list = names
                    .iter()
                    .map(|i| format!("#{i}"))
                    .collect::<Vec<_>>()
                    .join(", ");
                format!("a ghost: every box it explains is explained by fruit(s) {list}")
            }
            Rejection::Rendered => {
                "the views explain their boxes better without it (render and compare)".to_string()
            }
        }
    }
}

struct Cover {
    chosen: Vec<usize>,
    /// per view and box, whether a chosen fruit fits it (within [`COVER_ERROR`])
    fitted: Vec<Vec<bool>>,
    /// per view and box, how well the chosen fruits explain it
    quality: Vec<Vec<f64>>,
    reason: Vec<Option<Rejection>>,
}

/// Moves from `open` to `chosen`, one at a time, the hypothesis of the highest score (then
/// the cheapest, then the first) while that score reaches `floor`; `state` is computed from
/// the chosen once per step and passed to `score`.
fn greedy<T>(
    hyps: &[SphereFit],
    open: &mut Vec<usize>,
    chosen: &mut Vec<usize>,
    floor: f64,
    state: &dyn Fn(&[usize]) -> T,
    score: impl Fn(usize, &T) -> f64,
) {
    loop {
        let st = state(chosen);
        let pick = open
            .iter()
            .map(|&h| (h, score(h, &st)))
            .filter(|(_, g)| *g >= floor)
            .max_by(|a, b| {
                a.1.total_cmp(&b.1)
                    .then(hyps[b.0].cost.total_cmp(&hyps[a.0].cost))
                    .then(b.0.cmp(&a.0))
            });
        let Some((h, _)) = pick else { break };
        open.retain(|&x| x != h);
        chosen.push(h);
    }
}

/// Smallest gain in explained quality for a hypothesis to become a fruit: about two boxes
/// explained well, or several explained fairly.
pub const MIN_GAIN: f64 = 1.0;

/// A chosen fruit fits a box when the box's mean squared edge residual is at most this (σ²).
pub const COVER_ERROR: f64 = 6.0;

/// The greedy cover of the boxes by hypotheses, then the removal of redundant fruits.
///
/// Each box counts as explained by the nearest chosen fruit (in that view) that explains
/// it, with that fruit's quality ([`SphereFit::quality`], 1 for a perfect fit): of two fruits
/// on one line of sight the one in front is the one seen. Repeatedly the hypothesis that
/// raises the total quality of the boxes most is chosen, while it raises it by at least
/// [`MIN_GAIN`]. Then every box must come from some fruit: while a hypothesis fits (within
/// [`COVER_ERROR`]) boxes in `min_views` views that no chosen fruit fits, the one fitting
/// most such boxes (then the cheapest) is chosen, however little of it those boxes show.
/// Last, last chosen first, a fruit whose removal would lower the total by less than half of
/// [`MIN_GAIN`] and leave fewer than `min_views` of its boxes unfitted is dropped: the views
/// explain its boxes as well without it.
fn select(hyps: &[SphereFit], views: &[FitView<'_>], min_views: usize) -> Cover {
    let mut reason: Vec<Option<Rejection>> = vec![None; hyps.len()];
    let mut open: Vec<usize> = Vec::new();
    for (h, f) in hyps.iter().enumerate() {
        if f.views() < min_views {
            reason[h] = Some(Rejection::TooFewViews {
                views: f.views(),
                need: min_views,
            });
        } else {
            open.push(h);
        }
    }
    // each hypothesis' depth in each view, once: the cover compares them at every step
    let depths: Vec<Vec<f64>> = hyps
        .iter()
        .map(|f| views.iter().map(|v| v.depth(&f.centre)).collect())
        .collect();
    let depth = |h: usize, v: usize| depths[h][v];
    // best quality per box among the chosen, and who gives it
    let explain = |chosen: &[usize]| {
        let mut best: Vec<Vec<(f64, Option<usize>)>> = views
            .iter()
            .map(|v| vec![(0.0, None); v.boxes.len()])
            .collect();
        for &h in chosen {
            for (v, m) in hyps[h].matches.iter().enumerate() {
                if let Some((b, _)) = m {
                    let q = hyps[h].quality(v);
                    let wins = match best[v][*b].1 {
                        None => true,
                        Some(g) => depth(h, v) < depth(g, v),
                    };
                    if wins {
                        best[v][*b] = (q, Some(h));
                    }
                }
            }
        }
        best
    };
    let gain_of = |h: usize, best: &[Vec<(f64, Option<usize>)>]| {
        hyps[h]
            .matches
            .iter()
            .enumerate()
            .filter_map(|(v, m)| {
                m.map(|(b, _)| match best[v][b].1 {
                    Some(g) if depth(g, v) <= depth(h, v) => 0.0,
                    Some(_) => hyps[h].quality(v) - best[v][b].0,
                    None => hyps[h].quality(v),
                })
            })
            .sum::<f64>()
    };
    // the fruits that explain best the boxes `h` explains
    let explainers = |h: usize, best: &[Vec<(f64, Option<usize>)>]| -> Vec<usize> {
        hyps[h]
            .matches
            .iter()
            .enumerate()
            .filter_map(|(v, m)| m.and_then(|(b, _)| best[v][b].1))
            .collect()
    };
    let mut chosen = Vec::new();
    greedy(
        hyps,
        &mut open,
        &mut chosen,
        MIN_GAIN,
        &explain,
        |h, best| gain_of(h, best),
    );
    // every box must come from some fruit: a hypothesis that fits boxes no chosen fruit
    // fits, in `min_views` views, is a fruit however little of it those boxes show
    let fitted = |chosen: &[usize]| {
        let mut f: Vec<Vec<bool>> = views.iter().map(|v| vec![false; v.boxes.len()]).collect();
        for &h in chosen {
            for (v, m) in hyps[h].matches.iter().enumerate() {
                if let Some((b, _)) = m
                    && hyps[h].errors[v] <= COVER_ERROR
                {
                    f[v][*b] = true;
                }
            }
        }
        f
    };
    let newly = |h: usize, f: &[Vec<bool>]| {
        hyps[h]
            .matches
            .iter()
            .enumerate()
            .filter(|&(v, m)| m.is_some_and(|(b, _)| !f[v][b] && hyps[h].errors[v] <= COVER_ERROR))
            .count()
    };
    greedy(
        hyps,
        &mut open,
        &mut chosen,
        min_views as f64,
        &fitted,
        |h, f| newly(h, f) as f64,
    );
    let mut best = explain(&chosen);
    let total =
        |best: &[Vec<(f64, Option<usize>)>]| best.iter().flatten().map(|x| x.0).sum::<f64>();
    let mut i = chosen.len();
    while i > 0 {
        i -= 1;
        let h = chosen[i];
        let without: Vec<usize> = chosen.iter().copied().filter(|&x| x != h).collect();
        let after = explain(&without);
        if total(&best) - total(&after) < 0.5 * MIN_GAIN && newly(h, &fitted(&without)) < min_views
        {
            reason[h] = Some(Rejection::ExplainedBy(explainers(h, &after)));
            chosen.remove(i);
            best = after;
        }
    }
    for &h in &open {
        reason[h] = Some(Rejection::ExplainedBy(explainers(h, &best)));
    }
    let quality = best
        .iter()
        .map(|v| v.iter().map(|x| x.0).collect())
        .collect();
    Cover {
        fitted: fitted(&chosen),
        chosen,
        quality,
        reason,
    }
}

/// Marks the blobs that hold a fruit (a cell within its radius) and returns their cells.
fn mark_blobs(
    grid: &super::histogram::Grid,
    blob_cells: &[Vec<usize>],
    blobs: &mut [Blob],
    objects: &[(usize, Object)],
) -> Vec<usize> {
    let mut cells = Vec::new();
    for (b, bc) in blob_cells.iter().enumerate() {
        let near = bc.iter().any(|&c| {
            let p = grid.cell_centre(c);
            objects
                .iter()
                .any(|(_, o)| (p - o.position).norm() <= o.radius.max(grid.resolution))
        });
        if near {
            blobs[b].kept = true;
            cells.extend_from_slice(bc);
        }
    }
    cells
}

/// The thesis' centres for the chosen fruits: k-means over the cells of the blobs that hold
/// a fruit, seeded at the fruits, then eq. 4.10 or the k-means centre.
fn thesis_centres(
    grid: &super::histogram::Grid,
    prob: &[f32],
    cells: &[usize],
    objects: &mut [(usize, Object)],
    centre: Centre,
) {
    if cells.is_empty() {
        return;
    }
    let points: Vec<Vec3> = cells.iter().map(|&c| grid.cell_centre(c)).collect();
    let mut seeds: Vec<Vec3> = objects.iter().map(|(_, o)| o.position).collect();
    let assign = kmeans(&points, &mut seeds, 100);
    for (j, members) in members_of(&assign, seeds.len()).iter().enumerate() {
        let Some(c) = weigh(&points, cells, prob, members, grid.resolution) else {
            continue;
        };
        let o = &mut objects[j].1;
        o.position = match centre {
            Centre::Geometric => seeds[j],
            _ => c.centre,
        };
        o.spread = c.spread;
        o.cells = members.len();
    }
}

/// The members of each of `k` clusters.
fn members_of(assign: &[usize], k: usize) -> Vec<Vec<usize>> {
    let mut members = vec![Vec::new(); k];
    for (i, &a) in assign.iter().enumerate() {
        members[a].push(i);
    }
    members
}

/// A cluster of cells weighed by their probabilities.
struct Weighed {
    /// The weighted centre (eq. 4.10, weights divided by their sum).
    centre: Vec3,
    /// The weighted spatial covariance plus the cell's r²/12.
    spread: Mat3,
    /// The largest probability.
    peak: f64,
}

/// Weighs the cluster `members` (indices into `points` and `cells`); `None` when its
/// probabilities sum to zero.
fn weigh(
    points: &[Vec3],
    cells: &[usize],
    prob: &[f32],
    members: &[usize],
    resolution: f64,
) -> Option<Weighed> {
    let w: Vec<f64> = members.iter().map(|&i| prob[cells[i]] as f64).collect();
    let wsum: f64 = w.iter().sum();
    if members.is_empty() || wsum <= 0.0 {
        return None;
    }
    let centre = members
        .iter()
        .zip(&w)
        .fold(Vec3::zeros(), |acc, (&i, &wi)| acc + points[i] * wi)
        / wsum;
    let mut spread = Mat3::identity() * (resolution * resolution / 12.0);
    for (&i, &wi) in members.iter().zip(&w) {
        let d = points[i] - centre;
        spread += d * d.transpose() * (wi / wsum);
    }
    Some(Weighed {
        centre,
        spread,
        peak: w.iter().copied().fold(0.0, f64::max),
    })
}

/// The thesis' plain k-means (ghosts kept): every blob, as many clusters as fruits, seeded
/// at the farthest points.
fn thesis_kmeans(
    grid: &super::histogram::Grid,
    prob: &[f32],
    views: &[ViewRef<'_>],
    opts: &ExtractOptions,
    mut blobs: Vec<Blob>,
    blob_cells: &[Vec<usize>],
) -> Extraction {
    let k_target = opts
        .objects
        .unwrap_or_else(|| views.iter().map(|v| v.boxes.len()).max().unwrap_or(0));
    for b in &mut blobs {
        b.kept = true;
    }
    let cells: Vec<usize> = blob_cells.iter().flatten().copied().collect();
    if cells.is_empty() || k_target == 0 {
        return Extraction {
            objects: vec![],
            blobs,
            hypotheses: vec![],
            stages: vec![],
        };
    }
    let points: Vec<Vec3> = cells.iter().map(|&c| grid.cell_centre(c)).collect();
    let mut seeds: Vec<Vec3> = blobs.iter().take(1).map(|b| b.centre).collect();
    while seeds.len() < k_target.min(points.len()) {
        let far = points
            .iter()
            .enumerate()
            .map(|(i, p)| {
                (
                    i,
                    seeds
                        .iter()
                        .map(|s| (p - s).norm_squared())
                        .fold(f64::INFINITY, f64::min),
                )
            })
            .fold((0, -1.0), |best, x| if x.1 > best.1 { x } else { best });
        seeds.push(points[far.0]);
    }
    let assign = kmeans(&points, &mut seeds, 100);
    let cell = Mat3::identity() * (grid.resolution * grid.resolution / 12.0);
    let mut objects = Vec::new();
    for (j, members) in members_of(&assign, seeds.len()).iter().enumerate() {
        let Some(c) = weigh(&points, &cells, prob, members, grid.resolution) else {
            continue;
        };
        let position = match opts.centre {
            Centre::Geometric => seeds[j],
            _ => c.centre,
        };
        let cov =
            triangulation_cov(&position, views, opts.box_noise).map_or(c.spread, |t| t + cell);
        objects.push(Object {
            position,
            confidence: c.peak,
            covariance: cov,
            spread: c.spread,
            cells: members.len(),
            radius: 0.0,
        });
    }
    objects.sort_by(|a, b| cmp_position(&a.position, &b.position));
    Extraction {
        objects,
        blobs,
        hypotheses: vec![],
        stages: vec![],
    }
}

/// The box holding pixel (u, v) whose centre is nearest to it, if any holds it.
fn nearest_box_holding(boxes: &[BBox], u: f64, v: f64) -> Option<usize> {
    let d = |b: &BBox| (u - 0.5 * (b[0] + b[2])).powi(2) + (v - 0.5 * (b[1] + b[3])).powi(2);
    boxes
        .iter()
        .enumerate()
        .filter(|(_, b)| u >= b[0] && u <= b[2] && v >= b[1] && v <= b[3])
        .min_by(|a, b| d(a.1).total_cmp(&d(b.1)))
        .map(|x| x.0)
}

/// Per view, the box a point falls in (the one whose centre is nearest, if several hold it).
pub fn owners(p: &Vec3, views: &[ViewRef<'_>]) -> Vec<Option<usize>> {
    views
        .iter()
        .map(|v| {
            let (u, vv) = super::camera::project(v.intrinsics, v.pose, p)?;
            nearest_box_holding(v.boxes, u, vv)
        })
        .collect()
}

/// The covariance of a point triangulated from the centres of the boxes that hold it:
/// (Σ_v J_vᵀ J_v / σ_v²)⁻¹ with J_v the 2×3 Jacobian of view v's projection at `p` and
/// σ_v = `box_noise` × the box size (at least half a pixel). `None` with fewer than two views
/// or a degenerate geometry. This is what the position of a fruit is uncertain by; the
/// ensemble weighs the histogram filter with it.
pub fn triangulation_cov(p: &Vec3, views: &[ViewRef<'_>], box_noise: f64) -> Option<Mat3> {
    triangulation_cov_from(p, views, &owners(p, views), box_noise)
}

/// [`triangulation_cov`] with the box of each view given (`owners[v]`).
pub fn triangulation_cov_from(
    p: &Vec3,
    views: &[ViewRef<'_>],
    owners: &[Option<usize>],
    box_noise: f64,
) -> Option<Mat3> {
    let mut info = Mat3::zeros();
    let mut used = 0;
    for (v, o) in views.iter().zip(owners) {
        let Some(o) = o else { continue };
        let b = v.boxes[*o];
        let Some((j, _)) = super::camera::projection_jacobian(v.intrinsics, v.pose, p) else {
            continue;
        };
        let size = 0.5 * ((b[2] - b[0]) + (b[3] - b[1]));
        let sigma = (box_noise * size).max(0.5);
        info += j.transpose() * j / (sigma * sigma);
        used += 1;
    }
    if used < 2 {
        return None;
    }
    info.try_inverse()
        .filter(|c| c.iter().all(|v| v.is_finite()))
}

/// Lloyd's k-means from the given centres; returns each point's cluster. Ties go to the
/// lower cluster index, so the result is deterministic.
pub fn kmeans(points: &[Vec3], centres: &mut [Vec3], max_iter: usize) -> Vec<usize> {
    let mut assign = vec![usize::MAX; points.len()];
    for _ in 0..max_iter {
        let mut changed = false;
        for (i, p) in points.iter().enumerate() {
            let mut best = (0, f64::INFINITY);
            for (j, c) in centres.iter().enumerate() {
                let d = (p - c).norm_squared();
                if d < best.1 {
                    best = (j, d);
                }
            }
            if assign[i] != best.0 {
                assign[i] = best.0;
                changed = true;
            }
        }
        let mut sums = vec![(Vec3::zeros(), 0usize); centres.len()];
        for (i, p) in points.iter().enumerate() {
            sums[assign[i]].0 += p;
            sums[assign[i]].1 += 1;
        }
        for (c, (s, n)) in centres.iter_mut().zip(sums) {
            if n > 0 {
                *c = s / n as f64;
            }
        }
        if !changed {
            break;
        }
    }
    assign
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kmeans_separates_two_clouds() {
        let mut pts = Vec::new();
        for i in 0..10 {
            pts.push(Vec3::new(i as f64 * 0.01, 0.0, 0.0));
            pts.push(Vec3::new(1.0 + i as f64 * 0.01, 0.0, 0.0));
        }
        let mut c = [pts[0], pts[2]];
        let a = kmeans(&pts, &mut c, 50);
        assert!(
            (c[0].x - 0.045).abs() < 1e-12 && (c[1].x - 1.045).abs() < 1e-12,
            "{c:?}"
        );
        assert!(a.iter().step_by(2).all(|&x| x == 0));
    }
}
