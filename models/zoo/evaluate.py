"""FP32 metrics of a model-zoo model on its test split, with onnxruntime, written from the
model card alone (preprocessing, decoding, NMS) — the reference `trellis eval` reproduces.

    python models/zoo/evaluate.py models/<name> [--data DIR] [--write-card]

Detectors: Pascal VOC mAP@0.5 (all-point interpolation; IoU on continuous coordinates;
detections matched highest score first to the unmatched ground truth of their class with
the highest IoU; `difficult` ground truth neither rewards nor penalises), and total
precision, recall and F1 at the F1-optimal confidence threshold of the thesis' sweep (0 to
100 % in 1 % steps). Classifiers: accuracy, balanced accuracy, macro F1 and the confusion
matrix. With --write-card the metrics are stored in the card's "metrics".
"""
import argparse
import json
import os
import sys

import numpy as np
import onnxruntime as ort

sys.path.insert(0, os.path.dirname(__file__))
from common import image_array, load_voc  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def preprocess(img, pp):
    if pp["resize"] == "stretch" and (img.shape[1], img.shape[0]) != tuple(pp["size"]):
        from PIL import Image

        img = np.asarray(Image.fromarray(img).resize(tuple(pp["size"]), Image.BILINEAR))
    x = img.astype(np.float32) * np.float32(pp["scale"])
    x = (x - np.array(pp["mean"], np.float32)) / np.array(pp["std"], np.float32)
    return x.transpose(2, 0, 1)[None].astype(np.float32)


def anchors(levels):
    out = []
    for lv in levels:
        fh, fw = lv["feature_size"]
        sy, sx = lv["stride"]
        cy = (np.arange(fh) + lv["offset"]) * sy
        cx = (np.arange(fw) + lv["offset"]) * sx
        base = np.array(lv["boxes"], np.float64)
        shift = np.stack(np.broadcast_arrays(cx[None, :], cy[:, None], cx[None, :], cy[:, None]), -1)
        out.append((shift[:, :, None, :] + base[None, None]).reshape(-1, 4))
    return np.concatenate(out)


def decode_deltas(deltas, anc, weights, clamp):
    wx, wy, ww, wh = weights
    w = anc[:, 2] - anc[:, 0]
    h = anc[:, 3] - anc[:, 1]
    cx = anc[:, 0] + 0.5 * w
    cy = anc[:, 1] + 0.5 * h
    dx, dy = deltas[:, 0] / wx, deltas[:, 1] / wy
    dw = np.minimum(deltas[:, 2] / ww, clamp)
    dh = np.minimum(deltas[:, 3] / wh, clamp)
    pcx, pcy = dx * w + cx, dy * h + cy
    pw, ph = np.exp(dw) * w, np.exp(dh) * h
    return np.stack([pcx - 0.5 * pw, pcy - 0.5 * ph, pcx + 0.5 * pw, pcy + 0.5 * ph], 1)


def iou(a, b):
    x0 = np.maximum(a[:, None, 0], b[None, :, 0])
    y0 = np.maximum(a[:, None, 1], b[None, :, 1])
    x1 = np.minimum(a[:, None, 2], b[None, :, 2])
    y1 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    area = lambda r: (r[:, 2] - r[:, 0]) * (r[:, 3] - r[:, 1])  # noqa: E731
    return inter / np.maximum(area(a)[:, None] + area(b)[None, :] - inter, 1e-12)


def nms(boxes, scores, thr):
    order = np.argsort(-scores, kind="stable")
    keep = []
    while len(order):
        i = order[0]
        keep.append(i)
        if len(order) == 1:
            break
        ov = iou(boxes[i : i + 1], boxes[order[1:]])[0]
        order = order[1:][ov <= thr]
    return np.array(keep, np.int64)


