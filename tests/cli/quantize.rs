//! `trellis quantize` end to end: every model in models/ under each 8-bit scheme, the
//! artefacts and report it writes, determinism, the round trip through `inspect` and
//! `run`, `--keep-float`, `--eval` against the model card's metrics (computed by
//! onnxruntime and the evaluation script), and its error paths.

use std::path::{Path, PathBuf};
use std::process::Command;

#[path = "common.rs"]
mod common;
use common::{Case, assert_bad_input, assert_same_files, json, models, ok, python, root, trellis};

fn out_dir(name: &str) -> PathBuf {
    common::scratch("quantize", name)
}

/// The least output SQNR (dB) and cosine similarity a model's int8 simulation must reach
/// under min-max calibration. The trained models stay well above 12 dB in every scheme (a
/// broken kernel lands near 0 dB or below). The fixtures carry random weights that no tool
/// quantises well: onnxruntime's own quantize_static reaches 2.1 dB on MobileNetV2 ×0.5
/// (book: Benchmarks), so their floors are regression floors below the values measured.
fn floor(model: &str) -> (f64, f64) {
    if model.starts_with("models/fixtures/") {
        match Path::new(model).file_stem().unwrap().to_str().unwrap() {
            "tiny_resnet" => (20.0, 0.99),
            "retinanet_core" => (5.0, 0.85),
            "mobilenet_v3_small" => (5.0, 0.85),
            _ => (0.5, 0.45),
        }
    } else {
        (12.0, 0.9)
    }
}

const ARTEFACTS: [&str; 7] = [
    "model.onnx",
    "quantized.json",
    "quantized.txt",
    "calibration.json",
    "report.json",
    "report.txt",
    "sqnr.svg",
];

#[test]
fn every_model_quantises_under_every_8bit_scheme() {
    for Case { model, calib, .. } in models() {
        for scheme in ["tflite", "tensorrt", "dpu"] {
            let tag = format!(
                "{}_{scheme}",
                Path::new(&model).file_stem().unwrap().to_str().unwrap()
            );
            let out = out_dir(&tag);
            // Min-max everywhere so that the floor below measures the arithmetic, not an
            // observer's clipping; the schemes' own observers are exercised separately.
            let stdout = ok(&trellis(&[
                "quantize",
                &model,
                "--calib",
                &calib,
                "--scheme",
                scheme,
                "--method",
                "minmax",
                "--max-samples",
                "4",
                "--test-samples",
                "2",
                "--out",
                out.to_str().unwrap(),
            ]));
            for f in ARTEFACTS {
                assert!(out.join(f).is_file(), "{tag}: {f} missing");
            }
            let r = json(&out.join("report.json"));
            assert_eq!(r["scheme"], scheme, "{tag}");
            assert!(
                stdout.starts_with(&std::fs::read_to_string(out.join("report.txt")).unwrap()),
                "{tag}: the printed table is report.txt"
            );
            let (floor_db, floor_cos) = floor(&model);
            for o in r["outputs"].as_array().unwrap() {
                let db = o["sqnr_db"].as_f64().unwrap_or(f64::INFINITY);
                assert!(db > floor_db, "{tag}: output {} SQNR {db} dB", o["name"]);
                assert!(o["cosine"].as_f64().unwrap() > floor_cos, "{tag}: {o}");
            }
            assert!(!r["layers"].as_array().unwrap().is_empty(), "{tag}");
            assert!(!r["worst_layers"].as_array().unwrap().is_empty(), "{tag}");
            let svg = std::fs::read_to_string(out.join("sqnr.svg")).unwrap();
            assert!(svg.starts_with("<svg"), "{tag}");
            // Every weighted layer's weights are annotated as the scheme requires.
            let rec = json(&out.join("quantized.json"));
            let values = rec["values"].as_object().unwrap();
            let text = std::fs::read_to_string(out.join("quantized.txt")).unwrap();
            let want = match scheme {
                "tflite" => "i8:q(axis=0",
                "tensorrt" => "i8:q(axis=0",
                _ => "i8:q(fix_pos=",
            };
            assert!(text.contains(want), "{tag}: no {want} in quantized.txt");
            assert!(values.len() > 3, "{tag}");
        }
    }
}

