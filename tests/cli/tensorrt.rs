//! `trellis compile` for the TensorRT boards, proved against onnxruntime and the
//! published TensorRT rules (`tests/python/tensorrt_check.py`): every model in models/
//! gives, for a TensorRT 8 board (opset 13) and a TensorRT 10/11 board (opset 17), ONNX
//! files that pass `onnx.checker` and TensorRT's Q/DQ rules, a calibration cache that
//! both published readers parse identically, and outputs under onnxruntime that agree
//! with the interpreter: float32 to float rounding, float16 with the float16-storage
//! simulation, Q/DQ with the Q/DQ simulation to within one quantisation step of each
//! output. Also: every NVIDIA board's build recipe against a stand-in `trtexec`,
//! snapshots, determinism and bad input.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

#[path = "common.rs"]
mod common;
use common::{
    Case, assert_bad_input, assert_same_files, calibrated, json, models, ok, python, root, s,
    trellis,
};

fn out_dir(name: &str) -> PathBuf {
    common::scratch("tensorrt", name)
}

/// A scratch folder another step of the same test already filled.
fn out_dir_keep(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join("tensorrt")
        .join(name)
}

/// The bundle checker (rules, cache readers, onnxruntime); returns what it printed.
fn check(bundle: &Path, inputs: &[&str], out: &Path) -> serde_json::Value {
    let mut args = vec![s(bundle), s(out)];
    args.extend(inputs);
    common::python_json("tensorrt_check.py", &args)
}

fn read(path: &Path) -> Vec<f32> {
    let t = trellis::npy::read(&std::fs::read(path).unwrap())
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    t.as_f32().unwrap().to_vec()
}

fn max_abs(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (*x as f64 - *y as f64).abs())
        .fold(0.0, f64::max)
}

fn peak(a: &[f32]) -> f64 {
    a.iter().map(|x| x.abs() as f64).fold(0.0, f64::max)
}

/// One float16 step at `x`'s magnitude (a unit in the last place of the peak).
fn f16_ulp(x: f64) -> f64 {
    if x < 6.1e-5 {
        return 2f64.powi(-24);
    }
    2f64.powi(x.log2().floor() as i32 - 10)
}

