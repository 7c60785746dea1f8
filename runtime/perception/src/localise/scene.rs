//! Plant scenes for the simulator: fruits of many sizes in clusters, leaves, and the
//! bounding boxes an occlusion-aware camera sees of them.
//!
//! **Scenes.** A [`SceneSpec`] draws a fresh scene from a seeded generator each run: a tomato
//! *truss* (fruits hanging from a rachis, each touching the one it hangs from), a grape
//! *bunch* (berries packed into an inverted cone, touching or nearly so) or a *wall* of
//! separated fruits on the plant-row plane. Radii follow a clipped normal distribution per
//! scene; leaves are discs placed among and in front of the fruits.
//!
//! **What the camera sees.** [`render`] rasterises every fruit's silhouette at the image's
//! pixel centres and casts the pixel's ray against every nearer fruit and leaf. A fruit that
//! no ray reaches gives no box; one whose visible fraction is below `min_visible` gives none
//! either (a detector misses a fruit nine-tenths hidden); a partly hidden one gets the box of
//! its visible pixels, as a detector's box covers what it sees, and is marked truncated. A
//! side that the occlusion did not move keeps the exact analytic edge (the tangent-plane
//! roots of [`sphere_box_unclipped`]), so a scene without occlusion gives exactly the boxes of
//! the plain bounding-box camera. Boxes cut by the image border are marked truncated too.

use super::camera::{Intrinsics, Pose};
use super::histogram::BBox;
use super::{LocaliseError, Result, Vec3};
use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::Deserialize;

/// A fruit: a sphere.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fruit {
    /// Centre, base frame, metres.
    pub centre: Vec3,
    /// Radius, metres.
    pub radius: f64,
}

/// A leaf: a flat disc that hides what is behind it and is never detected.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Leaf {
    /// Centre, base frame.
    pub centre: Vec3,
    /// Unit normal.
    pub normal: Vec3,
    /// Radius, metres.
    pub radius: f64,
}

/// A leaf as written in a world file.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LeafSpec {
    /// Centre, base frame, metres.
    pub centre: [f64; 3],
    /// Normal (any length but zero).
    pub normal: [f64; 3],
    /// Radius, metres.
    pub radius: f64,
}

impl LeafSpec {
    /// The validated leaf; `field` names it in errors.
    pub fn leaf(&self, field: &str) -> Result<Leaf> {
        let c = Vec3::from(self.centre);
        let n = Vec3::from(self.normal);
        if c.iter().chain(n.iter()).any(|v| !v.is_finite()) || n.norm() < 1e-9 {
            return Err(LocaliseError::invalid(
                field,
                "centre and normal must be finite and the normal non-zero",
            ));
        }
        if !(self.radius.is_finite() && self.radius > 0.0) {
            return Err(LocaliseError::invalid(
                format!("{field}.radius"),
                "must be positive",
            ));
        }
        Ok(Leaf {
            centre: c,
            normal: n.normalize(),
            radius: self.radius,
        })
    }
}

/// A clipped normal distribution of fruit radii.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RadiusSpec {
    /// Mean radius, metres.
    pub mean: f64,
    /// Standard deviation, metres.
    #[serde(default)]
    pub sd: f64,
    /// Smallest radius drawn.
    pub min: f64,
    /// Largest radius drawn.
    pub max: f64,
}

impl RadiusSpec {
    fn sample(&self, rng: &mut ChaCha8Rng) -> f64 {
        let z: f64 = StandardNormal.sample(rng);
        (self.mean + self.sd * z).clamp(self.min, self.max)
    }
}

/// Which kind of plant scene to draw.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// A tomato truss: fruits hanging from a rachis, each touching its neighbour.
    Truss,
    /// A grape bunch: berries packed into an inverted cone.
    Bunch,
    /// Separated fruits on the plant-row plane (the thesis' setting).
    Wall,
}

/// A scene generator in a world file: a new scene per run.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneSpec {
    /// Kind of scene.
    pub preset: Preset,
    /// Centre of the scene, base frame.
    pub centre: [f64; 3],
    /// Fewest and most fruits, drawn uniformly.
    pub fruits: [usize; 2],
    /// Radius distribution.
    pub radius: RadiusSpec,
    /// Leaves per scene.
    #[serde(default)]
    pub leaves: usize,
    /// Largest gap between touching neighbours, metres (truss and bunch).
    #[serde(default = "default_gap")]
    pub gap: f64,
    /// Extent of the scene: truss and bunch height, wall width and height, metres.
    #[serde(default = "default_extent")]
    pub extent: [f64; 2],
}

