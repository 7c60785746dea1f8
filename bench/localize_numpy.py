"""The whole `trellis localize` call (histogram filter, clustering, ghost handling by sphere
fits and box cover) written the straightforward NumPy/SciPy way: the speed peer of
bench/localize_call.sh, and a cross-check of the fruits it finds (tests/tests/localise.rs).

Written from the steps the book's localisation chapter describes, not translated from the
Rust: the filter is bench/mv3d_numpy.py (thesis Algorithm 1) plus the per-cell view count;
blobs are scipy.ndimage.label with 26-connectivity; probability maxima a 3x3x3 maximum
filter; each seed grows into a sphere by scipy.optimize.least_squares (MINPACK
Levenberg-Marquardt) on the box-edge residuals (open edges of truncated boxes one-sided,
pulled weakly where a neighbour bounds them, the other edges of truncated boxes soft, a
log-normal size prior once the scene's sizes are known), matching and leave-one-out outlier
removal alternating; fruits are the greedy quality cover of the boxes (the nearest fruit
owning a box), the coverage pass and the removal pass; pair seeds and ray crossings as the
second round, fits among the unfitted boxes as the third, refits without the boxes of fruits
in front as the last.

usage: localize_numpy.py OBS.json [--time N]
  prints {"objects": [[x, y, z, r], ...], "stages_ms": {...}, "elapsed_ms": ...} (the last of
  N timed runs with --time, plus "median_ms" over them)
"""
import json
import sys
import time

import numpy as np
from scipy import ndimage
from scipy.optimize import least_squares

sys.path.insert(0, __file__.rsplit("/", 1)[0])
import mv3d_numpy as mv  # noqa: E402

FAR = 1e9
MIN_SCORE, BOX_NOISE, RADII = 0.5, 0.05, (0.003, 0.2)
OUTLIER, OPEN_PULL, MIN_GAIN, WELL = 4.0, 0.2, 1.0, 0.9
SOFT_BEYOND, SOFT_SCALE, COVER_ERROR, REFIT_ROUNDS = 0.3, 0.04, 6.0, 4


def optical(view):
    r = mv.quat_to_matrix(np.asarray(view["orientation"], dtype=float))
    m = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], dtype=float) @ r.T
    return m, -m @ np.asarray(view["position"], dtype=float)


def inter(a, b):
    w = min(a[2], b[2]) - max(a[0], b[0])
    h = min(a[3], b[3]) - max(a[1], b[1])
    return w * h if w > 0 and h > 0 else 0.0


def area(b):
    return max(b[2] - b[0], 0.0) * max(b[3] - b[1], 0.0)


