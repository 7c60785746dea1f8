#!/usr/bin/env python3
"""A new user's check: export torchvision networks nobody here wrote with torch.onnx at
opsets 13-17, run them with onnxruntime and with `trellis run`, and compare.

Usage: python models/try_torchvision.py [--trellis target/debug/trellis] [--work /tmp/tv]
Prints a Markdown table (max |diff| relative to the output's largest magnitude).
Random weights, BatchNorm statistics re-estimated on synthetic images (see generate.py).
"""
import argparse
import os
import subprocess
import sys

import numpy as np
import onnxruntime as ort
import torch
import torch.nn as nn
import torchvision

sys.path.insert(0, os.path.dirname(__file__))
from generate import recalibrate_bn, synthetic_images  # noqa: E402


class DetCore(nn.Module):
    """A torchvision detector without its anchor decoding and NMS: backbone (+FPN) and head."""

    def __init__(self, det):
        super().__init__()
        self.backbone, self.head = det.backbone, det.head

    def forward(self, x):
        feats = self.backbone(x)
        feats = list(feats.values()) if isinstance(feats, dict) else [feats]
        out = self.head(feats)
        return out["cls_logits"], out["bbox_regression"]


def cases():
    tv = torchvision.models
    det = torchvision.models.detection
    yield "resnet18", tv.resnet18(), 224, 13
    yield "mobilenet_v3_large", tv.mobilenet_v3_large(), 224, 17
    yield "shufflenet_v2_x1_0", tv.shufflenet_v2_x1_0(), 224, 15
    yield "squeezenet1_1", tv.squeezenet1_1(), 224, 13
    yield "efficientnet_b0", tv.efficientnet_b0(), 224, 17
    yield "mnasnet0_5", tv.mnasnet0_5(), 224, 14
    yield "regnet_y_400mf", tv.regnet_y_400mf(), 224, 16
    yield "densenet121", tv.densenet121(), 224, 13
    yield "ssdlite320_mobilenet_v3_large core", DetCore(det.ssdlite320_mobilenet_v3_large(weights=None, weights_backbone=None)), 320, 17
    yield "retinanet_resnet50_fpn core", DetCore(det.retinanet_resnet50_fpn(weights=None, weights_backbone=None)), 320, 13
    yield "ssd300_vgg16 core", DetCore(det.ssd300_vgg16(weights=None, weights_backbone=None)), 300, 15


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--trellis", default="target/debug/trellis")
    ap.add_argument("--work", default="/tmp/trellis-torchvision")
    ap.add_argument("--only", default=None)
    args = ap.parse_args()
    os.makedirs(args.work, exist_ok=True)
    torch.manual_seed(0)
    torch.set_num_threads(2)
    rng = np.random.default_rng(1)
    print("| model | opset | outputs | max rel diff | result |")
    print("|---|---|---|---|---|")
    for name, model, size, opset in cases():
        if args.only and args.only not in name:
            continue
        tag = name.split()[0]
        recalibrate_bn(model, rng, size, batches=2, batch=4)
        x = synthetic_images(rng, 1, size)
        path = os.path.join(args.work, f"{tag}.onnx")
        with torch.no_grad():
            torch.onnx.export(model, torch.from_numpy(x), path, opset_version=opset, input_names=["input"], dynamo=False)
        np.save(os.path.join(args.work, f"{tag}.input.npy"), x)
        want = ort.InferenceSession(path, providers=["CPUExecutionProvider"]).run(None, {"input": x})
        out_dir = os.path.join(args.work, f"{tag}.out")
        r = subprocess.run([args.trellis, "run", path, "--input", os.path.join(args.work, f"{tag}.input.npy"), "--out", out_dir],
                           capture_output=True, text=True)
        if r.returncode != 0:
            print(f"| {name} | {opset} | - | - | trellis exit {r.returncode}: {r.stderr.strip()[:160]} |")
            continue
        worst = 0.0
        for k, w in enumerate(want):
            got = np.load(os.path.join(out_dir, f"{k}.npy"))
            worst = max(worst, float(np.abs(got - w).max() / max(np.abs(w).max(), 1e-30)))
        verdict = "agrees" if worst <= 1e-4 else "DIFFERS"
        print(f"| {name} | {opset} | {len(want)} | {worst:.1e} | {verdict} |", flush=True)


if __name__ == "__main__":
    main()