fn default_gap() -> f64 {
    0.003
}
fn default_extent() -> [f64; 2] {
    [0.3, 0.3]
}

/// A drawn scene.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Scene {
    /// Fruits.
    pub fruits: Vec<Fruit>,
    /// Leaves.
    pub leaves: Vec<Leaf>,
}

impl SceneSpec {
    /// Checks the numbers; `field` names the section.
    pub fn validate(&self, field: &str) -> Result<()> {
        let r = &self.radius;
        let ok = [r.mean, r.sd, r.min, r.max, self.gap]
            .iter()
            .chain(self.centre.iter())
            .chain(self.extent.iter())
            .all(|v| v.is_finite());
        if !ok {
            return Err(LocaliseError::invalid(field, "every number must be finite"));
        }
        if !(0.0 < r.min && r.min <= r.mean && r.mean <= r.max && r.sd >= 0.0) {
            return Err(LocaliseError::invalid(
                format!("{field}.radius"),
                "need 0 < min ≤ mean ≤ max and sd ≥ 0",
            ));
        }
        if self.fruits[0] == 0 || self.fruits[0] > self.fruits[1] || self.fruits[1] > 500 {
            return Err(LocaliseError::invalid(
                format!("{field}.fruits"),
                "need 1 ≤ fewest ≤ most ≤ 500",
            ));
        }
        if self.leaves > 100 || self.gap < 0.0 || self.extent.iter().any(|e| *e <= 0.0) {
            return Err(LocaliseError::invalid(
                field,
                "leaves at most 100, gap ≥ 0, extent positive",
            ));
        }
        Ok(())
    }

    /// Draws a scene. Every fruit is placed without overlapping another; the number placed
    /// may fall short of the draw when the shape is full.
    pub fn generate(&self, rng: &mut ChaCha8Rng) -> Scene {
        let n = rng.random_range(self.fruits[0]..=self.fruits[1]);
        let c = Vec3::from(self.centre);
        let fruits = match self.preset {
            Preset::Wall => self.wall(n, c, rng),
            Preset::Truss | Preset::Bunch => self.cluster(n, c, rng),
        };
        let leaves = self.leaves(&fruits, rng);
        Scene { fruits, leaves }
    }

    fn wall(&self, n: usize, c: Vec3, rng: &mut ChaCha8Rng) -> Vec<Fruit> {
        // rejection sampling on the plant-row plane with at least 2 cm between surfaces,
        // a little depth jitter
        let mut out: Vec<Fruit> = Vec::new();
        let [w, h] = self.extent;
        for _ in 0..n * 200 {
            if out.len() == n {
                break;
            }
            let r = self.radius.sample(rng);
            let p = c + Vec3::new(
                rng.random_range(-0.03..0.03),
                rng.random_range(-0.5 * w..0.5 * w),
                rng.random_range(-0.5 * h..0.5 * h),
            );
            if out
                .iter()
                .all(|f| (f.centre - p).norm() >= f.radius + r + 0.02)
            {
                out.push(Fruit {
                    centre: p,
                    radius: r,
                });
            }
        }
        out
    }