class View:
    def __init__(self, view, cam):
        self.fx, self.fy, self.cx, self.cy = mv.intrinsics(cam)
        self.w, self.h = cam["width"], cam["height"]
        self.m, self.t = optical(view)
        self.hard = None
        dets = view["detections"]
        self.boxes = np.array([d["bbox"] for d in dets], dtype=float).reshape(-1, 4)
        flagged = [bool(d.get("truncated", False)) for d in dets]
        n = len(dets)
        self.open = np.zeros((n, 4), dtype=bool)
        self.soft = np.zeros((n, 4), dtype=bool)
        self.met = np.zeros((n, 4), dtype=bool)
        self.allowed = self.boxes.copy()
        self.trunc = np.zeros(n, dtype=bool)
        for i, b in enumerate(self.boxes):
            border = [b[0] <= 0.5, b[1] <= 0.5, b[2] >= self.w - 0.5, b[3] >= self.h - 0.5]
            o = list(border)
            a = self.allowed[i]
            for s in range(4):
                if border[s]:
                    a[s] = -FAR if s < 2 else FAR
            if flagged[i]:
                strips = [[b[0] - 3, b[1], b[0] + 1, b[3]], [b[0], b[1] - 3, b[2], b[1] + 1],
                          [b[2] - 1, b[1], b[2] + 3, b[3]], [b[0], b[3] - 1, b[2], b[3] + 3]]
                met = False
                for s, strip in enumerate(strips):
                    for j, other in enumerate(self.boxes):
                        if j != i and inter(strip, other) > 0:
                            o[s] = met = True
                            self.met[i, s] = True
                            if not border[s]:
                                a[s] = min(a[s], other[s]) if s < 2 else max(a[s], other[s])
                if not met and not any(border):
                    o = [True] * 4
                    a[:] = [-FAR, -FAR, FAR, FAR]
                else:
                    # edges no detection meets: something undetected may have cut them too
                    self.soft[i] = [not x for x in o]
            self.open[i] = o
            self.trunc[i] = flagged[i] or any(border)
        # how far a truncated box's fruit may reach when scoring: soft edges do not limit it
        self.hard = np.where(self.soft, np.where(np.arange(4) < 2, -FAR, FAR), self.allowed)

    def predict(self, c, r):
        """Silhouette boxes of spheres c (N, 3), r (N,); NaN rows behind the camera."""
        q = c @ self.m.T + self.t
        x, y, z = q[:, 0], q[:, 1], q[:, 2]
        ok = (z > r * 1.000001) & (r > 0)
        den = np.where(ok, z * z - r * r, 1.0)
        out = np.full((len(r), 4), np.nan)
        for axis, a, f, cc in [(0, x, self.fx, self.cx), (1, y, self.fy, self.cy)]:
            d = np.sqrt(np.maximum(r * r * (a * a + den), 0.0))
            out[:, axis] = np.where(ok, f * (a * z - d) / den + cc, np.nan)
            out[:, axis + 2] = np.where(ok, f * (a * z + d) / den + cc, np.nan)
        return out

    def clip(self, p):
        c = np.stack([np.maximum(p[:, 0], 0), np.maximum(p[:, 1], 0),
                      np.minimum(p[:, 2], self.w), np.minimum(p[:, 3], self.h)], axis=1)
        bad = ~((c[:, 0] < c[:, 2]) & (c[:, 1] < c[:, 3]))
        c[bad] = np.nan
        return c

    def scores(self, p, only=None):
        """Agreement of predicted (clipped) boxes p (..., 4) with every box (or box `only`);
        NaN predictions agree with nothing."""
        sel = slice(None) if only is None else slice(only, only + 1)
        b, al, tr = self.boxes[sel], self.hard[sel], self.trunc[sel]
        p = np.asarray(p)[..., None, :]
        w = np.minimum(p[..., 2], b[:, 2]) - np.maximum(p[..., 0], b[:, 0])
        h = np.minimum(p[..., 3], b[:, 3]) - np.maximum(p[..., 1], b[:, 1])
        it = np.where((w > 0) & (h > 0), w * h, 0.0)
        ab = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
        ap = (p[..., 2] - p[..., 0]) * (p[..., 3] - p[..., 1])
        iou = it / np.maximum(ap + ab - it, 1e-12)
        wa = np.minimum(p[..., 2], al[:, 2]) - np.maximum(p[..., 0], al[:, 0])
        ha = np.minimum(p[..., 3], al[:, 3]) - np.maximum(p[..., 1], al[:, 1])
        inside = np.where((wa > 0) & (ha > 0), wa * ha, 0.0) / np.maximum(ap, 1e-12)
        s = np.where(it > 0, np.where(tr, it / ab * inside, iou), 0.0)
        s = np.nan_to_num(s, nan=0.0)
        return s[..., 0] if only is not None else s

    def best(self, p, mn, among=None):
        if np.isnan(p[0]) or len(self.boxes) == 0:
            return None
        s = self.scores(p)
        if among is not None:
            s = np.where(among, s, -1.0)
        i = int(np.argmax(s))
        return (i, s[i]) if s[i] >= mn else None


def match(views, excluded, th, mn, among=None):
    c, r = th[None, :3], th[3:4]
    return [None if x else v.best(v.clip(v.predict(c, r))[0], mn, None if among is None else among[k])
            for k, (v, x) in enumerate(zip(views, excluded))]


def residuals(th, views, matches, prior, only=None):
    c, r = th[None, :3], th[3:4]
    out = []
    for k, (v, m) in enumerate(zip(views, matches)):
        if m is None or (only is not None and k != only):
            continue
        i = m[0]
        o, a, op, so = v.boxes[i], v.allowed[i], v.open[i], v.soft[i]
        sigma = max(BOX_NOISE * 0.5 * ((o[2] - o[0]) + (o[3] - o[1])), 1.0)
        p = v.predict(c, r)[0]
        if np.isnan(p[0]):
            out.extend([1e3] * 4)
            continue
        for s in range(4):
            if so[s]:
                beyond = p[s] < o[s] if s < 2 else p[s] > o[s]
                # beside a detection, the reach beyond counts in a share of the box
                met = any(op[k] and abs(a[k]) < FAR for k in range(4))
                scale = max(SOFT_SCALE * 0.5 * ((o[2] - o[0]) + (o[3] - o[1])), sigma) if met else sigma
                d = (SOFT_BEYOND * sigma / scale if beyond else 1.0) * (p[s] - o[s])
            elif not op[s]:
                d = p[s] - o[s]
            else:
                pull = OPEN_PULL if abs(a[s]) < FAR else 0.0
                if s < 2:
                    d = max(p[s] - o[s], 0) - max(a[s] - p[s], 0) + pull * min(p[s] - o[s], 0)
                else:
                    d = min(p[s] - o[s], 0) + max(p[s] - a[s], 0) + pull * max(p[s] - o[s], 0)
            out.append(d / sigma)
    if only is not None:
        return np.array(out)
    rr = th[3]
    out.append((RADII[0] - rr) * 1e3 if rr < RADII[0] else (rr - RADII[1]) * 1e3 if rr > RADII[1] else 0.0)
    if prior is not None:
        out.append((np.log(max(rr, RADII[0])) - prior[0]) / prior[1])
    return np.array(out)


