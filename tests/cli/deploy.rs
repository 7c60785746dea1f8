//! `trellis deploy`: one model to many boards. Each board's bundle is the bytes a separate
//! `compile` writes (with the board's overrides as compile flags), the boards share one
//! calibration, the deployment file round-trips through `--print-config` and builds the
//! same bundles, the comparison's figures are those `eval` and the bundles' own reports
//! give, a failing board leaves the others built, and bad deployments are refused with
//! the key named.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

#[path = "common.rs"]
mod common;
use common::{assert_bad_input, folder, json, ok, root, s, trellis};

fn out_dir(name: &str) -> PathBuf {
    common::scratch("deploy", name)
}

/// Absolute paths: a deployment file written by `--print-config` holds them, and the
/// reports name the model by the path given.
fn abs(p: &str) -> String {
    root().join(p).display().to_string()
}

/// Asserts two bundle folders hold the same files with the same bytes.
fn assert_same_bundle(a: &Path, b: &Path) {
    let (fa, fb) = (folder(a), folder(b));
    assert_eq!(
        fa.keys().collect::<Vec<_>>(),
        fb.keys().collect::<Vec<_>>(),
        "{} and {} hold different files",
        a.display(),
        b.display()
    );
    for (f, bytes) in &fa {
        assert!(
            *bytes == fb[f],
            "{f} differs between {} and {}",
            a.display(),
            b.display()
        );
    }
}

const MODEL: &str = "models/tomato_ssd_mobilenetv2";
const CALIB: &str = "models/data/tomato/calib";

/// The calibration flags every run here shares (few samples: the bytes are compared, not
/// the accuracy).
fn calibration<'a>() -> Vec<&'a str> {
    vec!["--max-samples", common::SAMPLES, "--test-samples", "1"]
}

/// Six boards over both targets, with per-board overrides, are built as `compile` builds
/// each of them, after one calibration run; the run's deployment file, written by
/// `--print-config`, prints itself back unchanged and deploys the same bundles.
#[test]
fn every_bundle_is_what_compile_writes_and_the_file_round_trips() {
    let base = out_dir("bundles");
    let (model, calib) = (abs(MODEL), abs(CALIB));
    let out = base.join("deployed");
    let boards = "coral-devboard,coral-usb,cpu-tflite,h100,rtx3090,jetson-tx2";
    let sets = [
        "board.h100.method=percentile",
        "board.cpu-tflite.io=int8",
        "board.jetson-tx2.precision=int8",
        "board.rtx3090.tensorrt=10.16.1",
    ];
    let mut args = vec![
        "deploy", &model, "--boards", boards, "--calib", &calib, "--out",
    ];
    args.push(s(&out));
    args.extend(calibration());
    for set in &sets {
        args.extend(["--set", set]);
    }
    args.push("--json");
    let summary: serde_json::Value = serde_json::from_str(&ok(&trellis(&args))).unwrap();
    assert_eq!(summary, json(&out.join("summary.json")));
    // The boards on the default `auto` share one calibration; the H100, which names its
    // observer, has its own (`auto` holds samples out of the statistics, a named observer
    // uses all of them, as `compile` does).
    assert_eq!(
        summary["calibration_runs"], 2,
        "one calibration per legalised graph and hold-out"
    );
    // Each board as its own compile, with the override as the flag it stands for.
    let flags: [(&str, &[&str]); 6] = [
        ("coral-devboard", &[]),
        ("coral-usb", &[]),
        ("cpu-tflite", &["--io", "int8"]),
        ("h100", &["--method", "percentile"]),
        ("rtx3090", &["--tensorrt", "10.16.1"]),
        ("jetson-tx2", &["--precision", "int8"]),
    ];
    for (board, extra) in flags {
        let alone = base.join(format!("compile_{board}"));
        let mut args = vec![
            "compile", &model, "--board", board, "--calib", &calib, "--out",
        ];
        args.push(s(&alone));
        args.extend(calibration());
        args.extend_from_slice(extra);
        ok(&trellis(&args));
        assert_same_bundle(&out.join(board), &alone);
    }
    let rows = summary["boards"].as_array().unwrap();
    let names: Vec<&str> = rows.iter().map(|r| r["board"].as_str().unwrap()).collect();
    assert_eq!(
        names,
        boards.split(',').collect::<Vec<_>>(),
        "rows in the order asked"
    );
    let precision = |b: &str| {
        rows.iter().find(|r| r["board"] == b).unwrap()["precision"]
            .as_str()
            .unwrap()
            .to_string()
    };
    assert_eq!(precision("jetson-tx2"), "int8");

    // The deployment file of that command line, and its round trip.
    let mut print = args_without_json(&args_of(&model, &calib, boards, &out, &sets));
    print.push("--print-config");
    let text = ok(&trellis(&print));
    let file = base.join("deploy.toml");
    std::fs::write(&file, &text).unwrap();
    assert!(text.contains(&format!("model = {model:?}")), "{text}");
    assert!(
        text.contains("[board.h100]\nmethod = \"percentile\""),
        "{text}"
    );
    assert_eq!(
        ok(&trellis(&["deploy", s(&file), "--print-config"])),
        text,
        "the file prints itself back"
    );
    let again = base.join("from_file");
    ok(&trellis(&["deploy", s(&file), "--out", s(&again)]));
    for board in boards.split(',') {
        assert_same_bundle(&out.join(board), &again.join(board));
    }
}