def detect(sess, card, img):
    """[(class, score, box)] in the pixel coordinates of `img`."""
    pp, dec = card["preprocess"], card["decoding"]
    x = preprocess(img, pp)
    outs = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, {card["input"]["name"]: x})))
    sx, sy = img.shape[1] / pp["size"][0], img.shape[0] / pp["size"][1]
    if dec["kind"] in ("retinanet", "ssd"):
        logits = outs[dec["outputs"]["scores"]][0]
        deltas = outs[dec["outputs"]["boxes"]][0]
        boxes = decode_deltas(deltas.astype(np.float64), anchors(dec["anchors"]),
                              dec["box_coder"]["weights"], dec["box_coder"]["dwh_clamp"])
        if dec["score"] == "sigmoid":
            with np.errstate(over="ignore"):  # exp(+large) = inf gives a score of exactly 0
                scores = 1 / (1 + np.exp(-logits.astype(np.float64)))
        else:
            logits = logits.astype(np.float64)
            e = np.exp(logits - logits.max(1, keepdims=True))
            scores = (e / e.sum(1, keepdims=True))[:, 1:]  # drop the background column
    else:
        nc = len(card["classes"])
        all_b, all_s = [], []
        for head in dec["heads"]:
            p = outs[head["output"]][0].astype(np.float64)
            g = p.shape[-1]
            p = p.reshape(len(head["anchors"]), 5 + nc, g, g)
            sig = lambda v: 1 / (1 + np.exp(-v))  # noqa: E731
            gy, gx = np.meshgrid(np.arange(g), np.arange(g), indexing="ij")
            s = head["stride"]
            for a, (aw, ah) in enumerate(head["anchors"]):
                cx = (sig(p[a, 0]) + gx) * s
                cy = (sig(p[a, 1]) + gy) * s
                clamp = dec.get("wh_clamp", 10.0)
                w = np.exp(np.minimum(p[a, 2], clamp)) * aw
                h = np.exp(np.minimum(p[a, 3], clamp)) * ah
                all_b.append(np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], -1).reshape(-1, 4))
                all_s.append((sig(p[a, 4])[..., None] * sig(p[a, 5:].transpose(1, 2, 0))).reshape(-1, nc))
        boxes, scores = np.concatenate(all_b), np.concatenate(all_s)
    boxes = boxes * np.array([sx, sy, sx, sy])
    boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0, img.shape[1])
    boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0, img.shape[0])
    cfg = dec["nms"]
    dets = []
    for c in range(scores.shape[1]):
        m = scores[:, c] > cfg["score_threshold"]
        if not m.any():
            continue
        b, s = boxes[m], scores[m, c]
        for i in nms(b, s, cfg["iou"]):
            dets.append((c, float(s[i]), b[i]))
    dets.sort(key=lambda d: -d[1])
    return dets[: cfg["top_k"]]


def match(dets, gts, ncls, thr=0.5):
    """Per detection (class, score, tp, ignored) and per class the number of non-difficult
    ground truths, VOC style."""
    rows = []
    npos = np.zeros(ncls, np.int64)
    for img_dets, (boxes, labels, diff) in zip(dets, gts):
        for c in range(ncls):
            npos[c] += int(((labels == c) & ~diff).sum())
        taken = np.zeros(len(boxes), bool)
        for c, s, b in sorted(img_dets, key=lambda d: -d[1]):
            idx = np.nonzero(labels == c)[0]
            if len(idx) == 0:
                rows.append((c, s, False, False))
                continue
            ov = iou(b[None], boxes[idx])[0]
            j = int(np.argmax(ov))
            g = idx[j]
            if ov[j] >= thr:
                if diff[g]:
                    rows.append((c, s, False, True))
                elif not taken[g]:
                    taken[g] = True
                    rows.append((c, s, True, False))
                else:
                    rows.append((c, s, False, False))
            else:
                rows.append((c, s, False, False))
    return rows, npos


def voc_ap(rec, prec):
    mrec = np.concatenate([[0.0], rec, [1.0]])
    mpre = np.concatenate([[0.0], prec, [0.0]])
    for i in range(len(mpre) - 2, -1, -1):
        mpre[i] = max(mpre[i], mpre[i + 1])
    i = np.nonzero(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[i + 1] - mrec[i]) * mpre[i + 1]))