def refine(views, matches, th, prior):
    try:
        return least_squares(residuals, th, args=(views, matches, prior), method="lm").x
    except ValueError:  # fewer residuals than parameters
        return th


def view_error(views, k, m, th):
    return float(np.mean(residuals(th, views, [m if j == k else None for j in range(len(views))], None, k) ** 2))


def fit(views, c0, r0, prior, among=None):
    th = np.array([*c0, np.clip(r0, *RADII)], dtype=float)
    matches, excluded = [None] * len(views), [False] * len(views)
    for rnd in range(4):
        new = match(views, excluded, th, 0.5 * MIN_SCORE if rnd == 0 else MIN_SCORE, among)
        same = all((a and a[0]) == (b and b[0]) for a, b in zip(new, matches))
        matches = new
        if rnd > 0 and same:
            break
        if sum(m is not None for m in matches) < 2:
            return None
        start = th
        th = refine(views, matches, start, prior)
        while True:
            errs = [view_error(views, k, m, th) for k, m in enumerate(matches) if m is not None]
            n = len(errs)
            if not errs or max(errs) <= OUTLIER or n <= 3:
                break
            best = None
            for k in [k for k, m in enumerate(matches) if m is not None]:
                wo = list(matches)
                wo[k] = None
                t2 = refine(views, wo, start, prior)
                cst = float(np.sum(residuals(t2, views, wo, prior) ** 2))
                if best is None or cst < best[0]:
                    best = (cst, k, t2)
            matches[best[1]], excluded[best[1]], th = None, True, best[2]
    matches = match(views, excluded, th, MIN_SCORE, among)
    n = sum(m is not None for m in matches)
    if n < 2 or not (RADII[0] <= th[3] <= RADII[1]) or not np.all(np.isfinite(th)):
        return None
    errors = [view_error(views, k, m, th) if m is not None else np.inf for k, m in enumerate(matches)]
    partial = []
    for v, m in zip(views, matches):
        if m is not None and v.trunc[m[0]]:
            p = v.clip(v.predict(th[None, :3], th[3:4]))[0]
            partial.append(0.0 if np.isnan(p[0]) else min(inter(p, v.boxes[m[0]]) / max(area(p), 1e-12), 1.0))
        else:
            partial.append(1.0)
    quality = [np.exp(-0.5 * e) * p if m is not None else 0.0 for e, p, m in zip(errors, partial, matches)]
    cost = sum(e for e in errors if np.isfinite(e)) * 4 / n
    return {"c": th[:3], "r": th[3], "matches": matches, "quality": quality, "cost": cost,
            "errors": errors}


def implied_radius(v, p, i):
    q = v.m @ p + v.t
    b = v.boxes[i]
    return 0.25 * q[2] * ((b[2] - b[0]) / v.fx + (b[3] - b[1]) / v.fy) if q[2] > 1e-6 else None


