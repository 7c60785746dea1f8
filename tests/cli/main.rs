//! Command-line tests of the `trellis` binary: `inspect` snapshots, `run` against
//! onnxruntime's outputs, and every error path (exit status 2, one clear message, no
//! panic, no partial output), including a corpus of truncated and bit-flipped models.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn fixture(name: &str) -> PathBuf {
    root().join("models/fixtures").join(name)
}

fn trellis(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_trellis"))
        .args(args)
        .current_dir(root())
        .output()
        .expect("the binary runs")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn tmp(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Exit 2, a message containing `needle`, no panic text.
fn assert_bad_input(o: &Output, needle: &str) {
    let e = stderr(o);
    assert_eq!(o.status.code(), Some(2), "expected exit 2, stderr: {e}");
    assert!(e.starts_with("error: "), "{e}");
    assert!(e.contains(needle), "expected {needle:?} in: {e}");
    assert!(!e.contains("panicked"), "{e}");
}

const FIXTURES: [&str; 4] = [
    "mobilenet_v2_050",
    "mobilenet_v3_small",
    "tiny_resnet",
    "retinanet_core",
];

#[test]
fn inspect_snapshots() {
    for name in FIXTURES {
        let rel = format!("models/fixtures/{name}.onnx");
        let o = trellis(&["inspect", &rel]);
        assert!(o.status.success(), "{}", stderr(&o));
        let text = String::from_utf8(o.stdout).unwrap();
        insta::assert_snapshot!(format!("inspect_{name}"), text);
    }
}

#[test]
fn canonical_ir_snapshot() {
    let o = trellis(&["inspect", "models/fixtures/errors/tiny.onnx", "--ir"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = String::from_utf8(o.stdout).unwrap();
    let ir = &text[text
        .find("graph \"g\"")
        .expect("the IR follows the summary")..];
    insta::assert_snapshot!("ir_tiny", ir);
}

#[test]
fn inspect_json_and_dot() {
    let o = trellis(&["inspect", "models/fixtures/retinanet_core.onnx", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["inputs"][0]["shape"], serde_json::json!([1, 3, 320, 320]));
    assert_eq!(v["outputs"].as_array().unwrap().len(), 2);
    // BatchNorm is folded by canonicalisation: none remains.
    assert!(v["ops"].get("BatchNorm").is_none(), "{}", v["ops"]);
    let nodes = v["nodes"].as_array().unwrap();
    let macs: u64 = nodes.iter().map(|n| n["macs"].as_u64().unwrap()).sum();
    assert_eq!(macs, v["total"]["macs"].as_u64().unwrap());
    let o = trellis(&["inspect", "models/fixtures/tiny_resnet.onnx", "--dot"]);
    let dot = String::from_utf8(o.stdout).unwrap();
    assert!(
        dot.starts_with("digraph trellis {") && dot.trim_end().ends_with('}'),
        "{dot}"
    );
    let raw = trellis(&[
        "inspect",
        "models/fixtures/retinanet_core.onnx",
        "--raw",
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_slice(&raw.stdout).unwrap();
    assert!(
        v["ops"]["BatchNorm"].as_u64().unwrap() > 0,
        "--raw shows BatchNorm before folding"
    );
}

#[test]
fn dump_after_prints_ir_and_rejects_unknown_pass() {
    let o = trellis(&[
        "inspect",
        "models/fixtures/errors/tiny.onnx",
        "--dump-after",
        "fold-batchnorm",
    ]);
    let out = String::from_utf8(o.stdout).unwrap();
    assert!(
        out.contains("// IR after fold-batchnorm") && out.contains("= Conv {kernel=3x3"),
        "{out}"
    );
    let o = trellis(&[
        "inspect",
        "models/fixtures/errors/tiny.onnx",
        "--dump-after",
        "no-such-pass",
    ]);
    assert_bad_input(&o, "no such pass");
}

fn read_npy(p: &Path) -> Vec<f32> {
    let t = trellis::npy::read(&std::fs::read(p).unwrap()).unwrap();
    t.as_f32().unwrap().to_vec()
}

#[test]
fn run_matches_onnxruntime_on_retinanet_core() {
    let out = tmp("run_retinanet");
    let o = trellis(&[
        "run",
        "models/fixtures/retinanet_core.onnx",
        "--input",
        "models/fixtures/retinanet_core.input.npy",
        "--out",
        out.to_str().unwrap(),
        "--threads",
        "2",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    for k in 0..2 {
        let got = read_npy(&out.join(format!("{k}.npy")));
        let want = read_npy(&fixture(&format!("retinanet_core.output_{k}.npy")));
        assert_eq!(got.len(), want.len());
        let mag = want.iter().fold(0f32, |m, v| m.max(v.abs()));
        let diff = got
            .iter()
            .zip(&want)
            .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(
            diff <= 1e-4 * mag,
            "output {k}: max diff {diff} vs magnitude {mag}"
        );
    }
    let names: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 2, "only the outputs are written: {names:?}");
}

#[test]
fn named_input_and_input_shape_override() {
    let out = tmp("run_named");
    let o = trellis(&[
        "run",
        "models/fixtures/errors/dynamic_dim.onnx",
        "--input",
        "x=models/fixtures/errors/tiny.input.npy",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        o.status.success(),
        "the .npy shape resolves the dynamic dim: {}",
        stderr(&o)
    );
    let o = trellis(&[
        "inspect",
        "models/fixtures/errors/dynamic_dim.onnx",
        "--input-shape",
        "x=1x3x16x8",
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["outputs"][0]["shape"], serde_json::json!([1, 4, 16, 8]));
}

#[test]
fn error_paths_exit_2_with_a_clear_message() {
    let e = "models/fixtures/errors";
    assert_bad_input(
        &trellis(&["inspect", "no/such/model.onnx"]),
        "cannot read no/such/model.onnx",
    );
    assert_bad_input(
        &trellis(&["inspect", "Cargo.toml"]),
        "not a valid ONNX model: this is a text file",
    );
    // the files users pass as a model by mistake are named for what they are
    let png = "models/data/tomato/calib/s0000_y420_x0980.png";
    assert_bad_input(
        &trellis(&["inspect", png]),
        "this is a PNG image, not an ONNX model",
    );
    let jpeg = tmp("sniff").join("photo.jpg");
    std::fs::create_dir_all(jpeg.parent().unwrap()).unwrap();
    std::fs::write(
        &jpeg,
        [
            0xFF, 0xD8, 0xFF, 0xE0, 0x00, 0x10, b'J', b'F', b'I', b'F', 0,
        ],
    )
    .unwrap();
    assert_bad_input(
        &trellis(&[
            "compile",
            jpeg.to_str().unwrap(),
            "--board",
            "coral-usb",
            "--out",
            "/nonexistent/x",
        ]),
        "this is a JPEG image, not an ONNX model",
    );
    let o = trellis(&["inspect", &format!("{e}/unsupported_op.onnx")]);
    assert_bad_input(
        &o,
        "node \"lrn0\" uses op \"LRN\" (domain \"\", opset 13), which Trellis does not support",
    );
    assert!(
        stderr(&o).contains("Supported ops of the default domain: Abs, Add"),
        "lists what is supported"
    );
    assert_bad_input(
        &trellis(&["inspect", &format!("{e}/custom_domain.onnx")]),
        "domain \"com.example\", opset 1",
    );
    assert_bad_input(
        &trellis(&["inspect", &format!("{e}/dynamic_dim.onnx")]),
        "input \"x\" has an unresolved dimension 2 (height)",
    );
    assert_bad_input(
        &trellis(&[
            "inspect",
            &format!("{e}/dynamic_dim.onnx"),
            "--input-shape",
            "x=1x3xhx8",
        ]),
        "positive integers",
    );
    assert_bad_input(
        &trellis(&[
            "inspect",
            &format!("{e}/dynamic_dim.onnx"),
            "--input-shape",
            "nope=1x3x8x8",
        ]),
        "input \"nope\": --input-shape names an input the model does not have (inputs: x)",
    );
    assert_bad_input(
        &trellis(&[
            "inspect",
            &format!("{e}/tiny.onnx"),
            "--input-shape",
            "x=1x3x8",
        ]),
        "rank 4",
    );
    assert_bad_input(
        &trellis(&["inspect", &format!("{e}/external_abs.onnx")]),
        "absolute paths are not allowed",
    );
    assert_bad_input(
        &trellis(&["inspect", &format!("{e}/external_dotdot.onnx")]),
        "'..'",
    );
    assert!(
        trellis(&["inspect", &format!("{e}/external_ok.onnx")])
            .status
            .success()
    );
}

#[test]
fn absurd_attributes_and_shapes_exit_2() {
    let cases = [
        ("absurd_zero_stride", "strides [0, 1] contains 0"),
        ("absurd_zero_group", "group 0 is invalid"),
        (
            "absurd_kernel_too_big",
            "window of 9 does not fit an axis of 8",
        ),
        ("absurd_resize_scale", "absurdly large"),
        ("absurd_expand", "absurdly large"),
        (
            "absurd_input_dim",
            "input \"x\": shape [1, 3, 1073741824, 1073741824] is absurdly large",
        ),
        ("absurd_reshape", "dimension -5 is invalid"),
        (
            "absurd_pad",
            "Pad: output shape [1, 3, 1099511627784, 8] is absurdly large",
        ),
    ];
    for (name, needle) in cases {
        assert_bad_input(
            &trellis(&["inspect", &format!("models/fixtures/errors/{name}.onnx")]),
            needle,
        );
    }
}

/// Small files that need much memory are refused with the figure they need, before the
/// memory is taken, at every stage that would take it: the file's own bytes, declared
/// initialiser sizes (the data file does not even exist), constants folded at import, and
/// a run's activations. Without the budget the same run gets past the check (and fails on
/// the missing data file instead).
#[test]
fn memory_budget_refuses_before_allocating() {
    let e = "models/fixtures/errors";
    let run = |budget: &str, model: &str, input: &str| {
        trellis(&[
            "--max-memory",
            budget,
            "run",
            &format!("{e}/{model}.onnx"),
            "--input",
            &format!("{e}/{input}.input.npy"),
            "--out",
            tmp(&format!("budget-{}", model.trim_start_matches("../")))
                .to_str()
                .unwrap(),
        ])
    };
    assert_bad_input(
        &run("2M", "../mobilenet_v2_050", "../mobilenet_v2_050"),
        "needs about 5.3 MiB, more than the memory budget of 2.0 MiB (--max-memory)",
    );
    assert_bad_input(
        &run("128M", "budget_initialiser", "budget_run"),
        "its initialiser declares 1.0 GiB, more than the memory budget of 128.0 MiB",
    );
    assert_bad_input(
        &trellis(&[
            "--max-memory",
            "none",
            "inspect",
            &format!("{e}/budget_initialiser.onnx"),
        ]),
        "budget_missing.bin",
    );
    for model in ["budget_fold", "budget_expand"] {
        assert_bad_input(
            &run("128M", model, "budget_fold"),
            "a constant of shape [8192, 8192] needs 256.0 MiB, more than the memory budget of 128.0 MiB",
        );
    }
    assert_bad_input(
        &run("128M", "budget_run", "budget_run"),
        "cannot run the model: the run needs about 3.0 GiB (0 B of constants, 2.0 GiB of activations at the peak, 1.0 GiB of kernel scratch), more than the memory budget of 128.0 MiB",
    );
    assert_bad_input(
        &trellis(&["--max-memory", "lots", "boards"]),
        "\"lots\" is not a size",
    );
}

#[test]
fn external_data_symlink_leaving_the_directory_is_refused() {
    let dir = tmp("symlink");
    let model_dir = dir.join("model");
    std::fs::create_dir_all(&model_dir).unwrap();
    std::fs::copy(
        fixture("errors/external_link.onnx"),
        model_dir.join("m.onnx"),
    )
    .unwrap();
    std::fs::copy(fixture("errors/external_ok.bin"), dir.join("outside.bin")).unwrap();
    std::os::unix::fs::symlink(dir.join("outside.bin"), model_dir.join("link.bin")).unwrap();
    let o = trellis(&["inspect", model_dir.join("m.onnx").to_str().unwrap()]);
    assert_bad_input(&o, "outside the model's directory");
    // A symlink that stays inside is fine.
    std::fs::remove_file(model_dir.join("link.bin")).unwrap();
    std::fs::copy(
        fixture("errors/external_ok.bin"),
        model_dir.join("real.bin"),
    )
    .unwrap();
    std::os::unix::fs::symlink(model_dir.join("real.bin"), model_dir.join("link.bin")).unwrap();
    assert!(
        trellis(&["inspect", model_dir.join("m.onnx").to_str().unwrap()])
            .status
            .success()
    );
}

#[test]
fn run_errors_leave_no_output() {
    let e = "models/fixtures/errors";
    let out = tmp("run_errors");
    let o_arg = out.join("o");
    let o = o_arg.to_str().unwrap();
    let cases: Vec<(Vec<String>, &str)> = vec![
        (
            vec![
                format!("{e}/tiny.onnx"),
                "--input".into(),
                format!("{e}/wrong_shape.npy"),
            ],
            "input \"x\" must be f32[1,3,8,8] but the .npy holds f32[1,3,9,9]",
        ),
        (
            vec![
                format!("{e}/tiny.onnx"),
                "--input".into(),
                "y=whatever.npy".into(),
            ],
            "the model has no input \"y\" (inputs: x)",
        ),
        (
            vec![
                format!("{e}/tiny.onnx"),
                "--input".into(),
                "missing.npy".into(),
            ],
            "cannot read missing.npy",
        ),
        (
            vec![
                format!("{e}/tiny.onnx"),
                "--input".into(),
                format!("{e}/tiny.onnx"),
            ],
            "not a valid .npy file",
        ),
        (
            vec![
                format!("{e}/unsupported_op.onnx"),
                "--input".into(),
                format!("{e}/tiny.input.npy"),
            ],
            "LRN",
        ),
    ];
    for (args, needle) in cases {
        let mut all: Vec<&str> = vec!["run"];
        all.extend(args.iter().map(|s| s.as_str()));
        all.extend(["--out", o]);
        assert_bad_input(&trellis(&all), needle);
        assert!(
            !o_arg.exists() || std::fs::read_dir(&o_arg).unwrap().next().is_none(),
            "no partial output for {args:?}"
        );
    }
}

/// A deterministic generator for the fuzz corpus.
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> u64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        self.0 >> 33
    }
}

#[test]
fn truncated_and_bit_flipped_models_never_crash() {
    let dir = tmp("fuzz");
    let mut rng = Lcg(0x007e_1115);
    let corpora = [("errors/tiny.onnx", 60, 120), ("tiny_resnet.onnx", 15, 40)];
    for (cases, (name, truncations, flips)) in corpora.into_iter().enumerate() {
        let bytes = std::fs::read(fixture(name)).unwrap();
        let mut corpus: Vec<Vec<u8>> = Vec::new();
        for k in 0..truncations {
            corpus.push(bytes[..bytes.len() * k / truncations].to_vec());
        }
        for _ in 0..flips {
            let mut b = bytes.clone();
            // Flip bits in the first 4 KiB (structure: headers, shapes, attributes) or anywhere.
            let span = if rng.next().is_multiple_of(2) {
                b.len().min(4096)
            } else {
                b.len()
            };
            let pos = (rng.next() as usize) % span;
            b[pos] ^= 1 << (rng.next() % 8);
            corpus.push(b);
        }
        for (i, b) in corpus.iter().enumerate() {
            let p = dir.join(format!("case{cases}_{i}.onnx"));
            std::fs::write(&p, b).unwrap();
            let ps = p.to_str().unwrap();
            let o = trellis(&["inspect", ps]);
            let code = o.status.code();
            assert!(
                code == Some(0) || code == Some(2),
                "{name} case {i}: exit {code:?}: {}",
                stderr(&o)
            );
            assert!(!stderr(&o).contains("panicked"), "{}", stderr(&o));
            if name == "errors/tiny.onnx" && code == Some(0) {
                let out = dir.join(format!("out{i}"));
                let o = trellis(&[
                    "run",
                    ps,
                    "--input",
                    "models/fixtures/errors/tiny.input.npy",
                    "--out",
                    out.to_str().unwrap(),
                ]);
                let code = o.status.code();
                assert!(
                    code == Some(0) || code == Some(2),
                    "{name} run case {i}: exit {code:?}: {}",
                    stderr(&o)
                );
            }
        }
    }
}

#[test]
fn help_explains_commands() {
    let o = trellis(&["--help"]);
    let h = String::from_utf8(o.stdout).unwrap();
    for c in ["inspect", "run", "ops", "Exit status"] {
        assert!(h.contains(c), "{h}");
    }
    let o = trellis(&["run", "--help"]);
    let h = String::from_utf8(o.stdout).unwrap();
    assert!(
        h.contains("--input-shape") && h.contains("--threads"),
        "{h}"
    );
}

/// `trellis run` on the small Conv → Relu model, writing into `out`, with extra flags.
fn run_tiny(out: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "run",
        "models/fixtures/errors/tiny.onnx",
        "--input",
        "models/fixtures/errors/tiny.input.npy",
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    trellis(&args)
}

#[test]
fn run_json_and_profile() {
    let out = tmp("run_profile");
    let o = run_tiny(&out, &["--json", "--threads", "1"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["outputs"][0]["shape"], serde_json::json!([1, 4, 8, 8]));
    assert_eq!(v["outputs"][0]["name"], "y");
    assert_eq!(v["threads"], 1);
    assert!(v.get("profile").is_none(), "no profile unless asked");

    let o = run_tiny(&out, &["--profile"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = String::from_utf8(o.stdout).unwrap();
    for needle in [
        "profile:",
        "  Conv ",
        "  Relu ",
        "conv0 (Conv)",
        "relu0 (Relu)",
        "GMAC/s",
    ] {
        assert!(text.contains(needle), "{needle:?} missing in {text}");
    }
    let o = run_tiny(&out, &["--profile", "--json"]);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let ops: Vec<&str> = v["profile"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["op"].as_str().unwrap())
        .collect();
    assert_eq!(ops, ["Conv", "Relu"]);
}

// ---- localize and simulate ----

/// An edit of a good JSON file, and the text its error must contain.
type Edit = Box<dyn Fn(&mut serde_json::Value)>;

/// Writes each edited copy of `good` and checks `trellis COMMAND FILE ARGS…` refuses it
/// (exit 2) with a message naming the field.
fn assert_each_edit_is_refused(
    good: &serde_json::Value,
    dir: &Path,
    cases: Vec<(&str, Edit, &str)>,
    command: &str,
    args: &[&str],
) {
    for (name, edit, needle) in cases {
        let mut v = good.clone();
        edit(&mut v);
        let path = dir.join(format!("{name}.json"));
        std::fs::write(&path, serde_json::to_string(&v).unwrap()).unwrap();
        let mut all = vec![command, path.to_str().unwrap()];
        all.extend_from_slice(args);
        assert_bad_input(&trellis(&all), needle);
    }
}

const OBS: &str = "models/worlds/six_spheres_obs.json";

#[test]
fn localize_json_is_the_documented_contract() {
    let o = trellis(&["localize", OBS, "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let top: Vec<&String> = v.as_object().unwrap().keys().collect();
    assert_eq!(top, ["elapsed_ms", "objects", "rejected", "stages_ms"]);
    let elapsed = v["elapsed_ms"].as_f64().unwrap();
    let stages = v["stages_ms"].as_object().unwrap();
    let names: Vec<&String> = stages.keys().collect();
    assert_eq!(
        names,
        [
            "centres",
            "clustering",
            "cover",
            "filter",
            "hypotheses",
            "parse",
            "verify"
        ]
    );
    let sum: f64 = stages.values().map(|x| x.as_f64().unwrap()).sum();
    assert!(sum > 0.0 && sum <= elapsed + 1e-6, "{sum} vs {elapsed}");
    assert!(v["rejected"].as_array().is_some());
    let objects = v["objects"].as_array().unwrap();
    assert_eq!(objects.len(), 6);
    for obj in objects {
        let keys: Vec<&String> = obj.as_object().unwrap().keys().collect();
        assert_eq!(keys, ["confidence", "position", "radius"]);
        assert_eq!(obj["position"].as_array().unwrap().len(), 3);
        let c = obj["confidence"].as_f64().unwrap();
        assert!(c > 0.0 && c <= 1.0);
        // the scene's fruits are 2.5 and 5 cm in radius
        let r = obj["radius"].as_f64().unwrap();
        assert!((r - 0.025).abs() < 0.002 || (r - 0.05).abs() < 0.002, "{r}");
    }
    // deterministic: the same positions again, whatever the method
    let again = trellis(&["localize", OBS, "--json"]);
    let w: serde_json::Value = serde_json::from_slice(&again.stdout).unwrap();
    assert_eq!(v["objects"], w["objects"]);
    for method in ["ekf", "ensemble"] {
        let o = trellis(&[
            "localize", OBS, "--json", "--method", method, "--kernel", "square",
        ]);
        assert!(o.status.success(), "{method}: {}", stderr(&o));
    }
    let text = trellis(&["localize", OBS]);
    assert!(String::from_utf8_lossy(&text.stdout).contains("6 object(s) from 3 view(s)"));
}

#[test]
fn bad_observation_files_name_the_field() {
    let dir = tmp("bad_obs");
    let good: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root().join(OBS)).unwrap()).unwrap();
    let cases: Vec<(&str, Edit, &str)> = vec![
        (
            "no_camera",
            Box::new(|v| {
                v.as_object_mut().unwrap().remove("camera");
            }),
            "missing field `camera`",
        ),
        (
            "zero_quat",
            Box::new(|v| v["views"][1]["orientation"] = serde_json::json!([0, 0, 0, 0])),
            "views[1].orientation",
        ),
        (
            "inverted_box",
            Box::new(|v| {
                v["views"][0]["detections"][2]["bbox"] = serde_json::json!([10, 10, 5, 20])
            }),
            "views[0].detections[2].bbox",
        ),
        (
            "unknown_field",
            Box::new(|v| v["views"][0]["pose"] = serde_json::json!(1)),
            "views[0].pose: unknown field `pose`",
        ),
        (
            "short_position",
            Box::new(|v| v["views"][2]["position"] = serde_json::json!([1, 2])),
            "views[2].position",
        ),
        (
            "both_intrinsics",
            Box::new(|v| v["camera"]["hfov_deg"] = serde_json::json!(60)),
            "camera",
        ),
        (
            "fine_grid",
            Box::new(|v| {
                v["grid"] =
                    serde_json::json!({"min": [0, 0, 0], "max": [10, 10, 10], "resolution": 0.0001})
            }),
            "grid.resolution",
        ),
        (
            "inverted_grid",
            Box::new(|v| {
                v["grid"] =
                    serde_json::json!({"min": [0, 0, 0], "max": [1, -1, 1], "resolution": 0.01})
            }),
            "grid.max",
        ),
        (
            "zero_objects",
            Box::new(|v| v["objects"] = serde_json::json!(0)),
            "objects",
        ),
        (
            "no_views",
            Box::new(|v| v["views"] = serde_json::json!([])),
            "views",
        ),
        (
            "wrong_type",
            Box::new(|v| v["camera"]["width"] = serde_json::json!("wide")),
            "camera.width",
        ),
    ];
    assert_each_edit_is_refused(&good, &dir, cases, "localize", &[]);
    let path = dir.join("garbage.json");
    std::fs::write(&path, b"{\"camera\": [1, 2").unwrap();
    assert_bad_input(&trellis(&["localize", path.to_str().unwrap()]), "EOF");
    assert_bad_input(&trellis(&["localize", "no/such/file.json"]), "cannot read");
    assert_bad_input(
        &trellis(&["localize", OBS, "--resolution", "0"]),
        "--resolution",
    );
}

#[test]
fn simulate_reports_metrics_sweeps_and_plots() {
    let o = trellis(&[
        "simulate",
        "models/worlds/six_spheres.json",
        "--runs",
        "1",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let h = &v["histogram"];
    for key in ["mae", "mse", "rmse", "mape", "euclidean"] {
        assert!(h[key].as_f64().is_some(), "{key} in {v}");
    }
    assert!(h["euclidean"].as_f64().unwrap() < 0.01);
    assert_eq!(h["lost"], 0);

    let dir = tmp("simulate");
    let svg = dir.join("sweep.svg");
    let o = trellis(&[
        "simulate",
        "models/worlds/bve_single.json",
        "--method",
        "ekf",
        "--runs",
        "2",
        "--experiment",
        "E2.1",
        "--experiment",
        "E2.6",
        "--sweep-initial-error",
        "0:0.02:0.01",
        "--plot",
        svg.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(
        v["sweep"].as_array().unwrap().len(),
        6,
        "two experiments × three levels"
    );
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(
        text.starts_with("<svg") && text.contains("E2.6"),
        "{}",
        &text[..100.min(text.len())]
    );

    let obs = dir.join("obs.json");
    let o = trellis(&[
        "simulate",
        "models/worlds/six_spheres_noisy.json",
        "--runs",
        "1",
        "--emit-observation",
        obs.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        trellis(&["localize", obs.to_str().unwrap()])
            .status
            .success()
    );

    assert_bad_input(
        &trellis(&[
            "simulate",
            "models/worlds/bve_single.json",
            "--method",
            "ekf",
            "--sweep-initial-error",
            "1:0:0.1",
        ]),
        "START:END:STEP",
    );
    assert_bad_input(
        &trellis(&[
            "simulate",
            "models/worlds/bve_single.json",
            "--method",
            "ekf",
            "--experiment",
            "E3.1",
        ]),
        "bve.experiment",
    );
    assert_bad_input(
        &trellis(&["simulate", "models/worlds/bve_single.json"]),
        "fixed views",
    );
    assert_bad_input(
        &trellis(&[
            "simulate",
            "models/worlds/six_spheres.json",
            "--method",
            "ekf",
        ]),
        "bve",
    );
}

#[test]
fn bad_world_files_name_the_field() {
    let dir = tmp("bad_world");
    let good: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(root().join("models/worlds/six_spheres_ensemble.json")).unwrap(),
    )
    .unwrap();
    let cases: Vec<(&str, Edit, &str)> = vec![
        (
            "radius",
            Box::new(|v| v["fruits"][3]["radius"] = serde_json::json!(-1)),
            "fruits[3].radius",
        ),
        (
            "no_fruits",
            Box::new(|v| v["fruits"] = serde_json::json!([])),
            "fruits",
        ),
        (
            "both_poses",
            Box::new(|v| v["views"][0]["orientation"] = serde_json::json!([0, 0, 0, 1])),
            "views[0]",
        ),
        (
            "look_at_self",
            Box::new(|v| v["views"][1]["look_at"] = v["views"][1]["position"].clone()),
            "views[1].look_at",
        ),
        (
            "drop",
            Box::new(|v| v["noise"]["drop"] = serde_json::json!(1.5)),
            "noise.drop",
        ),
        (
            "kernel",
            Box::new(|v| v["filter"]["kernel"] = serde_json::json!("box")),
            "filter.kernel",
        ),
        (
            "experiment",
            Box::new(|v| v["bve"]["experiment"] = serde_json::json!("E2.11")),
            "bve.experiment",
        ),
        (
            "iterations",
            Box::new(|v| v["bve"]["iterations"] = serde_json::json!(0)),
            "bve.iterations",
        ),
        (
            "sigma",
            Box::new(|v| v["bve"]["camera_sigma"] = serde_json::json!([0.05, 0, 0.01])),
            "bve.camera_sigma",
        ),
        (
            "resolution",
            Box::new(|v| v["filter"]["resolution"] = serde_json::json!(0.0001)),
            "grid.resolution",
        ),
    ];
    assert_each_edit_is_refused(&good, &dir, cases, "simulate", &["--runs", "1"]);
    assert_bad_input(
        &trellis(&["simulate", "models/worlds/six_spheres.json", "--runs", "0"]),
        "--runs",
    );
}

// ---- metrics ----

#[test]
fn metrics_json_and_errors() {
    let dir = tmp("metrics");
    let (ann, det) = (dir.join("ann"), dir.join("det"));
    std::fs::create_dir_all(&ann).unwrap();
    std::fs::create_dir_all(&det).unwrap();
    let voc = |objs: &[(&str, [i32; 4], u8)]| {
        let mut s = String::from("<annotation><filename>x.png</filename>");
        for (n, b, d) in objs {
            s += &format!(
                "<object><name>{n}</name><difficult>{d}</difficult><bndbox><xmin>{}</xmin><ymin>{}</ymin><xmax>{}</xmax><ymax>{}</ymax></bndbox></object>",
                b[0], b[1], b[2], b[3]
            );
        }
        s + "</annotation>"
    };
    std::fs::write(
        ann.join("a.xml"),
        voc(&[
            ("Red", [0, 0, 10, 10], 0),
            ("Red", [20, 20, 30, 30], 0),
            ("Green", [50, 50, 60, 60], 1),
        ]),
    )
    .unwrap();
    std::fs::write(ann.join("b.xml"), voc(&[("Red", [0, 0, 10, 10], 0)])).unwrap();
    std::fs::write(
        det.join("a.txt"),
        "Red 0.9 0 0 10 10\nRed 0.8 1 1 10 10\nGreen 0.7 50 50 60 60\nRed 0.6 70 70 80 80\n",
    )
    .unwrap();
    std::fs::write(det.join("b.txt"), "Red 0.5 0 0 10 11\n").unwrap();
    let o = trellis(&[
        "metrics",
        "--detections",
        det.to_str().unwrap(),
        "--annotations",
        ann.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let keys: Vec<&String> = v.as_object().unwrap().keys().collect();
    assert_eq!(keys, ["classes", "f1", "mAP", "precision", "recall"]);
    let red = &v["classes"]["Red"];
    let ck: Vec<&String> = red.as_object().unwrap().keys().collect();
    assert_eq!(ck, ["ap", "fn", "fp", "precision", "recall", "tp"]);
    // Red: TP, FP (duplicate), FP, TP over 3 positives → AP = 1/3 + 1/3·1/2 = 0.5
    assert_eq!(
        (red["tp"].as_u64(), red["fp"].as_u64(), red["fn"].as_u64()),
        (Some(2), Some(2), Some(1))
    );
    assert!((red["ap"].as_f64().unwrap() - 0.5).abs() < 1e-12);
    // Green's only box is difficult: its detection counts neither way, and it has no AP
    assert_eq!(
        (
            v["classes"]["Green"]["tp"].as_u64(),
            v["classes"]["Green"]["fp"].as_u64()
        ),
        (Some(0), Some(0))
    );
    assert!((v["mAP"].as_f64().unwrap() - 0.5).abs() < 1e-12);
    assert!((v["precision"].as_f64().unwrap() - 0.5).abs() < 1e-12);

    std::fs::write(det.join("b.txt"), "Red 0.5 0 0 10\n").unwrap();
    assert_bad_input(
        &trellis(&[
            "metrics",
            "--detections",
            det.to_str().unwrap(),
            "--annotations",
            ann.to_str().unwrap(),
        ]),
        "b.txt:1",
    );
    std::fs::write(det.join("b.txt"), "Red high 0 0 10 10\n").unwrap();
    assert_bad_input(
        &trellis(&[
            "metrics",
            "--detections",
            det.to_str().unwrap(),
            "--annotations",
            ann.to_str().unwrap(),
        ]),
        "score \"high\"",
    );
    std::fs::write(det.join("b.txt"), "").unwrap();
    std::fs::write(det.join("c.txt"), "Red 0.5 0 0 10 10\n").unwrap();
    assert_bad_input(
        &trellis(&[
            "metrics",
            "--detections",
            det.to_str().unwrap(),
            "--annotations",
            ann.to_str().unwrap(),
        ]),
        "no annotation c.xml",
    );
    std::fs::remove_file(det.join("c.txt")).unwrap();
    std::fs::write(
        ann.join("b.xml"),
        "<annotation><object><name>Red</name></object>",
    )
    .unwrap();
    assert_bad_input(
        &trellis(&[
            "metrics",
            "--detections",
            det.to_str().unwrap(),
            "--annotations",
            ann.to_str().unwrap(),
        ]),
        "b.xml",
    );
}

/// `completions` prints a script that knows every command and option; `man` writes a
/// page per command, rendered from the same definitions as `--help`.
#[test]
fn completions_and_manual_pages_come_from_the_definitions() {
    for shell in ["bash", "zsh", "fish"] {
        let o = trellis(&["completions", shell]);
        assert!(o.status.success(), "{shell}: {}", stderr(&o));
        let script = String::from_utf8_lossy(&o.stdout);
        for word in ["deploy", "print-config", "tune-threshold", "ripeness"] {
            assert!(script.contains(word), "{shell} completion lacks {word}");
        }
    }
    let dir = tmp("man");
    let o = trellis(&["man", "--out", dir.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let page = std::fs::read_to_string(dir.join("trellis-deploy.1")).unwrap();
    assert!(
        page.starts_with(".ie") || page.contains(".TH trellis-deploy"),
        "{page}"
    );
    assert!(page.contains("print\\-config"), "{page}");
    for cmd in ["inspect", "compile", "quantize", "eval", "completions"] {
        assert!(dir.join(format!("trellis-{cmd}.1")).is_file(), "{cmd}");
    }
    let top = trellis(&["man"]);
    assert!(String::from_utf8_lossy(&top.stdout).contains(".TH trellis 1"));
    assert_bad_input(&trellis(&["completions", "tcsh"]), "tcsh");
}

/// `-v` logs the steps on stderr, `RUST_LOG` picks the level per crate, `-q` silences
/// everything but errors; stdout carries the same result in each case.
#[test]
fn verbosity_flags_and_rust_log_control_stderr() {
    let model = fixture("tiny_resnet.onnx");
    let calib = fixture("tiny_resnet.input.npy");
    let dir = tmp("verbosity");
    let run = |flags: &[&str], env: Option<&str>| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_trellis"));
        c.args(flags)
            .args([
                "quantize",
                model.to_str().unwrap(),
                "--scheme",
                "tflite",
                "--calib",
                calib.to_str().unwrap(),
                "--test-samples",
                "1",
                "--out",
                dir.join("q").to_str().unwrap(),
                "--json",
            ])
            .current_dir(root())
            .env_remove("RUST_LOG");
        if let Some(e) = env {
            c.env("RUST_LOG", e);
        }
        let o = c.output().unwrap();
        assert!(o.status.success(), "{}", stderr(&o));
        o
    };
    let quiet = run(&["-q"], None);
    assert_eq!(stderr(&quiet), "");
    let normal = run(&[], None);
    assert_eq!(stderr(&normal), "", "warnings only, and there are none");
    let verbose = run(&["-v"], None);
    assert!(
        stderr(&verbose).contains("info: calibrated on 1 samples"),
        "{}",
        stderr(&verbose)
    );
    assert!(
        stderr(&verbose).contains("info: imported"),
        "{}",
        stderr(&verbose)
    );
    let debug = run(&[], Some("trellis_pipeline=debug"));
    assert!(
        stderr(&debug).contains("info: calibrated"),
        "{}",
        stderr(&debug)
    );
    assert!(
        stderr(&debug).contains("debug [trellis_pipeline::model]: canonicalised by fold-constants"),
        "{}",
        stderr(&debug)
    );
    // the report is the same whatever is logged (but for the calibration time)
    let report = |o: &Output| {
        let mut v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        v["calibration"]["seconds"] = serde_json::Value::Null;
        v
    };
    assert_eq!(report(&quiet), report(&verbose));
    assert_eq!(report(&quiet), report(&debug));
}

/// `trellis bench`: the JSON statistics follow from the latencies it lists (median, nearest
/// rank p90, throughput at the median), the profile covers every node `inspect` counts,
/// random inputs are the card's preprocessing of random pixels (`(p/255 − 0.5)/0.5` on
/// the 8-bit grid, the RG2C card's formula), given inputs are used as given, and misuse
/// exits 2 naming the fix. Nothing here asserts on time.
#[test]
fn bench_statistics_profile_inputs_and_errors() {
    let model = fixture("mobilenet_v2_050.onnx");
    let input = fixture("mobilenet_v2_050.input.npy");
    let dir = tmp("bench");
    let saved = dir.join("given");
    let o = trellis(&[
        "bench",
        model.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--threads",
        "1",
        "--runs",
        "5",
        "--warmup",
        "1",
        "--save-inputs",
        saved.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let doc: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let mut ms: Vec<f64> = doc["latencies_ms"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(ms.len(), 5);
    assert_eq!(doc["runs"], 5);
    assert_eq!(doc["threads"], 1);
    assert_eq!(doc["numerics"], "fp32");
    assert_eq!(doc["random_inputs"], serde_json::json!([]));
    ms.sort_by(f64::total_cmp);
    let f = |k: &str| doc[k].as_f64().unwrap();
    assert_eq!(f("min_ms"), ms[0]);
    assert_eq!(f("median_ms"), ms[2]);
    assert_eq!(f("p90_ms"), ms[4]); // nearest rank: ceil(0.9 · 5) = 5
    assert_eq!(f("max_ms"), ms[4]);
    assert!((f("throughput_per_s") - 1e3 / ms[2]).abs() < 1e-9);
    if cfg!(target_os = "linux") {
        assert!(doc["peak_rss_bytes"].as_u64().unwrap() > 1 << 20);
    }
    assert!(
        read_npy(&saved.join("0.npy")) == read_npy(&input),
        "the given input is what ran"
    );

    // random inputs through the card's preprocessing, and a profile of every node
    let cnv = root().join("models/rg2c_cnv");
    let random = dir.join("random");
    let o = trellis(&[
        "bench",
        cnv.to_str().unwrap(),
        "--runs",
        "2",
        "--warmup",
        "0",
        "--profile",
        "--save-inputs",
        random.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let doc: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(doc["random_inputs"], serde_json::json!(["images"]));
    let inspect = trellis(&[
        "inspect",
        cnv.join("model.onnx").to_str().unwrap(),
        "--json",
    ]);
    let summary: serde_json::Value = serde_json::from_slice(&inspect.stdout).unwrap();
    let profile = doc["profile"].as_array().unwrap();
    assert_eq!(
        profile.len() as u64,
        summary["total"]["nodes"].as_u64().unwrap(),
        "one profile entry per node"
    );
    assert!(profile.iter().all(|p| p["ms"].as_f64().unwrap() >= 0.0));
    let x = read_npy(&random.join("0.npy"));
    assert_eq!(x.len(), 3 * 32 * 32);
    let mut levels = std::collections::BTreeSet::new();
    for &v in &x {
        let p = (f64::from(v) + 1.0) * 255.0 / 2.0;
        assert!(
            (p - p.round()).abs() < 1e-3 && (0.0..=255.0).contains(&p),
            "{v}"
        );
        levels.insert(p.round() as i64);
    }
    assert!(levels.len() > 200, "random pixels, not a constant image");

    // a quantised folder runs in its scheme's integer execution, profiled node by node;
    // the board's numerics must be the folder's
    let q = dir.join("q");
    let o = trellis(&[
        "-q",
        "quantize",
        cnv.to_str().unwrap(),
        "--scheme",
        "tflite",
        "--calib",
        "models/data/rg2c/calib",
        "--max-samples",
        "4",
        "--out",
        q.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let qs = q.to_str().unwrap();
    let o = trellis(&[
        "bench",
        qs,
        "--board",
        "cpu-tflite",
        "--runs",
        "1",
        "--warmup",
        "0",
        "--profile",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let doc: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(doc["numerics"], "tflite");
    assert_eq!(
        doc["profile"].as_array().unwrap().len() as u64,
        summary["total"]["nodes"].as_u64().unwrap()
    );
    assert_bad_input(
        &trellis(&["bench", qs, "--precision", "dpu"]),
        "quantised for tflite",
    );
    assert_bad_input(&trellis(&["bench", qs, "--qdq", "--profile"]), "--qdq");

    // a compile bundle runs in its board's numerics: a TensorRT fp16 bundle's FP32 model in
    // float16 storage; a .tflite bundle has no model the interpreter reads, and the refusal
    // names the quantised folder to time instead
    let fp16 = dir.join("fp16_bundle");
    let o = trellis(&[
        "-q",
        "compile",
        cnv.to_str().unwrap(),
        "--board",
        "jetson-nano-4gb",
        "--precision",
        "fp16",
        "--out",
        fp16.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = trellis(&[
        "bench",
        fp16.to_str().unwrap(),
        "--runs",
        "1",
        "--warmup",
        "0",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let doc: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(doc["numerics"], "tensorrt fp16 (float16 storage)");
    let tflite = dir.join("tflite_bundle");
    let o = trellis(&[
        "-q",
        "compile",
        cnv.to_str().unwrap(),
        "--board",
        "cpu-tflite",
        "--calib",
        "models/data/rg2c/calib",
        "--max-samples",
        "4",
        "--out",
        tflite.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_bad_input(
        &trellis(&["bench", tflite.to_str().unwrap()]),
        "--scheme tflite",
    );
    assert_bad_input(
        &trellis(&["bench", fp16.to_str().unwrap(), "--precision", "fp32"]),
        "compile bundle",
    );

    // misuse: exit 2, the fix named
    let m = model.to_str().unwrap();
    assert_bad_input(&trellis(&["bench", m, "--runs", "0"]), "--runs");
    assert_bad_input(
        &trellis(&["bench", m, "--board", "cpu-tflite"]),
        "trellis quantize",
    );
    assert_bad_input(
        &trellis(&["bench", m, "--precision", "fp16", "--profile"]),
        "--profile",
    );
    assert_bad_input(&trellis(&["bench", m, "--qdq"]), "--qdq");
}
