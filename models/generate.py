#!/usr/bin/env python3
"""Generate Trellis' committed model fixtures (seeded, deterministic given the pinned
versions in models/requirements-gen.txt).

For each fixture: <name>.onnx (torch.onnx export, opset 13), <name>.input.npy (a synthetic
natural-looking image, normalised like ImageNet) and <name>.output_<k>.npy (onnxruntime's
outputs on that input). BatchNorm statistics are re-estimated on synthetic images so that
activations have realistic ranges (random-init BN statistics would not).

Usage:  python models/generate.py [--out models/fixtures]
"""
import argparse
import json
import os

import numpy as np
import onnx
import onnxruntime as ort
import torch
import torch.nn as nn
import torchvision
from torchvision.ops import FeaturePyramidNetwork
from torchvision.ops.feature_pyramid_network import LastLevelP6P7
from torchvision.models.detection.retinanet import RetinaNetHead

MEAN = np.array([0.485, 0.456, 0.406], np.float32).reshape(1, 3, 1, 1)
STD = np.array([0.229, 0.224, 0.225], np.float32).reshape(1, 3, 1, 1)


def synthetic_images(rng, n, size):
    """Greenhouse-like images: smooth leafy background, shaded round fruit, sensor noise."""
    h = w = size
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32) / size
    out = np.empty((n, 3, h, w), np.float32)
    for i in range(n):
        img = np.zeros((3, h, w), np.float32)
        base = rng.uniform(0.1, 0.5, 3).astype(np.float32) * np.array([0.6, 1.0, 0.5], np.float32)
        for c in range(3):
            img[c] = base[c]
            for _ in range(3):
                fx, fy, ph = rng.uniform(1, 6), rng.uniform(1, 6), rng.uniform(0, 6.3)
                img[c] += 0.08 * np.sin(2 * np.pi * (fx * xx + fy * yy) + ph)
        for _ in range(rng.integers(2, 7)):
            cx, cy = rng.uniform(0.1, 0.9, 2)
            r = rng.uniform(0.05, 0.18)
            colour = [np.array([0.8, 0.1, 0.1]), np.array([0.3, 0.7, 0.2]), np.array([0.9, 0.5, 0.1])][rng.integers(0, 3)]
            d2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / (r * r)
            mask = d2 < 1.0
            shade = np.clip(1.2 - 0.6 * d2 + 0.3 * np.exp(-((xx - cx + r / 3) ** 2 + (yy - cy + r / 3) ** 2) / (0.1 * r * r)), 0, 1.5)
            for c in range(3):
                img[c][mask] = (colour[c] * shade)[mask]
        img += rng.normal(0, 0.02, img.shape).astype(np.float32)
        out[i] = np.clip(img, 0, 1)
    return (out - MEAN) / STD


def recalibrate_bn(model, rng, size, batches=6, batch=8):
    for m in model.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.reset_running_stats()
            m.momentum = None  # cumulative average
    model.train()
    with torch.no_grad():
        for _ in range(batches):
            model(torch.from_numpy(synthetic_images(rng, batch, size)))
    model.eval()


class BasicBlock(nn.Module):
    def __init__(self, cin, cout, stride):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.down = None
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x):
        idt = x if self.down is None else self.down(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return self.relu(y + idt)


class TinyResNet(nn.Module):
    """ResNet-style backbone: stem, max-pool, four stages of two BasicBlocks."""

    def __init__(self, widths=(16, 32, 64, 128), num_classes=None):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, widths[0], 7, 2, 3, bias=False), nn.BatchNorm2d(widths[0]), nn.ReLU(inplace=True), nn.MaxPool2d(3, 2, 1))
        stages, cin = [], widths[0]
        for i, w in enumerate(widths):
            stages.append(nn.Sequential(BasicBlock(cin, w, 1 if i == 0 else 2), BasicBlock(w, w, 1)))
            cin = w
        self.stages = nn.ModuleList(stages)
        self.head = None if num_classes is None else nn.Linear(cin, num_classes)

    def features(self, x):
        x = self.stem(x)
        feats = []
        for s in self.stages:
            x = s(x)
            feats.append(x)
        return feats

    def forward(self, x):
        x = self.features(x)[-1]
        x = torch.flatten(nn.functional.adaptive_avg_pool2d(x, 1), 1)
        return self.head(x)


class RetinaNetCore(nn.Module):
    """Backbone + FPN P3–P7 (LastLevelP6P7: P6 from P5, ReLU, P7) + class/box subnets.
    Outputs the raw head tensors; no anchor decoding."""

    def __init__(self, num_classes=4, fpn=48):
        super().__init__()
        self.backbone = TinyResNet(widths=(16, 32, 64, 128))
        self.fpn = FeaturePyramidNetwork([32, 64, 128], fpn, extra_blocks=LastLevelP6P7(fpn, fpn))
        self.head = RetinaNetHead(fpn, num_anchors=9, num_classes=num_classes)

    def forward(self, x):
        c2, c3, c4, c5 = self.backbone.features(x)
        feats = list(self.fpn({"c3": c3, "c4": c4, "c5": c5}).values())
        out = self.head(feats)
        return out["cls_logits"], out["bbox_regression"]


def export(model, name, size, out_dir, rng, opset=13, output_names=("output",), fold=True):
    """fold=False keeps BatchNorm nodes and the exporter's Shape/Gather/Concat chains, so
    the fixture exercises Trellis' own folding."""
    recalibrate_bn(model, rng, size)
    x = synthetic_images(rng, 1, size)
    path = os.path.join(out_dir, f"{name}.onnx")
    torch.onnx.export(model, torch.from_numpy(x), path, opset_version=opset, input_names=["input"],
                      output_names=list(output_names), dynamo=False,
                      do_constant_folding=fold)
    m = onnx.load(path)
    onnx.checker.check_model(m)
    sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    outs = sess.run(None, {"input": x})
    np.save(os.path.join(out_dir, f"{name}.input.npy"), x)
    for k, o in enumerate(outs):
        np.save(os.path.join(out_dir, f"{name}.output_{k}.npy"), o.astype(np.float32))
    return {"name": name, "input": [1, 3, size, size], "outputs": [list(o.shape) for o in outs],
            "bytes": os.path.getsize(path), "opset": opset}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "fixtures"))
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    torch.set_num_threads(2)
    manifest = []
    manifest.append(export(torchvision.models.mobilenet_v2(width_mult=0.5, num_classes=4), "mobilenet_v2_050", 160, args.out, rng))
    manifest.append(export(torchvision.models.mobilenet_v3_small(width_mult=0.75, num_classes=4), "mobilenet_v3_small", 160, args.out, rng))
    manifest.append(export(TinyResNet(num_classes=4), "tiny_resnet", 128, args.out, rng, fold=False))
    manifest.append(export(RetinaNetCore(), "retinanet_core", 320, args.out, rng, output_names=("cls_logits", "bbox_regression"), fold=False))
    with open(os.path.join(args.out, "MANIFEST.json"), "w") as f:
        json.dump({"generator": "models/generate.py", "torch": torch.__version__, "torchvision": torchvision.__version__,
                   "onnxruntime": ort.__version__, "fixtures": manifest}, f, indent=2, sort_keys=True)
        f.write("\n")
    for m in manifest:
        print(f"{m['name']:<22} {m['bytes'] / 1e6:6.2f} MB  outputs {m['outputs']}")


if __name__ == "__main__":
    main()
