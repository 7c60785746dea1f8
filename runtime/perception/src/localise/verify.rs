//! Render and compare: how well a set of fruits explains every box of every view, and the
//! local search that improves the cover's set by that measure.
//!
//! The cover of [`super::objects`] scores each hypothesis by the boxes it explains alone.
//! In a bunch that is not enough: a ghost at the crossing of several berries' cones explains
//! sliver boxes about as well as the berries do, and a berry hidden behind a neighbour in one
//! view loses its boxes to whoever claimed them first. Here a *set* of fruits is judged as a
//! camera would see it: every view is rendered with the set's mutual occlusion (the
//! simulator's own rasteriser, [`super::scene::detect_one`], without leaves, which nothing
//! detects), each fruit's visible part gives the box a detector would draw, and the boxes
//! observed are assigned one to one to those predictions, cheapest pairs first. The cost of
//! the set is
//!
//! - per matched pair, the squared edge residuals in σ (σ = the box noise × the box size, at
//!   least [`SIGMA_PX`] pixels, the precision of a fitted sphere's silhouette). An edge of a
//!   truncated box that lies inside the predicted visible part costs at most
//!   [`C_MET_EDGE`] when another detection meets it (the set should then predict the cut)
//!   and at most [`C_LEAF_EDGE`] when none does (a leaf or something else undetected may
//!   have cut it);
//! - [`C_BOX`] per observed box no fruit of the set made;
//! - [`C_MISS`] per fruit visible (pro rata below half visible) that gave no box;
//! - [`C_FRUIT`] per fruit, and [`C_FEW`] per view a fruit is matched in short of
//!   `min_views`.
//!
//! **Search.** From the cover's fruits, repeatedly the single move that lowers the cost most
//! is made — removing a fruit, adding a hypothesis, or swapping one for a fruit that holds a
//! box it explains (or one within half their radii) — while one lowers it. Only hypotheses
//! that explain a box held at more than [`PROBLEM`] (or by nobody) are tried. A move re-renders
//! only the fruits the moved one can hide in each view, and renders are kept between moves
//! until what can hide them changes, so a round costs a few thousand small rasters. The
//! search is deterministic: candidates are scored in parallel, the best is taken with ties
//! broken by move order.

use super::fit::{FitView, SphereFit};
use super::histogram::BBox;
use super::objects::ViewRef;
use super::scene::{Detection, Projected, RenderOptions, detect_one};
use rayon::prelude::*;
use std::collections::HashMap;

/// An observed box no fruit of the set made.
pub const C_BOX: f64 = 16.0;
/// A fruit wholly visible (or at least half) that gave no box: a leaf may hide it, or the
/// detector missed it.
pub const C_MISS: f64 = 6.0;
/// Each fruit of the set.
pub const C_FRUIT: f64 = 2.0;
/// Each view short of `min_views` in which a fruit of the set is matched to a box.
pub const C_FEW: f64 = 4.0;
/// Most an inward edge of a truncated box costs when another detection meets it.
pub const C_MET_EDGE: f64 = 8.0;
/// Most an inward edge of a truncated box costs when no detection meets it.
pub const C_LEAF_EDGE: f64 = 1.0;
/// Smallest σ of a box edge, pixels.
pub const SIGMA_PX: f64 = 3.0;
/// A box matched at a higher cost than this is worth trying other hypotheses for.
pub const PROBLEM: f64 = 4.0;
/// Boxes held at more than this after the search (or by nobody) seed one more round of
/// hypotheses.
pub const REGROW: f64 = 1.0;
/// Moves of the local search at most.
const MAX_MOVES: usize = 200;

/// Renders for comparison: mutual occlusion, and every visible part counts.
const RENDER: RenderOptions = RenderOptions {
    occlusion: true,
    min_visible: 0.0,
};

/// No hypothesis, in a [`Key`].
const NONE: u32 = u32::MAX;

/// The cost of a fruit that gave no box, by the fraction of it that is visible.
fn miss(visible: f64) -> f64 {
    C_MISS * (visible / 0.5).min(1.0)
}

/// Whether two boxes share some area.
fn overlap(a: &BBox, b: &BBox) -> bool {
    a[0] < b[2] && b[0] < a[2] && a[1] < b[3] && b[1] < a[3]
}

