"""After training: evaluate each model, copy the small committed fixtures, write the cards'
metrics and READMEs.

    python models/zoo/publish.py [MODEL …] [--data models/.cache/data]

For each model directory models/<name>/ (with model.onnx and card.json from train.py):

* the FP32 metrics on the whole synthetic test split (card "metrics.fp32") and on the 32
  committed test images (card "metrics.fixture", which CI reproduces without torch);
* sample.input.npy (the first committed test image, preprocessed as the card says) and
  sample.output_<k>.npy, onnxruntime's outputs on it;
* README.md, the human model card.

Per dataset, models/data/<dataset>/ receives the 32 test images with their annotations
(test32/) and the calibration subset (calib/: 16 training tiles, or 32 chunks for RG2C).
"""
import argparse
import json
import os
import shutil
import sys

import numpy as np
import onnxruntime as ort

sys.path.insert(0, os.path.dirname(__file__))
import evaluate  # noqa: E402
from common import image_array  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODELS = ["tomato_retinanet", "tomato_ssd_mobilenetv2", "vineyard_yolov4tiny", "rg2c_cnv", "rg2c_mobilenetv1"]
TARGETS = {"detection": ("map50", 0.6, "mAP@0.5"), "classification": ("accuracy", 0.9, "accuracy")}