/// Every model, on a TensorRT 8 board and a TensorRT 10/11 board, in int8 and float16:
/// the bundle passes the rules, and onnxruntime's outputs agree with the interpreter's
/// prediction for each file. Every difference is printed. TensorRT's own entropy observer
/// throughout, as before `auto` became the default: the bounds below were measured with
/// it, and under `auto`'s ranges on these 4 samples a float-order rounding flip in the
/// random-weight RetinaNet core spreads further than the five-flip probe predicts.
#[test]
fn every_model_matches_the_interpreter_under_onnxruntime() {
    let mut table: BTreeMap<String, String> = BTreeMap::new();
    for Case {
        model,
        calib,
        input,
        stored,
    } in models()
    {
        let tag = Path::new(&model)
            .file_stem()
            .unwrap()
            .to_string_lossy()
            .into_owned();
        let base = out_dir(&tag);
        // The interpreter: FP32, float16 storage, and the Q/DQ simulation of the
        // tensorrt scheme calibrated on the same samples.
        let q = base.join("quantized");
        calibrated(
            "quantize",
            &model,
            ("--scheme", "tensorrt"),
            &calib,
            &q,
            &["--method", "entropy"],
        );
        let onnx = if model.ends_with(".onnx") {
            model.clone()
        } else {
            format!("{model}/model.onnx")
        };
        for (src, flag, dir) in [
            (s(&q).to_string(), None, "interp_qdq"),
            (onnx.clone(), None, "interp_fp32"),
            (onnx.clone(), Some("--fp16"), "interp_fp16"),
        ] {
            let mut args = vec!["run", &src, "--input", &input, "--out"];
            let out = base.join(dir);
            args.push(s(&out));
            if let Some(f) = flag {
                args.push(f);
            }
            ok(&trellis(&args));
        }
        for board in ["jetson-tx2", "h100"] {
            let int8 = base.join(format!("{board}_int8"));
            calibrated(
                "compile",
                &model,
                ("--board", board),
                &calib,
                &int8,
                &["--precision", "int8", "--method", "entropy"],
            );
            let fp16 = base.join(format!("{board}_fp16"));
            ok(&trellis(&[
                "compile",
                &model,
                "--board",
                board,
                "--precision",
                "fp16",
                "--out",
                s(&fp16),
            ]));
            let report = json(&int8.join("report.json"));
            let opset = if board == "h100" { 17 } else { 13 };
            assert_eq!(report["opset"], opset, "{tag} {board}");
            let header = if board == "h100" {
                "TRT-101601-EntropyCalibration2"
            } else {
                "TRT-8201-EntropyCalibration2"
            };
            assert_eq!(report["calibration_cache"]["header"], header);
            for f in [
                "model_fp32.onnx",
                "model_qdq.onnx",
                "model_qdq.onnx.txt",
                "calibration.cache",
                "build_engine.sh",
                "report.json",
                "report.txt",
            ] {
                assert!(int8.join(f).is_file(), "{tag} {board}: no {f}");
            }
            assert!(!int8.join("model_fp16.onnx").exists());
            assert!(
                fp16.join("model_fp16.onnx").is_file() && !fp16.join("model_qdq.onnx").exists()
            );
            let ort_int8 = base.join(format!("{board}_ort_int8"));
            let d = check(&int8, &[&input], &ort_int8);
            let rules = &d["models"]["qdq"]["rules"];
            assert_eq!(
                rules["activation_pairs"], report["qdq"]["activation_pairs"],
                "{tag}"
            );
            assert_eq!(
                rules["weights"], report["qdq"]["quantized_weights"],
                "{tag}"
            );
            assert_eq!(
                d["cache"]["tensors"], report["calibration_cache"]["tensors"],
                "{tag}"
            );
            assert_eq!(
                d["cache"]["shared_with_qdq"], rules["activation_pairs"],
                "{tag}: every Q/DQ tensor is in the cache with the same scale"
            );
            let ort_fp16 = base.join(format!("{board}_ort_fp16"));
            check(&fp16, &[&input], &ort_fp16);
            let outs = report["outputs"].as_array().unwrap();
            for (j, o) in outs.iter().enumerate() {
                let name = o["name"].as_str().unwrap();
                let f = format!("output_00000_{j}.npy");
                let fp32 = read(&base.join(format!("interp_fp32/{j}.npy")));
                // float32: onnxruntime on the cleaned model against the interpreter, to
                // 1e-5 of the peak or three times the floor the interpreter already
                // shows against onnxruntime's own output of the original model.
                let ort32 = read(&ort_int8.join("fp32").join(&f));
                let floor = max_abs(&fp32, &read(Path::new(&format!("{stored}{j}.npy"))));
                let d32 = max_abs(&fp32, &ort32);
                let p = peak(&fp32);
                assert!(
                    d32 <= (1e-5 * p).max(3.0 * floor),
                    "{tag} {board} {name}: fp32 differs by {d32:e} (peak {p:e}, floor {floor:e})"
                );
                // float16: the file computes the same network (onnxruntime's float16 run
                // within 2 % of the peak of FP32 on the trained models, 1.0 % measured on
                // the SSD; 10 % on the random-weight fixtures, which amplify rounding
                // through dozens of layers: 2.2 % measured on MobileNetV2), and the
                // float16-storage simulation agrees with that run to a few float16 steps
                // of the peak (to the same 10 % on the fixtures: 2.3 % measured on
                // MobileNetV2). (onnxruntime's CPU has no float16 kernel for most ops: it
                // casts around them and keeps runs of such nodes in float32, so it rounds
                // less often than the simulation, and than TensorRT, which rounds at each
                // fused layer's output.)
                // The trained models' activations are BatchNorm'd, of order 1, and float16
                // rounds relative to them: an output near zero (the RG2C MobileNet's first
                // test chunk sits at its decision boundary, logits ±0.27, float16 error
                // 0.008 against FP32 and the simulation alike) is held to the bounds at a
                // peak of 1.
                let scale = if model.starts_with("models/fixtures") {
                    p
                } else {
                    p.max(1.0)
                };
                let ort16 = read(&ort_fp16.join("fp16").join(&f));
                let sim16 = read(&base.join(format!("interp_fp16/{j}.npy")));
                let d16 = max_abs(&sim16, &ort16);
                let d16_fp32 = max_abs(&fp32, &ort16);
                let fp16_bound = if model.starts_with("models/fixtures") {
                    0.10
                } else {
                    0.02
                };
                assert!(
                    d16_fp32 <= fp16_bound * scale,
                    "{tag} {board} {name}: the float16 model differs from FP32 by {d16_fp32:e} (peak {p:e})"
                );
                let sim_bound = if model.starts_with("models/fixtures") {
                    fp16_bound * p
                } else {
                    8.0 * f16_ulp(scale)
                };
                assert!(
                    d16 <= sim_bound,
                    "{tag} {board} {name}: fp16 differs by {d16:e} (peak {p:e})"
                );
                // Q/DQ: within one quantisation step of the output (its peak / 127), or
                // twice the network's own response to five rounding flips where that is
                // larger. Two float orders of the same Q/DQ graph flip a few roundings;
                // the random-weight MobileNetV2 and RetinaNet core fixtures amplify five
                // flips at the input into 36 and 6 steps (measured); every trained model
                // stays within one step.
                let sim = read(&base.join(format!("interp_qdq/{j}.npy")));
                let ortq = read(&ort_int8.join("qdq").join(&f));
                let dq = max_abs(&sim, &ortq);
                let step = peak(&sim) / 127.0;
                let sens = d["models"]["qdq"]["flip_sensitivity_steps"][j]
                    .as_f64()
                    .unwrap_or(0.0);
                let bound = step * (2.0 * sens).max(1.0);
                assert!(
                    dq <= bound,
                    "{tag} {board} {name}: Q/DQ differs by {dq:e}, one step is {step:e} (five flips move it {sens:.2} steps)"
                );
                let exact =
                    sim.iter().zip(&ortq).filter(|(a, b)| a == b).count() as f64 / sim.len() as f64;
                table.insert(
                    format!("{tag}/{name} {board}"),
                    format!(
                        "fp32 {:.1e} rel, fp16 {:.2} ulp of the simulation ({:.1e} rel of FP32), Q/DQ {:.3} step ({:.0} % equal; five flips: {sens:.2} steps)",
                        d32 / p.max(1e-30),
                        d16 / f16_ulp(p),
                        d16_fp32 / p.max(1e-30),
                        dq / step.max(1e-30),
                        100.0 * exact
                    ),
                );
            }
        }
    }
    for (k, v) in &table {
        eprintln!("{k}: {v}");
    }
}

