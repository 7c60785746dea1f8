//! Fitting a sphere to the boxes it explains: the hypothesis test behind ghost handling.
//!
//! A fruit hypothesis is a sphere (centre c, radius r). In each view it predicts the exact
//! box of its silhouette ([`super::scene::sphere_box_unclipped`]). It *explains* an observed
//! box when the two agree: intersection over union at least [`FitOptions::min_score`] for a
//! whole box; for a truncated box (marked so in the observation file, or cut by the image
//! border) the fraction of the observed box inside the predicted one, because a truncated
//! box shows only part of the fruit.
//!
//! [`fit`] alternates matching (each view's best-agreeing box) with a Levenberg–Marquardt
//! fit of (c, r) to the matched boxes' edges, each edge's residual in units of its noise σ
//! (a fraction of the box size, at least half a pixel). An edge the fruit may extend beyond —
//! at the image border, or on the side of a truncated box where another detection meets it —
//! is a one-sided bound: the predicted silhouette must reach at least that far. When a
//! truncated box meets no other box (a leaf hid the rest), all four edges are bounds. This is
//! how a truncated box constrains only the visible side of a fruit.

use super::camera::Intrinsics;
use super::histogram::BBox;
use super::objects::ViewRef;
use super::{Mat3, Vec3};
use nalgebra::{Matrix4, Vector4};

/// Options of [`fit`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitOptions {
    /// Smallest agreement for a box to be explained.
    pub min_score: f64,
    /// σ of a box edge as a fraction of the box size (at least half a pixel).
    pub box_noise: f64,
    /// Plausible fruit radii, metres: a broad prior, not a size class.
    pub radius_range: (f64, f64),
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            min_score: 0.5,
            box_noise: 0.05,
            radius_range: (0.003, 0.2),
        }
    }
}

/// A view prepared for fitting: its camera as a matrix, and per box which edges are bounds.
#[derive(Debug, Clone)]
pub struct FitView<'a> {
    /// Intrinsics.
    pub k: &'a Intrinsics,
    /// World-to-optical rotation.
    pub m: Mat3,
    /// World-to-optical translation.
    pub t: Vec3,
    /// Boxes.
    pub boxes: &'a [BBox],
    /// Per box: truncated (flag or image border).
    pub truncated: Vec<bool>,
    /// Per box and edge (u_min, v_min, u_max, v_max): the edge is only a bound.
    pub open: Vec<[bool; 4]>,
    /// Per box, how far the silhouette may reach: the box itself on exact edges; on an open
    /// edge, the far side of the detections that meet it (what can hide the rest), or
    /// without limit at the image border or when nothing detected meets the box (a leaf).
    pub allowed: Vec<BBox>,
}

impl<'a> FitView<'a> {
    /// Prepares a view.
    pub fn new(v: &ViewRef<'a>) -> Self {
        let (m, t) = v.pose.world_to_optical();
        let k = v.intrinsics;
        let (w, h) = (k.width as f64, k.height as f64);
        let n = v.boxes.len();
        let mut truncated = vec![false; n];
        let mut open = vec![[false; 4]; n];
        let mut allowed: Vec<BBox> = v.boxes.to_vec();
        const FAR: f64 = 1e9;
        for (i, b) in v.boxes.iter().enumerate() {
            let border = [b[0] <= 0.5, b[1] <= 0.5, b[2] >= w - 0.5, b[3] >= h - 0.5];
            let flagged = v.truncated.get(i).copied().unwrap_or(false);
            let mut o = border;
            let a = &mut allowed[i];
            for s in 0..4 {
                if border[s] {
                    a[s] = if s < 2 { -FAR } else { FAR };
                }
            }
            if flagged {
                // the sides where another detection meets this one, and how far it reaches
                let strips = [
                    [b[0] - 3.0, b[1], b[0] + 1.0, b[3]],
                    [b[0], b[1] - 3.0, b[2], b[1] + 1.0],
                    [b[2] - 1.0, b[1], b[2] + 3.0, b[3]],
                    [b[0], b[3] - 1.0, b[2], b[3] + 3.0],
                ];
                let mut any = false;
                for (s, strip) in strips.iter().enumerate() {
                    for (j, other) in v.boxes.iter().enumerate() {
                        if j == i || intersection(strip, other) <= 0.0 {
                            continue;
                        }
                        o[s] = true;
                        any = true;
                        if !border[s] {
                            a[s] = if s < 2 {
                                a[s].min(other[s])
                            } else {
                                a[s].max(other[s])
                            };
                        }
                    }
                }
                if !any {
                    o = [true; 4];
                    *a = [-FAR, -FAR, FAR, FAR];
                }
            }
            truncated[i] = flagged || border.iter().any(|&x| x);
            open[i] = o;
        }
        FitView {
            k,
            m,
            t,
            boxes: v.boxes,
            truncated,
            open,
            allowed,
        }
    }