fn args_of<'a>(
    model: &'a str,
    calib: &'a str,
    boards: &'a str,
    out: &'a Path,
    sets: &'a [&'a str],
) -> Vec<&'a str> {
    let mut args = vec![
        "deploy",
        model,
        "--boards",
        boards,
        "--calib",
        calib,
        "--out",
        s(out),
    ];
    args.extend(calibration());
    for set in sets {
        args.extend(["--set", *set]);
    }
    args
}

fn args_without_json<'a>(args: &[&'a str]) -> Vec<&'a str> {
    args.iter().copied().filter(|a| *a != "--json").collect()
}

/// With `--eval`, each row's figures are what the other commands give: the accuracy in
/// FP32 and in each board's numerics is `eval`'s (of the model in float16, and of the
/// folder `quantize` writes for the Coral's scheme from the same samples), the size is
/// the byte count of the file the board loads, the operators off the accelerator are the
/// Edge TPU report's; a figure that does not apply (a frame rate without a performance
/// model, the accelerator of a CPU board) is null. summary.md and summary.svg show every
/// board.
#[test]
fn the_comparison_reports_what_eval_and_the_bundles_say() {
    let base = out_dir("compare");
    let out = base.join("deployed");
    let test = "models/data/tomato/test32";
    let mut args = vec![
        "deploy",
        MODEL,
        "--boards",
        "coral-usb,cpu-tflite,jetson-tx2",
        "--calib",
        CALIB,
        "--eval",
        test,
        "--out",
    ];
    args.push(s(&out));
    args.extend(calibration());
    ok(&trellis(&args));
    let summary = json(&out.join("summary.json"));
    let images = format!("{test}/images");
    let annotations = format!("{test}/annotations");
    let eval = |model: &str, extra: &[&str]| -> f64 {
        let mut a = vec![
            "eval",
            model,
            "--images",
            &images,
            "--annotations",
            &annotations,
            "--json",
        ];
        a.extend_from_slice(extra);
        let v: serde_json::Value = serde_json::from_str(&ok(&trellis(&a))).unwrap();
        // one entry, under the numerics' name
        let metrics = v["metrics"].as_object().unwrap();
        assert_eq!(metrics.len(), 1, "{v}");
        metrics.values().next().unwrap()["map50"]
            .as_f64()
            .unwrap_or_else(|| panic!("no map50 in {v}"))
    };
    let fp32 = eval(MODEL, &[]);
    let fp16 = eval(MODEL, &["--precision", "fp16"]);
    let q = base.join("edgetpu");
    let mut qa = vec![
        "quantize", MODEL, "--scheme", "edgetpu", "--calib", CALIB, "--out",
    ];
    qa.push(s(&q));
    qa.extend(calibration());
    ok(&trellis(&qa));
    let edgetpu = eval(s(&q), &[]);
    let keys: BTreeSet<&str> = [
        "board",
        "target",
        "precision",
        "metric",
        "value",
        "fp32_value",
        "drop",
        "fps",
        "size_bytes",
        "off_accelerator_ops",
    ]
    .into();
    for row in summary["boards"].as_array().unwrap() {
        let board = row["board"].as_str().unwrap();
        let got: BTreeSet<&str> = row
            .as_object()
            .unwrap()
            .keys()
            .map(|k| k.as_str())
            .collect();
        assert_eq!(got, keys, "{board}");
        assert_eq!(row["metric"], "map50");
        assert_eq!(row["fp32_value"].as_f64(), Some(fp32), "{board}");
        let want = if board == "jetson-tx2" { fp16 } else { edgetpu };
        assert_eq!(row["value"].as_f64(), Some(want), "{board}");
        let drop = row["drop"].as_f64().unwrap();
        assert!((drop - (fp32 - want)).abs() < 1e-12, "{board}: drop {drop}");
        let report_fps = &json(&out.join(board).join("report.json"))["performance"]["fps"];
        assert!(
            row["fps"].as_f64().unwrap() > 0.0,
            "{board}: a predicted frame rate"
        );
        assert_eq!(&row["fps"], report_fps, "{board}: the bundle's prediction");
        let loaded = if board == "jetson-tx2" {
            "model_fp16.onnx"
        } else {
            "model.tflite"
        };
        let bytes = std::fs::metadata(out.join(board).join(loaded))
            .unwrap()
            .len();
        assert_eq!(row["size_bytes"].as_u64(), Some(bytes), "{board}");
        let report = json(&out.join(board).join("report.json"));
        // preprocess.json describes the input of the file the board loads: channels-last
        // in a .tflite (as its report's input shape says), the ONNX layout for TensorRT
        let layout = json(&out.join(board).join("preprocess.json"))["layout"].clone();
        if board == "jetson-tx2" {
            assert_eq!(layout, "NCHW");
        } else {
            assert_eq!(layout, "NHWC");
            assert_eq!(report["inputs"][0]["shape"][3], 3, "{board}: channels last");
        }
        let off = &row["off_accelerator_ops"];
        match board {
            "coral-usb" => assert_eq!(off, &report["edgetpu"]["cpu_operations"]),
            "cpu-tflite" => assert!(off.is_null(), "a CPU board has no accelerator"),
            _ => assert_eq!(off.as_u64(), Some(0)),
        }
    }
    let md = std::fs::read_to_string(out.join("summary.md")).unwrap();
    // a board more than a point below FP32 gets a warning naming `compile --max-drop`
    let warnings: Vec<&str> = summary["warnings"]
        .as_array()
        .map(|w| w.iter().map(|w| w.as_str().unwrap()).collect())
        .unwrap_or_default();
    for row in summary["boards"].as_array().unwrap() {
        let board = row["board"].as_str().unwrap();
        let warned: Vec<&&str> = warnings
            .iter()
            .filter(|w| w.starts_with(&format!("{board}: map50 drops")))
            .collect();
        if row["drop"].as_f64().unwrap() > 0.01 {
            let [w] = warned[..] else {
                panic!("{board}: one warning expected in {warnings:?}")
            };
            assert!(
                w.contains(&format!("--board {board}")) && w.contains("--max-drop 0.01"),
                "{w}"
            );
            assert!(md.contains(*w), "summary.md shows it");
        } else {
            assert!(warned.is_empty(), "{board}: {warned:?}");
        }
    }
    assert!(
        !warnings.is_empty(),
        "the SSD loses more than a point somewhere: {summary}"
    );
    let svg = std::fs::read_to_string(out.join("summary.svg")).unwrap();
    assert!(svg.starts_with("<svg"), "{svg}");
    assert!(
        svg.contains("predicted frames per second"),
        "every board has a frame rate, so the plot is accuracy against it"
    );
    for board in ["coral-usb", "cpu-tflite", "jetson-tx2"] {
        assert!(md.contains(&format!("| {board} |")), "{md}");
        assert!(svg.contains(board), "the plot names {board}");
    }
}