/// `auto` is every scheme's default: it records its choice per value in calibration.json
/// and the contest it ran in the report (the winner has the best output SQNR); each
/// scheme's own observer stays available by name.
#[test]
fn auto_is_the_default_and_the_schemes_own_observers_stay_by_name() {
    for (scheme, own) in [
        ("tflite", "minmax"),
        ("tensorrt", "entropy"),
        ("dpu", "diffs"),
    ] {
        let run = |method: Option<&str>| {
            let out = out_dir(&format!("default_{scheme}_{}", method.unwrap_or("auto")));
            let mut args = vec![
                "quantize",
                "models/fixtures/tiny_resnet.onnx",
                "--calib",
                "models/fixtures/tiny_resnet.input.npy",
                "--scheme",
                scheme,
                "--out",
                out.to_str().unwrap(),
            ];
            if let Some(m) = method {
                args.extend(["--method", m]);
            }
            ok(&trellis(&args));
            (
                json(&out.join("report.json")),
                json(&out.join("calibration.json")),
            )
        };
        let (r, cal) = run(None);
        assert_eq!(r["method"], "auto", "{scheme}");
        assert_eq!(cal["method"], "auto", "{scheme}");
        let a = &r["auto"];
        let scores = a["sqnr_db"].as_array().unwrap();
        assert_eq!(
            scores[0][0], own,
            "{scheme}: the scheme's own observer competes first"
        );
        assert!(scores.iter().any(|p| p[0] == "per-value"), "{scheme}: {a}");
        let best = scores
            .iter()
            .map(|p| p[1].as_f64().unwrap())
            .fold(f64::NEG_INFINITY, f64::max);
        let winner = scores.iter().find(|p| p[0] == a["winner"]).unwrap();
        assert_eq!(winner[1].as_f64().unwrap(), best, "{scheme}: {a}");
        let chosen: Vec<&str> = cal["values"]
            .as_object()
            .unwrap()
            .values()
            .filter_map(|v| v["method"].as_str())
            .collect();
        assert!(!chosen.is_empty(), "{scheme}: no choice per value");
        if a["winner"] != "per-value" {
            assert!(
                chosen.iter().all(|m| *m == a["winner"]),
                "{scheme}: {chosen:?}"
            );
        }
        let counted: u64 = a["observers"]
            .as_object()
            .unwrap()
            .values()
            .map(|v| v.as_u64().unwrap())
            .sum();
        assert_eq!(counted as usize, chosen.len(), "{scheme}");
        let (r, cal) = run(Some(own));
        assert_eq!(r["method"], own);
        assert_eq!(cal["method"], own);
        assert!(r.get("auto").is_none());
        if scheme == "dpu" {
            let any_fix = cal["values"]
                .as_object()
                .unwrap()
                .values()
                .any(|v| v["fix_pos"].is_i64());
            assert!(any_fix, "diffs records fix positions");
        }
    }
    // The percentile observer with a custom percentile, and the n-bit scheme.
    let out = out_dir("percentile");
    ok(&trellis(&[
        "quantize",
        "models/fixtures/tiny_resnet.onnx",
        "--calib",
        "models/fixtures/tiny_resnet.input.npy",
        "--scheme",
        "tflite",
        "--method",
        "percentile",
        "--percentile",
        "99.9",
        "--out",
        out.to_str().unwrap(),
    ]));
    assert_eq!(json(&out.join("calibration.json"))["percentile"], 99.9);
    let out = out_dir("nbit");
    ok(&trellis(&[
        "quantize",
        "models/fixtures/tiny_resnet.onnx",
        "--calib",
        "models/fixtures/tiny_resnet.input.npy",
        "--scheme",
        "nbit",
        "--weight-bits",
        "1",
        "--act-bits",
        "4",
        "--out",
        out.to_str().unwrap(),
    ]));
    let text = std::fs::read_to_string(out.join("quantized.txt")).unwrap();
    assert!(text.contains("bipolar:q("), "1-bit weights are bipolar");
    assert!(
        text.contains("u4:q(") || text.contains("i4:q("),
        "4-bit activations"
    );
}

/// `auto` chooses on the calibration samples it holds out, then fits the ranges on every
/// sample: its table covers as many samples as a named observer's, with the same extremes
/// for every value (a held-out sample's outlier is in them).
#[test]
fn auto_fits_its_ranges_on_every_calibration_sample() {
    let run = |method: &str| {
        let out = out_dir(&format!("fit_all_{method}"));
        ok(&trellis(&[
            "quantize",
            "models/rg2c_cnv",
            "--calib",
            "models/data/rg2c/calib",
            "--scheme",
            "tflite",
            "--method",
            method,
            "--max-samples",
            "8",
            "--test-samples",
            "1",
            "--out",
            out.to_str().unwrap(),
        ]));
        (
            json(&out.join("report.json")),
            json(&out.join("calibration.json")),
        )
    };
    let (report, auto) = run("auto");
    let (_, minmax) = run("minmax");
    assert_eq!(report["auto"]["held_out"], 2, "{}", report["auto"]);
    assert_eq!(auto["samples"], 8);
    assert_eq!(minmax["samples"], 8);
    let (a, m) = (
        auto["values"].as_object().unwrap(),
        minmax["values"].as_object().unwrap(),
    );
    assert_eq!(a.len(), m.len());
    for (name, v) in a {
        for k in ["min", "max"] {
            assert_eq!(v[k], m[name][k], "{name} {k}");
        }
        if v["method"] == "minmax" {
            assert_eq!(v["range"], m[name]["range"], "{name}");
        }
    }
}

/// Same bytes at 1 and 2 threads and at every instruction-set level; the folder loads back.
#[test]
fn artefacts_are_deterministic_and_round_trip() {
    let run_at = |level: Option<common::Isa>, threads: &str, name: &str| {
        let out = out_dir(name);
        let args = [
            "quantize",
            "models/rg2c_cnv",
            "--calib",
            "models/data/rg2c/calib",
            "--scheme",
            "tflite",
            "--max-samples",
            "6",
            "--test-samples",
            "2",
            // min-max, so that the one-image check below measures the int8 execution,
            // not an observer's clips (`auto` picks clips here that move this image's
            // logit by 18 %; its determinism is in tests/cli/determinism.rs)
            "--method",
            "minmax",
            "--threads",
            threads,
            "--out",
            out.to_str().unwrap(),
        ];
        ok(&match level {
            Some(l) => common::trellis_at(l, &args),
            None => trellis(&args),
        });
        out
    };
    let a = run_at(None, "1", "det_a");
    let b = run_at(None, "2", "det_b");
    let files: Vec<&str> = ARTEFACTS
        .iter()
        .chain(&["preprocess.json", "card.json"])
        .copied()
        .collect();
    assert_same_files(&a, &b, &files);
    for level in common::lower_levels() {
        let c = run_at(Some(level), "2", &format!("det_{level}"));
        assert_same_files(&a, &c, &files);
    }
    // `inspect` loads the folder and prints the same annotated IR.
    let ir = ok(&trellis(&["inspect", a.to_str().unwrap(), "--ir"]));
    let text = std::fs::read_to_string(a.join("quantized.txt")).unwrap();
    assert!(
        ir.ends_with(&text),
        "inspect of the folder prints quantized.txt"
    );
    // `run` on the folder computes in int8: close to FP32 but not equal to it.
    let ro = out_dir("det_run");
    ok(&trellis(&[
        "run",
        a.to_str().unwrap(),
        "--input",
        "models/rg2c_cnv/sample.input.npy",
        "--out",
        ro.to_str().unwrap(),
    ]));
    let read = |p: &Path| {
        trellis::npy::read(&std::fs::read(p).unwrap())
            .unwrap()
            .to_f64_vec()
    };
    let q = read(&ro.join("0.npy"));
    let f = read(&root().join("models/rg2c_cnv/sample.output_0.npy"));
    assert_ne!(q, f, "the quantised run differs from FP32");
    assert!(
        (q[0] - f[0]).abs() < 0.05 * f[0].abs().max(1.0),
        "{q:?} vs {f:?}"
    );
    // A record naming a value the model lacks is refused.
    let rec = std::fs::read_to_string(a.join("quantized.json")).unwrap();
    std::fs::write(
        a.join("quantized.json"),
        rec.replace("\"logits\"", "\"nope\""),
    )
    .unwrap();
    assert_bad_input(
        &trellis(&["inspect", a.to_str().unwrap()]),
        "the model has no value \"nope\"",
    );
    std::fs::write(
        a.join("quantized.json"),
        rec.replace("\"model.onnx\"", "\"../model.onnx\""),
    )
    .unwrap();
    assert_bad_input(
        &trellis(&["inspect", a.to_str().unwrap()]),
        "is not a plain file name",
    );
}