def start_radius(views, p):
    rs = []
    for v in views:
        q = v.m @ p + v.t
        if q[2] <= 1e-6 or len(v.boxes) == 0:
            continue
        u, w = v.fx * q[0] / q[2] + v.cx, v.fy * q[1] / q[2] + v.cy
        b = v.boxes
        inside = (u >= b[:, 0]) & (u <= b[:, 2]) & (w >= b[:, 1]) & (w <= b[:, 3])
        if inside.any():
            d = (u - 0.5 * (b[:, 0] + b[:, 2])) ** 2 + (w - 0.5 * (b[:, 1] + b[:, 3])) ** 2
            rs.append(implied_radius(v, p, int(np.argmin(np.where(inside, d, np.inf)))))
    return sorted(rs)[len(rs) // 2] if rs else None


def within(h, among):
    return among is None or all(m is None or among[k][m[0]] for k, m in enumerate(h["matches"]))


def add_new(hyps, f):
    ids = [m and m[0] for m in f["matches"]]
    if not any(np.linalg.norm(h["c"] - f["c"]) < 0.5 * min(h["r"], f["r"]) and [m and m[0] for m in h["matches"]] == ids for h in hyps):
        hyps.append(f)


def grow(views, starts, prior, hyps, among=None):
    tried = []
    for p, r in starts:
        p = np.asarray(p, dtype=float)
        if any(np.linalg.norm(h["c"] - p) < 0.3 * h["r"] and (r is None or abs(h["r"] - r) < 0.15 * r)
               and within(h, among) for h in hyps):
            continue
        r0 = r if r is not None else start_radius(views, p)
        if r0 is None:
            continue
        if any(np.linalg.norm(q - p) < 0.4 * min(rq, r0) and abs(rq - r0) < 0.15 * r0 for q, rq in tried):
            continue
        tried.append((p, r0))
        f = fit(views, p, r0, prior, among)
        if f is not None:
            add_new(hyps, f)


def depth(h, v):
    return float((v.m @ h["c"] + v.t)[2])


def select(hyps, views, min_views):
    nv = lambda h: sum(m is not None for m in h["matches"])  # noqa: E731
    open_ = [k for k, h in enumerate(hyps) if nv(h) >= min_views]

    def explain(chosen):
        # per box: quality and depth of the nearest chosen fruit that explains it
        best = [np.zeros(len(v.boxes)) for v in views]
        near = [np.full(len(v.boxes), np.inf) for v in views]
        for k in chosen:
            for vi, m in enumerate(hyps[k]["matches"]):
                if m is not None:
                    d = depth(hyps[k], views[vi])
                    if d < near[vi][m[0]]:
                        near[vi][m[0]], best[vi][m[0]] = d, hyps[k]["quality"][vi]
        return best, near

    def gain(k, bn):
        best, near = bn
        g = 0.0
        for vi, m in enumerate(hyps[k]["matches"]):
            if m is None:
                continue
            if depth(hyps[k], views[vi]) < near[vi][m[0]]:
                g += hyps[k]["quality"][vi] - best[vi][m[0]]
        return g

    def fitted(chosen):
        f = [np.zeros(len(v.boxes), dtype=bool) for v in views]
        for k in chosen:
            for vi, m in enumerate(hyps[k]["matches"]):
                if m is not None and hyps[k]["errors"][vi] <= COVER_ERROR:
                    f[vi][m[0]] = True
        return f

    def newly(k, f):
        return sum(1 for vi, m in enumerate(hyps[k]["matches"])
                   if m is not None and not f[vi][m[0]] and hyps[k]["errors"][vi] <= COVER_ERROR)

    def greedy(chosen, floor, state, score):
        # the highest score (then the cheapest, then the first) while it reaches the floor
        while True:
            st = state(chosen)
            cands = [(score(k, st), -hyps[k]["cost"], -k) for k in open_]
            cands = [c for c in cands if c[0] >= floor]
            if not cands:
                return
            k = -max(cands)[2]
            open_.remove(k)
            chosen.append(k)

    chosen = []
    greedy(chosen, MIN_GAIN, explain, gain)
    # every box comes from some fruit: those fitting boxes nobody fits, in min_views views
    greedy(chosen, min_views, fitted, newly)
    best = explain(chosen)
    total = lambda b: sum(x.sum() for x in b[0])  # noqa: E731
    i = len(chosen)
    while i > 0:
        i -= 1
        without = [x for x in chosen if x != chosen[i]]
        after = explain(without)
        if total(best) - total(after) < 0.5 * MIN_GAIN and newly(chosen[i], fitted(without)) < min_views:
            chosen.pop(i)
            best = after
    return chosen, best[0], fitted(chosen)


def box_family(v, i):
    b, op = v.boxes[i], v.open[i]
    if op.sum() > 1:
        return None
    rows, rhs = [], []
    for s in range(4):
        if op[s]:
            continue
        a = (b[s] - (v.cx if s % 2 == 0 else v.cy)) / (v.fx if s % 2 == 0 else v.fy)
        n = np.sqrt(1 + a * a)
        sign = 1.0 if s < 2 else -1.0
        row = [sign / n, 0.0, -1.0] if s % 2 == 0 else [0.0, sign / n, -1.0]
        rows.append(row)
        rhs.append(sign * a / n)
    x, *_ = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)
    return x if x[2] > 0 and np.all(np.isfinite(x)) else None


