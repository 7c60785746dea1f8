"""Trains the model zoo on the procedural datasets and exports each network core to ONNX
with its model card (models/<name>/). Developer-only: needs torch (requirements-gen.txt);
CPU-friendly (minutes per model on two cores). Deterministic from --seed up to
torch's CPU kernels.

    python models/zoo/train.py MODEL [--data models/.cache/data] [--epochs N] [--seed 0]

MODEL: tomato_retinanet | tomato_ssd_mobilenetv2 | vineyard_yolov4tiny | rg2c_cnv |
rg2c_mobilenetv1 | all
"""
import argparse
import os
import random
import sys
import time
from collections import OrderedDict

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(__file__))
from common import (BOX_CLAMP, MEAN, STD, anchor_levels, export, image_array, load_voc,  # noqa: E402
                    preprocess_card, write_card)
from datasets import TOMATO_CLASSES, VINE_CLASSES  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def save_weights(model, name):
    """The trained weights, for later checks and fine-tuning (not committed)."""
    d = os.path.join(ROOT, ".cache", "weights")
    os.makedirs(d, exist_ok=True)
    torch.save(model.state_dict(), os.path.join(d, name + ".pt"))


def seed_all(seed):
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    torch.set_num_threads(int(os.environ.get("TRELLIS_TRAIN_THREADS", "2")))


def conv_bn(cin, cout, k=3, s=1, act=None, groups=1):
    return nn.Sequential(nn.Conv2d(cin, cout, k, s, k // 2, groups=groups, bias=False),
                         nn.BatchNorm2d(cout), act or nn.ReLU(inplace=True))


# ---------------------------------------------------------------- detection data

class Detections(torch.utils.data.Dataset):
    """Tiles as float tensors in [0, 1] with boxes; horizontal flips and brightness jitter
    when `augment`."""

    def __init__(self, items, size=None, augment=False, label_offset=0):
        self.items, self.size, self.augment, self.off = items, size, augment, label_offset

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        path, boxes, labels, _ = self.items[i]
        img = image_array(path)
        h, w = img.shape[:2]
        boxes = boxes.copy()
        if self.size is not None:
            sw, sh = self.size[0] / w, self.size[1] / h
            img = image_array(path, self.size)
            boxes *= np.array([sw, sh, sw, sh], np.float32)
        x = torch.from_numpy(img.astype(np.float32) / 255.0).permute(2, 0, 1)
        if self.augment:
            if random.random() < 0.5:
                x = x.flip(-1)
                W = x.shape[-1]
                boxes = np.stack([W - boxes[:, 2], boxes[:, 1], W - boxes[:, 0], boxes[:, 3]], 1).astype(np.float32)
            x = (x * random.uniform(0.75, 1.25)).clamp(0, 1)
        return x, {"boxes": torch.from_numpy(boxes).reshape(-1, 4),
                   "labels": torch.from_numpy(labels + self.off)}


def loader(ds, batch, shuffle):
    return torch.utils.data.DataLoader(ds, batch_size=batch, shuffle=shuffle, num_workers=0,
                                       collate_fn=lambda b: tuple(zip(*b)))


def train_loop(model, data, epochs, lr, step_fn, log):
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=epochs * len(data), pct_start=0.15)
    t0 = time.time()
    for ep in range(epochs):
        model.train()
        total, n = 0.0, 0
        for batch in data:
            loss = step_fn(model, batch)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            opt.step()
            sched.step()
            total += float(loss.detach())
            n += 1
        log(f"epoch {ep + 1}/{epochs} loss {total / max(n, 1):.4f} ({time.time() - t0:.0f} s)")


# ---------------------------------------------------------------- RetinaNet

class SmallResNetFPN(nn.Module):
    """A small residual backbone (C3–C5 at strides 8, 16, 32) with a torchvision FPN and
    LastLevelP6P7: P3–P7, 48 channels."""

    def __init__(self, width=48):
        super().__init__()
        from torchvision.ops import FeaturePyramidNetwork
        from torchvision.ops.feature_pyramid_network import LastLevelP6P7

        def block(cin, cout, s):
            return nn.Sequential(conv_bn(cin, cout, 3, s), conv_bn(cout, cout, 3, 1))

        self.stem = nn.Sequential(conv_bn(3, 16, 3, 2), conv_bn(16, 24, 3, 2))
        self.c3 = block(24, 48, 2)
        self.c4 = block(48, 80, 2)
        self.c5 = block(80, 128, 2)
        self.fpn = FeaturePyramidNetwork([48, 80, 128], width, extra_blocks=LastLevelP6P7(width, width))
        self.out_channels = width

    def forward(self, x):
        c3 = self.c3(self.stem(x))
        c4 = self.c4(c3)
        c5 = self.c5(c4)
        return self.fpn(OrderedDict([("0", c3), ("1", c4), ("2", c5)]))