/// The cost of reading box `o` as the detection of the visible part `d`: squared edge
/// residuals in σ, inward edges of a truncated box capped (see the module doc).
fn pair_cost(d: &Detection, o: &BBox, truncated: bool, met: [bool; 4], box_noise: f64) -> f64 {
    let p = &d.bbox;
    let sigma = (box_noise * 0.5 * ((o[2] - o[0]) + (o[3] - o[1]))).max(SIGMA_PX);
    (0..4)
        .map(|s| {
            // positive: the box reaches beyond the visible part
            let out = if s < 2 { p[s] - o[s] } else { o[s] - p[s] } / sigma;
            if out >= 0.0 || !truncated {
                out * out
            } else if met[s] {
                (out * out).min(C_MET_EDGE)
            } else {
                (out * out).min(C_LEAF_EDGE)
            }
        })
        .sum()
}

/// Per box, the fruit matched to it and at what cost.
type Holder = Vec<Option<(usize, f64)>>;

/// One view's cost and, per box, the fruit (hypothesis index) matched to it: the pairs of a
/// prediction and a box are taken cheapest first (then by prediction and box order), each
/// prediction and box once, while a pair costs less than leaving both unmatched.
fn view_cost(v: &FitView<'_>, preds: &[Detection], box_noise: f64) -> (f64, Holder) {
    let mut pairs: Vec<(f64, usize, usize)> = Vec::new();
    for (p, d) in preds.iter().enumerate() {
        for (b, o) in v.boxes.iter().enumerate() {
            if !overlap(&d.bbox, o) {
                continue;
            }
            let c = pair_cost(d, o, v.truncated[b], v.met[b], box_noise);
            if c < C_BOX + miss(d.visible) {
                pairs.push((c, p, b));
            }
        }
    }
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
    let mut done = vec![false; preds.len()];
    let mut holder = vec![None; v.boxes.len()];
    let mut cost = 0.0;
    for (c, p, b) in pairs {
        if !done[p] && holder[b].is_none() {
            done[p] = true;
            holder[b] = Some((preds[p].fruit, c));
            cost += c;
        }
    }
    cost += holder.iter().filter(|u| u.is_none()).count() as f64 * C_BOX;
    for (p, d) in preds.iter().enumerate() {
        if !done[p] {
            cost += miss(d.visible);
        }
    }
    (cost, holder)
}

/// A render of hypothesis `h` in view `v`, at its version, with `add` added and `rem`
/// removed when they can hide it (else [`NONE`]).
type Key = (u32, u32, u32, u32, u32);

/// The views, prepared, and every hypothesis as each view sees it.
struct Verifier<'a> {
    views: &'a [ViewRef<'a>],
    fviews: &'a [FitView<'a>],
    frames: Vec<Projected>,
    box_noise: f64,
    min_views: usize,
}

/// A set of fruits with its renders and matches.
struct State {
    set: Vec<usize>,
    member: Vec<bool>,
    /// per view and hypothesis, its detection (valid for the members)
    dets: Vec<Vec<Option<Detection>>>,
    /// per view and hypothesis, bumped whenever what can hide it changes
    version: Vec<Vec<u32>>,
    view_cost: Vec<f64>,
    holders: Vec<Holder>,
    /// per hypothesis, views in which a box is matched to it
    matched: Vec<usize>,
    cost: f64,
}

/// A move's effect: the cost after it, and per changed view its cost and holders.
struct Outcome {
    cost: f64,
    views: Vec<(usize, f64, Holder)>,
}