def pair_seeds(views, radii, wanted):
    z_steps = np.linspace(0, 1, 24)
    out = []
    for va, a in enumerate(views):
        mt = a.m.T
        o = -(mt @ a.t)
        for ia in range(len(a.boxes)):
            fam = box_family(a, ia)
            if fam is None:
                continue
            d = mt @ np.array([fam[0], fam[1], 1.0])
            k = fam[2]
            z0, z1 = radii[0] / k, radii[1] / k
            zs = z0 * (z1 / z0) ** z_steps
            cs, rs = o + zs[:, None] * d, zs * k
            for vb, b in enumerate(views):
                if vb == va or len(b.boxes) == 0:
                    continue
                ends = cs[[0, -1]] @ b.m.T + b.t
                if np.any(ends[:, 2] <= 1e-6):
                    continue
                pu = b.fx * ends[:, 0] / ends[:, 2] + b.cx
                pv = b.fy * ends[:, 1] / ends[:, 2] + b.cy
                pred = b.clip(b.predict(cs, rs))
                for ib, bb in enumerate(b.boxes):
                    if not (wanted[va][ia] and wanted[vb][ib]):
                        continue
                    if pu.max() < bb[0] or pu.min() > bb[2] or pv.max() < bb[1] or pv.min() > bb[3]:
                        continue
                    sc = b.scores(pred, ib)
                    n = int(np.argmax(sc))
                    if sc[n] <= 0:
                        continue
                    pa = a.clip(a.predict(cs[n:n + 1], rs[n:n + 1]))[0]
                    own = a.scores(pa, ia)
                    if min(sc[n], own) >= 0.5:
                        out.append((min(sc[n], own), cs[n], rs[n], va, vb))
    out.sort(key=lambda x: -x[0])
    groups = []
    for _, c, r, va, vb in out:
        for g in groups:
            if np.linalg.norm(g[0] - c) < 0.25 * g[1] and abs(g[1] - r) < 0.15 * g[1]:
                g[2].update((va, vb))
                break
        else:
            groups.append([c, r, {va, vb}])
    return [(g[0], g[1]) for g in groups if len(g[2]) >= 3]


def ray_crossings(views, unexplained):
    rays = []
    for vi, bi in unexplained:
        v, b = views[vi], views[vi].boxes[bi]
        d = np.array([(0.5 * (b[0] + b[2]) - v.cx) / v.fx, (0.5 * (b[1] + b[3]) - v.cy) / v.fy, 1.0])
        rays.append((-(v.m.T @ v.t), v.m.T @ d / np.linalg.norm(d)))
    out = []
    for n, (va, ba) in enumerate(unexplained):
        oa, da = rays[n]
        for m in range(n + 1, len(unexplained)):
            vb, bb = unexplained[m]
            if vb == va:
                continue
            ob, db = rays[m]
            w = oa - ob
            b, d, e = da @ db, da @ w, db @ w
            den = 1 - b * b
            if den < 1e-6:
                continue
            s, t = (b * e - d) / den, (e - b * d) / den
            if s <= 0 or t <= 0:
                continue
            pa, pb = oa + da * s, ob + db * t
            mid = 0.5 * (pa + pb)
            ra, rb = implied_radius(views[va], mid, ba), implied_radius(views[vb], mid, bb)
            if ra is None or rb is None:
                continue
            gap = np.linalg.norm(pa - pb) / min(ra, rb)
            if gap <= 1:
                out.append((gap, mid, 0.5 * (ra + rb)))
    out.sort(key=lambda x: x[0])
    return [(m, r) for _, m, r in out[: 4 * len(unexplained)]]


def refit_behind(views, hyps, chosen, prior):
    # a rejected hypothesis holding a box that a chosen fruit in front of it fits, refitted
    # without the boxes of the chosen fruits in front of it
    holders = [[[] for _ in v.boxes] for v in views]
    for g in chosen:
        for vi, m in enumerate(hyps[g]["matches"]):
            if m is not None and hyps[g]["errors"][vi] <= COVER_ERROR:
                holders[vi][m[0]].append(g)
    out = []
    for k, h in enumerate(hyps):
        if k in chosen:
            continue
        mask = [np.array([all(depth(hyps[g], v) >= depth(h, v) for g in gs) for gs in holders[vi]], dtype=bool)
                for vi, v in enumerate(views)]
        if not any(m is not None and not mask[vi][m[0]] for vi, m in enumerate(h["matches"])):
            continue
        f = fit(views, h["c"], h["r"], prior, mask)
        if f is not None:
            out.append(f)
    return out


# render and compare (the book: "Render and compare"): every view rendered with the set's
# mutual occlusion, boxes assigned one to one to the visible parts, cheapest pairs first
C_BOX, C_MISS, C_FRUIT, C_FEW = 16.0, 6.0, 2.0, 4.0
C_MET_EDGE, C_LEAF_EDGE, SIGMA_PX, PROBLEM, REGROW = 8.0, 1.0, 3.0, 4.0, 1.0