def detection_metrics(rows, npos, classes):
    aps = {}
    for c, name in enumerate(classes):
        r = sorted([x for x in rows if x[0] == c and not x[3]], key=lambda x: -x[1])
        tp = np.cumsum([x[2] for x in r])
        fp = np.cumsum([not x[2] for x in r])
        if npos[c] == 0:
            continue
        rec = tp / npos[c] if len(r) else np.zeros(0)
        prec = tp / np.maximum(tp + fp, 1e-12) if len(r) else np.zeros(0)
        aps[name] = voc_ap(rec, prec)
    best = None
    for t in range(101):
        thr = t / 100
        kept = [x for x in rows if x[1] >= thr and not x[3]]
        tp = sum(x[2] for x in kept)
        fp = len(kept) - tp
        fn = int(npos.sum()) - tp
        p = tp / (tp + fp) if tp + fp else 0.0
        rc = tp / (tp + fn) if tp + fn else 0.0
        f1 = 2 * p * rc / (p + rc) if p + rc else 0.0
        if best is None or f1 > best["f1"]:
            best = {"threshold": thr, "precision": p, "recall": rc, "f1": f1, "tp": tp, "fp": fp, "fn": fn}
    return {"map50": float(np.mean(list(aps.values()))), "ap50": aps, **best}


def evaluate_detector(model_dir, card, data, split):
    sess = ort.InferenceSession(os.path.join(model_dir, card["model"]), providers=["CPUExecutionProvider"])
    items = load_voc(data, split, card["classes"])
    dets, gts = [], []
    for path, boxes, labels, diff in items:
        dets.append(detect(sess, card, image_array(path)))
        gts.append((boxes, labels, diff))
    rows, npos = match(dets, gts, len(card["classes"]))
    m = detection_metrics(rows, npos, card["classes"])
    m["images"] = len(items)
    return m


def evaluate_classifier(model_dir, card, data, split):
    sess = ort.InferenceSession(os.path.join(model_dir, card["model"]), providers=["CPUExecutionProvider"])
    classes = card["classes"]
    conf = np.zeros((len(classes), len(classes)), np.int64)
    for t, cls in enumerate(classes):
        d = os.path.join(data, split, cls)
        for f in sorted(os.listdir(d)) if os.path.isdir(d) else []:
            x = preprocess(image_array(os.path.join(d, f)), card["preprocess"])
            out = sess.run(None, {card["input"]["name"]: x})[0][0]
            if card["output"]["kind"] == "binary-logit":
                pred = classes.index(card["output"]["positive_class"]) if out[0] > card["output"]["threshold"] else 1 - classes.index(card["output"]["positive_class"])
            else:
                pred = int(np.argmax(out))
            conf[t, pred] += 1
    recall = conf.diagonal() / np.maximum(conf.sum(1), 1)
    precision = conf.diagonal() / np.maximum(conf.sum(0), 1)
    f1 = np.where(precision + recall > 0, 2 * precision * recall / np.maximum(precision + recall, 1e-12), 0)
    return {"accuracy": float(conf.diagonal().sum() / conf.sum()), "balanced_accuracy": float(recall.mean()),
            "macro_f1": float(f1.mean()), "confusion": conf.tolist(), "images": int(conf.sum())}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model_dir")
    ap.add_argument("--data", default=os.path.join(ROOT, ".cache", "data"))
    ap.add_argument("--split", default="test")
    ap.add_argument("--dataset-dir", default="", help="a folder inside the dataset, e.g. test32")
    ap.add_argument("--write-card", action="store_true")
    a = ap.parse_args()
    card = json.load(open(os.path.join(a.model_dir, "card.json")))
    data = os.path.join(a.data, card["training"]["dataset"], a.dataset_dir)
    if card["task"] == "detection":
        m = evaluate_detector(a.model_dir, card, data, a.split)
    else:
        m = evaluate_classifier(a.model_dir, card, data, a.split)
    m["split"] = a.split
    m["data"] = os.path.relpath(data, ROOT) if data.startswith(ROOT) else data
    print(json.dumps(m, indent=2))
    if a.write_card:
        card["metrics"] = {"fp32": m}
        with open(os.path.join(a.model_dir, "card.json"), "w") as f:
            json.dump(card, f, indent=2)
            f.write("\n")


if __name__ == "__main__":
    main()