impl<'a> Verifier<'a> {
    fn new(
        views: &'a [ViewRef<'a>],
        fviews: &'a [FitView<'a>],
        hyps: &[SphereFit],
        box_noise: f64,
        min_views: usize,
    ) -> Self {
        let frames = views
            .iter()
            .map(|v| {
                Projected::new(
                    v.intrinsics,
                    v.pose,
                    hyps.iter().map(|f| (f.centre, f.radius)),
                )
            })
            .collect();
        Verifier {
            views,
            fviews,
            frames,
            box_noise,
            min_views,
        }
    }

    /// The detection of `h` in view `v`, hidden by the fruits of `set`.
    fn render(&self, v: usize, h: usize, set: impl Iterator<Item = usize>) -> Option<Detection> {
        let f = &self.frames[v];
        detect_one(self.views[v].intrinsics, h, f, set, &[], &RENDER)
    }

    /// The cost of a fruit matched in `matched` views.
    fn penalty(&self, matched: usize) -> f64 {
        self.min_views.saturating_sub(matched) as f64 * C_FEW
    }

    /// `set` rendered and scored from scratch (`n` hypotheses).
    fn state(&self, set: Vec<usize>, n: usize) -> State {
        let mut member = vec![false; n];
        for &h in &set {
            member[h] = true;
        }
        let dets: Vec<Vec<Option<Detection>>> = (0..self.views.len())
            .map(|v| {
                let mut d = vec![None; n];
                for &h in &set {
                    d[h] = self.render(v, h, set.iter().copied());
                }
                d
            })
            .collect();
        let mut matched = vec![0usize; n];
        let mut view_costs = Vec::new();
        let mut holders = Vec::new();
        for v in 0..self.views.len() {
            let preds: Vec<Detection> = set.iter().filter_map(|&h| dets[v][h]).collect();
            let (c, holder) = view_cost(&self.fviews[v], &preds, self.box_noise);
            for (h, _) in holder.iter().flatten() {
                matched[*h] += 1;
            }
            view_costs.push(c);
            holders.push(holder);
        }
        let cost = C_FRUIT * set.len() as f64
            + view_costs.iter().sum::<f64>()
            + set.iter().map(|&h| self.penalty(matched[h])).sum::<f64>();
        State {
            set,
            member,
            dets,
            version: vec![vec![0; n]; self.views.len()],
            view_cost: view_costs,
            holders,
            matched,
            cost,
        }
    }

    /// The renders a move changes in view `v`: (hypothesis, key).
    fn keys(
        &self,
        st: &State,
        v: usize,
        add: Option<usize>,
        rem: Option<usize>,
    ) -> Vec<(usize, Key)> {
        let f = &self.frames[v];
        let rel = |x: Option<usize>, h: usize| match x {
            Some(x) if f.can_hide(x, h) => x as u32,
            _ => NONE,
        };
        let mut out = Vec::new();
        if let Some(a) = add
            && f.boxes[a].is_some()
        {
            out.push((a, (v as u32, a as u32, st.version[v][a], NONE, rel(rem, a))));
        }
        for &h in &st.set {
            if Some(h) == rem {
                continue;
            }
            let (ra, rr) = (rel(add, h), rel(rem, h));
            if ra != NONE || rr != NONE {
                out.push((h, (v as u32, h as u32, st.version[v][h], ra, rr)));
            }
        }
        out
    }

    /// Renders the keys `cache` lacks.
    fn fill(&self, st: &State, cache: &mut HashMap<Key, Option<Detection>>, keys: Vec<Key>) {
        let mut todo: Vec<Key> = keys
            .into_iter()
            .filter(|k| !cache.contains_key(k))
            .collect();
        todo.sort_unstable();
        todo.dedup();
        let done: Vec<Option<Detection>> = todo
            .par_iter()
            .map(|&(v, h, _, a, r)| {
                let set = st
                    .set
                    .iter()
                    .copied()
                    .filter(|&x| x as u32 != r)
                    .chain((a != NONE).then_some(a as usize));
                self.render(v as usize, h as usize, set)
            })
            .collect();
        cache.extend(todo.into_iter().zip(done));
    }

    /// The cost after adding `add` and removing `rem`, from the renders in `cache` (which
    /// must hold every key of the move), recomputing only the views the move changes.
    fn outcome(
        &self,
        st: &State,
        cache: &HashMap<Key, Option<Detection>>,
        add: Option<usize>,
        rem: Option<usize>,
    ) -> Outcome {
        let mut cost = st.cost + C_FRUIT * (add.is_some() as i32 - rem.is_some() as i32) as f64;
        let mut matched: Vec<(usize, usize)> = Vec::new(); // (hypothesis, new count)
        let count = |matched: &mut Vec<(usize, usize)>, h: usize, delta: isize| match matched
            .iter_mut()
            .find(|m| m.0 == h)
        {
            Some(m) => m.1 = (m.1 as isize + delta) as usize,
            None => matched.push((h, (st.matched[h] as isize + delta) as usize)),
        };
        let mut views = Vec::new();
        for v in 0..self.views.len() {
            let keys = self.keys(st, v, add, rem);
            let rem_seen = rem.is_some_and(|r| st.dets[v][r].is_some());
            if keys.is_empty() && !rem_seen {
                continue;
            }
            let new_det = |h: usize| match keys.iter().find(|k| k.0 == h) {
                Some((_, k)) => cache[k],
                None => st.dets[v][h],
            };
            let preds: Vec<Detection> = st
                .set
                .iter()
                .copied()
                .filter(|&h| Some(h) != rem)
                .chain(add)
                .filter_map(new_det)
                .collect();
            let (c, holder) = view_cost(&self.fviews[v], &preds, self.box_noise);
            cost += c - st.view_cost[v];
            for (h, _) in st.holders[v].iter().flatten() {
                count(&mut matched, *h, -1);
            }
            for (h, _) in holder.iter().flatten() {
                count(&mut matched, *h, 1);
            }
            views.push((v, c, holder));
        }
        // the penalties of the fruits whose matches changed, of the one removed and the one added
        if let Some(r) = rem {
            cost -= self.penalty(st.matched[r]);
        }
        if let Some(a) = add {
            cost += self.penalty(matched.iter().find(|m| m.0 == a).map_or(0, |m| m.1));
        }
        for &(h, n) in &matched {
            if Some(h) != rem && Some(h) != add {
                cost += self.penalty(n) - self.penalty(st.matched[h]);
            }
        }
        Outcome { cost, views }
    }

    /// Makes the move whose outcome is `out`.
    fn apply(
        &self,
        st: &mut State,
        cache: &HashMap<Key, Option<Detection>>,
        add: Option<usize>,
        rem: Option<usize>,
        out: Outcome,
    ) {
        for v in 0..self.views.len() {
            for (h, k) in self.keys(st, v, add, rem) {
                st.dets[v][h] = cache[&k];
            }
        }
        if let Some(r) = rem {
            st.set.retain(|&x| x != r);
            st.member[r] = false;
            for d in &mut st.dets {
                d[r] = None;
            }
        }
        if let Some(a) = add {
            st.set.push(a);
            st.member[a] = true;
        }
        // what can hide each hypothesis changed where the moved fruits can hide it
        for (v, f) in self.frames.iter().enumerate() {
            for h in 0..f.boxes.len() {
                if add.is_some_and(|x| f.can_hide(x, h)) || rem.is_some_and(|x| f.can_hide(x, h)) {
                    st.version[v][h] += 1;
                }
            }
        }
        for (v, c, holder) in out.views {
            for (h, _) in st.holders[v].iter().flatten() {
                st.matched[*h] -= 1;
            }
            for (h, _) in holder.iter().flatten() {
                st.matched[*h] += 1;
            }
            st.view_cost[v] = c;
            st.holders[v] = holder;
        }
        st.cost = out.cost;
    }
}

