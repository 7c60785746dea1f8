//! From a filtered grid to fruits (§4.2.1.4): support, connected blobs, ghost rejection,
//! k-means (eq. 4.9) and the geometric or weighted centre (eq. 4.10).
//!
//! **Support.** A cell can hold a fruit only if it projected inside a detection box in every
//! view: the intersection of the back-projected cones, the visual hull.
//!
//! **Ghosts.** With several fruits and few views, cones of *different* fruits cross and the
//! crossing is inside a box in every view too: a ghost blob that the thesis' k-means would
//! take for a fruit. Two facts single ghosts out:
//!
//! 1. *Size consistency.* Seen from view v at depth z_v, a box of w × h pixels implies a fruit
//!    diameter D_v = z_v · (w/f_x + h/f_y)/2. For a real fruit every view implies the same
//!    diameter; a ghost borrows the boxes of fruits at other depths, so its implied diameters
//!    disagree. The ratio max D_v / min D_v is the blob's inconsistency.
//! 2. *Explaining away.* Each box was produced by one fruit. Blobs are accepted from the most
//!    consistent down; a blob all of whose boxes (one per view) are already claimed by
//!    accepted blobs adds no evidence of its own and is a ghost.
//!
//! A blob whose inconsistency exceeds [`ExtractOptions::ghost_ratio`] or that is explained
//! away is discarded. Blobs lighter than [`ExtractOptions::min_mass`] of the heaviest are
//! discarded too (slivers at box corners). k-means then runs over the cells of the kept
//! blobs, started at the blob centres, and the centres follow eq. 4.10 with the weights
//! normalised by their sum (the thesis' printed 1/N is a typo for the weight sum).
//!
//! **Never invent a fruit.** When fewer consistent blobs than fruits are left — a fruit was
//! missed in some view, so no cell is inside a box in every view — fewer fruits are
//! reported. The thesis' k-means would split a real fruit or take a ghost to make up the
//! count; with ghost rejection off ([`ExtractOptions::reject_ghosts`]) that is what
//! happens, seeded at the farthest points.

use super::camera::{Intrinsics, Pose};
use super::histogram::{BBox, HistogramFilter};
use super::{Mat3, Vec3};

/// Which centre of a cluster to report.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Centre {
    /// The k-means centre μ_j (eq. 4.9).
    Geometric,
    /// The probability-weighted centre (eq. 4.10).
    Weighted,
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
    /// Largest accepted ratio of implied fruit diameters between views.
    pub ghost_ratio: f64,
    /// Blobs lighter than this fraction of the heaviest blob's mass are dropped.
    pub min_mass: f64,
    /// σ of a box centre as a fraction of the box size, for the covariance of each centre.
    pub box_noise: f64,
}