/// A stand-in `trtexec` that prints a version banner and records its arguments.
fn fake_trtexec(dir: &Path, number: u32) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let p = dir.join(format!("trtexec_{number}"));
    std::fs::write(
        &p,
        format!(
            "#!/bin/sh\necho \"&&&& RUNNING TensorRT.trtexec [TensorRT v{number}] # trtexec $*\"\n[ \"$1\" = --help ] && exit 0\necho \"$*\" >> \"$(dirname \"$0\")/calls_{number}.txt\"\n"
        ),
    )
    .unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o755)).unwrap();
    p
}

/// Runs the bundle's build_engine.sh with a stand-in trtexec of version `number`; returns
/// (exit code, the arguments trtexec got, stderr).
fn build(bundle: &Path, number: u32, args: &[&str]) -> (Option<i32>, String, String) {
    let dir = bundle.join("fake");
    let exe = fake_trtexec(&dir, number);
    let calls = dir.join(format!("calls_{number}.txt"));
    let _ = std::fs::remove_file(&calls);
    let o = Command::new(bundle.join("build_engine.sh"))
        .args(args)
        .env("TRTEXEC", &exe)
        .output()
        .unwrap();
    (
        o.status.code(),
        std::fs::read_to_string(&calls)
            .unwrap_or_default()
            .trim()
            .to_string(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

/// Every NVIDIA board: its TensorRT versions, cache stamp and build lines, run against a
/// stand-in trtexec of each generation.
#[test]
fn every_nvidia_board_gets_its_recipe() {
    let model = "models/fixtures/tiny_resnet.onnx";
    let x = "models/fixtures/tiny_resnet.input.npy";
    let mut fps = std::collections::BTreeMap::new();
    for (board, cache, gens) in [
        ("jetson-nano-2gb", Some(8201), vec![8201]),
        ("jetson-nano-4gb", Some(8201), vec![8201]),
        ("jetson-tx2", Some(8201), vec![8201]),
        ("rtx3090", Some(101601), vec![101601]),
        ("h100", Some(101601), vec![101601, 110400]),
    ] {
        let b = out_dir(&format!("board_{board}"));
        calibrated(
            "compile",
            model,
            ("--board", board),
            x,
            &b,
            &["--precision", "int8", "--method", "entropy"],
        );
        let r = json(&b.join("report.json"));
        // every board predicts its frame rate in the keys every target uses
        let perf = &r["performance"];
        for k in ["latency_ms", "fps", "bound_by", "per_op"] {
            assert!(!perf[k].is_null(), "{board}: performance.{k}");
        }
        fps.insert(board, perf["fps"].as_f64().unwrap());
        let jetson = board.starts_with("jetson");
        let warns: Vec<&str> = r["warnings"]
            .as_array()
            .unwrap()
            .iter()
            .filter_map(|w| w.as_str())
            .collect();
        // The Jetsons' GPUs have no int8 instructions; one calibration sample leaves the
        // entropy observer (named: `auto` would not choose it) at 4.1 dB on this fixture,
        // which every board's report flags.
        assert_eq!(
            warns.iter().any(|w| w.contains("no int8 instructions")),
            jetson,
            "{board}: {warns:?}"
        );
        assert!(
            warns
                .iter()
                .any(|w| w.contains("entropy observer") && w.contains("4.1 dB")),
            "{board}: {warns:?}"
        );
        let text = std::fs::read_to_string(b.join("calibration.cache")).unwrap();
        assert!(
            text.starts_with(&format!("TRT-{}-EntropyCalibration2\n", cache.unwrap())),
            "{board}"
        );
        for &g in &gens {
            let (code, calls, err) = build(&b, g, &["int8"]);
            assert_eq!(code, Some(0), "{board} v{g}: {err}");
            let want = match g {
                8201 => "--onnx=model_qdq.onnx --int8 --saveEngine=model_int8.plan",
                101601 => "--onnx=model_qdq.onnx --stronglyTyped --saveEngine=model_int8.plan",
                _ => "--onnx=model_qdq.onnx --saveEngine=model_int8.plan",
            };
            assert_eq!(calls, want, "{board} v{g}");
            let (code, calls, err) = build(&b, g, &["int8-calib", "--fp16"]);
            if g == 110400 {
                assert_eq!(code, Some(2));
                assert!(err.contains("no precision flags"), "{err}");
                let (code, _, err) = build(&b, g, &["int8-calib"]);
                assert_eq!(code, Some(2));
                assert!(err.contains("removed implicit calibration"), "{err}");
            } else {
                assert_eq!(code, Some(0), "{board} v{g}: {err}");
                assert_eq!(
                    calls,
                    "--onnx=model_fp32.onnx --int8 --fp16 --calib=calibration.cache --saveEngine=model_int8_calib.plan"
                );
            }
            let (code, calls, _) = build(&b, g, &["fp32"]);
            assert_eq!(
                (code, calls.as_str()),
                (
                    Some(0),
                    "--onnx=model_fp32.onnx --saveEngine=model_fp32.plan"
                )
            );
        }
        // TensorRT 10 builds Q/DQ weakly typed when float16 fallback is asked for.
        if gens.contains(&101601) {
            let (_, calls, _) = build(&b, 101601, &["int8", "--fp16"]);
            assert_eq!(
                calls,
                "--onnx=model_qdq.onnx --int8 --fp16 --saveEngine=model_int8.plan"
            );
        }
        // A cache stamped for another version would be recalibrated on random data.
        let other = if jetson { 8001 } else { 100300 };
        let (code, calls, err) = build(&b, other, &["int8-calib"]);
        assert_eq!(code, Some(2), "{board}");
        assert!(
            calls.is_empty() && err.contains("would recalibrate"),
            "{err}"
        );
        // A generation the bundle was not made for, a mode it lacks, a bad banner.
        let (code, _, err) = build(&b, if jetson { 101601 } else { 8201 }, &["int8"]);
        assert_eq!(code, Some(2));
        assert!(err.contains("this bundle was made for TensorRT"), "{err}");
        let (code, _, err) = build(&b, gens[0], &["fp16"]);
        assert_eq!(code, Some(2));
        assert!(err.contains("no mode fp16"), "{err}");
        let (code, _, err) = build(&b, 42, &["int8"]);
        assert_eq!(code, Some(2));
        assert!(err.contains("cannot tell the TensorRT version"), "{err}");
    }
    // Boards of one generation get the same model files and cache.
    for group in [
        &["jetson-nano-2gb", "jetson-nano-4gb", "jetson-tx2"][..],
        &["rtx3090", "h100"][..],
    ] {
        for f in ["model_fp32.onnx", "model_qdq.onnx", "calibration.cache"] {
            let first =
                std::fs::read(out_dir_keep(&format!("board_{}", group[0])).join(f)).unwrap();
            for b in &group[1..] {
                let other = std::fs::read(out_dir_keep(&format!("board_{b}")).join(f)).unwrap();
                assert!(first == other, "{f}: {} and {b} differ", group[0]);
            }
        }
    }
    // float16 on each generation.
    for (board, g, want) in [
        (
            "jetson-nano-2gb",
            8201,
            "--onnx=model_fp32.onnx --fp16 --saveEngine=model_fp16.plan",
        ),
        (
            "rtx3090",
            101601,
            "--onnx=model_fp16.onnx --stronglyTyped --saveEngine=model_fp16.plan",
        ),
        (
            "h100",
            110400,
            "--onnx=model_fp16.onnx --saveEngine=model_fp16.plan",
        ),
    ] {
        let b = out_dir(&format!("fp16_{board}"));
        ok(&trellis(&[
            "compile",
            model,
            "--board",
            board,
            "--precision",
            "fp16",
            "--out",
            s(&b),
        ]));
        let (code, calls, err) = build(&b, g, &[]);
        assert_eq!(code, Some(0), "{err}");
        assert_eq!(calls, want, "{board}");
    }
    // --tensorrt stamps the board's actual version.
    let b = out_dir("tensorrt_override");
    calibrated(
        "compile",
        model,
        ("--board", "jetson-nano-4gb"),
        x,
        &b,
        &["--precision", "int8", "--tensorrt", "8.0.1"],
    );
    assert!(
        std::fs::read_to_string(b.join("calibration.cache"))
            .unwrap()
            .starts_with("TRT-8001-")
    );
    assert_eq!(build(&b, 8001, &["int8-calib"]).0, Some(0));
    // the data-centre GPU is faster than the embedded ones, the TX2 than the Nano
    assert!(fps["h100"] > fps["jetson-tx2"], "{fps:?}");
    assert!(fps["jetson-tx2"] > fps["jetson-nano-4gb"], "{fps:?}");
    assert_eq!(fps["jetson-nano-2gb"], fps["jetson-nano-4gb"], "one GPU");
}

/// Canonical dumps of a Q/DQ model, its cache and the build recipes, and `inspect` on
/// both kinds of file.
#[test]
fn snapshots_of_fixture_artefacts() {
    for f in ["tiny_resnet", "mobilenet_v3_small"] {
        let model = format!("models/fixtures/{f}.onnx");
        let x = format!("models/fixtures/{f}.input.npy");
        for board in ["jetson-tx2", "h100"] {
            let b = out_dir(&format!("snap_{f}_{board}"));
            calibrated(
                "compile",
                &model,
                ("--board", board),
                &x,
                &b,
                &["--precision", "int8"],
            );
            let dump = ok(&trellis(&[
                "inspect",
                "--proto",
                s(&b.join("model_qdq.onnx")),
            ]));
            assert_eq!(
                dump,
                std::fs::read_to_string(b.join("model_qdq.onnx.txt")).unwrap()
            );
            insta::assert_snapshot!(format!("qdq_{f}_{board}"), dump);
            insta::assert_snapshot!(
                format!("cache_{f}_{board}"),
                ok(&trellis(&["inspect", s(&b.join("calibration.cache"))]))
            );
            if f == "tiny_resnet" {
                insta::assert_snapshot!(
                    format!("build_engine_{board}"),
                    std::fs::read_to_string(b.join("build_engine.sh")).unwrap()
                );
            }
        }
    }
}

/// Same input, same bytes, at 1 and 2 threads and at every instruction-set level.
#[test]
fn bundles_are_deterministic() {
    let model = "models/tomato_ssd_mobilenetv2";
    let calib = "models/data/tomato/calib";
    let (a, b) = (out_dir("det_a"), out_dir("det_b"));
    calibrated(
        "compile",
        model,
        ("--board", "h100"),
        calib,
        &a,
        &["--threads", "1"],
    );
    calibrated(
        "compile",
        model,
        ("--board", "h100"),
        calib,
        &b,
        &["--threads", "2"],
    );
    let mut names: Vec<String> = std::fs::read_dir(&a)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(
        names,
        [
            "build_engine.sh",
            "calibration.cache",
            "decoding.json",
            "model_fp32.onnx",
            "model_qdq.onnx",
            "model_qdq.onnx.txt",
            "preprocess.json",
            "report.json",
            "report.txt"
        ]
    );
    assert_same_files(&a, &b, &names);
    for level in common::lower_levels() {
        let c = out_dir(&format!("det_{level}"));
        let board = ("--board", "h100");
        common::calibrated_at(Some(level), "compile", model, board, calib, &c, &[]);
        assert_same_files(&a, &c, &names);
    }
    let dec = json(&a.join("decoding.json"));
    assert_eq!(dec["decoding"]["kind"], "ssd");
    assert_eq!(dec["outputs"][0]["name"], "cls_logits");
    assert_eq!(dec["outputs"][0]["dtype"], "float32");
}

#[test]
fn bad_input_is_refused_with_exit_2() {
    let m = "models/fixtures/tiny_resnet.onnx";
    let x = "models/fixtures/tiny_resnet.input.npy";
    let out = out_dir("bad");
    let o = s(&out);
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec!["--board", "h100", "--tensorrt", "9.1.0"],
            "TensorRT 8, 10 and 11",
        ),
        (
            vec!["--board", "h100", "--tensorrt", "ten"],
            "MAJOR.MINOR.PATCH",
        ),
        (
            vec![
                "--board",
                "cpu-tflite",
                "--tensorrt",
                "10.16.1",
                "--precision",
                "fp32",
            ],
            "applies to TensorRT boards",
        ),
        (
            vec!["--board", "h100", "--io", "int8", "--calib", x],
            "--io int8 is for TFLite boards",
        ),
        (vec!["--board", "h100"], "needs calibration data"),
        (
            vec!["--board", "zcu104-finn", "--io", "int8", "--calib", x],
            "a FINN accelerator streams the integers",
        ),
    ];
    for (extra, needle) in cases {
        let mut args = vec!["compile", m];
        args.extend(extra);
        args.extend(["--out", o]);
        assert_bad_input(&trellis(&args), needle);
        assert!(!out.exists(), "a refused compile left {o}");
    }
    let dir = out_dir("bad_files");
    std::fs::create_dir_all(&dir).unwrap();
    for (text, needle) in [
        ("TRT-8201-EntropyCalibration2\nx: 3c0102\n", "line 2"),
        ("hello\n", "does not start with \"TRT-\""),
        (
            "TRT-8201-EntropyCalibration2\nx: 3c010204\nx: 3c010204\n",
            "appears twice",
        ),
    ] {
        let p = dir.join("c.cache");
        std::fs::write(&p, text).unwrap();
        assert_bad_input(&trellis(&["inspect", s(&p)]), needle);
    }
    // An op with no form at the board's opset is named.
    assert_bad_input(
        &trellis(&[
            "compile",
            "models/fixtures/ops/resize_linear_half_pixel_symmetric_up_o19/model.onnx",
            "--board",
            "h100",
            "--precision",
            "fp32",
            "--out",
            o,
        ]),
        "has no ONNX opset 17 form: half_pixel_symmetric exists from opset 18",
    );
    assert!(!out.exists());
    let p = dir.join("not.onnx");
    std::fs::write(&p, b"\x08\x07garbage").unwrap();
    assert_bad_input(
        &trellis(&["inspect", "--proto", s(&p)]),
        "not a valid ONNX model",
    );
}

/// The GPU proof script (tests/device/tensorrt_check.sh) runs its CPU part here — the
/// bundles, the predictions and the engine plan — so it cannot rot where no GPU is; its
/// TensorRT runner at least compiles.
#[test]
fn the_device_script_dry_runs() {
    let out = out_dir("device_dry");
    let o = Command::new("bash")
        .arg(root().join("tests/device/tensorrt_check.sh"))
        .arg("--dry-run")
        .arg(&out)
        .env("TRELLIS", env!("CARGO_BIN_EXE_trellis"))
        .env("MODELS", "rg2c_mobilenetv1")
        .current_dir(root())
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert_eq!(text.matches("engine: TensorRT").count(), 7, "{text}");
    assert!(text.contains("engine: TensorRT 10, rg2c_mobilenetv1 bundle int8, mode int8-calib"));
    for f in [
        "int8/model_qdq.onnx",
        "int8/calibration.cache",
        "fp16/model_fp16.onnx",
        "predicted_int8/0.npy",
        "predicted_fp16/0.npy",
        "predicted_fp32/0.npy",
    ] {
        assert!(out.join("rg2c_mobilenetv1").join(f).is_file(), "no {f}");
    }
    let o = Command::new(python())
        .arg("-c")
        .arg("import ast, sys; ast.parse(open(sys.argv[1]).read())")
        .arg(root().join("tests/device/tensorrt_run.py"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// `eval --precision fp16` scores a detector in float16 storage (what the fp16 bundle
/// computes, checked against onnxruntime above): on the tomato SSD it keeps FP32's mAP.
#[test]
fn eval_in_float16() {
    let doc: serde_json::Value = serde_json::from_str(&ok(&trellis(&[
        "eval",
        "models/tomato_ssd_mobilenetv2",
        "--images",
        "models/data/tomato/test32/images",
        "--annotations",
        "models/data/tomato/test32/annotations",
        "--precision",
        "fp16",
        "--compare",
        "fp32",
        "--json",
    ])))
    .unwrap();
    let (fp32, fp16) = (
        doc["metrics"]["fp32"]["map50"].as_f64().unwrap(),
        doc["metrics"]["fp16"]["map50"].as_f64().unwrap(),
    );
    assert!((fp32 - 0.6508).abs() < 1e-4, "the card's FP32 mAP: {fp32}");
    assert!(
        (fp16 - fp32).abs() < 0.01 && fp16 != fp32,
        "float16 mAP {fp16} against FP32 {fp32}"
    );
    let q = out_dir("eval_fp16_q");
    calibrated(
        "quantize",
        "models/rg2c_cnv",
        ("--scheme", "tensorrt"),
        "models/data/rg2c/calib",
        &q,
        &[],
    );
    assert_bad_input(
        &trellis(&[
            "eval",
            s(&q),
            "--images",
            "models/data/rg2c/test32",
            "--precision",
            "fp16",
        ]),
        "float model",
    );
    eprintln!("tomato SSD mAP@0.5: FP32 {fp32}, float16 {fp16}");
}

/// `compile --eval` for a float precision scores the numerics that predict the board
/// (float16 storage for a TensorRT fp16 engine): the report's figures are what `trellis
/// eval --precision fp16` measures on the same folder.
#[test]
fn compile_eval_of_an_fp16_engine_is_what_eval_measures() {
    let out = out_dir("fp16_eval");
    let data = "models/data/rg2c/test32";
    ok(&trellis(&[
        "compile",
        "models/rg2c_mobilenetv1",
        "--board",
        "jetson-tx2",
        "--precision",
        "fp16",
        "--eval",
        data,
        "--out",
        out.to_str().unwrap(),
    ]));
    let r = json(&out.join("report.json"));
    let measured: serde_json::Value = serde_json::from_str(&ok(&trellis(&[
        "eval",
        "models/rg2c_mobilenetv1",
        "--images",
        data,
        "--precision",
        "fp16",
        "--json",
    ])))
    .unwrap();
    for k in ["accuracy", "balanced_accuracy", "macro_f1"] {
        assert_eq!(r["eval"]["fp16"][k], measured["metrics"]["fp16"][k], "{k}");
    }
    assert!(
        r["eval"]["drop"]["balanced_accuracy"].is_number(),
        "{}",
        r["eval"]
    );
}