/// What the search settled on.
pub(crate) struct Verdict {
    /// The fruits, the cover's order kept, those added last.
    pub set: Vec<usize>,
    /// Per hypothesis, the views in which a box is matched to it (members only).
    pub matched: Vec<usize>,
    /// Per view and box: held by nobody or at more than [`REGROW`].
    pub regrow: Vec<Vec<bool>>,
}

/// Improves `chosen` by single removals, additions and swaps while the cost falls.
pub(crate) fn improve(
    views: &[ViewRef<'_>],
    fviews: &[FitView<'_>],
    hyps: &[SphereFit],
    chosen: &[usize],
    box_noise: f64,
    min_views: usize,
) -> Verdict {
    let ver = Verifier::new(views, fviews, hyps, box_noise, min_views);
    let mut st = ver.state(chosen.to_vec(), hyps.len());
    type Move = (Option<usize>, Option<usize>);
    let mut cache: HashMap<Key, Option<Detection>> = HashMap::new();
    for _ in 0..MAX_MOVES {
        // boxes explained badly or not at all
        let problem: Vec<Vec<bool>> = st
            .holders
            .iter()
            .map(|v| {
                v.iter()
                    .map(|h| h.is_none_or(|(_, c)| c > PROBLEM))
                    .collect()
            })
            .collect();
        let mut moves: Vec<Move> = Vec::new();
        for &g in &st.set {
            moves.push((None, Some(g)));
        }
        for (h, f) in hyps.iter().enumerate() {
            if f.views() + 1 < min_views || st.member[h] {
                continue;
            }
            let wanted = f
                .matches
                .iter()
                .enumerate()
                .any(|(v, m)| m.is_some_and(|(b, _)| problem[v][b]));
            if !wanted {
                continue;
            }
            moves.push((Some(h), None));
            for &g in &st.set {
                let near = (f.centre - hyps[g].centre).norm() < 0.5 * (f.radius + hyps[g].radius);
                let holds = f.matches.iter().enumerate().any(|(v, m)| {
                    m.is_some_and(|(b, _)| st.holders[v][b].is_some_and(|x| x.0 == g))
                });
                if near || holds {
                    moves.push((Some(h), Some(g)));
                }
            }
        }
        let mut keys: Vec<Key> = Vec::new();
        for &(a, r) in &moves {
            for v in 0..views.len() {
                keys.extend(ver.keys(&st, v, a, r).into_iter().map(|k| k.1));
            }
        }
        ver.fill(&st, &mut cache, keys);
        let best = moves
            .par_iter()
            .enumerate()
            .map(|(i, &(a, r))| (ver.outcome(&st, &cache, a, r).cost - st.cost, i))
            .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let Some((d, i)) = best else { break };
        if d >= -1e-9 {
            break;
        }
        let (a, r) = moves[i];
        let out = ver.outcome(&st, &cache, a, r);
        ver.apply(&mut st, &cache, a, r, out);
        cache.retain(|k, _| st.version[k.0 as usize][k.1 as usize] == k.2);
    }
    let regrow = st
        .holders
        .iter()
        .map(|v| {
            v.iter()
                .map(|h| h.is_none_or(|(_, c)| c > REGROW))
                .collect()
        })
        .collect();
    Verdict {
        set: st.set,
        matched: st.matched,
        regrow,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::localise::Vec3;
    use crate::localise::sim::{World, draw_scene, observe_scene, run_rng, scene_observation};

    fn sphere(centre: Vec3, radius: f64, matches: Vec<Option<(usize, f64)>>) -> SphereFit {
        let n = matches.len();
        SphereFit {
            centre,
            radius,
            matches,
            cost: 0.0,
            errors: vec![0.0; n],
            partial: vec![1.0; n],
        }
    }

    #[test]
    fn the_search_restores_a_dropped_berry_and_drops_a_ghost() {
        // a generated bunch seen noise-free; the hypotheses are the true berries (with the
        // boxes they made) and a ghost between two touching berries. Started from the truth
        // less one berry seen in three views plus the ghost, the search must end at the truth
        let world = World::parse(include_str!("../../../../models/worlds/bunch.json")).unwrap();
        let spec = world.scene.unwrap();
        let mut rng = run_rng(0, 2);
        let scene = draw_scene(&world, &spec, &mut rng);
        let (dets, seen) = observe_scene(&world, &scene, &mut rng);
        let obs = scene_observation(&world, &dets);
        let views: Vec<ViewRef<'_>> = obs.view_refs().collect();
        let fviews: Vec<FitView<'_>> = views.iter().map(FitView::new).collect();
        let boxes_of = |i: usize| -> Vec<Option<(usize, f64)>> {
            dets.iter()
                .map(|d| d.iter().position(|x| x.fruit == i).map(|b| (b, 1.0)))
                .collect()
        };
        let seen_fruits: Vec<usize> = (0..scene.fruits.len()).filter(|&i| seen[i] > 0).collect();
        let mut hyps: Vec<SphereFit> = seen_fruits
            .iter()
            .map(|&i| sphere(scene.fruits[i].centre, scene.fruits[i].radius, boxes_of(i)))
            .collect();
        // the berry to drop: seen in exactly three views; the ghost: halfway between two
        // berries seen in three views or more, claiming the first one's boxes
        let dropped = seen_fruits.iter().position(|&i| seen[i] == 3).unwrap();
        let (a, b) = (0..seen_fruits.len())
            .flat_map(|a| (a + 1..seen_fruits.len()).map(move |b| (a, b)))
            .find(|&(a, b)| {
                let (fa, fb) = (&scene.fruits[seen_fruits[a]], &scene.fruits[seen_fruits[b]]);
                a != dropped
                    && b != dropped
                    && seen[seen_fruits[a]] >= 3
                    && (fa.centre - fb.centre).norm() < 1.3 * (fa.radius + fb.radius)
            })
            .unwrap();
        let (fa, fb) = (&scene.fruits[seen_fruits[a]], &scene.fruits[seen_fruits[b]]);
        hyps.push(sphere(
            0.5 * (fa.centre + fb.centre),
            0.5 * (fa.radius + fb.radius),
            boxes_of(seen_fruits[a]),
        ));
        let ghost = hyps.len() - 1;
        let start: Vec<usize> = (0..seen_fruits.len())
            .filter(|&h| h != dropped)
            .chain([ghost])
            .collect();
        let verdict = improve(&views, &fviews, &hyps, &start, 0.01, 3);
        let mut set = verdict.set.clone();
        set.sort();
        assert_eq!(set, (0..seen_fruits.len()).collect::<Vec<_>>());
        assert!(verdict.matched[dropped] >= 3, "{:?}", verdict.matched);
    }
}