    fn cluster(&self, n: usize, c: Vec3, rng: &mut ChaCha8Rng) -> Vec<Fruit> {
        let height = self.extent[0];
        let top = c + Vec3::new(0.0, 0.0, 0.5 * height);
        // the bunch's cone: radius at the top, shrinking to a quarter at the bottom
        let cone_r = |z: f64| {
            let s = ((top.z - z) / height).clamp(0.0, 1.0);
            self.extent[1] * 0.5 * (1.0 - 0.75 * s)
        };
        let inside = |p: &Vec3, r: f64| match self.preset {
            Preset::Bunch => {
                let axial = ((p.x - c.x).powi(2) + (p.y - c.y).powi(2)).sqrt();
                p.z <= top.z && p.z >= top.z - height && axial + r <= cone_r(p.z) + r * 0.5
            }
            _ => p.z <= top.z + 0.01 && p.z >= top.z - height - 0.05,
        };
        let r0 = self.radius.sample(rng);
        let mut out = vec![Fruit {
            centre: top - Vec3::new(0.0, 0.0, r0),
            radius: r0,
        }];
        let mut tries = 0;
        while out.len() < n && tries < n * 400 {
            tries += 1;
            let r = self.radius.sample(rng);
            let gap = rng.random_range(0.0..=self.gap);
            // a truss grows from its last fruits downwards; a bunch from any berry, any way
            let (parent, dir) = match self.preset {
                Preset::Truss => {
                    let back = rng.random_range(1..=out.len().min(2));
                    let d = Vec3::new(
                        rng.random_range(-0.6..0.6),
                        rng.random_range(-1.0..1.0),
                        rng.random_range(-1.2..-0.1),
                    );
                    (out.len() - back, d)
                }
                _ => {
                    let d = Vec3::new(
                        StandardNormal.sample(rng),
                        StandardNormal.sample(rng),
                        StandardNormal.sample(rng),
                    );
                    (rng.random_range(0..out.len()), d)
                }
            };
            if dir.norm() < 1e-6 {
                continue;
            }
            let pf = out[parent];
            let p = pf.centre + dir.normalize() * (pf.radius + r + gap);
            if !inside(&p, r) {
                continue;
            }
            if out
                .iter()
                .all(|f| (f.centre - p).norm() >= f.radius + r - 1e-9)
            {
                out.push(Fruit {
                    centre: p,
                    radius: r,
                });
            }
        }
        out
    }

    fn leaves(&self, fruits: &[Fruit], rng: &mut ChaCha8Rng) -> Vec<Leaf> {
        let (mut lo, mut hi) = (Vec3::repeat(f64::INFINITY), Vec3::repeat(f64::NEG_INFINITY));
        for f in fruits {
            lo = lo.inf(&(f.centre - Vec3::repeat(f.radius)));
            hi = hi.sup(&(f.centre + Vec3::repeat(f.radius)));
        }
        let mut out = Vec::new();
        for _ in 0..self.leaves * 50 {
            if out.len() == self.leaves {
                break;
            }
            let centre = Vec3::new(
                lo.x - rng.random_range(0.0..0.06),
                rng.random_range(lo.y - 0.05..hi.y + 0.05),
                rng.random_range(lo.z - 0.05..hi.z + 0.05),
            );
            let radius = rng.random_range(0.03..0.06);
            if fruits
                .iter()
                .any(|f| (f.centre - centre).norm() < f.radius + radius)
            {
                continue;
            }
            let normal = Vec3::new(
                1.0,
                rng.random_range(-0.7..0.7),
                rng.random_range(-0.7..0.7),
            )
            .normalize();
            out.push(Leaf {
                centre,
                normal,
                radius,
            });
        }
        out
    }
}

/// The exact, unclipped bounding box of a sphere's silhouette: the image lines whose planes
/// through the optical centre are tangent to the sphere, the roots t of
/// (Z² − r²) t² − 2XZ t + X² − r² = 0 with t = (u − c_x)/f_x (and likewise for v). `None`
/// when the sphere is behind the camera or contains it.
pub fn sphere_box_unclipped(
    k: &Intrinsics,
    pose: &Pose,
    centre: &Vec3,
    radius: f64,
) -> Option<BBox> {
    let (m, t) = pose.world_to_optical();
    let q = m * centre + t;
    let (x, y, z, r) = (q.x, q.y, q.z, radius);
    if z <= r * 1.000001 {
        return None;
    }
    let roots = |a: f64| {
        let den = z * z - r * r;
        let disc = (r * r * (a * a + z * z - r * r)).sqrt();
        ((a * z - disc) / den, (a * z + disc) / den)
    };
    let (tu0, tu1) = roots(x);
    let (tv0, tv1) = roots(y);
    Some([
        k.fx * tu0 + k.cx,
        k.fy * tv0 + k.cy,
        k.fx * tu1 + k.cx,
        k.fy * tv1 + k.cy,
    ])
}

