"""Shared pieces of the model-zoo scripts: Pascal VOC loading, image tensors, ONNX export,
anchor descriptions, model cards. Developer-only (needs torch; see requirements-gen.txt)."""
import json
import math
import os
import xml.etree.ElementTree as ET

import numpy as np
from PIL import Image

MEAN = [0.485, 0.456, 0.406]
STD = [0.229, 0.224, 0.225]


def load_voc(root, split, classes):
    """[(png path, boxes (n, 4) float32 xyxy, labels (n,) int64 0-based, difficult (n,) bool)]"""
    out = []
    ann_dir = os.path.join(root, "annotations", split)
    for name in sorted(os.listdir(ann_dir)):
        t = ET.parse(os.path.join(ann_dir, name)).getroot()
        boxes, labels, diff = [], [], []
        for o in t.findall("object"):
            b = o.find("bndbox")
            boxes.append([float(b.find(k).text) for k in ("xmin", "ymin", "xmax", "ymax")])
            labels.append(classes.index(o.find("name").text))
            diff.append(o.find("difficult").text == "1")
        out.append((
            os.path.join(root, "images", split, name[:-4] + ".png"),
            np.array(boxes, np.float32).reshape(-1, 4),
            np.array(labels, np.int64),
            np.array(diff, bool),
        ))
    return out


def image_array(path, size=None):
    """HWC uint8 RGB, stretched to `size` (w, h) if given."""
    im = Image.open(path).convert("RGB")
    if size is not None and im.size != tuple(size):
        im = im.resize(tuple(size), Image.BILINEAR)
    return np.asarray(im)


def normalise(hwc_uint8):
    """NCHW float32 with the ImageNet mean/std used by every detector card."""
    x = hwc_uint8.astype(np.float32) / 255.0
    x = (x - np.array(MEAN, np.float32)) / np.array(STD, np.float32)
    return x.transpose(2, 0, 1)[None].copy()


def preprocess_card(size, mean=MEAN, std=STD, resize="stretch"):
    return {
        "layout": "NCHW",
        "colour": "RGB",
        "resize": resize,
        "size": list(size),
        "scale": 1.0 / 255.0,
        "mean": list(mean),
        "std": list(std),
        "formula": "x = (pixel / 255 - mean) / std, per channel",
    }


def export(module, example, path, input_name, output_names):
    import onnx
    import torch

    module.eval()
    torch.onnx.export(module, example, path, opset_version=13, input_names=[input_name],
                      output_names=output_names, dynamo=False, do_constant_folding=True)
    onnx.checker.check_model(onnx.load(path))


def anchor_levels(anchors_per_level, feature_sizes, strides, offset):
    """Describes anchors as, per level, the feature size, stride, centre offset and the
    list of (x0, y0, x1, y1) boxes about a centre; anchor k of location (y, x) is
    box_k + ((x + offset)·stride_x, (y + offset)·stride_y) repeated on both corners, with
    locations in row-major order and the boxes fastest. Checks the description reproduces
    `anchors_per_level` (a list of (n, 4) arrays) exactly."""
    levels = []
    for anchors, (fh, fw), (sy, sx) in zip(anchors_per_level, feature_sizes, strides):
        a = np.asarray(anchors, np.float64).reshape(fh, fw, -1, 4)
        cy = (np.arange(fh) + offset) * sy
        cx = (np.arange(fw) + offset) * sx
        base = a[0, 0] - np.array([cx[0], cy[0], cx[0], cy[0]])
        rebuilt = base[None, None] + np.stack(
            np.broadcast_arrays(cx[None, :, None], cy[:, None, None], cx[None, :, None], cy[:, None, None]), -1)
        err = np.abs(rebuilt - a).max()
        assert err < 1e-3, f"anchor description does not reproduce the anchors (max error {err})"
        levels.append({
            "feature_size": [int(fh), int(fw)],
            "stride": [float(sy), float(sx)],
            "offset": float(offset),
            "boxes": [[round(float(v), 6) for v in b] for b in base],
        })
    return levels


def write_card(dirpath, card):
    os.makedirs(dirpath, exist_ok=True)
    with open(os.path.join(dirpath, "card.json"), "w") as f:
        json.dump(card, f, indent=2)
        f.write("\n")


BOX_CLAMP = math.log(1000.0 / 16)