/// A classifier deployed with `--eval` to the FINN board and a TFLite board: each row's
/// accuracy is what `eval --board` gives for that board. (The FINN bundle's streamlined
/// graph ends in the TopK the accelerator streams out, an index a metric cannot read:
/// `deploy` scores the quantised graph before lowering, as `compile --eval` does; it used
/// to fail with "the model gave no f32 output".)
#[test]
fn a_classifier_is_scored_on_every_board_the_finn_board_included() {
    let out = out_dir("classifier");
    let (model, calib, test) = (
        "models/rg2c_mobilenetv1",
        "models/data/rg2c/calib",
        "models/data/rg2c/test32",
    );
    let mut args = vec![
        "deploy",
        model,
        "--boards",
        "zcu104-finn,cpu-tflite",
        "--calib",
        calib,
        "--eval",
        test,
        "--out",
    ];
    args.push(s(&out));
    ok(&trellis(&args));
    let summary = json(&out.join("summary.json"));
    for row in summary["boards"].as_array().unwrap() {
        let board = row["board"].as_str().unwrap();
        let metric = row["metric"].as_str().unwrap();
        let a = [
            "eval", model, "--board", board, "--calib", calib, "--images", test, "--json",
        ];
        let v: serde_json::Value = serde_json::from_str(&ok(&trellis(&a))).unwrap();
        let metrics = v["metrics"].as_object().unwrap();
        assert_eq!(metrics.len(), 1, "{v}");
        let want = metrics.values().next().unwrap()[metric].as_f64();
        assert!(want.is_some(), "{board}: no {metric} in {v}");
        assert_eq!(row["value"].as_f64(), want, "{board}: {row}");
    }
}