class Seen:
    """Every hypothesis as one view sees it: optical-frame sphere, analytic and clipped box."""

    def __init__(self, v, hyps):
        c = np.array([h["c"] for h in hyps]).reshape(-1, 3)
        r = np.array([h["r"] for h in hyps])
        self.q = c @ v.m.T + v.t
        self.r = r
        self.a = v.predict(c, r)
        self.c = v.clip(self.a)

    def ok(self, h):
        return not np.isnan(self.c[h][0])

    def hides(self, x, h):
        if x == h or not self.ok(x) or not self.ok(h):
            return False
        a, b = self.c[x], self.c[h]
        overl = a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]
        return overl and self.q[x][2] - self.r[x] <= self.q[h][2] + self.r[h]


def render(v, sn, h, members):
    """The box a detector would draw of hypothesis h hidden by the members: (bbox, visible
    fraction) or None."""
    if not sn.ok(h):
        return None
    a, c = sn.a[h], sn.c[h]
    cut = bool(np.any(a != c))
    occ = [x for x in members if sn.hides(x, h)]
    if not occ and not cut:
        return (c.copy(), 1.0)
    us = np.arange(int(np.floor(c[0])), int(np.ceil(c[2])))
    vs = np.arange(int(np.floor(c[1])), int(np.ceil(c[3])))
    uu, vv = np.meshgrid(us, vs)
    dx, dy = (uu + 0.5 - v.cx) / v.fx, (vv + 0.5 - v.cy) / v.fy

    def hit(q, r):
        b = dx * q[0] + dy * q[1] + q[2]
        dd = dx * dx + dy * dy + 1.0
        disc = b * b - dd * (q @ q - r * r)
        with np.errstate(invalid="ignore"):
            t = (b - np.sqrt(disc)) / dd
        return np.where(disc >= 0, t, np.nan)

    ts = hit(sn.q[h], sn.r[h])
    mine = ~np.isnan(ts)
    hidden = np.zeros_like(mine)
    for x in occ:
        tx = hit(sn.q[x], sn.r[x])
        hidden |= ~np.isnan(tx) & (tx > 0) & (tx < ts)
    seen = mine & ~hidden
    total, nseen = int(mine.sum()), int(seen.sum())
    if total == 0 or (nseen == total and not cut):
        return (c.copy(), 1.0)
    if nseen == 0:
        return None
    b = np.array([max(uu[seen].min(), c[0]), max(vv[seen].min(), c[1]),
                  min(uu[seen].max() + 1.0, c[2]), min(vv[seen].max() + 1.0, c[3])], dtype=float)
    for s_ in range(4):
        if abs(b[s_] - c[s_]) <= 1.5:
            b[s_] = c[s_]
    return (b, nseen / total)


def miss(vis):
    return C_MISS * min(vis / 0.5, 1.0)


def pair_cost(v, p, bi, box_noise):
    o = v.boxes[bi]
    sigma = max(box_noise * 0.5 * ((o[2] - o[0]) + (o[3] - o[1])), SIGMA_PX)
    c = 0.0
    for s_ in range(4):
        out = ((p[s_] - o[s_]) if s_ < 2 else (o[s_] - p[s_])) / sigma
        if out >= 0 or not v.trunc[bi]:
            c += out * out
        else:
            c += min(out * out, C_MET_EDGE if v.met[bi, s_] else C_LEAF_EDGE)
    return c


def view_cost(v, preds, box_noise):
    """preds: [(hypothesis, (bbox, visible))]; the cost and, per box, (holder, pair cost)."""
    pairs = []
    for pi, (h, (p, vis)) in enumerate(preds):
        for bi, o in enumerate(v.boxes):
            if p[0] < o[2] and o[0] < p[2] and p[1] < o[3] and o[1] < p[3]:
                c = pair_cost(v, p, bi, box_noise)
                if c < C_BOX + miss(vis):
                    pairs.append((c, pi, bi))
    pairs.sort()
    done, holder, cost = [False] * len(preds), [None] * len(v.boxes), 0.0
    for c, pi, bi in pairs:
        if not done[pi] and holder[bi] is None:
            done[pi], holder[bi] = True, (preds[pi][0], c)
            cost += c
    cost += C_BOX * sum(x is None for x in holder)
    cost += sum(miss(vis) for d, (_, (_, vis)) in zip(done, preds) if not d)
    return cost, holder


def set_cost(views, seens, dets, members, min_views, box_noise):
    total, holders, matched = C_FRUIT * len(members), [], {}
    for vi, v in enumerate(views):
        preds = [(h, dets[vi][h]) for h in members if dets[vi][h] is not None]
        c, hd = view_cost(v, preds, box_noise)
        total += c
        holders.append(hd)
        for x in hd:
            if x is not None:
                matched[x[0]] = matched.get(x[0], 0) + 1
    total += sum(C_FEW * max(min_views - matched.get(h, 0), 0) for h in members)
    return total, holders, matched