    /// The exact box of sphere (c, r), unclipped; `None` behind the camera.
    pub fn predict(&self, c: &Vec3, r: f64) -> Option<BBox> {
        let q = self.m * c + self.t;
        let (x, y, z) = (q.x, q.y, q.z);
        if z <= r * 1.000001 || r <= 0.0 {
            return None;
        }
        let den = z * z - r * r;
        let root = |a: f64| {
            let disc = (r * r * (a * a + den)).sqrt();
            ((a * z - disc) / den, (a * z + disc) / den)
        };
        let (u0, u1) = root(x);
        let (v0, v1) = root(y);
        let k = self.k;
        Some([
            k.fx * u0 + k.cx,
            k.fy * v0 + k.cy,
            k.fx * u1 + k.cx,
            k.fy * v1 + k.cy,
        ])
    }

    /// The predicted box clipped to the image.
    pub fn predict_clipped(&self, c: &Vec3, r: f64) -> Option<BBox> {
        self.predict(c, r)
            .and_then(|b| super::scene::clip_to_image(self.k, &b))
    }

    /// How well predicted (clipped) box `p` explains box `i`.
    pub fn score(&self, p: &BBox, i: usize) -> f64 {
        let o = &self.boxes[i];
        let inter = intersection(p, o);
        if inter <= 0.0 {
            return 0.0;
        }
        if self.truncated[i] {
            // the observed part inside the prediction, times the prediction inside what may
            // hide the rest
            let a = &self.allowed[i];
            let inside = intersection(p, a) / area(p).max(1e-12);
            inter / area(o) * inside
        } else {
            inter / (area(p) + area(o) - inter)
        }
    }

    /// The box that best explains a predicted box, with its score, if any reaches `min`.
    pub fn best_match(&self, p: &BBox, min: f64) -> Option<(usize, f64)> {
        let mut best: Option<(usize, f64)> = None;
        for i in 0..self.boxes.len() {
            let s = self.score(p, i);
            if s >= min && best.is_none_or(|(_, bs)| s > bs) {
                best = Some((i, s));
            }
        }
        best
    }
}

fn area(b: &BBox) -> f64 {
    (b[2] - b[0]).max(0.0) * (b[3] - b[1]).max(0.0)
}

/// Area of the intersection of two boxes.
pub fn intersection(a: &BBox, b: &BBox) -> f64 {
    let w = a[2].min(b[2]) - a[0].max(b[0]);
    let h = a[3].min(b[3]) - a[1].max(b[1]);
    if w > 0.0 && h > 0.0 { w * h } else { 0.0 }
}

/// A fitted sphere and the boxes it explains.
#[derive(Debug, Clone, PartialEq)]
pub struct SphereFit {
    /// Centre.
    pub centre: Vec3,
    /// Radius.
    pub radius: f64,
    /// Per view, the box it explains and how well.
    pub matches: Vec<Option<(usize, f64)>>,
    /// Sum of squared edge residuals (in σ) over the matched boxes, per matched box.
    pub cost: f64,
    /// Per view, the mean squared edge residual (σ²) of the box it explains (∞ for none).
    pub errors: Vec<f64>,
    /// Per view, the share of the predicted silhouette's box the explained box covers: 1
    /// for a whole box, less for a truncated one.
    pub partial: Vec<f64>,
}

impl SphereFit {
    /// Views in which it explains a box.
    pub fn views(&self) -> usize {
        self.matches.iter().filter(|m| m.is_some()).count()
    }
}

/// The implied radius of a fruit at `p` whose box in view `v` is box `i`.
pub fn implied_radius(v: &FitView<'_>, p: &Vec3, i: usize) -> Option<f64> {
    let q = v.m * p + v.t;
    let b = v.boxes[i];
    (q.z > 1e-6).then(|| 0.25 * q.z * ((b[2] - b[0]) / v.k.fx + (b[3] - b[1]) / v.k.fy))
}

