//! Helpers the CLI test binaries share: the binary, its working folder, scratch folders,
//! the project's Python, the checks every error path makes, the models every suite runs
//! and the calibrating command they all use.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
pub use trellis_interp::isa::{self, Isa};

/// The repository root (the binary runs there).
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Runs `trellis` with `args` from the repository root.
pub fn trellis(args: &[&str]) -> Output {
    trellis_cmd(args).output().expect("the binary runs")
}

fn trellis_cmd(args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_trellis"));
    c.args(args).current_dir(root());
    c
}

/// Runs `trellis` with its interpreter capped at instruction-set level `level`
/// (`TRELLIS_ISA`).
pub fn trellis_at(level: Isa, args: &[&str]) -> Output {
    trellis_cmd(args)
        .env(isa::ENV, level.name())
        .output()
        .expect("the binary runs")
}

/// The instruction-set levels below this CPU's best: a command run at each must write the
/// bytes it writes at the best.
pub fn lower_levels() -> Vec<Isa> {
    isa::available()
        .into_iter()
        .filter(|&l| l < isa::detected())
        .collect()
}

/// An empty scratch folder `group/name` under the target's temporary folder.
pub fn scratch(group: &str, name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join(group)
        .join(name);
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// The command's stdout, after asserting it succeeded.
pub fn ok(o: &Output) -> String {
    assert!(
        o.status.success(),
        "exit {:?}: {}",
        o.status.code(),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// A JSON file.
pub fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// Asserts that every file in `files` has the same bytes in folders `a` and `b` (two runs
/// of one command, e.g. at different thread counts).
pub fn assert_same_files<S: AsRef<str>>(a: &Path, b: &Path, files: &[S]) {
    for f in files {
        let f = f.as_ref();
        let (x, y) = (
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
        );
        assert!(x == y, "{f} differs between runs");
    }
}

/// Asserts exit 2 with an `error:` line containing `needle`, and no panic.
pub fn assert_bad_input(o: &Output, needle: &str) {
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "expected exit 2, stderr: {e}");
    assert!(e.starts_with("error: "), "{e}");
    assert!(e.contains(needle), "expected {needle:?} in: {e}");
    assert!(!e.contains("panicked"), "{e}");
}

/// The project's Python (`.venv`, made by `.ci/run`), or `$TRELLIS_PYTHON`.
pub fn python() -> PathBuf {
    std::env::var_os("TRELLIS_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| root().join(".venv/bin/python"))
}

/// A path as the `&str` an argument list takes.
pub fn s(p: &Path) -> &str {
    p.to_str().expect("test paths are UTF-8")
}

/// One model of models/: the model argument, its calibration data, a test input, and the
/// prefix of onnxruntime's stored outputs on that input (`{stored}{j}.npy`).
pub struct Case {
    /// A model folder or an `.onnx` file.
    pub model: String,
    /// Calibration images, or the fixture's input batch.
    pub calib: String,
    /// A test input `.npy`.
    pub input: String,
    /// Prefix of the stored output `.npy` files.
    pub stored: String,
}

/// The five zoo models and the four fixtures.
pub fn models() -> Vec<Case> {
    let mut v: Vec<Case> = [
        ("tomato_retinanet", "tomato"),
        ("tomato_ssd_mobilenetv2", "tomato"),
        ("vineyard_yolov4tiny", "vineyard"),
        ("rg2c_cnv", "rg2c"),
        ("rg2c_mobilenetv1", "rg2c"),
    ]
    .iter()
    .map(|(m, d)| Case {
        model: format!("models/{m}"),
        calib: format!("models/data/{d}/calib"),
        input: format!("models/{m}/sample.input.npy"),
        stored: format!("models/{m}/sample.output_"),
    })
    .collect();
    for f in [
        "mobilenet_v2_050",
        "mobilenet_v3_small",
        "tiny_resnet",
        "retinanet_core",
    ] {
        let x = format!("models/fixtures/{f}.input.npy");
        v.push(Case {
            model: format!("models/fixtures/{f}.onnx"),
            calib: x.clone(),
            input: x,
            stored: format!("models/fixtures/{f}.output_"),
        });
    }
    v
}

/// Calibration samples the tests use (the same for `quantize` and `compile`, so both
/// quantise identically).
pub const SAMPLES: &str = "4";

/// A calibrating command (`compile`, `quantize`) on `SAMPLES` samples and one test sample,
/// writing `out`; asserts success.
pub fn calibrated(
    cmd: &str,
    model: &str,
    target: (&str, &str),
    calib: &str,
    out: &Path,
    extra: &[&str],
) {
    calibrated_at(None, cmd, model, target, calib, out, extra)
}

/// [`calibrated`] with the interpreter capped at `level` (none: the environment's).
pub fn calibrated_at(
    level: Option<Isa>,
    cmd: &str,
    model: &str,
    target: (&str, &str),
    calib: &str,
    out: &Path,
    extra: &[&str],
) {
    let mut args = vec![
        cmd,
        model,
        target.0,
        target.1,
        "--calib",
        calib,
        "--max-samples",
        SAMPLES,
        "--test-samples",
        "1",
        "--out",
        s(out),
    ];
    args.extend_from_slice(extra);
    ok(&match level {
        Some(l) => trellis_at(l, &args),
        None => trellis(&args),
    });
}

/// Every file of a folder and its sub-folders (a FINN bundle's `hls/`), by relative path,
/// with its bytes.
pub fn folder(dir: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    let mut out = std::collections::BTreeMap::new();
    for e in std::fs::read_dir(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
        let e = e.unwrap();
        let name = e.file_name().to_string_lossy().into_owned();
        if e.file_type().unwrap().is_dir() {
            for (sub, bytes) in folder(&e.path()) {
                out.insert(format!("{name}/{sub}"), bytes);
            }
        } else {
            out.insert(name, std::fs::read(e.path()).unwrap());
        }
    }
    out
}

/// Runs a Python script of `tests/python/` (in the repository root) with `args`; asserts it
/// succeeded and returns the JSON line it printed.
pub fn python_json<S: AsRef<std::ffi::OsStr>>(script: &str, args: &[S]) -> serde_json::Value {
    let o = Command::new(python())
        .arg(root().join("tests/python").join(script))
        .args(args)
        .current_dir(root())
        .output()
        .expect("python runs");
    assert!(
        o.status.success(),
        "{script} failed: {}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_str(String::from_utf8_lossy(&o.stdout).trim()).unwrap()
}

/// An f32 (or integer) `.npy` as its shape and float values.
pub fn read_npy(path: &Path) -> (Vec<usize>, Vec<f32>) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let t = trellis::npy::read(&bytes).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let v: Vec<f32> = match t.as_f32() {
        Some(x) => x.to_vec(),
        None => t.to_f64_vec().iter().map(|&x| x as f32).collect(),
    };
    (t.shape.clone(), v)
}
