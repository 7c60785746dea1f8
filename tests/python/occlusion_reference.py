"""Independent reference for the simulator's occlusion-aware boxes.

Renders a whole ID image by casting every pixel centre's ray against every sphere and leaf
disc (NumPy, no per-fruit windows, no analytic edges), then prints per view the pixel
bounding box of each fruit's visible pixels and its visible fraction, as JSON.

usage: occlusion_reference.py OBSERVATION.json SCENE.json
"""
import json
import sys

import numpy as np


def rotation(q):
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


# optical axes in the body frame: optical z = body x, optical x = -body y, optical y = -body z
BODY_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def main():
    obs = json.load(open(sys.argv[1]))
    scene = json.load(open(sys.argv[2]))
    cam = obs["camera"]
    w, h = cam["width"], cam["height"]
    fx, fy, cx, cy = cam["fx"], cam["fy"], cam["cx"], cam["cy"]
    uu, vv = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.stack([(uu - cx) / fx, (vv - cy) / fy, np.ones_like(uu)], axis=-1)
    out = []
    for view in obs["views"]:
        r_wb = rotation(view["orientation"])  # body -> world
        m = (r_wb @ BODY_FROM_OPTICAL).T  # world -> optical
        t = -m @ np.array(view["position"])
        depth = np.full((h, w), np.inf)
        ident = np.full((h, w), -1)
        dd = np.sum(rays * rays, axis=-1)
        for i, f in enumerate(scene["fruits"]):
            c = m @ np.array(f["centre"]) + t
            b = rays @ c
            disc = b * b - dd * (c @ c - f["radius"] ** 2)
            hit = disc >= 0
            tt = np.where(hit, (b - np.sqrt(np.maximum(disc, 0))) / dd, np.inf)
            nearer = hit & (tt > 0) & (tt < depth)
            depth[nearer] = tt[nearer]
            ident[nearer] = i
        for leaf in scene["leaves"]:
            c = m @ np.array(leaf["centre"]) + t
            n = m @ np.array(leaf["normal"])
            den = rays @ n
            with np.errstate(divide="ignore", invalid="ignore"):
                tt = (c @ n) / den
            p = rays * tt[..., None]
            inside = np.sum((p - c) ** 2, axis=-1) <= leaf["radius"] ** 2
            nearer = (np.abs(den) > 1e-12) & (tt > 0) & (tt < depth) & inside
            depth[nearer] = tt[nearer]
            ident[nearer] = -2
        boxes = {}
        for i, f in enumerate(scene["fruits"]):
            c = m @ np.array(f["centre"]) + t
            b = rays @ c
            disc = b * b - dd * (c @ c - f["radius"] ** 2)
            silhouette = (disc >= 0) & (b > 0)
            total = int(silhouette.sum())
            ys, xs = np.nonzero(ident == i)
            if total == 0 or len(xs) == 0:
                continue
            boxes[i] = {
                "bbox": [int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1],
                "visible": len(xs) / total,
            }
        out.append(boxes)
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main()