/// A box clipped to the image; `None` when nothing of it is inside.
pub fn clip_to_image(k: &Intrinsics, b: &BBox) -> Option<BBox> {
    let (w, h) = (k.width as f64, k.height as f64);
    let c = [b[0].max(0.0), b[1].max(0.0), b[2].min(w), b[3].min(h)];
    (c[0] < c[2] && c[1] < c[3]).then_some(c)
}

/// One noise-free detection of a fruit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    /// The box of the fruit's visible part.
    pub bbox: BBox,
    /// Index of the fruit.
    pub fruit: usize,
    /// The box is cut by occlusion or by the image border: the fruit extends beyond it.
    pub truncated: bool,
    /// Fraction of the silhouette's pixels that are visible.
    pub visible: f64,
}

/// Options of [`render`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderOptions {
    /// Fruits and leaves hide what is behind them.
    pub occlusion: bool,
    /// A fruit whose visible fraction is below this gives no box.
    pub min_visible: f64,
}

/// The noise-free detections of `fruits` from `pose`, in fruit order (see the module doc).
pub fn render(
    k: &Intrinsics,
    pose: &Pose,
    fruits: &[Fruit],
    leaves: &[Leaf],
    opts: &RenderOptions,
) -> Vec<Detection> {
    let (m, t) = pose.world_to_optical();
    let seen = Projected::new(k, pose, fruits.iter().map(|f| (f.centre, f.radius)));
    let discs: Vec<(Vec3, Vec3, f64)> = leaves
        .iter()
        .map(|l| (m * l.centre + t, m * l.normal, l.radius))
        .filter(|(c, _, r)| c.z + r > 1e-6)
        .collect();
    (0..fruits.len())
        .filter_map(|i| detect_one(k, i, &seen, 0..fruits.len(), &discs, opts))
        .collect()
}

/// Spheres as one camera sees them: each in the optical frame, with its analytic and its
/// clipped silhouette box (`None` when behind the camera or outside the image).
pub(crate) struct Projected {
    /// Centre (optical frame) and radius.
    pub spheres: Vec<(Vec3, f64)>,
    /// Analytic and clipped box.
    pub boxes: Vec<Option<(BBox, BBox)>>,
}

impl Projected {
    /// Projects the spheres (centre, base frame; radius).
    pub fn new(k: &Intrinsics, pose: &Pose, spheres: impl Iterator<Item = (Vec3, f64)>) -> Self {
        let (m, t) = pose.world_to_optical();
        let (spheres, boxes) = spheres
            .map(|(c, r)| {
                let b = sphere_box_unclipped(k, pose, &c, r)
                    .and_then(|a| Some((a, clip_to_image(k, &a)?)));
                ((m * c + t, r), b)
            })
            .unzip();
        Projected { spheres, boxes }
    }

    /// Whether sphere `x` can hide part of sphere `h`: their clipped boxes share some area and
    /// `x` is not wholly behind `h`.
    pub fn can_hide(&self, x: usize, h: usize) -> bool {
        let (Some((_, bx)), Some((_, bh))) = (self.boxes[x], self.boxes[h]) else {
            return false;
        };
        let (cx, rx) = self.spheres[x];
        let (ch, rh) = self.spheres[h];
        x != h
            && cx.z - rx <= ch.z + rh
            && bx[0] < bh[2]
            && bx[2] > bh[0]
            && bx[1] < bh[3]
            && bx[3] > bh[1]
    }
}

