"""MonoVisual3DFilter (thesis Algorithm 1) in vectorised NumPy: the independent reference
for the Rust filter's numerics (tests/tests/localise.rs) and its speed peer (bench/run.sh).

Written from the thesis' equations, not from the Rust code: cell centres are built in the
base frame, taken to the camera body frame by the inverse of the pose quaternion, to the
optical frame (optical z = body x, x = -body y, y = -body z), projected with eq. 4.7;
eq. 4.2 averages the box kernels (eq. 4.4 square, eq. 4.5 Gaussian with sigma = a fraction of
the box size), eq. 4.6 normalises the view by its maximum, eq. 4.3 multiplies, and the state
is normalised after every view.

usage: mv3d_numpy.py OBS.json GRID_MIN GRID_MAX RES KERNEL SIGMA OUT.npy [--time N]
  GRID_MIN/MAX as x,y,z; KERNEL square|gaussian; writes the final state (float64, shape
  nz, ny, nx) normalised to a maximum of one; --time N prints the median seconds per view.
"""
import json
import sys
import time

import numpy as np


def quat_to_matrix(q):
    x, y, z, w = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def intrinsics(cam):
    if "hfov_deg" in cam:
        f = 0.5 * cam["width"] / np.tan(0.5 * np.deg2rad(cam["hfov_deg"]))
        return f, f, cam["width"] / 2, cam["height"] / 2
    return cam["fx"], cam["fy"], cam["cx"], cam["cy"]


def grid_cells(gmin, gmax, res):
    dims = [max(1, int(np.ceil((b - a) / res - 1e-9))) for a, b in zip(gmin, gmax)]
    axes = [gmin[i] + (np.arange(dims[i]) + 0.5) * res for i in range(3)]
    z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    return np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1), dims


def view_likelihood(cells, view, cam, kernel, sigma):
    fx, fy, cx, cy = intrinsics(cam)
    r = quat_to_matrix(np.asarray(view["orientation"], dtype=float))
    body = (cells - np.asarray(view["position"])) @ r  # rows: r^T (p - t)
    optical = np.stack([-body[:, 1], -body[:, 2], body[:, 0]], axis=1)
    front = optical[:, 2] > 1e-6
    zsafe = np.where(front, optical[:, 2], 1.0)
    u = fx * optical[:, 0] / zsafe + cx
    v = fy * optical[:, 1] / zsafe + cy
    boxes = [d["bbox"] for d in view["detections"]]
    p = np.zeros(len(cells))
    for b in boxes:
        if kernel == "square":
            p += ((u >= b[0]) & (u <= b[2]) & (v >= b[1]) & (v <= b[3])).astype(float)
        else:
            su, sv = sigma * (b[2] - b[0]), sigma * (b[3] - b[1])
            u0, v0 = 0.5 * (b[0] + b[2]), 0.5 * (b[1] + b[3])
            p += np.exp(-((u - u0) ** 2) / (2 * su * su) - ((v - v0) ** 2) / (2 * sv * sv))
    p = p / len(boxes) * front
    m = p.max()
    return p / m if m > 0 else p


def run(obs, cells, kernel, sigma):
    state = np.ones(len(cells))
    for view in obs["views"]:
        if not view["detections"]:
            continue
        state = state * view_likelihood(cells, view, obs["camera"], kernel, sigma)
        m = state.max()
        if m > 0:
            state = state / m
    return state


def main():
    args = sys.argv[1:]
    timing = None
    if "--time" in args:
        i = args.index("--time")
        timing = int(args[i + 1])
        del args[i : i + 2]
    path, gmin, gmax, res, kernel, sigma, out = args
    obs = json.load(open(path))
    gmin = [float(v) for v in gmin.split(",")]
    gmax = [float(v) for v in gmax.split(",")]
    cells, dims = grid_cells(gmin, gmax, float(res))
    state = run(obs, cells, kernel, float(sigma))
    np.save(out, state.reshape(dims[2], dims[1], dims[0]))
    if timing:
        views = [v for v in obs["views"] if v["detections"]]
        samples = []
        for _ in range(timing):
            t0 = time.perf_counter()
            run(obs, cells, kernel, float(sigma))
            samples.append((time.perf_counter() - t0) / len(views))
        print(json.dumps({"cells": len(cells), "seconds_per_view": float(np.median(samples))}))


if __name__ == "__main__":
    main()