/// `all` means every board that can take the model: the tiny ResNet's float residual adds
/// keep it off FINN's dataflow board, which is skipped with its reason (row, stderr, no
/// folder) while the run succeeds; named, the same board fails the run with exit 2.
#[test]
fn all_skips_a_board_that_cannot_take_the_model() {
    let (model, calib) = (
        "models/fixtures/tiny_resnet.onnx",
        "models/fixtures/tiny_resnet.input.npy",
    );
    let out = out_dir("all_skips");
    let mut args = vec!["deploy", model, "--calib", calib, "--out"];
    args.push(s(&out));
    args.extend(calibration());
    let o = trellis(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        stderr.contains("skipped: zcu104-finn: ") && stderr.contains("Add"),
        "{stderr}"
    );
    let summary = json(&out.join("summary.json"));
    let rows = summary["boards"].as_array().unwrap();
    assert_eq!(rows.len(), listed_boards(), "{summary}");
    for row in rows {
        let board = row["board"].as_str().unwrap();
        let skipped = row.get("error").is_some();
        assert_eq!(skipped, board == "zcu104-finn", "{row}");
        assert_eq!(out.join(board).is_dir(), !skipped, "{board}");
    }
    let named = out_dir("named_fails");
    let mut args = vec![
        "deploy",
        model,
        "--boards",
        "cpu-tflite,zcu104-finn",
        "--calib",
        calib,
        "--out",
    ];
    args.push(s(&named));
    args.extend(calibration());
    let o = trellis(&args);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("error: zcu104-finn: "));
}

/// How many boards `trellis boards` lists (every built-in board writes bundles).
fn listed_boards() -> usize {
    let listed = ok(&trellis(&["boards"]));
    listed.lines().filter(|l| !l.trim().is_empty()).count()
}

