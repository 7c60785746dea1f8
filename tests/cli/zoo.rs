//! The model zoo (models/<name>/, made by models/zoo/): every committed model loads through
//! `trellis inspect` and runs through `trellis run` with onnxruntime's outputs on its sample
//! input; its card's decoding section describes exactly the outputs the network has; and the
//! card's fixture metrics are reproduced by the committed evaluation script
//! (models/zoo/evaluate.py, onnxruntime) on the committed test images. `trellis run` writes
//! the same bytes at every instruction-set level the CPU offers (`TRELLIS_ISA`).

use std::path::{Path, PathBuf};
use std::process::Command;

fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The project's Python (`.venv`, made by `.ci/run`), or `$TRELLIS_PYTHON`.
fn python() -> PathBuf {
    std::env::var_os("TRELLIS_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo_root().join(".venv/bin/python"))
}

struct Array {
    shape: Vec<usize>,
    data: Vec<f64>,
}

fn read_npy(path: &Path) -> Array {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let t = trellis::npy::read(&bytes).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    Array {
        shape: t.shape.clone(),
        data: t.to_f64_vec(),
    }
}

const MODELS: [&str; 5] = [
    "tomato_retinanet",
    "tomato_ssd_mobilenetv2",
    "vineyard_yolov4tiny",
    "rg2c_cnv",
    "rg2c_mobilenetv1",
];

fn card(name: &str) -> serde_json::Value {
    let path = repo_root().join("models").join(name).join("card.json");
    serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap()
}

fn trellis() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_trellis"))
}

#[test]
fn every_model_inspects_and_runs_like_onnxruntime() {
    let out_root = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("zoo");
    for name in MODELS {
        let dir = repo_root().join("models").join(name);
        let model = dir.join("model.onnx");
        let o = Command::new(trellis())
            .args(["inspect", model.to_str().unwrap(), "--json"])
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(
            v["inputs"][0]["shape"],
            card(name)["input"]["shape"],
            "{name}: input shape"
        );

        let out = out_root.join(name);
        let o = Command::new(trellis())
            .args(["run", model.to_str().unwrap(), "--input"])
            .arg(dir.join("sample.input.npy"))
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let mut k = 0;
        while dir.join(format!("sample.output_{k}.npy")).exists() {
            let want = read_npy(&dir.join(format!("sample.output_{k}.npy")));
            let got = read_npy(&out.join(format!("{k}.npy")));
            assert_eq!(got.shape, want.shape, "{name} output {k}");
            let scale = want.data.iter().fold(0f64, |m, v| m.max(v.abs())).max(1e-6);
            let d = got
                .data
                .iter()
                .zip(&want.data)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            assert!(
                d <= 1e-4 * scale,
                "{name} output {k}: max diff {d} (scale {scale})"
            );
            k += 1;
        }
        assert!(k > 0, "{name}: no sample outputs");
        // The same bytes at every lower instruction-set level.
        for level in trellis_interp::isa::available() {
            let other = out_root.join(format!("{name}_{level}"));
            let o = Command::new(trellis())
                .args(["run", model.to_str().unwrap(), "--input"])
                .arg(dir.join("sample.input.npy"))
                .arg("--out")
                .arg(&other)
                .env(trellis_interp::isa::ENV, level.name())
                .output()
                .unwrap();
            assert!(o.status.success(), "{name} at {level}");
            for i in 0..k {
                let f = format!("{i}.npy");
                assert!(
                    std::fs::read(out.join(&f)).unwrap() == std::fs::read(other.join(&f)).unwrap(),
                    "{name} output {i}: {level} differs from {}",
                    trellis_interp::isa::detected()
                );
            }
        }
    }
}

fn anchors_in(dec: &serde_json::Value) -> usize {
    dec["anchors"]
        .as_array()
        .unwrap()
        .iter()
        .map(|lv| {
            let fs = lv["feature_size"].as_array().unwrap();
            (fs[0].as_u64().unwrap() * fs[1].as_u64().unwrap()) as usize
                * lv["boxes"].as_array().unwrap().len()
        })
        .sum()
}