def improve(views, hyps, chosen, min_views, box_noise):
    """Single removals, additions and swaps while the cost falls; re-renders only the fruits
    a moved one can hide."""
    seens = [Seen(v, hyps) for v in views]
    members = list(chosen)
    dets = [{h: render(v, sn, h, members) for h in members} for v, sn in zip(views, seens)]
    cost, holders, matched = set_cost(views, seens, dets, members, min_views, box_noise)
    nv = lambda h: sum(m is not None for m in h["matches"])  # noqa: E731

    def trial(add, rem):
        new = [x for x in members if x != rem] + ([add] if add is not None else [])
        nd = []
        for vi, (v, sn) in enumerate(zip(views, seens)):
            d = {h: dets[vi][h] for h in new if h != add}
            for h in new:
                if h == add or any(x is not None and sn.hides(x, h) for x in (add, rem)):
                    d[h] = render(v, sn, h, new)
            nd.append(d)
        c, hd, mt = set_cost(views, seens, nd, new, min_views, box_noise)
        return c, new, nd, hd, mt

    for _ in range(200):
        problem = [[x is None or x[1] > PROBLEM for x in hd] for hd in holders]
        moves = [(None, g) for g in members]
        for h, f in enumerate(hyps):
            if nv(f) + 1 < min_views or h in members:
                continue
            if not any(m is not None and problem[vi][m[0]] for vi, m in enumerate(f["matches"])):
                continue
            moves.append((h, None))
            for g in members:
                near = np.linalg.norm(f["c"] - hyps[g]["c"]) < 0.5 * (f["r"] + hyps[g]["r"])
                holds = any(m is not None and holders[vi][m[0]] is not None and holders[vi][m[0]][0] == g
                            for vi, m in enumerate(f["matches"]))
                if near or holds:
                    moves.append((h, g))
        if not moves:
            break
        best = None
        for i, (a, r) in enumerate(moves):
            out = trial(a, r)
            if best is None or out[0] < best[0][0]:
                best = (out, i)
        if best[0][0] - cost >= -1e-9:
            break
        cost, members, dets, holders, matched = best[0]
    regrow = [np.array([x is None or x[1] > REGROW for x in hd], dtype=bool) for hd in holders]
    return members, matched, regrow