/// A board that fails (here: a node to keep in float that the model does not have) is
/// reported, with nothing written for it, while the others are built; the exit status
/// is 2 (the input's fault).
#[test]
fn a_failing_board_does_not_stop_the_others() {
    let out = out_dir("failing");
    let mut args = vec![
        "deploy",
        MODEL,
        "--boards",
        "coral-usb,jetson-tx2",
        "--calib",
        CALIB,
        "--set",
        "board.coral-usb.keep_float=[\"no_such_node\"]",
        "--out",
    ];
    args.push(s(&out));
    args.extend(calibration());
    let o = trellis(&args);
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains("coral-usb") && e.contains("no_such_node"), "{e}");
    assert!(e.contains("1 of 2 boards failed"), "{e}");
    assert!(!e.contains("panicked"), "{e}");
    assert!(!out.join("coral-usb").exists());
    assert!(out.join("jetson-tx2/model_fp16.onnx").is_file());
    let summary = json(&out.join("summary.json"));
    let row = &summary["boards"][0];
    assert_eq!(row["board"], "coral-usb");
    assert!(
        row["error"].as_str().unwrap().contains("no_such_node"),
        "{row}"
    );
    assert!(
        row["size_bytes"].is_null() && row["precision"].is_null(),
        "{row}"
    );
    assert!(summary["boards"][1]["error"].is_null());
    // on one thread (the boards one after another), the same bytes
    let serial = out_dir("failing_serial");
    let mut one = args.clone();
    let at = one.iter().position(|a| *a == s(&out)).unwrap();
    one[at] = s(&serial);
    one.extend(["--threads", "1"]);
    assert_eq!(trellis(&one).status.code(), Some(2));
    assert_same_bundle(&out.join("jetson-tx2"), &serial.join("jetson-tx2"));
    for f in ["summary.json", "summary.md", "summary.svg"] {
        assert!(
            std::fs::read(out.join(f)).unwrap() == std::fs::read(serial.join(f)).unwrap(),
            "{f} depends on the thread count"
        );
    }
}

/// Bad deployments exit 2 with the offending key named and write nothing.
#[test]
fn bad_deployments_name_the_key_and_write_nothing() {
    let base = out_dir("bad");
    let out = base.join("out");
    let model = abs(MODEL);
    let file = |name: &str, body: &str| {
        let p = base.join(name);
        std::fs::create_dir_all(&base).unwrap();
        std::fs::write(
            &p,
            format!("model = {model:?}\nout = {:?}\n{body}", s(&out)),
        )
        .unwrap();
        p
    };
    let cases: Vec<(PathBuf, &str)> = vec![
        (
            file("top.toml", "boards = \"all\"\nmodle = 1\n"),
            "unknown field `modle`",
        ),
        (
            file(
                "board_key.toml",
                "boards = [\"h100\"]\n[board.h100]\nmethd = \"mse\"\n",
            ),
            "board.h100.methd",
        ),
        (
            file(
                "type.toml",
                "boards = \"all\"\n[calibration]\nmax_samples = \"ten\"\n",
            ),
            "calibration.max_samples",
        ),
        (
            file(
                "method.toml",
                "boards = [\"h100\"]\n[board.h100]\nmethod = \"best\"\n",
            ),
            "board.h100.method = \"best\" is not an observer",
        ),
        (
            file(
                "io.toml",
                "boards = [\"coral-usb\"]\n[board.coral-usb]\nio = \"uint8\"\n",
            ),
            "board.coral-usb.io",
        ),
        (
            file(
                "stray.toml",
                "boards = [\"h100\"]\n[board.rtx3090]\nmethod = \"mse\"\n",
            ),
            "board.rtx3090: the deployment has no board",
        ),
        (
            file("twice.toml", "boards = [\"h100\", \"h100\"]\n"),
            "board h100 is named twice",
        ),
        (
            file("unknown.toml", "boards = [\"jetson-orin\"]\n"),
            "jetson-orin",
        ),
        (file("empty.toml", "boards = []\n"), "no boards"),
        (
            file(
                "precision.toml",
                "boards = [\"coral-usb\"]\n[board.coral-usb]\nprecision = \"int3\"\n",
            ),
            "board.coral-usb.precision",
        ),
        (file("broken.toml", "boards = [\"h100\"\n"), "broken.toml"),
    ];
    for (path, needle) in &cases {
        let o = trellis(&["deploy", s(path)]);
        assert_bad_input(&o, needle);
        assert!(!out.exists(), "{}: wrote {}", path.display(), out.display());
    }
    // The same rules for the command line.
    let bad_set = trellis(&[
        "deploy",
        MODEL,
        "--set",
        "calibration.max_samples",
        "--out",
        s(&out),
    ]);
    assert_bad_input(&bad_set, "expected KEY=VALUE");
    let no_out = trellis(&["deploy", MODEL, "--boards", "jetson-tx2"]);
    assert_bad_input(&no_out, "--out");
    let deep = trellis(&[
        "deploy",
        MODEL,
        "--set",
        "board.h100.method.x=1",
        "--out",
        s(&out),
    ]);
    assert_bad_input(&deep, "board.h100.method");
    assert!(!out.exists());
}