def copy_fixtures(data_root, dataset):
    src = os.path.join(data_root, dataset)
    dst = os.path.join(ROOT, "data", dataset)
    if os.path.isdir(dst):
        shutil.rmtree(dst)
    if dataset == "rg2c":
        for split, n in (("test", 16), ("train", 16)):
            for cls in ("grape", "no_grape"):
                files = sorted(os.listdir(os.path.join(src, split, cls)))
                step = max(1, len(files) // n)
                out = os.path.join(dst, "test32" if split == "test" else "calib", cls)
                os.makedirs(out, exist_ok=True)
                for f in files[::step][:n]:
                    shutil.copy(os.path.join(src, split, cls, f), out)
        return
    tiles = sorted(f[:-4] for f in os.listdir(os.path.join(src, "annotations", "test")))
    step = max(1, len(tiles) // 32)
    for sub in ("images", "annotations"):
        os.makedirs(os.path.join(dst, "test32", sub, "test"), exist_ok=True)
    for t in tiles[::step][:32]:
        shutil.copy(os.path.join(src, "images", "test", t + ".png"), os.path.join(dst, "test32", "images", "test"))
        shutil.copy(os.path.join(src, "annotations", "test", t + ".xml"), os.path.join(dst, "test32", "annotations", "test"))
    calib = [line.strip() for line in open(os.path.join(src, "calib.txt")) if line.strip()][:16]
    os.makedirs(os.path.join(dst, "calib"), exist_ok=True)
    for t in calib:
        shutil.copy(os.path.join(src, "images", "train", t + ".png"), os.path.join(dst, "calib"))


def first_fixture_image(dataset):
    d = os.path.join(ROOT, "data", dataset, "test32")
    if dataset == "rg2c":
        p = os.path.join(d, "grape")
    else:
        p = os.path.join(d, "images", "test")
    return os.path.join(p, sorted(os.listdir(p))[0])


def readme(card):
    m = card["metrics"]["fp32"]
    f = card["metrics"]["fixture"]
    key, target, label = TARGETS[card["task"]]
    met = m[key] >= target
    lines = [f"# {card['name']}", "", card.get("architecture", ""), ""]
    lines += ["| | |", "|---|---|",
              f"| task | {card['task']} |",
              f"| input | `{card['input']['name']}` {'×'.join(map(str, card['input']['shape']))}, "
              f"{card['preprocess']['colour']} {card['preprocess']['layout']} |",
              f"| preprocessing | {card['preprocess']['resize']} to {card['preprocess']['size'][0]}×{card['preprocess']['size'][1]}; "
              f"{card['preprocess']['formula']} (mean {card['preprocess']['mean']}, std {card['preprocess']['std']}) |",
              f"| classes | {', '.join(card['classes'])} |",
              f"| training data | `{card['training']['dataset']}` from `{card['training']['generator']}` (seed {card['training']['data_seed']}) |",
              f"| training | `{card['training']['script']}`, seed {card['training']['seed']}, {card['training']['epochs']} epochs |"]
    if card["training"].get("labels"):
        lines += [f"| labels | {card['training']['labels']} |"]
    lines += [""]
    if card["task"] == "detection":
        dec = card["decoding"]
        lines += ["## Decoding", "",
                  f"Kind `{dec['kind']}`, scores by {dec['score']}; NMS per class at IoU {dec['nms']['iou']}, "
                  f"score ≥ {dec['nms']['score_threshold']}, top {dec['nms']['top_k']}. "
                  "The exact anchors, box coder and output layout are in `card.json` (`decoding`).", ""]
        lines += ["## FP32 metrics", "",
                  f"On the synthetic test split ({m['images']} tiles), Pascal VOC, IoU ≥ 0.5, all-point AP:", "",
                  "| mAP@0.5 | precision | recall | F1 | F1-optimal threshold |", "|---|---|---|---|---|",
                  f"| {m['map50']:.4f} | {m['precision']:.4f} | {m['recall']:.4f} | {m['f1']:.4f} | {m['threshold']:.2f} |", "",
                  "Per class AP: " + ", ".join(f"{k} {v:.4f}" for k, v in m["ap50"].items()) + ".", "",
                  f"On the 32 committed test tiles (`models/data/{card['training']['dataset']}/test32`): mAP@0.5 "
                  f"{f['map50']:.4f}, F1 {f['f1']:.4f} at {f['threshold']:.2f}.", ""]
    else:
        lines += ["## FP32 metrics", "",
                  f"On the synthetic test split ({m['images']} chunks):", "",
                  "| accuracy | balanced accuracy | macro F1 |", "|---|---|---|",
                  f"| {m['accuracy']:.4f} | {m['balanced_accuracy']:.4f} | {m['macro_f1']:.4f} |", "",
                  f"Confusion matrix (rows truth, columns prediction, order {card['classes']}): {m['confusion']}.", "",
                  f"On the 32 committed test chunks: accuracy {f['accuracy']:.4f}.", ""]
    lines += [f"Target ({label} ≥ {target}): **{'met' if met else 'missed'}** ({m[key]:.4f}).", "",
              "Reproduce: `python models/zoo/datasets.py && python models/zoo/train.py "
              f"{card['name']} && python models/zoo/publish.py {card['name']}`.", ""]
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("models", nargs="*", default=MODELS)
    ap.add_argument("--data", default=os.path.join(ROOT, ".cache", "data"))
    a = ap.parse_args()
    done = set()
    for name in a.models:
        d = os.path.join(ROOT, name)
        card = json.load(open(os.path.join(d, "card.json")))
        ds = card["training"]["dataset"]
        if ds not in done:
            copy_fixtures(a.data, ds)
            done.add(ds)
        fn = evaluate.evaluate_detector if card["task"] == "detection" else evaluate.evaluate_classifier
        full = fn(d, card, os.path.join(a.data, ds), "test")
        fixture_root = os.path.join(ROOT, "data", ds, "test32")
        fixture = fn(d, card, fixture_root if ds == "rg2c" else fixture_root, "." if ds == "rg2c" else "test")
        full["split"], fixture["split"] = "test", "test32"
        card["metrics"] = {"fp32": full, "fixture": fixture}
        key, target, _ = TARGETS[card["task"]]
        card["target"] = {"metric": key, "at_least": target, "met": bool(full[key] >= target)}
        with open(os.path.join(d, "card.json"), "w") as f:
            json.dump(card, f, indent=2)
            f.write("\n")
        img = image_array(first_fixture_image(ds))
        x = evaluate.preprocess(img, card["preprocess"])
        np.save(os.path.join(d, "sample.input.npy"), x)
        sess = ort.InferenceSession(os.path.join(d, card["model"]), providers=["CPUExecutionProvider"])
        for k, o in enumerate(sess.run(None, {card["input"]["name"]: x})):
            np.save(os.path.join(d, f"sample.output_{k}.npy"), o.astype(np.float32))
        with open(os.path.join(d, "README.md"), "w") as f:
            f.write(readme(card))
        key = TARGETS[card["task"]][0]
        print(f"{name}: {key} {full[key]:.4f} (fixture {fixture[key]:.4f})")


if __name__ == "__main__":
    main()