/// The detection of sphere `i` of `seen`, hidden only by the spheres of `others` (any order;
/// `i` itself is skipped) and the leaf discs; `None` when it gives no box.
pub(crate) fn detect_one(
    k: &Intrinsics,
    i: usize,
    seen: &Projected,
    others: impl Iterator<Item = usize>,
    discs: &[(Vec3, Vec3, f64)],
    opts: &RenderOptions,
) -> Option<Detection> {
    let (analytic, clipped) = seen.boxes[i]?;
    let cut = clipped != analytic;
    if !opts.occlusion && !cut {
        return Some(Detection {
            bbox: clipped,
            fruit: i,
            truncated: cut,
            visible: 1.0,
        });
    }
    let (occluders, discs): (Vec<(Vec3, f64, BBox)>, _) = if opts.occlusion {
        (
            others
                .filter(|&j| seen.can_hide(j, i))
                .filter_map(|j| {
                    seen.boxes[j].map(|(a, _)| (seen.spheres[j].0, seen.spheres[j].1, a))
                })
                .collect(),
            discs,
        )
    } else {
        (Vec::new(), &[][..])
    };
    // a silhouette cut by the border is narrower than its clipped tangent box: rasterise
    match visible_box(k, seen.spheres[i], &clipped, &occluders, discs, cut) {
        Visibility::Whole => Some(Detection {
            bbox: clipped,
            fruit: i,
            truncated: cut,
            visible: 1.0,
        }),
        Visibility::Hidden => None,
        Visibility::Part { bbox, fraction } => {
            if fraction < opts.min_visible {
                return None;
            }
            // sides the occlusion did not move keep the exact edge
            let mut b = bbox;
            let mut moved = false;
            for s in 0..4 {
                if (b[s] - clipped[s]).abs() <= 1.5 {
                    b[s] = clipped[s];
                } else {
                    moved = true;
                }
            }
            Some(Detection {
                bbox: b,
                fruit: i,
                truncated: cut || moved,
                visible: fraction,
            })
        }
    }
}

enum Visibility {
    Whole,
    Hidden,
    Part { bbox: BBox, fraction: f64 },
}