#[test]
fn keep_float_leaves_a_node_in_float() {
    let out = out_dir("keep_float");
    let node = "/features/features.0/features.0.0/Conv";
    ok(&trellis(&[
        "quantize",
        "models/rg2c_cnv",
        "--calib",
        "models/data/rg2c/calib",
        "--scheme",
        "tflite",
        "--max-samples",
        "2",
        "--test-samples",
        "1",
        "--keep-float",
        node,
        "--out",
        out.to_str().unwrap(),
    ]));
    let r = json(&out.join("report.json"));
    let floats: Vec<&str> = r["float_nodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    assert!(floats.contains(&node), "{floats:?}");
    let text = std::fs::read_to_string(out.join("quantized.txt")).unwrap();
    let w = text
        .lines()
        .find(|l| l.contains("const %onnx::Conv_82"))
        .unwrap();
    assert!(!w.contains("q("), "its weights stay float: {w}");
}

#[test]
fn eval_reproduces_the_card_and_reports_the_drop() {
    let out = out_dir("eval_ssd");
    ok(&trellis(&[
        "quantize",
        "models/tomato_ssd_mobilenetv2",
        "--calib",
        "models/data/tomato/calib",
        "--scheme",
        "tflite",
        "--max-samples",
        "8",
        "--test-samples",
        "1",
        "--eval",
        "models/data/tomato/test32",
        "--out",
        out.to_str().unwrap(),
    ]));
    let r = json(&out.join("report.json"));
    let card = json(&root().join("models/tomato_ssd_mobilenetv2/card.json"));
    let want = &card["metrics"]["fixture"];
    let got = &r["eval"]["fp32"];
    // The card's numbers come from onnxruntime and models/zoo/evaluate.py: the APs, which
    // no threshold changes (its P/R/F1 are at the fixture's own F1-optimal threshold,
    // which `eval --tune-threshold` reproduces; the report's are at the card's FP32
    // threshold, as `eval`'s are).
    let (g, w) = (
        got["map50"].as_f64().unwrap(),
        want["map50"].as_f64().unwrap(),
    );
    assert!((g - w).abs() < 1e-9, "map50: {g} vs card {w}");
    for (c, w) in want["ap50"].as_object().unwrap() {
        let g = got["classes"][c]["ap50"].as_f64().unwrap();
        assert!(
            (g - w.as_f64().unwrap()).abs() < 1e-9,
            "{c}: {g} vs card {w}"
        );
    }
    assert_eq!(got["images"], want["images"]);
    let q = &r["eval"]["tflite"];
    let drop = r["eval"]["drop"]["map50"].as_f64().unwrap();
    assert!((drop - (got["map50"].as_f64().unwrap() - q["map50"].as_f64().unwrap())).abs() < 1e-12);
    let text = std::fs::read_to_string(out.join("report.txt")).unwrap();
    assert!(
        text.contains("on models/data/tomato/test32 (threshold: 0.32)"),
        "{text}"
    );
    // `eval --compare` of the folder reports the same figures at the same threshold, in
    // both columns: one rule for every command.
    let e: serde_json::Value = serde_json::from_str(&ok(&trellis(&[
        "eval",
        out.to_str().unwrap(),
        "--images",
        "models/data/tomato/test32/images",
        "--annotations",
        "models/data/tomato/test32/annotations",
        "--compare",
        "fp32",
        "--json",
    ])))
    .unwrap();
    for col in ["fp32", "tflite"] {
        for k in [
            "map50",
            "threshold",
            "precision",
            "recall",
            "f1",
            "tp",
            "fp",
            "fn",
        ] {
            assert_eq!(e["metrics"][col][k], r["eval"][col][k], "{col} {k}");
        }
        assert_eq!(
            e["metrics"][col]["classes"], r["eval"][col]["classes"],
            "{col}"
        );
    }
    assert_eq!(r["eval"]["threshold"], card["metrics"]["fp32"]["threshold"]);
}

#[test]
fn bad_input_exits_2_and_writes_nothing() {
    let out = out_dir("bad");
    let o = out.to_str().unwrap();
    let q = |extra: &[&str]| {
        let mut args = vec!["quantize"];
        args.extend_from_slice(extra);
        args.extend_from_slice(&["--out", o]);
        trellis(&args)
    };
    assert_bad_input(
        &q(&[
            "models/rg2c_cnv",
            "--calib",
            "models/fixtures/tiny_resnet.input.npy",
            "--scheme",
            "tflite",
        ]),
        "is neither the model input [1, 3, 32, 32] nor a batch",
    );
    assert_bad_input(
        &q(&[
            "models/rg2c_cnv",
            "--calib",
            "models/data/rg2c/calib",
            "--scheme",
            "tflite",
            "--keep-float",
            "no_such_node",
        ]),
        "--keep-float names no node of the model: no_such_node",
    );
    assert_bad_input(
        &q(&[
            "models/fixtures/tiny_resnet.onnx",
            "--calib",
            "models/data/rg2c/calib",
            "--scheme",
            "tflite",
        ]),
        "is a folder of images: give --preprocess",
    );
    assert_bad_input(
        &q(&[
            "models/fixtures/tiny_resnet.onnx",
            "--calib",
            "models/fixtures/tiny_resnet.input.npy",
            "--scheme",
            "tflite",
            "--eval",
            "models/data/rg2c/test32",
        ]),
        "--eval needs the model card",
    );
    assert_bad_input(
        &q(&[
            "models/rg2c_cnv",
            "--calib",
            "models/data/rg2c/calib",
            "--scheme",
            "nbit",
            "--weight-bits",
            "9",
        ]),
        "--weight-bits must be 1..=8",
    );
    assert_bad_input(
        &q(&[
            "models/rg2c_cnv",
            "--calib",
            "models/data/rg2c/calib",
            "--scheme",
            "tflite",
            "--percentile",
            "0",
        ]),
        "--percentile must be in (0, 100]",
    );
    // A spec with an unknown field, and one with a zero size.
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("quantize");
    std::fs::create_dir_all(&dir).unwrap();
    let spec = dir.join("bad_spec.json");
    std::fs::write(&spec, r#"{"layout":"NCHW","colour":"RGB","resize":"stretch","size":[32,32],"scale":1.0,"sharpen":true}"#).unwrap();
    assert_bad_input(
        &q(&[
            "models/rg2c_cnv",
            "--calib",
            "models/data/rg2c/calib",
            "--scheme",
            "tflite",
            "--preprocess",
            spec.to_str().unwrap(),
        ]),
        "unknown field `sharpen`",
    );
    std::fs::write(
        &spec,
        r#"{"layout":"NCHW","colour":"RGB","resize":"stretch","size":[0,32],"scale":1.0}"#,
    )
    .unwrap();
    assert_bad_input(
        &q(&[
            "models/rg2c_cnv",
            "--calib",
            "models/data/rg2c/calib",
            "--scheme",
            "tflite",
            "--preprocess",
            spec.to_str().unwrap(),
        ]),
        "size 0×32",
    );
    // A corrupt image in the calibration folder is named.
    let imgs = dir.join("bad_images");
    let _ = std::fs::remove_dir_all(&imgs);
    std::fs::create_dir_all(&imgs).unwrap();
    std::fs::write(imgs.join("broken.png"), b"\x89PNG\r\n\x1a\nnot really").unwrap();
    assert_bad_input(
        &q(&[
            "models/rg2c_cnv",
            "--calib",
            imgs.to_str().unwrap(),
            "--scheme",
            "tflite",
        ]),
        "broken.png",
    );
    assert!(!out.exists(), "no output after a refused run");
}

/// TensorRT's own entropy calibrator calls every RG2C chunk one class (balanced accuracy
/// 0.5, FP32 0.97); the default `auto` loses at most one point there, which min-max does
/// too (measured on the test split, FP32 from the model as the card computes it). A drop
/// above one point is a warning in the report that names the worst layers and the flags.
#[test]
fn auto_avoids_the_entropy_collapse_of_the_rg2c_mobilenet() {
    let run = |method: Option<&str>| -> serde_json::Value {
        let out = out_dir(&format!("auto_rg2c_{}", method.unwrap_or("auto")));
        let mut args = vec![
            "quantize",
            "models/rg2c_mobilenetv1",
            "--calib",
            "models/data/rg2c/calib",
            "--scheme",
            "tensorrt",
            "--test-samples",
            "1",
            "--eval",
            "models/data/rg2c/test32",
            "--out",
            out.to_str().unwrap(),
        ];
        if let Some(m) = method {
            args.extend(["--method", m]);
        }
        ok(&trellis(&args));
        json(&out.join("report.json"))
    };
    let drop = |r: &serde_json::Value| r["eval"]["drop"]["balanced_accuracy"].as_f64().unwrap();
    let (auto, entropy, minmax) = (run(None), run(Some("entropy")), run(Some("minmax")));
    assert!(drop(&entropy) > 0.3, "entropy: {}", entropy["eval"]);
    assert!(drop(&minmax) <= 0.01, "minmax: {}", minmax["eval"]);
    assert!(drop(&auto) <= 0.01, "auto: {}", auto["eval"]);
    let warning = entropy["warnings"][0].as_str().unwrap();
    let worst = entropy["worst_layers"][0]["node"].as_str().unwrap();
    for part in [
        "balanced accuracy drops",
        worst,
        &format!("--keep-float {worst}"),
        "--method auto",
    ] {
        assert!(warning.contains(part), "{part:?} not in {warning}");
    }
    assert!(auto.get("warnings").is_none(), "{}", auto["warnings"]);
}

#[test]
fn eval_reproduces_every_card_in_fp32() {
    // The cards' fixture metrics were computed by onnxruntime and models/zoo/evaluate.py.
    for (m, d) in [
        ("tomato_retinanet", "tomato"),
        ("tomato_ssd_mobilenetv2", "tomato"),
        ("vineyard_yolov4tiny", "vineyard"),
        ("rg2c_cnv", "rg2c"),
        ("rg2c_mobilenetv1", "rg2c"),
    ] {
        let card = json(&root().join("models").join(m).join("card.json"));
        let want = &card["metrics"]["fixture"];
        let model = format!("models/{m}");
        let base = format!("models/data/{d}/test32");
        let mut args = vec!["eval", &model, "--json", "--tune-threshold"];
        let (imgs, anns) = (format!("{base}/images"), format!("{base}/annotations"));
        if card["task"] == "classification" {
            args.extend_from_slice(&["--images", &base]);
        } else {
            args.extend_from_slice(&["--images", &imgs, "--annotations", &anns]);
        }
        let doc: serde_json::Value = serde_json::from_str(&ok(&trellis(&args))).unwrap();
        let got = &doc["metrics"]["fp32"];
        // the throughput of the (parallel) run: every image in the time taken, at least
        // one inference per image (a tiled detector runs several)
        let t = &doc["throughput"]["fp32"];
        let (per_s, inf_s, secs) = (
            t["images_per_s"].as_f64().unwrap(),
            t["inferences_per_s"].as_f64().unwrap(),
            t["seconds"].as_f64().unwrap(),
        );
        assert!(per_s > 0.0 && inf_s >= per_s * (1.0 - 1e-9), "{m}: {t}");
        assert!(
            (per_s * secs - got["images"].as_f64().unwrap()).abs() < 1e-6,
            "{m}: {t}"
        );
        let keys: &[&str] = if card["task"] == "classification" {
            &["accuracy", "balanced_accuracy", "macro_f1"]
        } else {
            &["map50", "f1", "precision", "recall", "threshold"]
        };
        for k in keys {
            let (g, w) = (got[k].as_f64().unwrap(), want[k].as_f64().unwrap());
            assert!((g - w).abs() < 1e-9, "{m}: {k} {g} vs card {w}");
        }
        for k in ["tp", "fp", "fn", "confusion", "images"] {
            if want.get(k).is_some() {
                assert_eq!(got[k], want[k], "{m}: {k}");
            }
        }
        if card["task"] != "classification" {
            for (c, ap) in want["ap50"].as_object().unwrap() {
                let g = got["classes"][c]["ap50"].as_f64().unwrap();
                assert!((g - ap.as_f64().unwrap()).abs() < 1e-9, "{m}: AP {c}");
            }
        }
    }
}

#[test]
fn eval_compares_a_target_with_fp32_and_writes_curves() {
    let out = out_dir("eval_yolo");
    let o = ok(&trellis(&[
        "eval",
        "models/vineyard_yolov4tiny",
        "--images",
        "models/data/vineyard/test32/images",
        "--annotations",
        "models/data/vineyard/test32/annotations",
        "--precision",
        "dpu",
        "--calib",
        "models/data/vineyard/calib",
        "--max-samples",
        "4",
        "--compare",
        "fp32",
        "--out",
        out.to_str().unwrap(),
    ]));
    assert!(o.contains("drop"), "{o}");
    let doc = json(&out.join("metrics.json"));
    assert_eq!(doc["precision"], "dpu");
    let (f, q) = (&doc["metrics"]["fp32"], &doc["metrics"]["dpu"]);
    let d = doc["drop"]["map50"].as_f64().unwrap();
    assert!((d - (f["map50"].as_f64().unwrap() - q["map50"].as_f64().unwrap())).abs() < 1e-12);
    // Without --tune-threshold the card's tuned FP32 threshold applies to both.
    let card = json(&root().join("models/vineyard_yolov4tiny/card.json"));
    assert_eq!(doc["threshold"], card["metrics"]["fp32"]["threshold"]);
    assert_eq!(f["threshold"], q["threshold"]);
    for f in ["pr_curves.svg", "f1_threshold.svg"] {
        assert!(
            std::fs::read_to_string(out.join(f))
                .unwrap()
                .starts_with("<svg"),
            "{f}"
        );
    }
}

#[test]
fn eval_bad_input_exits_2() {
    assert_bad_input(
        &trellis(&[
            "eval",
            "models/tomato_ssd_mobilenetv2",
            "--images",
            "models/data/tomato/test32/images",
        ]),
        "a detector needs --annotations DIR",
    );
    assert_bad_input(
        &trellis(&[
            "eval",
            "models/rg2c_cnv",
            "--images",
            "models/data/rg2c/test32",
            "--precision",
            "tflite",
        ]),
        "tflite numerics need --calib DATA",
    );
    assert_bad_input(
        &trellis(&[
            "eval",
            "models/rg2c_cnv",
            "--images",
            "models/data/rg2c/test32",
            "--compare",
            "int8",
        ]),
        "--compare takes fp32",
    );
    assert_bad_input(
        &trellis(&[
            "eval",
            "models/fixtures/tiny_resnet.onnx",
            "--images",
            "models/data/rg2c/test32",
        ]),
        "eval needs the model card",
    );
}

#[test]
fn ripeness_fit_is_least_squares_and_eval_scores_it() {
    let dir = out_dir("ripeness");
    std::fs::create_dir_all(&dir).unwrap();
    let map = dir.join("map.json");
    let boxes = [
        "--images",
        "models/data/tomato/test32/images",
        "--annotations",
        "models/data/tomato/test32/annotations",
    ];
    let mut args = vec!["ripeness", "fit", "--json", "--out", map.to_str().unwrap()];
    args.extend_from_slice(&boxes);
    let fit: serde_json::Value = serde_json::from_str(&ok(&trellis(&args))).unwrap();
    let mut args = vec!["ripeness", "eval", "--json", "--map", map.to_str().unwrap()];
    args.extend_from_slice(&boxes);
    let ev: serde_json::Value = serde_json::from_str(&ok(&trellis(&args))).unwrap();
    // numpy's polyfit on the same hues, and the metrics recomputed from the predictions.
    let code = r#"
import json, sys
import numpy as np
fit, ev = json.loads(sys.argv[1]), json.loads(sys.argv[2])
coef = np.polyfit(np.array(fit["hues"]), np.array(fit["truth"], float), 2)
t, p = np.array(ev["truth"]), np.array(ev["predicted"])
rec = [np.mean(p[t == c] == c) for c in range(4) if (t == c).any()]
f1 = []
for c in range(4):
    tp = np.sum((p == c) & (t == c)); pp = np.sum(p == c); ap = np.sum(t == c)
    pr = tp / pp if pp else 0.0; rc = tp / ap if ap else 0.0
    f1.append(2 * pr * rc / (pr + rc) if pr + rc else 0.0)
print(json.dumps({"coef": list(coef), "acc": float(np.mean(t == p)), "bal": float(np.mean(rec)), "f1": float(np.mean(f1))}))
"#;
    let o = Command::new(python())
        .args(["-c", code, &fit.to_string(), &ev.to_string()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let want: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    for k in 0..3 {
        let (g, w) = (
            fit["coefficients"][k].as_f64().unwrap(),
            want["coef"][k].as_f64().unwrap(),
        );
        assert!(
            (g - w).abs() <= 1e-6 * w.abs().max(1e-3),
            "coefficient {k}: {g} vs numpy {w}"
        );
    }
    for (k, w) in [
        ("accuracy", "acc"),
        ("balanced_accuracy", "bal"),
        ("macro_f1", "f1"),
    ] {
        let (g, w) = (ev[k].as_f64().unwrap(), want[w].as_f64().unwrap());
        assert!((g - w).abs() < 1e-12, "{k}: {g} vs {w}");
    }
    assert!(ev["boxes"].as_u64().unwrap() > 20);
    // Ripeness is learnable from hue on this data: far better than chance (0.25).
    assert!(ev["balanced_accuracy"].as_f64().unwrap() > 0.5, "{ev}");
    std::fs::write(&map, r#"{"coefficients": [1, "x", 2]}"#).unwrap();
    let mut args = vec!["ripeness", "eval", "--map", map.to_str().unwrap()];
    args.extend_from_slice(&boxes);
    assert_bad_input(&trellis(&args), "must be three finite numbers");
}

#[test]
fn tiled_eval_merges_tiles_like_separate_images() {
    // Two committed 300×300 test tiles side by side in one 600×300 image, with both
    // annotations (the second shifted by 300 px). Tiled at 300 with no overlap, the
    // detector sees exactly the two tiles, so the mosaic's detections are the tiles'.
    let dir = out_dir("mosaic");
    let (imgs, anns) = (dir.join("images"), dir.join("annotations"));
    std::fs::create_dir_all(&imgs).unwrap();
    std::fs::create_dir_all(&anns).unwrap();
    let src = root().join("models/data/tomato/test32");
    let mut names: Vec<String> = std::fs::read_dir(src.join("images/test"))
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    // The two tiles with the most fruit.
    let fruit = |n: &String| {
        let x = format!("{}.xml", &n[..n.len() - 4]);
        std::fs::read_to_string(src.join("annotations/test").join(x))
            .unwrap()
            .matches("<object>")
            .count()
    };
    names.sort_by_key(|n| (std::cmp::Reverse(fruit(n)), n.clone()));
    let (a, b) = (&names[0], &names[1]);
    let code = r#"
import sys, re
from PIL import Image
src, a, b, out_img, out_ann = sys.argv[1:]
ia, ib = Image.open(f"{src}/images/test/{a}"), Image.open(f"{src}/images/test/{b}")
m = Image.new("RGB", (ia.width + ib.width, ia.height))
m.paste(ia, (0, 0)); m.paste(ib, (ia.width, 0)); m.save(out_img)
def objects(name, dx):
    x = open(f"{src}/annotations/test/{name[:-4]}.xml").read()
    objs = re.findall(r"<object>.*?</object>", x, re.S)
    def shift(o):
        for t in ("xmin", "xmax"):
            o = re.sub(rf"<{t}>([0-9.]+)</{t}>", lambda v: f"<{t}>{float(v.group(1)) + dx}</{t}>", o)
        return o
    return [shift(o) for o in objs]
body = "".join(objects(a, 0) + objects(b, ia.width))
open(out_ann, "w").write(f"<annotation><size><width>{m.width}</width><height>{m.height}</height><depth>3</depth></size>{body}</annotation>")
"#;
    let o = Command::new(python())
        .args([
            "-c",
            code,
            src.to_str().unwrap(),
            a,
            b,
            imgs.join("mosaic.png").to_str().unwrap(),
            anns.join("mosaic.xml").to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // The two tiles as separate images.
    let pair = out_dir("pair");
    for sub in ["images", "annotations"] {
        std::fs::create_dir_all(pair.join(sub)).unwrap();
    }
    for n in [a, b] {
        std::fs::copy(src.join("images/test").join(n), pair.join("images").join(n)).unwrap();
        let x = format!("{}.xml", &n[..n.len() - 4]);
        std::fs::copy(
            src.join("annotations/test").join(&x),
            pair.join("annotations").join(&x),
        )
        .unwrap();
    }
    let eval = |images: &Path, annotations: &Path, extra: &[&str]| -> serde_json::Value {
        let mut args = vec![
            "eval",
            "models/tomato_ssd_mobilenetv2",
            "--images",
            images.to_str().unwrap(),
            "--annotations",
            annotations.to_str().unwrap(),
            "--threshold",
            "0.3",
            "--json",
        ];
        args.extend_from_slice(extra);
        serde_json::from_str(&ok(&trellis(&args))).unwrap()
    };
    let tiled = eval(&imgs, &anns, &["--tile", "300", "--overlap", "0"]);
    let separate = eval(&pair.join("images"), &pair.join("annotations"), &[]);
    let (t, s) = (&tiled["metrics"]["fp32"], &separate["metrics"]["fp32"]);
    for k in ["tp", "fp", "fn"] {
        assert_eq!(t[k], s[k], "{k}: tiled {t} vs separate {s}");
    }
    assert!(t["tp"].as_u64().unwrap() > 0, "the tiles have detections");
}

#[test]
fn boards_list_and_eval_in_a_boards_numerics() {
    let list: serde_json::Value =
        serde_json::from_str(&ok(&trellis(&["boards", "--json"]))).unwrap();
    let names: Vec<&str> = list
        .as_array()
        .unwrap()
        .iter()
        .map(|b| b["name"].as_str().unwrap())
        .collect();
    for n in [
        "coral-devboard",
        "coral-usb",
        "cpu-tflite",
        "jetson-nano-2gb",
        "jetson-nano-4gb",
        "jetson-tx2",
        "rtx3090",
        "h100",
        "zcu104",
        "zcu102",
        "kv260",
        "kv260-b3136",
        "zcu104-finn",
    ] {
        assert!(names.contains(&n), "{n} in {names:?}");
    }
    let doc: serde_json::Value = serde_json::from_str(&ok(&trellis(&[
        "eval",
        "models/rg2c_cnv",
        "--images",
        "models/data/rg2c/test32",
        "--board",
        "kv260",
        "--calib",
        "models/data/rg2c/calib",
        "--max-samples",
        "4",
        "--json",
    ])))
    .unwrap();
    assert_eq!(doc["precision"], "dpu");
    assert!(
        doc["metrics"]["dpu"]["accuracy"].as_f64().unwrap() > 0.9,
        "{doc}"
    );
    assert_bad_input(
        &trellis(&[
            "eval",
            "models/rg2c_cnv",
            "--images",
            "models/data/rg2c/test32",
            "--board",
            "coral-mini",
        ]),
        "no board \"coral-mini\" (boards: coral-devboard, coral-usb",
    );
}

fn read_f32(path: &Path) -> Vec<f32> {
    let t = trellis::npy::read(&std::fs::read(path).unwrap())
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    t.as_f32().expect("float32 outputs").to_vec()
}

/// `quantize --format qdq` writes a standard Q/DQ ONNX for every scheme that onnxruntime
/// (every graph optimisation off, so the pairs run as written; `tests/python/qdq_run.py`
/// also checks the file with onnx.checker and ONNX's Q/DQ rules) runs as the
/// interpreter's Q/DQ simulation of the same folder (`run --qdq`) predicts: per-tensor
/// and per-channel int8 with zero points (tflite, edgetpu after its rewrites), fixed
/// points (dpu after its legalisation), n-bit grids with their Clip and bipolar values as
/// Where (nbit). The TensorRT scheme's Q/DQ file is the TensorRT bundle's, proved in the
/// tensorrt tests. Every output of every case agrees to the bit on at least 95 % of its
/// elements and within two steps of its grid everywhere: the float sums between the pairs
/// run in another order in onnxruntime and now and then flip a rounding (YOLOv4-tiny under
/// edgetpu, on the calibration tiles of 2026-12-25: 95.7 and 96.9 % equal, one step at
/// most, measured — 94.2 % before the preprocessing resized exactly as Pillow does, so the
/// share moves with the data; every other case is bit-identical).
/// Each case uses its scheme's own observer: on 4 calibration samples `auto` gives the
/// SSD percentile-like clips under which one depthwise sum lands 2e-6 from a rounding tie
/// (x/s = 30.499998), onnxruntime's order rounds it the other way, and the flip spreads
/// through the network (84.6 % of the outputs bit-equal; book: Quantisation).
#[test]
fn qdq_export_runs_in_onnxruntime_as_the_simulation_predicts() {
    let cases: [(&str, &str, &str, &[&str]); 8] = [
        ("tomato_ssd_mobilenetv2", "tomato", "tflite", &[]),
        ("vineyard_yolov4tiny", "vineyard", "tflite", &[]),
        ("vineyard_yolov4tiny", "vineyard", "edgetpu", &[]),
        ("tomato_ssd_mobilenetv2", "tomato", "dpu", &[]),
        ("vineyard_yolov4tiny", "vineyard", "dpu", &[]),
        (
            "tomato_ssd_mobilenetv2",
            "tomato",
            "nbit",
            &["--weight-bits", "4", "--act-bits", "4"],
        ),
        (
            "vineyard_yolov4tiny",
            "vineyard",
            "nbit",
            &["--weight-bits", "2", "--act-bits", "3"],
        ),
        (
            "vineyard_yolov4tiny",
            "vineyard",
            "nbit",
            &["--weight-bits", "1", "--act-bits", "1"],
        ),
    ];
    for (model, data, scheme, extra) in cases {
        let tag = format!("{model}_{scheme}{}", extra.concat());
        let dir = out_dir(&format!("qdq_{tag}"));
        let calib = format!("models/data/{data}/calib");
        let input = format!("models/{model}/sample.input.npy");
        let model_dir = format!("models/{model}");
        let own = trellis_passes::quantize::Scheme::parse(scheme)
            .unwrap()
            .own_method()
            .name();
        let mut args = vec![
            "quantize",
            &model_dir,
            "--scheme",
            scheme,
            "--calib",
            &calib,
            "--max-samples",
            common::SAMPLES,
            "--test-samples",
            "1",
            "--format",
            "qdq",
            "--method",
            own,
        ];
        args.extend_from_slice(extra);
        let q = dir.join("q");
        args.extend_from_slice(&["--out", common::s(&q)]);
        ok(&trellis(&args));
        assert!(q.join("model_qdq.onnx.txt").is_file(), "{tag}: no dump");
        let sim = dir.join("sim");
        ok(&trellis(&[
            "run",
            common::s(&q),
            "--qdq",
            "--input",
            &input,
            "--out",
            common::s(&sim),
        ]));
        let ort = dir.join("ort");
        let o = Command::new(python())
            .arg(root().join("tests/python/qdq_run.py"))
            .arg(q.join("model_qdq.onnx"))
            .arg(&ort)
            .arg(&input)
            .current_dir(root())
            .output()
            .expect("python runs");
        assert!(
            o.status.success(),
            "{tag}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let report: serde_json::Value =
            serde_json::from_str(String::from_utf8_lossy(&o.stdout).trim()).unwrap();
        let ops = &report["ops"];
        match (scheme, extra.get(1).copied()) {
            ("nbit", Some("1")) => assert!(ops["Where"].as_u64() > Some(0), "{tag}: {ops}"),
            ("nbit", Some("2")) => assert!(ops["Clip"].as_u64() > Some(0), "{tag}: {ops}"),
            _ => assert!(ops["QuantizeLinear"].as_u64() > Some(0), "{tag}: {ops}"),
        }
        let outputs = report["outputs"].as_array().unwrap().len();
        assert!(outputs > 0);
        for k in 0..outputs {
            let a = read_f32(&sim.join(format!("{k}.npy")));
            let b = read_f32(&ort.join(format!("{k}.npy")));
            assert_eq!(a.len(), b.len(), "{tag} output {k}");
            // every output is annotated, so the simulation's values lie on its grid: the
            // least gap between them is one grid step (2·scale for bipolar values)
            let mut grid: Vec<f32> = a.clone();
            grid.sort_by(f32::total_cmp);
            grid.dedup();
            assert!(
                grid.len() > 1,
                "{tag} output {k} is constant: nothing is compared"
            );
            let step = grid
                .windows(2)
                .map(|w| (w[1] - w[0]) as f64)
                .fold(f64::INFINITY, f64::min);
            let worst = a
                .iter()
                .zip(&b)
                .map(|(x, y)| (x - y).abs() as f64)
                .fold(0.0, f64::max);
            let equal = a.iter().zip(&b).filter(|(x, y)| x == y).count() as f64 / a.len() as f64;
            eprintln!(
                "{tag} output {k}: {:.1} % equal, {:.3} step at most",
                100.0 * equal,
                worst / step.max(1e-30)
            );
            assert!(
                equal >= 0.95,
                "{tag} output {k}: only {:.1} % equal",
                100.0 * equal
            );
            assert!(
                worst <= 2.0 * step * (1.0 + 1e-4),
                "{tag} output {k}: {worst:e} apart, one step {step:e}"
            );
        }
    }
}

/// `--max-drop`: the DPU's power-of-two scheme costs the RG2C MobileNet one chunk of the
/// 32 test chunks (3.1 points of balanced accuracy) with its own observer. Within a
/// 2-point budget the search keeps layers in float until the drop measured on the test
/// split is within it; the result is exactly what `--keep-float` on those nodes gives (the
/// folder's files byte for byte), `trellis eval` of the folder (which reads the kept nodes
/// from quantized.json) measures the value the report claims, and a budget the default
/// already meets changes nothing and measures no sensitivity.
#[test]
fn max_drop_keeps_layers_in_float_until_the_budget_holds() {
    let run = |name: &str, extra: &[&str]| -> (PathBuf, serde_json::Value) {
        let out = out_dir(name);
        let mut args = vec![
            "quantize",
            "models/rg2c_mobilenetv1",
            "--calib",
            "models/data/rg2c/calib",
            "--scheme",
            "dpu",
            "--method",
            "diffs",
            "--test-samples",
            "1",
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        ok(&trellis(&args));
        let r = json(&out.join("report.json"));
        (out, r)
    };
    let eval = ["--eval", "models/data/rg2c/test32"];
    let (out, r) = run("max_drop", &[&eval[..], &["--max-drop", "0.02"]].concat());
    let m = &r["max_drop"];
    let f = |k: &str| m[k].as_f64().unwrap();
    assert!(f("drop_before") > 0.02, "{m}");
    assert!(
        m["met"].as_bool().unwrap() && f("drop_after") <= 0.02,
        "{m}"
    );
    assert_eq!(
        r["eval"]["drop"]["balanced_accuracy"].as_f64().unwrap(),
        f("drop_after")
    );
    let kept = m["kept_float"].as_array().unwrap();
    assert!(!kept.is_empty() && kept.len() <= 8, "{m}");
    assert!(r.get("warnings").is_none(), "{}", r["warnings"]);
    let gains: Vec<f64> = m["sensitivity"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["gain_db"].as_f64().unwrap())
        .collect();
    assert!(gains.windows(2).all(|w| w[0] >= w[1]), "{gains:?}");
    let nodes: Vec<&str> = kept
        .iter()
        .flat_map(|k| k["nodes"].as_array().unwrap())
        .map(|n| n.as_str().unwrap())
        .collect();
    let record = json(&out.join("quantized.json"));
    for n in &nodes {
        assert!(
            record["keep_float"]
                .as_array()
                .unwrap()
                .iter()
                .any(|k| k == n),
            "{n}"
        );
    }

    // the same as naming the nodes
    let flags: Vec<&str> = nodes.iter().flat_map(|n| ["--keep-float", n]).collect();
    let (by_name, _) = run("max_drop_by_name", &flags);
    assert_same_files(
        &out,
        &by_name,
        &["quantized.json", "quantized.txt", "calibration.json"],
    );

    // `eval` of the folder measures what the report says
    let measured: serde_json::Value = serde_json::from_str(&ok(&trellis(&[
        "eval",
        out.to_str().unwrap(),
        "--images",
        "models/data/rg2c/test32",
        "--json",
    ])))
    .unwrap();
    assert_eq!(
        measured["metrics"]["dpu"]["balanced_accuracy"]
            .as_f64()
            .unwrap(),
        f("after")
    );

    // a budget the default meets: nothing kept, nothing measured
    let (loose, r) = run(
        "max_drop_loose",
        &[&eval[..], &["--max-drop", "0.05"]].concat(),
    );
    let (plain, _) = run("max_drop_plain", &eval);
    assert_eq!(r["max_drop"]["kept_float"], serde_json::json!([]));
    assert_eq!(r["max_drop"]["evaluations"], 1);
    assert_eq!(r["max_drop"]["sensitivity"], serde_json::json!([]));
    assert_same_files(&loose, &plain, &["quantized.json", "quantized.txt"]);

    // bad budgets
    for (args, needle) in [
        (vec!["--max-drop", "0.02"], "--max-drop needs --eval DIR"),
        (
            [&eval[..], &["--max-drop", "2"]].concat(),
            "--max-drop is a fraction",
        ),
    ] {
        let out = out_dir("max_drop_bad");
        let _ = std::fs::remove_dir_all(&out);
        let mut a = vec![
            "quantize",
            "models/rg2c_mobilenetv1",
            "--calib",
            "models/data/rg2c/calib",
            "--scheme",
            "dpu",
            "--out",
            out.to_str().unwrap(),
        ];
        a.extend(args);
        assert_bad_input(&trellis(&a), needle);
        assert!(!out.exists(), "no output after a refused run");
    }
}