impl Default for ExtractOptions {
    fn default() -> Self {
        ExtractOptions {
            objects: None,
            centre: Centre::Weighted,
            reject_ghosts: true,
            ghost_ratio: 1.5,
            min_mass: 0.01,
            box_noise: 0.05,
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
    /// max/min implied diameter across views (∞ if some view has no box at the centre).
    pub inconsistency: f64,
    /// Whether it was kept.
    pub kept: bool,
}

/// What [`extract`] found.
#[derive(Debug, Clone, PartialEq)]
pub struct Extraction {
    /// The fruits, sorted by x, then y, then z of their position.
    pub objects: Vec<Object>,
    /// Every blob of the support with its verdict.
    pub blobs: Vec<Blob>,
}

impl Extraction {
    /// Blobs rejected as ghosts or slivers.
    pub fn rejected(&self) -> usize {
        self.blobs.iter().filter(|b| !b.kept).count()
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
    let k_target = opts
        .objects
        .unwrap_or_else(|| views.iter().map(|v| v.boxes.len()).max().unwrap_or(0));
    let prob = filter.probabilities().to_vec();
    let hits = filter.hits();
    if n_views == 0 || k_target == 0 {
        return Extraction {
            objects: vec![],
            blobs: vec![],
        };
    }
    let support: Vec<bool> = hits
        .iter()
        .zip(&prob)
        .map(|(&h, &p)| h == n_views && p > 0.0)
        .collect();

    // connected blobs (26-neighbourhood), labelled in scan order
    let [nx, ny, nz] = grid.dims;
    let mut label = vec![u32::MAX; grid.len()];
    let mut blob_cells: Vec<Vec<usize>> = Vec::new();
    let mut stack = Vec::new();
    for start in 0..grid.len() {
        if !support[start] || label[start] != u32::MAX {
            continue;
        }
        let id = blob_cells.len() as u32;
        let mut cells = Vec::new();
        label[start] = id;
        stack.push(start);
        while let Some(c) = stack.pop() {
            cells.push(c);
            let [i, j, k] = grid.coords(c);
            for dk in -1i64..=1 {
                for dj in -1i64..=1 {
                    for di in -1i64..=1 {
                        let (a, b, cc) = (i as i64 + di, j as i64 + dj, k as i64 + dk);
                        if a < 0
                            || b < 0
                            || cc < 0
                            || a >= nx as i64
                            || b >= ny as i64
                            || cc >= nz as i64
                        {
                            continue;
                        }
                        let nb = grid.index(a as usize, b as usize, cc as usize);
                        if support[nb] && label[nb] == u32::MAX {
                            label[nb] = id;
                            stack.push(nb);
                        }
                    }
                }
            }
        }
        blob_cells.push(cells);
    }

    let centre_of = |c: usize| {
        let [i, j, k] = grid.coords(c);
        grid.centre(i, j, k)
    };
    let mut blobs: Vec<Blob> = blob_cells
        .iter()
        .map(|cells| {
            let mass: f64 = cells.iter().map(|&c| prob[c] as f64).sum();
            let centre = cells
                .iter()
                .fold(Vec3::zeros(), |acc, &c| acc + centre_of(c) * prob[c] as f64)
                / mass;
            Blob {
                cells: cells.len(),
                mass,
                centre,
                inconsistency: inconsistency(&centre, views).0,
                kept: false,
            }
        })
        .collect();

    // decide which blobs are fruits
    let heaviest = blobs.iter().map(|b| b.mass).fold(0.0, f64::max);
    let mut order: Vec<usize> = (0..blobs.len()).collect();
    if opts.reject_ghosts {
        order.retain(|&b| {
            blobs[b].mass >= opts.min_mass * heaviest && blobs[b].inconsistency <= opts.ghost_ratio
        });
        order.sort_by(|&a, &b| {
            blobs[a]
                .inconsistency
                .total_cmp(&blobs[b].inconsistency)
                .then(a.cmp(&b))
        });
        let mut claimed: Vec<Vec<bool>> =
            views.iter().map(|v| vec![false; v.boxes.len()]).collect();
        let mut kept = Vec::new();
        for b in order {
            if kept.len() == k_target {
                break;
            }
            let owners = inconsistency(&blobs[b].centre, views).1;
            let new_evidence = owners
                .iter()
                .enumerate()
                .any(|(v, o)| o.is_some_and(|o| !claimed[v][o]));
            if !new_evidence {
                continue;
            }
            for (v, o) in owners.iter().enumerate() {
                if let Some(o) = o {
                    claimed[v][*o] = true;
                }
            }
            kept.push(b);
        }
        for &b in &kept {
            blobs[b].kept = true;
        }
    } else {
        for b in &mut blobs {
            b.kept = true;
        }
    }

    // k-means over the kept cells, seeded at the kept blobs' centres
    let kept: Vec<usize> = (0..blobs.len()).filter(|&b| blobs[b].kept).collect();
    let cells: Vec<usize> = kept
        .iter()
        .flat_map(|&b| blob_cells[b].iter().copied())
        .collect();
    if cells.is_empty() {
        return Extraction {
            objects: vec![],
            blobs,
        };
    }
    let points: Vec<Vec3> = cells.iter().map(|&c| centre_of(c)).collect();
    let mut seeds: Vec<Vec3> = kept.iter().map(|&b| blobs[b].centre).collect();
    seeds.truncate(k_target);
    if !opts.reject_ghosts {
        // the thesis' k-means: as many clusters as fruits, seeded at the farthest points
        seeds.truncate(1);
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
    }
    let assign = kmeans(&points, &mut seeds, 100);

    let mut objects = Vec::new();
    for (j, mu) in seeds.iter().enumerate() {
        let members: Vec<usize> = (0..points.len()).filter(|&i| assign[i] == j).collect();
        if members.is_empty() {
            continue;
        }
        let w: Vec<f64> = members.iter().map(|&i| prob[cells[i]] as f64).collect();
        let wsum: f64 = w.iter().sum();
        let wc = members
            .iter()
            .zip(&w)
            .fold(Vec3::zeros(), |acc, (&i, &wi)| acc + points[i] * wi)
            / wsum;
        let position = match opts.centre {
            Centre::Geometric => *mu,
            Centre::Weighted => wc,
        };
        let cell = Mat3::identity() * (grid.resolution * grid.resolution / 12.0);
        let mut spread = cell;
        for (&i, &wi) in members.iter().zip(&w) {
            let d = points[i] - wc;
            spread += d * d.transpose() * (wi / wsum);
        }
        let cov = triangulation_cov(&position, views, opts.box_noise).map_or(spread, |t| t + cell);
        let confidence = w.iter().copied().fold(0.0, f64::max);
        objects.push(Object {
            position,
            confidence,
            covariance: cov,
            spread,
            cells: members.len(),
        });
    }
    objects.sort_by(|a, b| {
        a.position
            .x
            .total_cmp(&b.position.x)
            .then(a.position.y.total_cmp(&b.position.y))
            .then(a.position.z.total_cmp(&b.position.z))
    });
    Extraction { objects, blobs }
}

/// The implied-diameter ratio of a point across the views, and per view the box it falls in
/// (the one whose centre is nearest, if several hold it).
pub fn inconsistency(p: &Vec3, views: &[ViewRef<'_>]) -> (f64, Vec<Option<usize>>) {
    let mut dmin = f64::INFINITY;
    let mut dmax: f64 = 0.0;
    let mut owners = Vec::with_capacity(views.len());
    let mut missing = false;
    for v in views {
        if v.boxes.is_empty() {
            owners.push(None);
            continue;
        }
        let (m, t) = v.pose.world_to_optical();
        let q = m * p + t;
        let k = v.intrinsics;
        let mut best: Option<(usize, f64)> = None;
        if q.z > 1e-9 {
            let (u, vv) = (k.fx * q.x / q.z + k.cx, k.fy * q.y / q.z + k.cy);
            for (i, b) in v.boxes.iter().enumerate() {
                if u >= b[0] && u <= b[2] && vv >= b[1] && vv <= b[3] {
                    let d = (u - 0.5 * (b[0] + b[2])).powi(2) + (vv - 0.5 * (b[1] + b[3])).powi(2);
                    if best.is_none_or(|(_, bd)| d < bd) {
                        best = Some((i, d));
                    }
                }
            }
        }
        match best {
            Some((i, _)) => {
                let b = v.boxes[i];
                let d = q.z * 0.5 * ((b[2] - b[0]) / k.fx + (b[3] - b[1]) / k.fy);
                dmin = dmin.min(d);
                dmax = dmax.max(d);
                owners.push(Some(i));
            }
            None => {
                missing = true;
                owners.push(None);
            }
        }
    }
    let ratio = if missing || dmin <= 0.0 || !dmin.is_finite() {
        f64::INFINITY
    } else {
        dmax / dmin
    };
    (ratio, owners)
}

/// The covariance of a point triangulated from the centres of the boxes that hold it:
/// (Σ_v J_vᵀ J_v / σ_v²)⁻¹ with J_v the 2×3 Jacobian of view v's projection at `p` and
/// σ_v = `box_noise` × the box size (at least half a pixel). `None` with fewer than two views
/// or a degenerate geometry. This is what the position of a fruit is uncertain by; the
/// ensemble weighs the histogram filter with it.
pub fn triangulation_cov(p: &Vec3, views: &[ViewRef<'_>], box_noise: f64) -> Option<Mat3> {
    let owners = inconsistency(p, views).1;
    let mut info = Mat3::zeros();
    let mut used = 0;
    for (v, o) in views.iter().zip(&owners) {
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
