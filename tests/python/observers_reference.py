"""Reference values for Trellis' range observers, written from the published algorithms.

* Histogram and entropy: NVIDIA's pytorch-quantization HistogramCalibrator
  (tools/pytorch-quantization/pytorch_quantization/calib/histogram.py, TensorRT v10.5):
  2048 bins of |x| over [0, max] from the first batch, later batches extend the range with
  bins of the same width; `_compute_amax_entropy` with bins[0] = bins[1], candidates
  i = 128 .. len(bins), Q built with numpy.digitize over linspace(0, i, 129), empty bins
  excluded, scipy.stats.entropy, the last minimum, amax = bin edge i.
* Percentile: `_compute_amax_percentile` (cumsum of the normalised histogram,
  searchsorted, the bin edge at that index).
* MSE: `_compute_amax_mse` (bin centres from 128 on, fake quantisation with scale
  127/amax, round half to even, clamp to [-128, 127], count-weighted mean).
* diffs: Vitis AI's cpu_diff_S (step = max(min/-128.5, max/127.5), fp0 = floor(log2(1/step)),
  positions fp0 .. fp0+scope-1, least squared error, first minimum), rounding half up.

Usage: observers_reference.py B0.npy B1.npy …  → JSON on stdout (the calibration batches
in order).
"""

import json
import sys

import numpy as np
from scipy.stats import entropy

NUM_BINS = 2048
START_BIN = 128
NBINS_Q = 128


def collect(batches):
    hist, edges = None, None
    for x in batches:
        x = np.abs(x.astype(np.float64).ravel())
        x_max = x.max()
        if hist is None:
            width = x_max / NUM_BINS
            hist = np.zeros(NUM_BINS)
            edges = np.arange(NUM_BINS + 1) * width
        else:
            width = edges[1] - edges[0]
            if x_max > edges[-1]:
                n = int(np.ceil(x_max / width))
                hist = np.concatenate([hist, np.zeros(n - len(hist))])
                edges = np.arange(n + 1) * width
        idx = np.minimum(np.floor(x / width).astype(np.int64), len(hist) - 1)
        hist += np.bincount(idx, minlength=len(hist))
    return hist, edges


def entropy_amax(hist, edges):
    bins = hist.copy()
    bins[0] = bins[1]
    total = bins.sum()
    divergences = []
    for i in range(START_BIN, len(bins) + 1):
        space = np.linspace(0, i, num=NBINS_Q + 1)
        digitized = np.digitize(range(i), space) - 1
        digitized[bins[:i] == 0] = -1
        counts = np.zeros(NBINS_Q)
        for idx, d in enumerate(digitized):
            if d != -1:
                counts[d] += bins[idx]
        keys, nums = np.unique(digitized[digitized != -1], return_counts=True)
        for k, n in zip(keys, nums):
            counts[k] /= n
        q = np.zeros(i)
        for idx, d in enumerate(digitized):
            if d != -1:
                q[idx] = counts[d]
        p = bins[:i].copy()
        p[-1] += bins[i:].sum()
        assert round(p.sum()) == round(total)
        divergences.append(entropy(p, q))
    div = np.array(divergences)
    last = len(div) - 1 - np.argmin(div[::-1])
    return float(edges[last + START_BIN])


def percentile_amax(hist, edges, pct):
    cdf = np.cumsum(hist / hist.sum())
    idx = np.searchsorted(cdf, pct / 100.0)
    return float(edges[idx])


def mse_amax(hist, edges):
    centres = (edges[1:] + edges[:-1]) / 2
    best, arg = None, None
    for i in range(START_BIN, len(centres)):
        amax = centres[i]
        scale = 127.0 / amax
        q = np.clip(np.round(centres * scale), -128, 127) / scale
        mse = ((q - centres) ** 2 * hist).mean()
        if best is None or mse < best:
            best, arg = mse, i
    return float(centres[arg])


def diffs(x, scope):
    x = x.astype(np.float64).ravel()
    step = max(x.min() / -128.5, x.max() / 127.5)
    fp0 = 18 if step <= np.finfo(np.float32).tiny else int(np.floor(np.log2(1.0 / step)))
    best, arg = None, None
    for fp in range(fp0, fp0 + scope):
        s = 2.0 ** fp
        q = np.clip(np.floor(x * s + 0.5), -128, 127) / s
        err = ((x - q) ** 2).sum()
        if best is None or err < best:
            best, arg = err, fp
    return min(arg, 12)


def main():
    batches = [np.load(p) for p in sys.argv[1:]]
    hist, edges = collect(batches)
    out = {
        "bins": len(hist),
        "entropy": entropy_amax(hist, edges),
        "percentile_99_9": percentile_amax(hist, edges, 99.9),
        "percentile_99_99": percentile_amax(hist, edges, 99.99),
        "mse": mse_amax(hist, edges),
        "diffs": [diffs(b, 5) for b in batches],
        "diffs_scope1": [diffs(b, 1) for b in batches],
        # every given batch as one calibration batch of several samples
        "diffs_together": diffs(np.concatenate([b.ravel() for b in batches]), 5),
        "diffs_together_scope1": diffs(np.concatenate([b.ravel() for b in batches]), 1),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