#[test]
fn cards_describe_the_outputs() {
    for name in MODELS {
        let c = card(name);
        let dir = repo_root().join("models").join(name);
        assert!(dir.join("README.md").exists(), "{name}: README.md");
        let classes = c["classes"].as_array().unwrap().len();
        if c["task"] == "detection" {
            let dec = &c["decoding"];
            match dec["kind"].as_str().unwrap() {
                "retinanet" | "ssd" => {
                    // outputs: scores (1, anchors, classes [+ background]) and boxes (1, anchors, 4)
                    let scores = read_npy(&dir.join("sample.output_0.npy"));
                    let boxes = read_npy(&dir.join("sample.output_1.npy"));
                    let n = anchors_in(dec);
                    let bg = usize::from(!dec["background_class"].is_null());
                    assert_eq!(scores.shape, vec![1, n, classes + bg], "{name}");
                    assert_eq!(boxes.shape, vec![1, n, 4], "{name}");
                }
                "yolo" => {
                    for (k, head) in dec["heads"].as_array().unwrap().iter().enumerate() {
                        let t = read_npy(&dir.join(format!("sample.output_{k}.npy")));
                        let a = head["anchors"].as_array().unwrap().len();
                        let size = c["input"]["shape"][2].as_u64().unwrap() as usize;
                        let g = size / head["stride"].as_u64().unwrap() as usize;
                        assert_eq!(t.shape, vec![1, a * (5 + classes), g, g], "{name}");
                    }
                }
                other => panic!("{name}: unknown decoding kind {other}"),
            }
        }
        assert!(
            c["metrics"]["fp32"].is_object() && c["metrics"]["fixture"].is_object(),
            "{name}"
        );
    }
}

fn approx(a: &serde_json::Value, b: &serde_json::Value, path: &str) {
    match (a, b) {
        (serde_json::Value::Number(x), serde_json::Value::Number(y)) => {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            assert!(
                (x - y).abs() <= 1e-9 * (1.0 + y.abs()),
                "{path}: {x} vs {y}"
            );
        }
        (serde_json::Value::Object(x), serde_json::Value::Object(y)) => {
            for (k, v) in y {
                if k == "data" {
                    continue;
                }
                approx(&x[k], v, &format!("{path}.{k}"));
            }
        }
        (serde_json::Value::Array(x), serde_json::Value::Array(y)) => {
            assert_eq!(x.len(), y.len(), "{path}");
            for (i, (p, q)) in x.iter().zip(y).enumerate() {
                approx(p, q, &format!("{path}[{i}]"));
            }
        }
        _ => assert_eq!(a, b, "{path}"),
    }
}

#[test]
fn fixture_metrics_are_reproduced_by_the_evaluation_script() {
    for name in MODELS {
        let c = card(name);
        let ds = c["training"]["dataset"].as_str().unwrap();
        let split = if ds == "rg2c" { "." } else { "test" };
        let data = repo_root().join("models/data");
        let o = Command::new(python())
            .arg(repo_root().join("models/zoo/evaluate.py"))
            .arg(Path::new("models").join(name))
            .arg("--data")
            .arg(&data)
            .args(["--split", split, "--dataset-dir", "test32"])
            .current_dir(repo_root())
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let got: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        let mut want = c["metrics"]["fixture"].clone();
        want.as_object_mut().unwrap().remove("split");
        approx(&got, &want, name);
    }
}