/// Rasterises one sphere (optical frame) inside its clipped box and casts each pixel's ray
/// against the other spheres and the discs.
fn visible_box(
    k: &Intrinsics,
    (q, r): (Vec3, f64),
    clipped: &BBox,
    others: &[(Vec3, f64, BBox)],
    discs: &[(Vec3, Vec3, f64)],
    cut: bool,
) -> Visibility {
    if others.is_empty() && discs.is_empty() && !cut {
        return Visibility::Whole;
    }
    let hit = |d: &Vec3, c: &Vec3, r: f64| {
        let (b, dd, cc) = (d.dot(c), d.dot(d), c.dot(c) - r * r);
        let disc = b * b - dd * cc;
        (disc >= 0.0).then(|| (b - disc.sqrt()) / dd)
    };
    let (u0, u1) = (clipped[0].floor() as i64, clipped[2].ceil() as i64);
    let (v0, v1) = (clipped[1].floor() as i64, clipped[3].ceil() as i64);
    let (mut total, mut seen) = (0usize, 0usize);
    let mut bb = [
        f64::INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NEG_INFINITY,
    ];
    // a ray meets a sphere only inside its tangent box (widened against rounding)
    const EPS: f64 = 1e-3;
    let mut row: Vec<&(Vec3, f64, BBox)> = Vec::with_capacity(others.len());
    for v in v0..v1 {
        let pv = v as f64 + 0.5;
        row.clear();
        row.extend(
            others
                .iter()
                .filter(|o| pv >= o.2[1] - EPS && pv <= o.2[3] + EPS),
        );
        for u in u0..u1 {
            let pu = u as f64 + 0.5;
            let d = Vec3::new((pu - k.cx) / k.fx, (pv - k.cy) / k.fy, 1.0);
            let Some(t_self) = hit(&d, &q, r) else {
                continue;
            };
            total += 1;
            let behind_fruit = row.iter().any(|(c, rr, b)| {
                pu >= b[0] - EPS
                    && pu <= b[2] + EPS
                    && hit(&d, c, *rr).is_some_and(|t| t > 0.0 && t < t_self)
            });
            let behind_leaf = || {
                discs.iter().any(|(c, n, rr)| {
                    let den = n.dot(&d);
                    if den.abs() < 1e-12 {
                        return false;
                    }
                    let t = n.dot(c) / den;
                    t > 0.0 && t < t_self && (d * t - c).norm_squared() <= rr * rr
                })
            };
            if behind_fruit || behind_leaf() {
                continue;
            }
            seen += 1;
            bb[0] = bb[0].min(u as f64);
            bb[1] = bb[1].min(v as f64);
            bb[2] = bb[2].max(u as f64 + 1.0);
            bb[3] = bb[3].max(v as f64 + 1.0);
        }
    }
    if total == 0 || (seen == total && !cut) {
        // sub-pixel fruits are either seen whole or not at all
        return Visibility::Whole;
    }
    if seen == 0 {
        return Visibility::Hidden;
    }
    let c = clipped;
    // the fraction of the silhouette inside the image that is visible
    Visibility::Part {
        bbox: [
            bb[0].max(c[0]),
            bb[1].max(c[1]),
            bb[2].min(c[2]),
            bb[3].min(c[3]),
        ],
        fraction: seen as f64 / total as f64,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn camera() -> (Intrinsics, Pose) {
        let k = Intrinsics::from_hfov(640, 480, 69.0).unwrap();
        (k, Pose::look_at(Vec3::zeros(), Vec3::new(1.0, 0.0, 0.0)))
    }

    #[test]
    fn a_fruit_behind_another_is_truncated_or_hidden() {
        let (k, pose) = camera();
        let front = Fruit {
            centre: Vec3::new(0.8, 0.0, 0.0),
            radius: 0.05,
        };
        let opts = RenderOptions {
            occlusion: true,
            min_visible: 0.0,
        };
        // straight behind and smaller: hidden
        let hidden = Fruit {
            centre: Vec3::new(1.0, 0.0, 0.0),
            radius: 0.03,
        };
        let d = render(&k, &pose, &[front, hidden], &[], &opts);
        assert_eq!(d.len(), 1);
        assert_eq!(d[0].fruit, 0);
        assert!(!d[0].truncated);
        // half behind, to the left (+y is left, smaller u): the right side is cut
        let half = Fruit {
            centre: Vec3::new(1.0, 0.08, 0.0),
            radius: 0.05,
        };
        let d = render(&k, &pose, &[front, half], &[], &opts);
        let whole = sphere_box_unclipped(&k, &pose, &half.centre, half.radius).unwrap();
        let b = d[1].bbox;
        assert!(d[1].truncated && d[1].visible < 0.9 && d[1].visible > 0.1);
        assert_eq!(b[0], whole[0], "the visible left edge stays exact");
        assert!(
            b[2] < whole[2] - 5.0,
            "the hidden right side is cut: {b:?} vs {whole:?}"
        );
        assert!(
            b[2] > d[0].bbox[0] && b[2] < d[0].bbox[2],
            "it ends behind the front fruit: {b:?} vs {:?}",
            d[0].bbox
        );
        // without occlusion both are whole
        let plain = RenderOptions {
            occlusion: false,
            min_visible: 0.0,
        };
        let d = render(&k, &pose, &[front, half], &[], &plain);
        assert_eq!(d[1].bbox, whole);
    }

    #[test]
    fn a_leaf_hides_what_is_behind_it() {
        let (k, pose) = camera();
        let f = Fruit {
            centre: Vec3::new(1.0, 0.0, 0.0),
            radius: 0.04,
        };
        let leaf = Leaf {
            centre: Vec3::new(0.7, 0.0, 0.0),
            normal: Vec3::x(),
            radius: 0.1,
        };
        let opts = RenderOptions {
            occlusion: true,
            min_visible: 0.0,
        };
        assert!(render(&k, &pose, &[f], &[leaf], &opts).is_empty());
        let aside = Leaf {
            centre: Vec3::new(0.7, 0.1, 0.0),
            ..leaf
        };
        let d = render(&k, &pose, &[f], &[aside], &opts);
        assert_eq!(d.len(), 1);
        assert!(d[0].truncated);
    }

    #[test]
    fn generated_scenes_never_overlap() {
        for preset in [Preset::Truss, Preset::Bunch, Preset::Wall] {
            let spec = SceneSpec {
                preset,
                centre: [0.6, 0.0, 0.5],
                fruits: [10, 40],
                radius: RadiusSpec {
                    mean: 0.02,
                    sd: 0.005,
                    min: 0.01,
                    max: 0.03,
                },
                leaves: 3,
                gap: 0.003,
                extent: [0.3, 0.3],
            };
            spec.validate("scene").unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            for _ in 0..5 {
                let s = spec.generate(&mut rng);
                assert!(s.fruits.len() >= 5, "{preset:?}: {}", s.fruits.len());
                for (i, a) in s.fruits.iter().enumerate() {
                    for b in &s.fruits[i + 1..] {
                        assert!((a.centre - b.centre).norm() >= a.radius + b.radius - 1e-9);
                    }
                }
            }
        }
    }
}