/// Fits a sphere starting from centre `c0` and radius `r0`; `None` when it explains boxes
/// in fewer than two views or leaves the plausible radii.
pub fn fit(views: &[FitView<'_>], c0: Vec3, r0: f64, opts: &FitOptions) -> Option<SphereFit> {
    let (rmin, rmax) = opts.radius_range;
    let mut theta = Vector4::new(c0.x, c0.y, c0.z, r0.clamp(rmin, rmax));
    let mut matches = vec![None; views.len()];
    let mut excluded = vec![false; views.len()];
    let mut res = Vec::new();
    for round in 0..4 {
        let min = if round == 0 {
            0.5 * opts.min_score
        } else {
            opts.min_score
        };
        let new = match_views(views, &excluded, &theta, min);
        let same = new
            .iter()
            .zip(&matches)
            .all(|(a, b)| a.map(|x| x.0) == b.map(|x: (usize, f64)| x.0));
        matches = new;
        if round > 0 && same {
            break;
        }
        if matches.iter().filter(|m| m.is_some()).count() < 2 {
            return None;
        }
        theta = refine(views, &matches, theta, opts, &mut res);
        // a box the sphere cannot fit (another fruit's, matched by mistake) is dropped and
        // the rest refitted, worst first, while three views remain
        loop {
            let worst = (0..views.len())
                .filter_map(|v| {
                    matches[v].map(|(i, _)| (v, view_error(&views[v], i, &theta, opts, &mut res)))
                })
                .max_by(|a, b| a.1.total_cmp(&b.1));
            let n = matches.iter().filter(|m| m.is_some()).count();
            match worst {
                Some((v, e)) if e > OUTLIER && n > 3 => {
                    matches[v] = None;
                    excluded[v] = true;
                    theta = refine(views, &matches, theta, opts, &mut res);
                }
                _ => break,
            }
        }
    }
    let c = Vec3::new(theta[0], theta[1], theta[2]);
    // the final verdict uses the final sphere
    let matches = match_views(views, &excluded, &theta, opts.min_score);
    let n = matches.iter().filter(|m| m.is_some()).count();
    if n < 2 || !(rmin..=rmax).contains(&theta[3]) || theta.iter().any(|x| !x.is_finite()) {
        return None;
    }
    let errors: Vec<f64> = views
        .iter()
        .zip(&matches)
        .map(|(v, m)| match m {
            Some((i, _)) => view_error(v, *i, &theta, opts, &mut res),
            None => f64::INFINITY,
        })
        .collect();
    let cost = errors.iter().filter(|e| e.is_finite()).sum::<f64>() * 4.0 / n as f64;
    let partial = views
        .iter()
        .zip(&matches)
        .map(|(v, m)| match m {
            Some((i, _)) if v.truncated[*i] => v.predict_clipped(&c, theta[3]).map_or(0.0, |p| {
                (intersection(&p, &v.boxes[*i]) / area(&p).max(1e-12)).min(1.0)
            }),
            _ => 1.0,
        })
        .collect();
    Some(SphereFit {
        centre: c,
        radius: theta[3],
        matches,
        cost,
        errors,
        partial,
    })
}

impl SphereFit {
    /// How well it explains its box in view `v`, in [0, 1]: exp(−e/2) of the box's mean
    /// squared edge residual e (σ²), times the share of the predicted silhouette the box
    /// covers (a truncated box is evidence for the part it shows); 0 where it explains none.
    pub fn quality(&self, v: usize) -> f64 {
        (-0.5 * self.errors[v]).exp() * self.partial[v]
    }
}

/// Per view (but the excluded), the box that sphere `theta` explains best, if one reaches
/// `min`.
fn match_views(
    views: &[FitView<'_>],
    excluded: &[bool],
    theta: &Vector4<f64>,
    min: f64,
) -> Vec<Option<(usize, f64)>> {
    let c = Vec3::new(theta[0], theta[1], theta[2]);
    views
        .iter()
        .zip(excluded)
        .map(|(v, &x)| {
            if x {
                return None;
            }
            v.predict_clipped(&c, theta[3])
                .and_then(|p| v.best_match(&p, min))
        })
        .collect()
}

/// A matched box whose mean squared edge residual exceeds this (σ²) is an outlier.
const OUTLIER: f64 = 4.0;

/// Mean squared edge residual (σ²) of box `i` of view `v` under sphere `theta`.
fn view_error(
    v: &FitView<'_>,
    i: usize,
    theta: &Vector4<f64>,
    opts: &FitOptions,
    buf: &mut Vec<f64>,
) -> f64 {
    residuals(std::slice::from_ref(v), &[Some((i, 1.0))], theta, opts, buf);
    buf[..4].iter().map(|r| r * r).sum::<f64>() / 4.0
}

fn residuals(
    views: &[FitView<'_>],
    matches: &[Option<(usize, f64)>],
    theta: &Vector4<f64>,
    opts: &FitOptions,
    out: &mut Vec<f64>,
) {
    out.clear();
    let c = Vec3::new(theta[0], theta[1], theta[2]);
    let r = theta[3];
    for (v, m) in views.iter().zip(matches) {
        let Some((i, _)) = m else { continue };
        let o = v.boxes[*i];
        let sigma = (opts.box_noise * 0.5 * ((o[2] - o[0]) + (o[3] - o[1]))).max(1.0);
        let a = v.allowed[*i];
        match v.predict(&c, r) {
            None => out.extend([1e3; 4]),
            Some(p) => {
                for s in 0..4 {
                    let d = if !v.open[*i][s] {
                        p[s] - o[s]
                    } else if s < 2 {
                        // allowed[s] ≤ p ≤ observed
                        (p[s] - o[s]).max(0.0) - (a[s] - p[s]).max(0.0)
                    } else {
                        (p[s] - o[s]).min(0.0) + (p[s] - a[s]).max(0.0)
                    };
                    out.push(d / sigma);
                }
            }
        }
    }
    // keep the radius inside the plausible range
    let (lo, hi) = opts.radius_range;
    out.push(if r < lo {
        (lo - r) * 1e3
    } else if r > hi {
        (r - hi) * 1e3
    } else {
        0.0
    });
}

/// Levenberg–Marquardt on the edge residuals with a central-difference Jacobian.
fn refine(
    views: &[FitView<'_>],
    matches: &[Option<(usize, f64)>],
    mut theta: Vector4<f64>,
    opts: &FitOptions,
    res: &mut Vec<f64>,
) -> Vector4<f64> {
    let cost = |th: &Vector4<f64>, buf: &mut Vec<f64>| {
        residuals(views, matches, th, opts, buf);
        buf.iter().map(|x| x * x).sum::<f64>()
    };
    let mut cur = cost(&theta, res);
    let mut lambda = 1e-3;
    let (mut plus, mut minus) = (Vec::new(), Vec::new());
    let mut jac: Vec<[f64; 4]> = Vec::new();
    for _ in 0..30 {
        residuals(views, matches, &theta, opts, res);
        let n = res.len();
        jac.clear();
        jac.resize(n, [0.0; 4]);
        for a in 0..4 {
            let h = 1e-6 * theta[a].abs().max(0.01);
            let mut tp = theta;
            tp[a] += h;
            let mut tm = theta;
            tm[a] -= h;
            residuals(views, matches, &tp, opts, &mut plus);
            residuals(views, matches, &tm, opts, &mut minus);
            for i in 0..n {
                jac[i][a] = (plus[i] - minus[i]) / (2.0 * h);
            }
        }
        let mut jtj = Matrix4::zeros();
        let mut jtr = Vector4::zeros();
        for i in 0..n {
            let row = Vector4::from(jac[i]);
            jtj += row * row.transpose();
            jtr += row * res[i];
        }
        let mut improved = false;
        for _ in 0..8 {
            let mut a = jtj;
            for d in 0..4 {
                a[(d, d)] += lambda * jtj[(d, d)].max(1e-9);
            }
            let Some(step) = a.lu().solve(&(-jtr)) else {
                lambda *= 10.0;
                continue;
            };
            let cand = theta + step;
            let c = cost(&cand, &mut plus);
            if c.is_finite() && c < cur {
                let small = step.norm() < 1e-9 * (1.0 + theta.norm());
                theta = cand;
                cur = c;
                lambda = (lambda / 3.0).max(1e-9);
                improved = !small;
                break;
            }
            lambda *= 4.0;
        }
        if !improved || cur < 1e-18 {
            break;
        }
    }
    theta
}