def build_retinanet():
    from torchvision.models.detection import RetinaNet
    from torchvision.models.detection.anchor_utils import AnchorGenerator
    from torchvision.models.detection.retinanet import RetinaNetHead

    # tomatoes are round: one size per level and three aspect ratios near one are enough
    sizes = ((20,), (40,), (80,), (160,), (256,))
    ag = AnchorGenerator(sizes, ((0.6, 1.0, 1.6),) * 5)
    backbone = SmallResNetFPN()
    head = RetinaNetHead(backbone.out_channels, ag.num_anchors_per_location()[0], len(TOMATO_CLASSES))
    for h in (head.classification_head, head.regression_head):
        h.conv = nn.Sequential(*list(h.conv)[:2])  # two 3×3 convs per subnet instead of four
    model = RetinaNet(backbone, len(TOMATO_CLASSES), min_size=300, max_size=300, image_mean=MEAN,
                      image_std=STD, anchor_generator=ag, head=head, size_divisible=1)
    return model, sizes


class RetinaCore(nn.Module):
    """Backbone + FPN + heads; no anchors, decoding or NMS (as the thesis deploys it)."""

    def __init__(self, m):
        super().__init__()
        self.m = m

    def forward(self, x):
        feats = list(self.m.backbone(x).values())
        out = self.m.head(feats)
        return out["cls_logits"], out["bbox_regression"]


def torchvision_anchors(model, size):
    """The anchors torchvision trained with, per level, for a `size` (h, w) input (its
    AnchorGenerator or SSD's DefaultBoxGenerator)."""
    from torchvision.models.detection.image_list import ImageList

    x = torch.zeros(1, 3, *size)
    with torch.no_grad():
        feats = list(model.backbone(x).values())
        anchors = model.anchor_generator(ImageList(x, [size]), feats)[0].numpy()
    shapes = [tuple(f.shape[-2:]) for f in feats]
    counts = [h * w * model.anchor_generator.num_anchors_per_location()[i] for i, (h, w) in enumerate(shapes)]
    per_level = np.split(anchors, np.cumsum(counts)[:-1])
    return per_level, shapes