def localize(obs):
    t = [time.perf_counter()]
    lap = lambda: t.append(time.perf_counter())  # noqa: E731
    cam = obs["camera"]
    used = [v for v in obs["views"] if v["detections"]]
    if "grid" in obs:
        g = obs["grid"]
        cells, dims = mv.grid_cells(g["min"], g["max"], g["resolution"])
    else:
        # the default domain: the first camera's body axes, out to twice the reach (0.645 m)
        # along its optical axis and ±reach across, at 1 cm
        reach = 0.645
        axes = mv.quat_to_matrix(np.asarray(used[0]["orientation"], dtype=float))
        origin = np.asarray(used[0]["position"], dtype=float) + axes @ np.array([0.0, -reach, -reach])
        local, dims = mv.grid_cells([0.0] * 3, [2 * reach] * 3, 0.01)
        cells = origin + local @ axes.T
    state, hits = np.ones(len(cells)), np.zeros(len(cells), dtype=np.int32)
    for v in used:
        state = state * mv.view_likelihood(cells, v, cam, "gaussian", 0.5)
        state = state / max(state.max(), 1e-300)
        state[state < 1e-30] = 0.0  # as the Rust filter flushes (no subnormal floats)
        # the square kernel's support: inside some box of the view
        fx, fy, cx, cy = mv.intrinsics(cam)
        m, tt = optical(v)
        q = cells @ m.T + tt
        zs = np.where(q[:, 2] > 1e-6, q[:, 2], 1.0)
        u, w = fx * q[:, 0] / zs + cx, fy * q[:, 1] / zs + cy
        inside = np.zeros(len(cells), dtype=bool)
        for d in v["detections"]:
            b = d["bbox"]
            inside |= (u >= b[0]) & (u <= b[2]) & (w >= b[1]) & (w <= b[3])
        hits += inside & (q[:, 2] > 1e-6)
    lap()
    prob = state.reshape(dims[2], dims[1], dims[0])
    support = (hits.reshape(prob.shape) == len(used)) & (prob > 0)
    labels, nblobs = ndimage.label(support, structure=np.ones((3, 3, 3)))
    pts = cells.reshape(dims[2], dims[1], dims[0], 3)
    idx = np.arange(1, nblobs + 1)
    mass = ndimage.sum(prob, labels, idx)
    centres = np.stack([ndimage.sum(prob * pts[..., a], labels, idx) for a in range(3)], axis=1) / mass[:, None]
    lap()
    top = prob[support].max() if nblobs else 0.0
    masked = np.where(support, prob, 0.0)
    peak = (masked == ndimage.maximum_filter(masked, size=3, mode="constant")) & support & (prob >= 0.01 * top)
    order = np.argsort(-masked[peak], kind="stable")
    views = [View(v, cam) for v in used]
    total = sum(len(v.boxes) for v in views)
    seeds = pts[peak][order][: 8 * total + 8]
    starts = [(c, None) for c in centres] + [(c, None) for c in seeds]
    min_views = min(3, max(2, len(views)))  # localize's default, capped at the views
    hyps = []
    grow(views, starts, None, hyps)
    chosen, best, fitted = select(hyps, views, min_views)
    lap()
    logs = [np.log(hyps[k]["r"]) for k in chosen
            if any(m is not None and not views[vi].trunc[m[0]] for vi, m in enumerate(hyps[k]["matches"]))]
    prior = None
    if len(logs) >= 3:
        prior = (float(np.mean(logs)), max(float(np.std(logs, ddof=1)), 0.05))
        wanted = [q < WELL for q in best]
        if any(w.any() for w in wanted):
            spread = np.exp(3 * prior[1])
            seeds = pair_seeds(views, (np.exp(prior[0]) / spread, np.exp(prior[0]) * spread), wanted)
            n0 = len(hyps)
            grow(views, seeds, prior, hyps)
            if len(hyps) > n0:
                chosen, best, fitted = select(hyps, views, min_views)
    unexplained = [(vi, bi) for vi, q in enumerate(best) for bi in range(len(q)) if q[bi] < 0.5]
    if unexplained:
        n0 = len(hyps)
        grow(views, ray_crossings(views, unexplained), prior, hyps)
        if len(hyps) > n0:
            chosen, best, fitted = select(hyps, views, min_views)
    # third round: among the boxes no chosen fruit fits
    unfitted = [~f for f in fitted]
    free = [(vi, bi) for vi, u in enumerate(unfitted) for bi in range(len(u)) if u[bi]]
    if len(free) >= min_views:
        starts = [(h["c"], h["r"]) for k, h in enumerate(hyps) if k not in chosen
                  and sum(1 for vi, m in enumerate(h["matches"]) if m is not None and unfitted[vi][m[0]]) >= 2]
        n0 = len(hyps)
        grow(views, starts + ray_crossings(views, free), prior, hyps, unfitted)
        if len(hyps) > n0:
            chosen, best, fitted = select(hyps, views, min_views)
    for _ in range(REFIT_ROUNDS):
        n0 = len(hyps)
        for f in refit_behind(views, hyps, chosen, prior):
            add_new(hyps, f)
        if len(hyps) == n0:
            break
        chosen, best, fitted = select(hyps, views, min_views)
    lap()
    # render and compare, then one more round of hypotheses for what it leaves unexplained
    box_noise = BOX_NOISE
    members, matched, regrow = improve(views, hyps, chosen, min_views, box_noise)
    free = [(vi, bi) for vi, u in enumerate(regrow) for bi in range(len(u)) if u[bi]]
    if len(free) >= min_views:
        n0 = len(hyps)
        grow(views, ray_crossings(views, free), prior, hyps, regrow)
        if len(hyps) > n0:
            members, matched, regrow = improve(views, hyps, members, min_views, box_noise)
    nv = lambda h: sum(m is not None for m in h["matches"])  # noqa: E731
    chosen = [h for h in members if max(matched.get(h, 0), nv(hyps[h])) >= min_views]
    lap()
    if obs.get("objects") is not None:
        chosen = chosen[: obs["objects"]]
    objects = sorted([[*hyps[k]["c"], hyps[k]["r"]] for k in chosen])
    names = ["filter", "clustering", "hypotheses", "cover", "verify"]
    stages = {n: (t[i + 1] - t[i]) * 1e3 for i, n in enumerate(names)}
    return {"objects": [[float(x) for x in o] for o in objects], "stages_ms": stages,
            "elapsed_ms": (t[-1] - t[0]) * 1e3}


def main():
    args = sys.argv[1:]
    runs = 1
    if "--time" in args:
        i = args.index("--time")
        runs = int(args[i + 1])
        del args[i : i + 2]
    obs = json.load(open(args[0]))
    times = []
    for _ in range(runs):
        out = localize(obs)
        times.append(out["elapsed_ms"])
    out["median_ms"] = float(np.median(times))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
