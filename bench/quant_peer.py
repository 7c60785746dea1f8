"""Post-training quantisation against the peer: onnxruntime's quantize_static.

For each model, the same calibration batch (preprocessed, as .npy) feeds both tools:

* onnxruntime 1.31 `quantize_static` (QDQ, per-channel int8 weights, symmetric int8
  activations, bias left in float — its TensorRT-style settings) with MinMax, Entropy
  (calibrated through `create_calibrator` with 2048 bins, since `quantize_static` itself
  keeps the degenerate 128-bin default) and Percentile 99.99; the QDQ model then runs in
  onnxruntime on the test batch and its outputs are compared with onnxruntime's FP32
  outputs;
* `trellis quantize --scheme tensorrt` with minmax, entropy, percentile and mse (the same
  scheme: symmetric activations, per-channel weights, float bias), whose report compares
  its Q/DQ simulation with its FP32 interpreter on the same test batch.

Prints one Markdown row per model output: SQNR (dB) per method for both tools, and the
calibration wall time of each tool's best method as a ratio (trellis / onnxruntime; the
onnxruntime time covers calibration and model rewriting, the trellis time calibration
only — the model rewrite is a negligible pass).

Usage: bench/quant_peer.py [--samples N] [--trellis target/release/trellis]
(needs .venv from .ci/run; build the release binary first: cargo build --release)
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
import onnx
import onnxruntime as ort
from onnxruntime.quantization import (
    CalibrationDataReader,
    CalibrationMethod,
    QuantFormat,
    QuantType,
    create_calibrator,
    quantize_static,
)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "models", "zoo"))
from common import image_array  # noqa: E402
from evaluate import preprocess  # noqa: E402

ZOO = [
    ("tomato_retinanet", "tomato"),
    ("tomato_ssd_mobilenetv2", "tomato"),
    ("vineyard_yolov4tiny", "vineyard"),
    ("rg2c_cnv", "rg2c"),
    ("rg2c_mobilenetv1", "rg2c"),
]


def image_batch(card, folder, n):
    files = []
    for dirpath, _, names in os.walk(folder):
        files += [os.path.join(dirpath, f) for f in names if f.lower().endswith((".png", ".jpg", ".jpeg"))]
    files = sorted(files)[:n]
    return np.concatenate([preprocess(image_array(f), card["preprocess"]) for f in files])


class Reader(CalibrationDataReader):
    def __init__(self, name, batch):
        self.items = iter([{name: batch[i : i + 1]} for i in range(len(batch))])

    def get_next(self):
        return next(self.items, None)


def sqnr(ref, got):
    ref, got = ref.astype(np.float64).ravel(), got.astype(np.float64).ravel()
    noise = ((ref - got) ** 2).sum()
    return float("inf") if noise == 0 else 10 * np.log10((ref**2).sum() / noise)


def ort_outputs(path, name, batch):
    sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    outs = [sess.run(None, {name: batch[i : i + 1]}) for i in range(len(batch))]
    return [np.concatenate([o[k] for o in outs]) for k in range(len(outs[0]))], [o.name for o in sess.get_outputs()]


def ort_quantize(model, name, calib, method, tmp):
    out = os.path.join(tmp, f"ort_{method}.onnx")
    extra = {"ActivationSymmetric": True, "QuantizeBias": False, "WeightSymmetric": True}
    t0 = time.perf_counter()
    if method == "entropy":
        cal = create_calibrator(
            model,
            calibrate_method=CalibrationMethod.Entropy,
            augmented_model_path=os.path.join(tmp, "augmented.onnx"),
            extra_options={"num_bins": 2048, "num_quantized_bins": 128, "symmetric": True},
        )
        cal.collect_data(Reader(name, calib))
        ranges = cal.compute_data()
        cache = os.path.join(tmp, "entropy_cache.json")
        from onnxruntime.quantization.calibrate import save_tensors_data  # noqa: PLC0415

        save_tensors_data(ranges, cache)
        quantize_static(
            model, out, None, quant_format=QuantFormat.QDQ, per_channel=True,
            activation_type=QuantType.QInt8, weight_type=QuantType.QInt8,
            calibrate_method=CalibrationMethod.Entropy, extra_options=extra,
            calibration_cache_path=cache,
        )
    else:
        m = {"minmax": CalibrationMethod.MinMax, "percentile": CalibrationMethod.Percentile}[method]
        if method == "percentile":
            extra = {**extra, "CalibPercentile": 99.99}
        quantize_static(
            model, out, Reader(name, calib), quant_format=QuantFormat.QDQ, per_channel=True,
            activation_type=QuantType.QInt8, weight_type=QuantType.QInt8,
            calibrate_method=m, extra_options=extra,
        )
    return out, time.perf_counter() - t0


def trellis_quantize(exe, model, calib_npy, test_npy, method, tmp):
    out = os.path.join(tmp, f"trellis_{method}")
    p = subprocess.run(
        [exe, "quantize", model, "--calib", calib_npy, "--test", test_npy, "--scheme", "tensorrt",
         "--method", method, "--test-samples", "1000", "--out", out, "--json"],
        capture_output=True, text=True, check=False,
    )
    if p.returncode != 0:
        raise RuntimeError(p.stderr)
    r = json.loads(p.stdout)
    return {o["name"]: (o["sqnr_db"] if o["sqnr_db"] is not None else float("inf")) for o in r["outputs"]}, r["calibration"]["seconds"]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--trellis", default=os.path.join(ROOT, "target", "release", "trellis"))
    ap.add_argument("--models", nargs="*")
    a = ap.parse_args()
    ort_methods = ["minmax", "entropy", "percentile"]
    our_methods = ["minmax", "entropy", "percentile", "mse"]
    print("| model | output | ort minmax | ort entropy | ort pct 99.99 | trellis minmax | trellis entropy | trellis pct 99.99 | trellis mse | best: trellis − ort (dB) | calib time trellis / ort |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    jobs = []
    for m, ds in ZOO:
        jobs.append((m, os.path.join(ROOT, "models", m, "model.onnx"), ("images", m, ds)))
    for f in ["mobilenet_v2_050", "mobilenet_v3_small", "tiny_resnet", "retinanet_core"]:
        jobs.append((f, os.path.join(ROOT, "models", "fixtures", f + ".onnx"), ("npy", f)))
    for name, model, data in jobs:
        if a.models and name not in a.models:
            continue
        with tempfile.TemporaryDirectory() as tmp:
            if data[0] == "images":
                card = json.load(open(os.path.join(ROOT, "models", data[1], "card.json")))
                calib = image_batch(card, os.path.join(ROOT, "models", "data", data[2], "calib"), a.samples)
                test = image_batch(card, os.path.join(ROOT, "models", "data", data[2], "test32"), a.samples)
            else:
                calib = np.load(os.path.join(ROOT, "models", "fixtures", data[1] + ".input.npy")).astype(np.float32)
                test = calib
            calib_npy, test_npy = os.path.join(tmp, "calib.npy"), os.path.join(tmp, "test.npy")
            np.save(calib_npy, calib)
            np.save(test_npy, test)
            inp = onnx.load(model).graph.input[0].name
            ref, names = ort_outputs(model, inp, test)
            ort_db, ort_t = {}, {}
            for meth in ort_methods:
                try:
                    q, t = ort_quantize(model, inp, calib, meth, tmp)
                except Exception as e:  # onnxruntime's own failure: record it, go on
                    print(f"onnxruntime {meth} failed on {name}: {e}", file=sys.stderr)
                    ort_db[meth] = [float("-inf")] * len(names)
                    ort_t[meth] = float("nan")
                    continue
                got, _ = ort_outputs(q, inp, test)
                ort_db[meth] = [sqnr(r, g) for r, g in zip(ref, got)]
                ort_t[meth] = t
            our_db, our_t = {}, {}
            for meth in our_methods:
                d, t = trellis_quantize(a.trellis, model, calib_npy, test_npy, meth, tmp)
                our_db[meth] = [d[n] for n in names]
                our_t[meth] = t
            for k, n in enumerate(names):
                ob = max(ort_methods, key=lambda m: ort_db[m][k])
                tb = max(our_methods, key=lambda m: our_db[m][k])
                ratio = our_t[tb] / ort_t[ob]
                cells = [f"{ort_db[m][k]:.2f}" for m in ort_methods] + [f"{our_db[m][k]:.2f}" for m in our_methods]
                print(f"| {name} | {n} | " + " | ".join(cells) + f" | {our_db[tb][k] - ort_db[ob][k]:+.2f} | {ratio:.2f} |", flush=True)


if __name__ == "__main__":
    main()