def train_retinanet(a):
    seed_all(a.seed)
    data = os.path.join(a.data, "tomato")
    train = load_voc(data, "train", TOMATO_CLASSES)
    model, sizes = build_retinanet()

    def step(m, batch):
        imgs, targets = batch
        losses = m(list(imgs), list(targets))
        return losses["classification"] + losses["bbox_regression"]

    train_loop(model, loader(Detections(train, augment=True), 8, True), a.epochs or 60, 3e-3, step, print)
    model.eval()
    name = "tomato_retinanet"
    out = os.path.join(ROOT, name)
    os.makedirs(out, exist_ok=True)
    save_weights(model, name)
    core = RetinaCore(model)
    export(core, torch.zeros(1, 3, 300, 300), os.path.join(out, "model.onnx"), "images",
           ["cls_logits", "bbox_regression"])
    per_level, shapes = torchvision_anchors(model, (300, 300))
    strides = [(300 // h, 300 // w) for h, w in shapes]  # torchvision's integer strides
    card = base_card(name, "detection", "tomato", a, size=(300, 300))
    card["architecture"] = ("RetinaNet: small residual backbone (C3–C5), torchvision FPN P3–P7 with "
                            "LastLevelP6P7 (48 channels), class and box subnets of two 3×3 convs")
    card["classes"] = TOMATO_CLASSES
    card["decoding"] = {
        "kind": "retinanet",
        "outputs": {"scores": "cls_logits", "boxes": "bbox_regression"},
        "score": "sigmoid",
        "background_class": None,
        "anchors": anchor_levels(per_level, shapes, strides, 0.0),
        "anchor_generation": {"sizes": [list(s) for s in sizes], "aspect_ratios": [0.6, 1.0, 1.6]},
        "box_coder": {"encoding": "dx,dy,dw,dh", "weights": [1.0, 1.0, 1.0, 1.0], "dwh_clamp": BOX_CLAMP},
        "nms": {"iou": 0.5, "score_threshold": 0.05, "top_k": 300, "per_class": True},
    }
    write_card(out, card)


# ---------------------------------------------------------------- SSD MobileNetV2

class MobileNetV2SSD(nn.Module):
    """MobileNetV2 ×0.5 features at strides 16 and 32 plus four extra layers: six maps
    (19, 10, 5, 3, 2, 1 for a 300 input), as SSD300."""

    def __init__(self):
        super().__init__()
        from torchvision.models import mobilenet_v2

        f = mobilenet_v2(width_mult=0.5).features
        self.to16 = f[:14]  # stride 16, 48 channels
        self.to32 = f[14:18]  # stride 32, 160 channels

        def extra(cin, mid, cout):
            return nn.Sequential(conv_bn(cin, mid, 1), conv_bn(mid, cout, 3, 2))

        self.extras = nn.ModuleList([extra(160, 64, 128), extra(128, 64, 128), extra(128, 32, 64), extra(64, 32, 64)])
        self.out_channels = [48, 160, 128, 128, 64, 64]

    def forward(self, x):
        a = self.to16(x)
        b = self.to32(a)
        outs = [a, b]
        for e in self.extras:
            outs.append(e(outs[-1]))
        return OrderedDict((str(i), o) for i, o in enumerate(outs))


def build_ssd():
    from torchvision.models.detection.anchor_utils import DefaultBoxGenerator
    from torchvision.models.detection.ssd import SSD, SSDHead

    backbone = MobileNetV2SSD()
    ag = DefaultBoxGenerator([[2], [2, 3], [2, 3], [2, 3], [2], [2]], min_ratio=0.1, max_ratio=0.6)
    head = SSDHead(backbone.out_channels, ag.num_anchors_per_location(), len(TOMATO_CLASSES) + 1)
    return SSD(backbone, ag, (300, 300), len(TOMATO_CLASSES) + 1, image_mean=MEAN, image_std=STD, head=head)


class SSDCore(nn.Module):
    def __init__(self, m):
        super().__init__()
        self.m = m

    def forward(self, x):
        feats = list(self.m.backbone(x).values())
        out = self.m.head(feats)
        return out["cls_logits"], out["bbox_regression"]


def train_ssd(a):
    seed_all(a.seed)
    data = os.path.join(a.data, "tomato")
    train = load_voc(data, "train", TOMATO_CLASSES)
    model = build_ssd()

    def step(m, batch):
        imgs, targets = batch
        losses = m(list(imgs), list(targets))
        return losses["classification"] + losses["bbox_regression"]

    train_loop(model, loader(Detections(train, augment=True, label_offset=1), 8, True), a.epochs or 8, 3e-3, step, print)
    model.eval()
    name = "tomato_ssd_mobilenetv2"
    out = os.path.join(ROOT, name)
    os.makedirs(out, exist_ok=True)
    save_weights(model, name)
    export(SSDCore(model), torch.zeros(1, 3, 300, 300), os.path.join(out, "model.onnx"), "images",
           ["cls_logits", "bbox_regression"])
    per_level, shapes = torchvision_anchors(model, (300, 300))
    strides = [(300 / h, 300 / w) for h, w in shapes]
    card = base_card(name, "detection", "tomato", a, size=(300, 300))
    card["architecture"] = "SSD: MobileNetV2 ×0.5 (strides 16 and 32) + four extra layers, torchvision SSDHead"
    card["classes"] = TOMATO_CLASSES
    card["decoding"] = {
        "kind": "ssd",
        "outputs": {"scores": "cls_logits", "boxes": "bbox_regression"},
        "score": "softmax",
        "background_class": 0,
        "anchors": anchor_levels(per_level, shapes, strides, 0.5),
        "box_coder": {"encoding": "dx,dy,dw,dh", "weights": [10.0, 10.0, 5.0, 5.0], "dwh_clamp": BOX_CLAMP},
        "nms": {"iou": 0.45, "score_threshold": 0.01, "top_k": 200, "per_class": True},
    }
    write_card(out, card)


# ---------------------------------------------------------------- YOLOv4-tiny

YOLO_ANCHORS = {32: [(28, 60), (60, 90), (34, 200)], 16: [(10, 12), (22, 26), (40, 48)]}
YOLO_SIZE = 320


class YoloTiny(nn.Module):
    """YOLOv4-tiny-style: conv/BN/LeakyReLU(0.1) with CSP-like split blocks, heads at strides
    32 and 16 joined by a nearest ×2 upsample and a concat."""

    def __init__(self, nc):
        super().__init__()
        act = lambda: nn.LeakyReLU(0.1, inplace=True)  # noqa: E731

        def c(cin, cout, k=3, s=1):
            return conv_bn(cin, cout, k, s, act())

        class CSP(nn.Module):
            def __init__(self, ch):
                super().__init__()
                self.a = c(ch, ch)
                self.b = c(ch // 2, ch // 2)
                self.c = c(ch // 2, ch // 2)
                self.d = c(ch, ch, 1)

            def forward(self, x):
                x = self.a(x)
                h = x.shape[1] // 2
                y1 = self.b(x[:, h:])
                y2 = self.c(y1)
                y = self.d(torch.cat([y2, y1], 1))
                return torch.cat([x, y], 1), y

        self.stem = nn.Sequential(c(3, 16, 3, 2), c(16, 32, 3, 2))
        self.csp1, self.csp2, self.csp3 = CSP(32), CSP(64), CSP(128)
        self.pool = nn.MaxPool2d(2, 2)
        self.tail = c(256, 256)
        self.neck = c(256, 128, 1)
        self.head32 = nn.Sequential(c(128, 256), nn.Conv2d(256, 3 * (5 + nc), 1))
        self.reduce = c(128, 64, 1)
        self.head16 = nn.Sequential(c(64 + 128, 128), nn.Conv2d(128, 3 * (5 + nc), 1))

    def forward(self, x):
        x = self.stem(x)  # /4
        x, _ = self.csp1(x)
        x = self.pool(x)  # /8
        x, _ = self.csp2(x)
        x = self.pool(x)  # /16
        x, route = self.csp3(x)  # route: 128 ch at /16
        x = self.pool(x)  # /32
        x = self.neck(self.tail(x))
        p32 = self.head32(x)
        up = F.interpolate(self.reduce(x), scale_factor=2, mode="nearest")
        p16 = self.head16(torch.cat([up, route], 1))
        return p32, p16


def yolo_loss(outputs, targets, nc):
    """YOLOv3-style loss: each box goes to the anchor (of all six) its shape matches best,
    in the cell holding its centre; BCE on objectness (others zero), class and the centre
    offset, squared error on log size."""
    device = outputs[0].device
    anchors = [(32, YOLO_ANCHORS[32]), (16, YOLO_ANCHORS[16])]
    flat = [(s, k, aw, ah) for s, al in anchors for k, (aw, ah) in enumerate(al)]
    loss = torch.zeros((), device=device)
    objs = []
    preds = []
    for (s, _), p in zip(anchors, outputs):
        n, _, g, _ = p.shape
        preds.append(p.view(n, 3, 5 + nc, g, g).permute(0, 1, 3, 4, 2))
        objs.append(torch.zeros(n, 3, g, g, device=device))
    box_terms = []
    for b, t in enumerate(targets):
        for (x0, y0, x1, y1), lab in zip(t["boxes"].tolist(), t["labels"].tolist()):
            w, h = x1 - x0, y1 - y0
            if w < 2 or h < 2:
                continue
            ious = [min(w, aw) * min(h, ah) / (w * h + aw * ah - min(w, aw) * min(h, ah)) for _, _, aw, ah in flat]
            s, k, aw, ah = flat[int(np.argmax(ious))]
            li = 0 if s == 32 else 1
            g = preds[li].shape[2]
            cx, cy = (x0 + x1) / 2 / s, (y0 + y1) / 2 / s
            gx, gy = min(int(cx), g - 1), min(int(cy), g - 1)
            p = preds[li][b, k, gy, gx]
            objs[li][b, k, gy, gx] = 1.0
            tgt_xy = torch.tensor([cx - gx, cy - gy], device=device)
            tgt_wh = torch.tensor([np.log(w / aw), np.log(h / ah)], device=device, dtype=torch.float32)
            cls = torch.zeros(nc, device=device)
            cls[lab] = 1.0
            scale = 2.0 - w * h / (YOLO_SIZE * YOLO_SIZE)
            box_terms.append(scale * (F.binary_cross_entropy_with_logits(p[:2], tgt_xy, reduction="sum")
                                      + F.mse_loss(p[2:4], tgt_wh, reduction="sum"))
                             + F.binary_cross_entropy_with_logits(p[5:], cls, reduction="sum"))
    if box_terms:
        loss = loss + torch.stack(box_terms).sum() / len(targets)
    for pr, ob in zip(preds, objs):
        loss = loss + F.binary_cross_entropy_with_logits(pr[..., 4], ob, reduction="sum") / len(targets) * 0.5
    return loss


def train_yolo(a):
    seed_all(a.seed)
    data = os.path.join(a.data, "vineyard")
    train = load_voc(data, "train", VINE_CLASSES)
    nc = len(VINE_CLASSES)
    model = YoloTiny(nc)
    mean = torch.tensor(MEAN).view(1, 3, 1, 1)
    std = torch.tensor(STD).view(1, 3, 1, 1)

    def step(m, batch):
        imgs, targets = batch
        x = (torch.stack(imgs) - mean) / std
        return yolo_loss(m(x), targets, nc)

    train_loop(model, loader(Detections(train, size=(YOLO_SIZE, YOLO_SIZE), augment=True), 8, True),
               a.epochs or 30, 2e-3, step, print)
    model.eval()
    name = "vineyard_yolov4tiny"
    out = os.path.join(ROOT, name)
    os.makedirs(out, exist_ok=True)
    save_weights(model, name)
    export(model, torch.zeros(1, 3, YOLO_SIZE, YOLO_SIZE), os.path.join(out, "model.onnx"), "images",
           ["yolo_s32", "yolo_s16"])
    card = base_card(name, "detection", "vineyard", a, size=(YOLO_SIZE, YOLO_SIZE))
    card["architecture"] = ("YOLOv4-tiny-style: conv/BN/LeakyReLU(0.1), CSP split blocks, heads at strides 32 "
                            "and 16 joined by nearest ×2 upsample + concat")
    card["classes"] = VINE_CLASSES
    card["decoding"] = {
        "kind": "yolo",
        "score": "sigmoid(objectness) × sigmoid(class)",
        "layout": "channel a·(5 + C) + k of anchor a: tx, ty, tw, th, objectness, class 0 … C−1",
        "box": "cx = (sigmoid(tx) + x)·stride, cy = (sigmoid(ty) + y)·stride, w = exp(min(tw, wh_clamp))·anchor_w, h = exp(min(th, wh_clamp))·anchor_h",
        "wh_clamp": 10.0,
        "heads": [
            {"output": "yolo_s32", "stride": 32, "anchors": [list(v) for v in YOLO_ANCHORS[32]]},
            {"output": "yolo_s16", "stride": 16, "anchors": [list(v) for v in YOLO_ANCHORS[16]]},
        ],
        "nms": {"iou": 0.45, "score_threshold": 0.01, "top_k": 200, "per_class": True},
    }
    write_card(out, card)


# ---------------------------------------------------------------- classifiers

RG2C_CLASSES = ["no_grape", "grape"]


def load_chunks(root, split):
    xs, ys = [], []
    for label, cls in enumerate(RG2C_CLASSES):
        d = os.path.join(root, split, cls)
        for f in sorted(os.listdir(d)):
            xs.append(image_array(os.path.join(d, f)))
            ys.append(label)
    return np.stack(xs), np.array(ys, np.int64)


class CNV(nn.Module):
    """The CNV of thesis table 3.6 (FINN's topology): conv 64, 64, pool, conv 128, 128,
    pool, conv 256, 256 (all 3×3, unpadded, BatchNorm + ReLU), FC 256→512→512→1."""

    def __init__(self):
        super().__init__()

        def c(cin, cout):
            return nn.Sequential(nn.Conv2d(cin, cout, 3, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))

        self.features = nn.Sequential(c(3, 64), c(64, 64), nn.MaxPool2d(2), c(64, 128), c(128, 128), nn.MaxPool2d(2),
                                      c(128, 256), c(256, 256))
        self.fc = nn.Sequential(nn.Flatten(), nn.Linear(256, 512, bias=False), nn.BatchNorm1d(512), nn.ReLU(inplace=True),
                                nn.Linear(512, 512, bias=False), nn.BatchNorm1d(512), nn.ReLU(inplace=True),
                                nn.Linear(512, 1))

    def forward(self, x):
        return self.fc(self.features(x))


class MobileNetV1(nn.Module):
    """MobileNet v1 ×0.5 for 32×32 inputs (first convolution at stride 1), with the thesis'
    head: global average pooling, a fully connected layer, two logits."""

    def __init__(self, width=0.5):
        super().__init__()
        cfg = [(64, 1), (128, 2), (128, 1), (256, 2), (256, 1), (512, 2)] + [(512, 1)] * 5 + [(1024, 2), (1024, 1)]
        ch = int(32 * width)
        layers = [conv_bn(3, ch, 3, 1)]
        for cout, s in cfg:
            cout = int(cout * width)
            layers += [conv_bn(ch, ch, 3, s, groups=ch), conv_bn(ch, cout, 1)]
            ch = cout
        self.features = nn.Sequential(*layers)
        self.head = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(ch, 2))

    def forward(self, x):
        return self.head(self.features(x))


def chunk_tensors(root, split):
    """A split's chunks as NCHW tensors, x = (pixel / 255 − 0.5) / 0.5, and their labels."""
    x, y = load_chunks(root, split)
    return torch.from_numpy((x.astype(np.float32) / 255.0 - 0.5) / 0.5).permute(0, 3, 1, 2), torch.from_numpy(y)


def balanced_loader(xt, yt):
    """Batches of 64 drawn with replacement, each class equally likely."""
    y = yt.numpy()
    w = 1.0 / np.bincount(y)[y]
    sampler = torch.utils.data.WeightedRandomSampler(torch.from_numpy(w), len(y), replacement=True)
    return torch.utils.data.DataLoader(torch.utils.data.TensorDataset(xt, yt), batch_size=64, sampler=sampler)


def random_flip(xb):
    """The batch mirrored left–right half of the time."""
    return xb.flip(-1) if random.random() < 0.5 else xb


def train_classifier(a, name, model, epochs, lr):
    seed_all(a.seed)
    xt, yt = chunk_tensors(os.path.join(a.data, "rg2c"), "train")
    binary = name.endswith("cnv")
    data = balanced_loader(xt, yt)

    def step(m, batch):
        xb, yb = batch
        out = m(random_flip(xb))
        if binary:
            return F.binary_cross_entropy_with_logits(out[:, 0], yb.float())
        return F.cross_entropy(out, yb)

    train_loop(model, data, epochs, lr, step, print)
    model.eval()
    out = os.path.join(ROOT, name)
    os.makedirs(out, exist_ok=True)
    save_weights(model, name)
    export(model, torch.zeros(1, 3, 32, 32), os.path.join(out, "model.onnx"), "images", ["logits"])
    card = base_card(name, "classification", "rg2c", a, size=(32, 32))
    card["training"]["epochs"] = epochs
    card["preprocess"] = preprocess_card((32, 32), [0.5] * 3, [0.5] * 3)
    card["architecture"] = " ".join(model.__doc__.split()) if model.__doc__ else name
    card["classes"] = RG2C_CLASSES
    card["output"] = ({"kind": "binary-logit", "positive_class": "grape", "threshold": 0.0} if binary
                      else {"kind": "logits", "activation": "softmax"})
    write_card(out, card)


def base_card(name, task, dataset, a, size):
    return {
        "name": name,
        "task": task,
        "model": "model.onnx",
        "input": {"name": "images", "shape": [1, 3, size[1], size[0]]},
        "preprocess": preprocess_card(size),
        "training": {"dataset": dataset, "generator": "models/zoo/datasets.py", "data_seed": 0,
                     "seed": a.seed, "epochs": a.epochs, "script": "models/zoo/train.py " + name},
    }


def cli(doc, jobs_of):
    """The training scripts' command line: MODEL (or all), --data, --epochs, --seed; runs
    the jobs `jobs_of(args)` names."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model")
    ap.add_argument("--data", default=os.path.join(ROOT, ".cache", "data"))
    ap.add_argument("--epochs", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    jobs = jobs_of(a)
    names = list(jobs) if a.model == "all" else [a.model]
    for n in names:
        if n not in jobs:
            sys.exit(f"unknown model {n!r}; one of {', '.join(jobs)} or all")
        print(f"== {n}")
        jobs[n]()


def main():
    cli(__doc__, lambda a: {
        "tomato_retinanet": lambda: train_retinanet(a),
        "tomato_ssd_mobilenetv2": lambda: train_ssd(a),
        "vineyard_yolov4tiny": lambda: train_yolo(a),
        "rg2c_cnv": lambda: train_classifier(a, "rg2c_cnv", CNV(), a.epochs or 8, 2e-3),
        "rg2c_mobilenetv1": lambda: train_classifier(a, "rg2c_mobilenetv1", MobileNetV1(), a.epochs or 12, 3e-3),
    })


if __name__ == "__main__":
    main()
