//! Shared helpers for the Trellis test suite: locating the Python environment and its
//! reference data, reading `.npy` and ONNX `TensorProto` files, comparing tensors.

use std::path::{Path, PathBuf};
use std::process::Command;
use trellis_ir::Tensor;

pub mod nets;
pub mod perf;

/// The repository root.
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ has a parent")
        .to_path_buf()
}

/// The Python interpreter of the project's virtual environment (`.venv`, made by `.ci/run`),
/// or `$TRELLIS_PYTHON`.
pub fn python() -> PathBuf {
    if let Ok(p) = std::env::var("TRELLIS_PYTHON") {
        return PathBuf::from(p);
    }
    let venv = repo_root().join(".venv/bin/python");
    assert!(
        venv.exists(),
        "the Python environment is missing: run .ci/run (or `python3 -m venv .venv && .venv/bin/pip install -r requirements.txt`), or set TRELLIS_PYTHON"
    );
    venv
}

/// Runs a Python snippet in the project's environment and returns its stdout.
pub fn python_eval(code: &str) -> String {
    let out = Command::new(python())
        .arg("-c")
        .arg(code)
        .output()
        .expect("python runs");
    assert!(
        out.status.success(),
        "python failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout)
        .expect("utf-8")
        .trim()
        .to_string()
}

/// Runs `tests/python/qonnx_cases.py` (the qonnx-executed conformance cases) with `args`
/// and returns its stdout, failing the test with its stderr if it fails.
pub fn qonnx_cases(args: &[&str]) -> String {
    let out = Command::new(python())
        .arg(repo_root().join("tests/python/qonnx_cases.py"))
        .args(args)
        .output()
        .expect("python runs");
    assert!(
        out.status.success(),
        "qonnx_cases.py {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).trim().to_string()
}

/// The ONNX backend test data shipped in the `onnx` wheel.
pub fn onnx_backend_data() -> PathBuf {
    if let Ok(p) = std::env::var("ONNX_BACKEND_DATA") {
        return PathBuf::from(p);
    }
    let dir = python_eval(
        "import onnx, os; print(os.path.join(os.path.dirname(onnx.__file__), 'backend', 'test', 'data'))",
    );
    PathBuf::from(dir)
}

/// Reads a `.npy` file.
pub fn read_npy(path: &Path) -> Tensor {
    let bytes =
        std::fs::read(path).unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    trellis::npy::read(&bytes).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Reads a serialised ONNX `TensorProto` (`input_0.pb` in the backend test data).
pub fn read_tensor_pb(path: &Path) -> Result<Tensor, String> {
    use prost::Message;
    let bytes = std::fs::read(path).map_err(|e| e.to_string())?;
    let t = trellis_onnx::pb::TensorProto::decode(bytes.as_slice()).map_err(|e| e.to_string())?;
    trellis_onnx::tensor::tensor_from_proto(&t, None).map_err(|e| e.to_string())
}

/// Whether two tensors are the same bits: shape, type and every element's bit pattern (so
/// `-0.0` differs from `0.0` and a NaN equals only the same NaN).
pub fn same_bits(a: &Tensor, b: &Tensor) -> bool {
    use trellis_ir::TensorData;
    a.shape == b.shape
        && a.dtype == b.dtype
        && match (&a.data, &b.data) {
            (TensorData::F32(x), TensorData::F32(y)) => {
                x.len() == y.len() && x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits())
            }
            _ => a == b,
        }
}

/// Largest absolute difference and the largest magnitude of `want`.
pub fn max_abs_diff(got: &Tensor, want: &Tensor) -> (f64, f64) {
    let (g, w) = (got.to_f64_vec(), want.to_f64_vec());
    assert_eq!(g.len(), w.len(), "element counts differ");
    let diff = g
        .iter()
        .zip(&w)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    let mag = w.iter().map(|v| v.abs()).fold(0.0, f64::max);
    (diff, mag)
}

/// Checks `got` against `want` elementwise: `|g − w| ≤ atol + rtol·|w|`. Returns a message
/// naming the worst element when they disagree.
pub fn allclose(got: &Tensor, want: &Tensor, rtol: f64, atol: f64) -> Result<(), String> {
    if got.shape != want.shape {
        return Err(format!(
            "shape {:?} != expected {:?}",
            got.shape, want.shape
        ));
    }
    let (g, w) = (got.to_f64_vec(), want.to_f64_vec());
    let mut worst: Option<(usize, f64)> = None;
    for (i, (a, b)) in g.iter().zip(&w).enumerate() {
        let excess = (a - b).abs() - (atol + rtol * b.abs());
        let nan_mismatch = a.is_nan() != b.is_nan();
        if (excess > 0.0 || nan_mismatch) && worst.is_none_or(|(_, e)| excess > e) {
            worst = Some((i, if nan_mismatch { f64::INFINITY } else { excess }));
        }
    }
    match worst {
        None => Ok(()),
        Some((i, _)) => Err(format!("element {i}: got {} expected {}", g[i], w[i])),
    }
}
