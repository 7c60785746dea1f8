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
//! how a truncated box constrains only the visible side of a fruit. The other edges of a
//! truncated box look exact, but an undetected occluder (a leaf) may have cut them as well:
//! they are *soft* ([`FitView::soft`]), the silhouette must reach them and may reach beyond
//! them at a reduced cost ([`SOFT_BEYOND`], in units of [`SOFT_SCALE`] of the box); likewise
//! the edges of a box cut by the image border and flagged truncated, when no detection meets
//! it (in units of σ there). Where a detected
//! neighbour bounds an open edge, the edge also pulls weakly ([`OPEN_PULL`]) towards the
//! observed one: of the spheres the bounds allow, the one whose silhouette reaches least
//! beyond what was seen, which keeps small half-hidden fruits small. A matched box the fit
//! cannot explain is dropped by leave-one-out (the view whose removal leaves the best fit),
//! not by its residual under a fit it has dragged.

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
    /// The scene's size distribution, when known: mean and standard deviation of ln r. It
    /// enters the fit as one residual (ln r − mean) / sd, so it decides the radius only where
    /// the boxes leave it free (a fruit seen only truncated) and barely moves a fruit whose
    /// whole boxes fix its size.
    pub radius_prior: Option<(f64, f64)>,
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            min_score: 0.5,
            box_noise: 0.05,
            radius_range: (0.003, 0.2),
            radius_prior: None,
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
    /// Per box and edge: another detection meets the edge of this truncated box (the fruit
    /// behind which it is hidden, or the one it hides).
    pub met: Vec<[bool; 4]>,
    /// Per box and edge: an edge of a truncated box that no detection meets. It looks exact,
    /// but something undetected (a leaf) may have cut it too, so the silhouette may reach
    /// beyond it at a reduced cost ([`SOFT_BEYOND`]); it must still reach it.
    pub soft: Vec<[bool; 4]>,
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
        let mut soft = vec![[false; 4]; n];
        let mut met = vec![[false; 4]; n];
        let mut allowed: Vec<BBox> = v.boxes.to_vec();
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
                        met[i][s] = true;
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
                if !any && !border.iter().any(|&x| x) {
                    o = [true; 4];
                    *a = [-FAR, -FAR, FAR, FAR];
                } else {
                    soft[i] = std::array::from_fn(|s| !o[s]);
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
            met,
            soft,
        }
    }

    /// Depth of point `c` along the view's optical axis: of two fruits on one line of sight,
    /// the nearer one is seen.
    pub fn depth(&self, c: &Vec3) -> f64 {
        (self.m * c + self.t).z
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

    /// [`FitView::predict`] and the derivatives of its four edges with respect to
    /// (c_x, c_y, c_z, r).
    pub fn predict_jac(&self, c: &Vec3, r: f64) -> Option<(BBox, [[f64; 4]; 4])> {
        let q = self.m * c + self.t;
        let z = q.z;
        if z <= r * 1.000001 || r <= 0.0 {
            return None;
        }
        let den = z * z - r * r;
        let mut b = [0.0; 4];
        let mut jac = [[0.0; 4]; 4];
        // image axis 0 from optical x, axis 1 from optical y
        for (axis, a) in [q.x, q.y].into_iter().enumerate() {
            let (f, cc) = if axis == 0 {
                (self.k.fx, self.k.cx)
            } else {
                (self.k.fy, self.k.cy)
            };
            let root = (a * a + den).sqrt();
            let d = r * root;
            // derivatives of d and den with respect to (a, z, r)
            let dd = [r * a / root, r * z / root, root - r * r / root];
            let dden = [0.0, 2.0 * z, -2.0 * r];
            for (side, sign) in [(axis, -1.0), (axis + 2, 1.0)] {
                let n = a * z + sign * d;
                let dn = [z + sign * dd[0], a + sign * dd[1], sign * dd[2]];
                b[side] = f * n / den + cc;
                // ∂(n/den)/∂(a, z, r), then the chain to the centre through the rotation
                let g: [f64; 3] =
                    std::array::from_fn(|k| f * (dn[k] * den - n * dden[k]) / (den * den));
                let row_a = self.m.row(axis);
                let row_z = self.m.row(2);
                for k in 0..3 {
                    jac[side][k] = g[0] * row_a[k] + g[1] * row_z[k];
                }
                jac[side][3] = g[2];
            }
        }
        Some((b, jac))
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
            let mut a = self.allowed[i];
            for s in 0..4 {
                if self.soft[i][s] {
                    a[s] = if s < 2 { -FAR } else { FAR };
                }
            }
            let inside = intersection(p, &a) / area(p).max(1e-12);
            inter / area(o) * inside
        } else {
            inter / (area(p) + area(o) - inter)
        }
    }

    /// The box that best explains a predicted box, with its score, if any reaches `min`;
    /// only the boxes `among` marks when given.
    pub fn best_match(&self, p: &BBox, min: f64, among: Option<&[bool]>) -> Option<(usize, f64)> {
        let mut best: Option<(usize, f64)> = None;
        for i in 0..self.boxes.len() {
            if among.is_some_and(|a| !a[i]) {
                continue;
            }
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

/// The spheres box `i` fixes up to their depth, when it has at least three exact edges: in
/// the view's optical frame the centre is z·(x, y, 1) and the radius z·k for every depth z.
/// Each exact edge is a plane through the camera tangent to the sphere (n·q = r), linear in
/// (x, y, k) once z = 1; three edges determine them, four are solved by least squares.
fn box_family(v: &FitView<'_>, i: usize) -> Option<(f64, f64, f64)> {
    let b = v.boxes[i];
    let k = v.k;
    let open = v.open[i];
    if open.iter().filter(|&&o| o).count() > 1 {
        return None;
    }
    // per exact edge s, with a = the edge's normalised image coordinate on its axis and
    // σ = +1 on the near sides (u_min, v_min), −1 on the far ones: σ(coordinate − a)/√(1 + a²)
    // = k, the row (σ/√(1 + a²) on the axis, −1 on k) with right-hand side σa/√(1 + a²)
    let mut ata = Mat3::zeros();
    let mut atb = Vec3::zeros();
    for s in (0..4).filter(|&s| !open[s]) {
        let axis = s % 2;
        let (f, c) = if axis == 0 {
            (k.fx, k.cx)
        } else {
            (k.fy, k.cy)
        };
        let sign = if s < 2 { 1.0 } else { -1.0 };
        let a = (b[s] - c) / f;
        let n = (1.0 + a * a).sqrt();
        let mut row = Vec3::new(0.0, 0.0, -1.0);
        row[axis] = sign / n;
        ata += row * row.transpose();
        atb += row * (sign * a / n);
    }
    let x = ata.lu().solve(&atb)?;
    (x.z > 0.0 && x.iter().all(|v| v.is_finite())).then_some((x.x, x.y, x.z))
}

/// Seeds from pairs of boxes in different views. A box with at least three exact edges
/// fixes its fruit up to depth (`box_family`); along that family, the depth at which the
/// sphere best explains a box of another view (sampled over the radii `radii` allows, where
/// the family's centre projects into that box) gives a seed when the sphere explains both
/// boxes. Only pairs of two `wanted` boxes (per view and box) are tried. Noise-free, a whole
/// box and any box of the same fruit in another view give its sphere up to the sampling
/// step, which the fit then removes.
pub fn pair_seeds(
    views: &[FitView<'_>],
    radii: (f64, f64),
    wanted: &[Vec<bool>],
) -> Vec<(Vec3, Option<f64>)> {
    const SAMPLES: usize = 24;
    let mut out: Vec<(f64, Vec3, f64, (usize, usize))> = Vec::new();
    for (va, a) in views.iter().enumerate() {
        let mt = a.m.transpose();
        for ia in (0..a.boxes.len()).filter(|&i| wanted[va][i]) {
            let Some((x, y, k)) = box_family(a, ia) else {
                continue;
            };
            // the centre at depth z is o + z·d (world), the radius z·k
            let d = mt * Vec3::new(x, y, 1.0);
            let o = -(mt * a.t);
            let (z0, z1) = (radii.0 / k, radii.1 / k);
            for (vb, b) in views.iter().enumerate() {
                if vb == va {
                    continue;
                }
                // the family's centres seen from view b: a segment, clipped to each box
                let proj = |z: f64| {
                    let q = b.m * (o + d * z) + b.t;
                    (q.z > 1e-6).then(|| [b.k.fx * q.x / q.z + b.k.cx, b.k.fy * q.y / q.z + b.k.cy])
                };
                let (Some(p0), Some(p1)) = (proj(z0), proj(z1)) else {
                    continue;
                };
                for (ib, bb) in b.boxes.iter().enumerate() {
                    if !wanted[vb][ib] {
                        continue;
                    }
                    let (lo, hi) = (p0[0].min(p1[0]), p0[0].max(p1[0]));
                    let (lv, hv) = (p0[1].min(p1[1]), p0[1].max(p1[1]));
                    if hi < bb[0] || lo > bb[2] || hv < bb[1] || lv > bb[3] {
                        continue;
                    }
                    let mut best: Option<(f64, f64)> = None;
                    for n in 0..SAMPLES {
                        // geometric steps in depth (radius and depth are proportional)
                        let z = z0 * (z1 / z0).powf(n as f64 / (SAMPLES - 1) as f64);
                        let c = o + d * z;
                        let Some(p) = b.predict_clipped(&c, z * k) else {
                            continue;
                        };
                        let sc = b.score(&p, ib);
                        if sc > best.map_or(0.0, |x| x.0) {
                            best = Some((sc, z));
                        }
                    }
                    let Some((sc, z)) = best else { continue };
                    let c = o + d * z;
                    let own = a
                        .predict_clipped(&c, z * k)
                        .map_or(0.0, |p| a.score(&p, ia));
                    let q = sc.min(own);
                    if q >= 0.5 {
                        out.push((q, c, z * k, (va, vb)));
                    }
                }
            }
        }
    }
    // the best-agreeing first; seeds of one sphere (centres within a quarter of the radius,
    // radii within 15 %) are one, and it is kept when its pairs span three views or more:
    // a fruit seen in three views gives pairs from all of them, while the crossing of two
    // fruits' boxes in two views rarely agrees with a third
    out.sort_by(|x, y| y.0.total_cmp(&x.0));
    let mut groups: Vec<(Vec3, f64, u64)> = Vec::new();
    for (_, c, r, (va, vb)) in out {
        let bits = (1u64 << va.min(63)) | (1u64 << vb.min(63));
        match groups
            .iter_mut()
            .find(|g| (g.0 - c).norm() < 0.25 * g.1 && (g.1 - r).abs() < 0.15 * g.1)
        {
            Some(g) => g.2 |= bits,
            None => groups.push((c, r, bits)),
        }
    }
    groups
        .into_iter()
        .filter(|g| g.2.count_ones() >= 3)
        .map(|(c, r, _)| (c, Some(r)))
        .collect()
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
    fit_among(views, c0, r0, opts, None)
}

/// [`fit`], matching only the boxes `among` marks (per view and box) when given: a fruit
/// sought among the boxes no chosen fruit fits, so that the box of the fruit in front of it
/// in a view where it is hidden cannot drag it.
pub fn fit_among(
    views: &[FitView<'_>],
    c0: Vec3,
    r0: f64,
    opts: &FitOptions,
    among: Option<&[Vec<bool>]>,
) -> Option<SphereFit> {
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
        let new = match_views(views, &excluded, &theta, min, among);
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
        let start = theta;
        theta = refine(views, &matches, start, opts, &mut res);
        // a box the sphere cannot fit (another fruit's, matched by mistake) is dropped and
        // the rest refitted, while three views remain: the view whose removal leaves the best
        // fit, refitted from the round's start (a wrong box drags the joint fit, so the
        // worst-fitting box of the joint fit may well be a right one)
        loop {
            let worst = (0..views.len())
                .filter_map(|v| {
                    matches[v].map(|(i, _)| (v, view_error(&views[v], i, &theta, opts, &mut res)))
                })
                .max_by(|a, b| a.1.total_cmp(&b.1));
            let n = matches.iter().filter(|m| m.is_some()).count();
            match worst {
                Some((_, e)) if e > OUTLIER && n > 3 => {
                    let mut best: Option<(f64, usize, Vector4<f64>)> = None;
                    for v in (0..views.len()).filter(|&v| matches[v].is_some()) {
                        let mut without = matches.clone();
                        without[v] = None;
                        let th = refine(views, &without, start, opts, &mut res);
                        let c = total_cost(views, &without, &th, opts, &mut res);
                        if best.as_ref().is_none_or(|b| c < b.0) {
                            best = Some((c, v, th));
                        }
                    }
                    let (_, v, th) = best.expect("a matched view");
                    matches[v] = None;
                    excluded[v] = true;
                    theta = th;
                }
                _ => break,
            }
        }
    }
    let c = Vec3::new(theta[0], theta[1], theta[2]);
    // the final verdict uses the final sphere
    let matches = match_views(views, &excluded, &theta, opts.min_score, among);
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
    among: Option<&[Vec<bool>]>,
) -> Vec<Option<(usize, f64)>> {
    let c = Vec3::new(theta[0], theta[1], theta[2]);
    views
        .iter()
        .zip(excluded)
        .enumerate()
        .map(|(i, (v, &x))| {
            if x {
                return None;
            }
            v.predict_clipped(&c, theta[3])
                .and_then(|p| v.best_match(&p, min, among.map(|a| &a[i][..])))
        })
        .collect()
}

/// An `allowed` edge this far out is no bound (the image border, or nothing detected
/// beside a truncated box).
const FAR: f64 = 1e9;

/// Weight of an open edge's pull towards the observed edge: of the spheres the bounds allow,
/// the fit prefers the one whose silhouette reaches least beyond what was seen
/// (not at the image border, beyond which nothing is known).
pub const OPEN_PULL: f64 = 0.2;

/// Weight of a soft edge's residual when the silhouette reaches beyond it (see
/// [`FitView::soft`]).
pub const SOFT_BEYOND: f64 = 0.3;

/// On a truncated box that a detection meets, the reach beyond a soft edge is measured in
/// this share of the box size (at least the edge's σ): a prior on what an undetected
/// occluder may hide, the same whatever the detector's noise. A box cut only by the image
/// border keeps σ, since the border already explains its truncation.
pub const SOFT_SCALE: f64 = 0.04;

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
    residuals_jac(views, matches, theta, opts, out, None);
}

/// The residuals of `theta` (edges of the matched boxes in σ, the radius range, the size
/// prior) and, when `jac` is given, their derivatives with respect to (c, r).
fn residuals_jac(
    views: &[FitView<'_>],
    matches: &[Option<(usize, f64)>],
    theta: &Vector4<f64>,
    opts: &FitOptions,
    out: &mut Vec<f64>,
    mut jac: Option<&mut Vec<[f64; 4]>>,
) {
    out.clear();
    if let Some(j) = jac.as_deref_mut() {
        j.clear();
    }
    let c = Vec3::new(theta[0], theta[1], theta[2]);
    let r = theta[3];
    for (v, m) in views.iter().zip(matches) {
        let Some((i, _)) = m else { continue };
        let o = v.boxes[*i];
        let sigma = (opts.box_noise * 0.5 * ((o[2] - o[0]) + (o[3] - o[1]))).max(1.0);
        let a = v.allowed[*i];
        let predicted = if jac.is_some() {
            v.predict_jac(&c, r)
        } else {
            v.predict(&c, r).map(|p| (p, [[0.0; 4]; 4]))
        };
        match predicted {
            None => {
                out.extend([1e3; 4]);
                if let Some(j) = jac.as_deref_mut() {
                    j.extend([[0.0; 4]; 4]);
                }
            }
            Some((p, dp)) => {
                for s in 0..4 {
                    // the residual and its slope with respect to the predicted edge
                    let (d, slope) = if v.soft[*i][s] {
                        // short of the edge in full, beyond it at SOFT_BEYOND
                        let beyond = if s < 2 { p[s] < o[s] } else { p[s] > o[s] };
                        // beside a detection, the reach beyond counts in SOFT_SCALE of the box
                        // (what an occluder may hide), not in the detector's σ
                        let met = (0..4).any(|k| v.open[*i][k] && a[k].abs() < FAR);
                        let scale = if met {
                            (SOFT_SCALE * 0.5 * ((o[2] - o[0]) + (o[3] - o[1]))).max(sigma)
                        } else {
                            sigma
                        };
                        let w = if beyond {
                            SOFT_BEYOND * sigma / scale
                        } else {
                            1.0
                        };
                        (w * (p[s] - o[s]), w)
                    } else if !v.open[*i][s] {
                        (p[s] - o[s], 1.0)
                    } else {
                        // allowed ≤ p ≤ observed (mirrored on the far sides), and where a
                        // detected neighbour may hide the rest, weakly no farther than needed
                        let pull = if a[s].abs() < FAR { OPEN_PULL } else { 0.0 };
                        let (beyond, short, reach) = if s < 2 {
                            (p[s] > o[s], a[s] > p[s], p[s] < o[s])
                        } else {
                            (p[s] < o[s], p[s] > a[s], p[s] > o[s])
                        };
                        let d = if s < 2 {
                            (p[s] - o[s]).max(0.0) - (a[s] - p[s]).max(0.0)
                                + pull * (p[s] - o[s]).min(0.0)
                        } else {
                            (p[s] - o[s]).min(0.0)
                                + (p[s] - a[s]).max(0.0)
                                + pull * (p[s] - o[s]).max(0.0)
                        };
                        let slope = f64::from(u8::from(beyond))
                            + f64::from(u8::from(short))
                            + pull * f64::from(u8::from(reach));
                        (d, slope)
                    };
                    out.push(d / sigma);
                    if let Some(j) = jac.as_deref_mut() {
                        j.push(dp[s].map(|x| x * slope / sigma));
                    }
                }
            }
        }
    }
    // keep the radius inside the plausible range
    let (lo, hi) = opts.radius_range;
    let (range, drange) = if r < lo {
        ((lo - r) * 1e3, -1e3)
    } else if r > hi {
        ((r - hi) * 1e3, 1e3)
    } else {
        (0.0, 0.0)
    };
    out.push(range);
    if let Some(j) = jac.as_deref_mut() {
        j.push([0.0, 0.0, 0.0, drange]);
    }
    if let Some((mean, sd)) = opts.radius_prior {
        out.push((r.max(lo).ln() - mean) / sd);
        if let Some(j) = jac {
            j.push([0.0, 0.0, 0.0, if r > lo { 1.0 / (r * sd) } else { 0.0 }]);
        }
    }
}

/// Sum of squared residuals of `theta` over the matched boxes.
fn total_cost(
    views: &[FitView<'_>],
    matches: &[Option<(usize, f64)>],
    theta: &Vector4<f64>,
    opts: &FitOptions,
    buf: &mut Vec<f64>,
) -> f64 {
    residuals(views, matches, theta, opts, buf);
    buf.iter().map(|x| x * x).sum()
}

/// Levenberg–Marquardt on the edge residuals with their analytic Jacobian.
fn refine(
    views: &[FitView<'_>],
    matches: &[Option<(usize, f64)>],
    mut theta: Vector4<f64>,
    opts: &FitOptions,
    res: &mut Vec<f64>,
) -> Vector4<f64> {
    let cost = |th: &Vector4<f64>, buf: &mut Vec<f64>| total_cost(views, matches, th, opts, buf);
    let mut cur = cost(&theta, res);
    let mut lambda = 1e-3;
    let mut trial = Vec::new();
    let mut jac: Vec<[f64; 4]> = Vec::new();
    for _ in 0..30 {
        residuals_jac(views, matches, &theta, opts, res, Some(&mut jac));
        let n = res.len();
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
            let c = cost(&cand, &mut trial);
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::localise::camera::Pose;

    /// The analytic Jacobian of the residuals against central differences, on closed and
    /// open edges, with the size prior; and the residuals of `predict_jac` against those of
    /// `predict`.
    #[test]
    fn analytic_jacobian_matches_finite_differences() {
        let k = Intrinsics::new(640, 480, 466.0, 466.0, 320.0, 240.0).unwrap();
        let poses = [
            Pose::look_at(Vec3::new(0.2, -0.3, 0.45), Vec3::new(0.65, 0.0, 0.45)),
            Pose::look_at(Vec3::new(0.15, 0.1, 0.7), Vec3::new(0.65, 0.0, 0.45)),
        ];
        let boxes = [[300.0, 200.0, 340.0, 245.0], [330.0, 210.0, 372.0, 250.0]];
        let trunc = [true, false];
        let views: Vec<FitView<'_>> = poses
            .iter()
            .map(|p| {
                FitView::new(&ViewRef {
                    intrinsics: &k,
                    pose: p,
                    boxes: &boxes,
                    truncated: &trunc,
                })
            })
            .collect();
        assert!(
            views[0].open[0].iter().any(|&o| o),
            "the truncated box has an open edge"
        );
        let matches = vec![Some((0, 1.0)), Some((1, 1.0))];
        let opts = FitOptions {
            radius_prior: Some((0.028f64.ln(), 0.2)),
            ..FitOptions::default()
        };
        for theta in [
            Vector4::new(0.66, 0.01, 0.46, 0.03),
            Vector4::new(0.64, -0.02, 0.44, 0.02),
        ] {
            let (mut res, mut jac) = (Vec::new(), Vec::new());
            residuals_jac(&views, &matches, &theta, &opts, &mut res, Some(&mut jac));
            assert_eq!(res.len(), jac.len());
            // the residuals themselves agree with the ones from the plain prediction
            let mut plain = Vec::new();
            residuals(&views, &matches, &theta, &opts, &mut plain);
            for (x, y) in res.iter().zip(&plain) {
                assert!((x - y).abs() <= 1e-9 * (1.0 + y.abs()), "{x} vs {y}");
            }
            for a in 0..4 {
                let h = 1e-7;
                let (mut tp, mut tm) = (theta, theta);
                tp[a] += h;
                tm[a] -= h;
                let (mut rp, mut rm) = (Vec::new(), Vec::new());
                residuals(&views, &matches, &tp, &opts, &mut rp);
                residuals(&views, &matches, &tm, &opts, &mut rm);
                for i in 0..res.len() {
                    let fd = (rp[i] - rm[i]) / (2.0 * h);
                    let an = jac[i][a];
                    assert!(
                        (fd - an).abs() <= 1e-4 * (1.0 + fd.abs()),
                        "residual {i}, parameter {a}: analytic {an}, numeric {fd}"
                    );
                }
            }
        }
    }
}