#[test]
fn metrics_command_agrees_with_the_evaluation_script() {
    // detections of the bundled tomato detector on the committed test tiles, written as
    // `trellis metrics` files by the evaluation script's decoder; then both implementations
    // of the VOC metrics (Python, Rust) over every detection
    let det = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("zoo_metrics_det");
    let _ = std::fs::remove_dir_all(&det);
    std::fs::create_dir_all(&det).unwrap();
    let code = format!(
        r#"
import json, os, sys
sys.path.insert(0, "models/zoo")
import evaluate as ev, numpy as np, onnxruntime as ort
from common import load_voc, image_array
card = json.load(open("models/tomato_retinanet/card.json"))
sess = ort.InferenceSession("models/tomato_retinanet/model.onnx", providers=["CPUExecutionProvider"])
items = load_voc("models/data/tomato/test32", "test", card["classes"])
dets, gts = [], []
for path, b, l, d in items:
    ds = ev.detect(sess, card, image_array(path))
    dets.append(ds); gts.append((b, l, d))
    with open(os.path.join("{det}", os.path.basename(path)[:-4] + ".txt"), "w") as f:
        for c, s, bb in ds:
            f.write(card["classes"][c].replace(" ", "_") + " " + repr(s) + " " + " ".join(repr(float(v)) for v in bb) + "\n")
rows, npos = ev.match(dets, gts, len(card["classes"]))
m = ev.detection_metrics(rows, npos, card["classes"])
kept = [r for r in rows if not r[3]]
tp = sum(r[2] for r in kept); fp = len(kept) - tp; fn = int(npos.sum()) - tp
print(json.dumps({{"ap": {{k.replace(" ", "_"): v for k, v in m["ap50"].items()}}, "map": m["map50"], "tp": tp, "fp": fp, "fn": fn}}))
"#,
        det = det.display()
    );
    let o = Command::new(python())
        .arg("-c")
        .arg(&code)
        .current_dir(repo_root())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let want: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    // VOC annotations use "Light Red"; detection labels cannot hold spaces, so rename in a copy
    let ann = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("zoo_metrics_ann");
    let _ = std::fs::remove_dir_all(&ann);
    std::fs::create_dir_all(&ann).unwrap();
    let src = repo_root().join("models/data/tomato/test32/annotations/test");
    for e in std::fs::read_dir(&src).unwrap() {
        let p = e.unwrap().path();
        let text = std::fs::read_to_string(&p)
            .unwrap()
            .replace("<name>Light Red</name>", "<name>Light_Red</name>");
        std::fs::write(ann.join(p.file_name().unwrap()), text).unwrap();
    }
    let o = Command::new(trellis())
        .args([
            "metrics",
            "--json",
            "--detections",
            det.to_str().unwrap(),
            "--annotations",
            ann.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let got: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let close = |a: f64, b: f64, what: &str| assert!((a - b).abs() < 1e-9, "{what}: {a} vs {b}");
    close(
        got["mAP"].as_f64().unwrap(),
        want["map"].as_f64().unwrap(),
        "mAP",
    );
    for (label, ap) in want["ap"].as_object().unwrap() {
        close(
            got["classes"][label]["ap"].as_f64().unwrap(),
            ap.as_f64().unwrap(),
            label,
        );
    }
    let sum = |k: &str| {
        got["classes"]
            .as_object()
            .unwrap()
            .values()
            .map(|c| c[k].as_u64().unwrap())
            .sum::<u64>()
    };
    assert_eq!(
        (sum("tp"), sum("fp"), sum("fn")),
        (
            want["tp"].as_u64().unwrap(),
            want["fp"].as_u64().unwrap(),
            want["fn"].as_u64().unwrap()
        )
    );
}

#[test]
fn metrics_command_agrees_with_padilla_et_al() {
    // the metrics tool the thesis used (Padilla et al., PyPI object-detection-metrics):
    // random detections around the committed tomato annotations, difficult flags cleared
    // (that tool has none), every class, all-point AP at IoU 0.5
    let root = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("padilla");
    let (det, ann) = (root.join("det"), root.join("ann"));
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(&det).unwrap();
    std::fs::create_dir_all(&ann).unwrap();
    let code = format!(
        r#"
import glob, json, os, random
import xml.etree.ElementTree as ET
from podm.metrics import BoundingBox, get_pascal_voc_metrics, MethodAveragePrecision, MetricPerClass
random.seed(7)
gold, preds = [], []
for path in sorted(glob.glob("models/data/tomato/test32/annotations/test/*.xml")):
    stem = os.path.basename(path)[:-4]
    t = ET.parse(path)
    lines = []
    for o in t.getroot().findall("object"):
        o.find("difficult").text = "0"
        name = o.find("name").text.replace(" ", "_")
        o.find("name").text = name
        b = [float(o.find("bndbox/" + k).text) for k in ("xmin", "ymin", "xmax", "ymax")]
        gold.append(BoundingBox.of_bbox(stem, name, *b))
        for _ in range(random.randint(0, 3)):
            w, h = b[2] - b[0], b[3] - b[1]
            j = [random.gauss(0, 0.25) * s for s in (w, h, w, h)]
            d = [b[0] + j[0], b[1] + j[1], max(b[0] + j[0] + 1, b[2] + j[2]), max(b[1] + j[1] + 1, b[3] + j[3])]
            label = name if random.random() < 0.8 else random.choice(["Green", "Turning", "Light_Red", "Red"])
            s = round(random.random(), 3)
            lines.append((label, s, d))
    for _ in range(random.randint(0, 2)):
        x, y = random.uniform(0, 250), random.uniform(0, 250)
        lines.append((random.choice(["Green", "Red"]), round(random.random(), 3), [x, y, x + 40, y + 40]))
    t.write(os.path.join("{ann}", stem + ".xml"))
    if lines:
        with open(os.path.join("{det}", stem + ".txt"), "w") as f:
            for label, s, d in lines:
                f.write(f"{{label}} {{s!r}} " + " ".join(repr(v) for v in d) + "\n")
                preds.append(BoundingBox.of_bbox(stem, label, *d, score=s))
r = get_pascal_voc_metrics(gold, preds, 0.5, MethodAveragePrecision.AllPointsInterpolation)
print(json.dumps({{"mAP": MetricPerClass.mAP(r), "classes": {{k: {{"ap": v.ap, "tp": int(v.tp), "fp": int(v.fp)}} for k, v in r.items()}}}}))
"#,
        ann = ann.display(),
        det = det.display()
    );
    let o = Command::new(python())
        .arg("-c")
        .arg(&code)
        .current_dir(repo_root())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let want: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let o = Command::new(trellis())
        .args([
            "metrics",
            "--json",
            "--detections",
            det.to_str().unwrap(),
            "--annotations",
            ann.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let got: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(
        (got["mAP"].as_f64().unwrap() - want["mAP"].as_f64().unwrap()).abs() < 1e-6,
        "{got} vs {want}"
    );
    for (label, c) in want["classes"].as_object().unwrap() {
        let g = &got["classes"][label];
        assert!(
            (g["ap"].as_f64().unwrap() - c["ap"].as_f64().unwrap()).abs() < 1e-6,
            "{label}: {g} vs {c}"
        );
        assert_eq!(
            (g["tp"].as_u64(), g["fp"].as_u64()),
            (c["tp"].as_u64(), c["fp"].as_u64()),
            "{label}"
        );
    }
}

#[test]
fn rust_decoding_matches_the_evaluation_script() {
    use trellis_perception::decode::{self, Decoding, Output};
    for name in [
        "tomato_retinanet",
        "tomato_ssd_mobilenetv2",
        "vineyard_yolov4tiny",
    ] {
        let c = card(name);
        let ds = c["training"]["dataset"].as_str().unwrap();
        let code = format!(
            r#"
import json, os, sys
sys.path.insert(0, "models/zoo")
import evaluate as ev, onnxruntime as ort
from common import image_array
card = json.load(open("models/{name}/card.json"))
d = "models/data/{ds}/test32/images/test"
img = image_array(os.path.join(d, sorted(os.listdir(d))[0]))
sess = ort.InferenceSession("models/{name}/model.onnx", providers=["CPUExecutionProvider"])
print(json.dumps({{"size": [img.shape[1], img.shape[0]], "dets": [[c, s, [float(v) for v in b]] for c, s, b in ev.detect(sess, card, img)]}}))
"#
        );
        let o = Command::new(python())
            .arg("-c")
            .arg(&code)
            .current_dir(repo_root())
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let want: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();

        let dec: Decoding = serde_json::from_value(c["decoding"].clone()).unwrap();
        let dir = repo_root().join("models").join(name);
        let names: Vec<String> = match &dec {
            Decoding::Retinanet { outputs, .. } | Decoding::Ssd { outputs, .. } => {
                vec![outputs.scores.clone(), outputs.boxes.clone()]
            }
            Decoding::Yolo { heads, .. } => heads.iter().map(|h| h.output.clone()).collect(),
        };
        let arrays: Vec<(Vec<usize>, Vec<f32>)> = (0..names.len())
            .map(|k| {
                let a = read_npy(&dir.join(format!("sample.output_{k}.npy")));
                (a.shape, a.data.iter().map(|&v| v as f32).collect())
            })
            .collect();
        let outs: Vec<Output<'_>> = names
            .iter()
            .zip(&arrays)
            .map(|(n, (s, d))| Output {
                name: n,
                shape: s,
                data: d,
            })
            .collect();
        let size = &c["preprocess"]["size"];
        let input = (size[0].as_f64().unwrap(), size[1].as_f64().unwrap());
        let image = (
            want["size"][0].as_f64().unwrap(),
            want["size"][1].as_f64().unwrap(),
        );
        let classes = c["classes"].as_array().unwrap().len();
        let got = decode::decode(&dec, &outs, classes, input, image).unwrap();
        let want = want["dets"].as_array().unwrap();
        assert_eq!(got.len(), want.len(), "{name}: detection count");
        assert!(!got.is_empty(), "{name}: the sample image has detections");
        for (g, w) in got.iter().zip(want) {
            assert!(
                (g.score - w[1].as_f64().unwrap()).abs() < 1e-6,
                "{name}: {g:?} vs {w}"
            );
            for k in 0..4 {
                assert!(
                    (g.bbox[k] - w[2][k].as_f64().unwrap()).abs() < 1e-4,
                    "{name}: {g:?} vs {w}"
                );
            }
            assert_eq!(g.class as u64, w[0].as_u64().unwrap(), "{name}");
        }
    }
}

/// `stretch` preprocessing resizes exactly as Pillow's `Image.resize(size, BILINEAR)`, the
/// resize of the zoo's training and evaluation scripts: the same bytes on random images,
/// growing, shrinking (where Pillow widens its filter), each axis alone, and to one pixel.
#[test]
fn resize_is_pillows_bilinear_to_the_byte() {
    use trellis_perception::preprocess::load_image;
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("pillow_resize");
    std::fs::create_dir_all(&dir).unwrap();
    let cases: [((usize, usize), (usize, usize)); 9] = [
        ((300, 300), (320, 320)),
        ((320, 320), (300, 300)),
        ((300, 300), (64, 48)),
        ((37, 23), (100, 7)),
        ((640, 480), (300, 300)),
        ((120, 80), (90, 80)),
        ((120, 80), (120, 33)),
        ((5, 5), (1, 1)),
        ((1, 1), (3, 2)),
    ];
    let spec: Vec<String> = cases
        .iter()
        .map(|((w, h), (ow, oh))| format!("{w},{h},{ow},{oh}"))
        .collect();
    let code = r#"
import sys, numpy as np
from PIL import Image
out = sys.argv[1]
rng = np.random.default_rng(7)
for k, c in enumerate(sys.argv[2:]):
    w, h, ow, oh = map(int, c.split(","))
    # smooth gradients and noise, so that both rounding and saturation are exercised
    yy, xx = np.mgrid[0:h, 0:w]
    base = (xx * 255 / max(w - 1, 1) + yy * 97 / max(h - 1, 1))[..., None] % 256
    img = np.clip(base + rng.normal(0, 40, (h, w, 3)), 0, 255).astype(np.uint8)
    Image.fromarray(img).save(f"{out}/{k}.png")
    open(f"{out}/{k}.rgb", "wb").write(Image.fromarray(img).resize((ow, oh), Image.BILINEAR).tobytes())
"#;
    let o = Command::new(python())
        .arg("-c")
        .arg(code)
        .arg(&dir)
        .args(&spec)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for (k, (_, (ow, oh))) in cases.iter().enumerate() {
        let img = load_image(&dir.join(format!("{k}.png"))).unwrap();
        let want = std::fs::read(dir.join(format!("{k}.rgb"))).unwrap();
        let got = img.resize(*ow, *oh);
        assert_eq!((got.width, got.height), (*ow, *oh));
        let wrong = got.data.iter().zip(&want).filter(|(a, b)| a != b).count();
        assert_eq!(got.data.len(), want.len(), "case {}", spec[k]);
        assert_eq!(wrong, 0, "case {}: {wrong} bytes differ", spec[k]);
    }
}
