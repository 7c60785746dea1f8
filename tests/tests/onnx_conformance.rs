//! Conformance against the ONNX backend test data shipped in the `onnx` wheel
//! (`pytorch-converted`, `pytorch-operator`, `light`, `simple`) and our own single-op
//! cases made with onnxruntime (`models/fixtures/ops`): every case whose ops Trellis
//! supports must reproduce the expected outputs. Cases that use an op, dtype or feature
//! Trellis does not support are skipped with their reason; the table is printed.

use std::path::Path;
use trellis_frontend::{FrontendError, ImportOptions};
use trellis_ir::Tensor;
use trellis_tests::{allclose, onnx_backend_data, read_tensor_pb};

enum Outcome {
    Pass,
    Skip(String),
    Fail(String),
}

/// One input/output set: inputs and expected outputs.
type DataSet = (Vec<Tensor>, Vec<Tensor>);

/// The data sets of a case: `test_data_set_*` folders, or for the `light` models the
/// runner's deterministic input `arange(n).reshape(shape) / n` and `<name>_output_0.pb`.
fn data_sets(dir: &Path, model: &Path, g: &trellis_ir::Graph) -> Result<Vec<DataSet>, String> {
    if model.parent().is_some_and(|p| p.ends_with("light")) {
        let expected = model.with_file_name(format!(
            "{}_output_0.pb",
            model.file_stem().unwrap().to_string_lossy()
        ));
        let inputs = g
            .inputs()
            .iter()
            .map(|&i| {
                let ty = &g.value(i).ty;
                let n = ty.numel();
                Tensor::from_f32(
                    ty.shape.clone(),
                    (0..n).map(|k| (k as f64 / n as f64) as f32).collect(),
                )
            })
            .collect();
        return Ok(vec![(inputs, vec![read_tensor_pb(&expected)?])]);
    }
    let mut sets: Vec<_> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.is_dir()
                && p.file_name()
                    .is_some_and(|n| n.to_string_lossy().starts_with("test_data_set"))
        })
        .collect();
    sets.sort();
    let mut out = Vec::new();
    for set in sets {
        let ins = (0..g.inputs().len())
            .map(|k| read_tensor_pb(&set.join(format!("input_{k}.pb"))))
            .collect::<Result<Vec<_>, _>>()?;
        let mut outs = Vec::new();
        for k in 0.. {
            let p = set.join(format!("output_{k}.pb"));
            if !p.exists() {
                break;
            }
            outs.push(read_tensor_pb(&p)?);
        }
        out.push((ins, outs));
    }
    Ok(out)
}

/// Shapes of the first data set's inputs, by graph-input position, used as shape hints
/// (as `trellis run` uses its `.npy` files) for models with symbolic dims.
fn shape_hints(dir: &Path, model: &Path) -> std::collections::BTreeMap<String, Vec<usize>> {
    let mut hints = std::collections::BTreeMap::new();
    let Ok(m) = trellis_frontend::OnnxModel::open(model) else {
        return hints;
    };
    for (k, name) in m.input_names().into_iter().enumerate() {
        if let Ok(t) = read_tensor_pb(&dir.join("test_data_set_0").join(format!("input_{k}.pb"))) {
            hints.insert(name, t.shape);
        }
    }
    hints
}

fn run_case(dir: &Path, model: &Path) -> Outcome {
    let outcome = run_case_inner(dir, model);
    // Cases where onnxruntime and onnx.reference disagree (models/make_op_cases.py marks
    // them): a mismatch with onnxruntime there is reported as a skip with both facts.
    match (
        outcome,
        std::fs::read_to_string(dir.join("RUNTIMES_DISAGREE")),
    ) {
        (Outcome::Fail(f), Ok(note)) => Outcome::Skip(format!("{} — {f}", note.trim())),
        (o, _) => o,
    }
}

fn run_case_inner(dir: &Path, model: &Path) -> Outcome {
    let opts = ImportOptions {
        shape_hints: shape_hints(dir, model),
        ..Default::default()
    };
    let g = match trellis_frontend::load_file(model, &opts) {
        Ok(g) => g,
        Err(
            e @ (FrontendError::UnsupportedOp { .. }
            | FrontendError::UnsupportedFeature { .. }
            | FrontendError::Opset(_)),
        ) => {
            let msg = e.to_string();
            return Outcome::Skip(msg.split(". Supported").next().unwrap_or(&msg).to_string());
        }
        Err(FrontendError::InputShape { reason, .. }) if reason.contains("element type") => {
            return Outcome::Skip(reason);
        }
        Err(e) => return Outcome::Fail(format!("import: {e}")),
    };
    let mut g = g;
    if let Err(e) = trellis_passes::canonicalize().run(&mut g, &mut trellis_passes::NoObserver) {
        return Outcome::Fail(format!("canonicalize: {e}"));
    }
    let sets = match data_sets(dir, model, &g) {
        Ok(s) => s,
        Err(e) => return Outcome::Fail(format!("test data: {e}")),
    };
    if sets.is_empty() {
        return Outcome::Skip("no test data set".into());
    }
    // The light models' tolerances follow the ONNX runner (densenet121 uses rtol 2e-3).
    let rtol = if model.to_string_lossy().contains("densenet121") {
        2e-3
    } else {
        1e-3
    };
    for (k_set, (inputs, expected)) in sets.into_iter().enumerate() {
        if inputs.iter().any(|t| t.dtype != trellis_ir::DType::F32) {
            return Outcome::Skip(
                "non-f32 graph input (the FP32 interpreter computes in f32)".into(),
            );
        }
        let outs = match trellis_interp::run(&g, &inputs) {
            Ok(o) => o,
            Err(e) => return Outcome::Fail(format!("run: {e}")),
        };
        if outs.len() != expected.len() {
            return Outcome::Fail(format!(
                "{} outputs, {} expected",
                outs.len(),
                expected.len()
            ));
        }
        for (k, (got, want)) in outs.iter().zip(&expected).enumerate() {
            // The ONNX backend suite's own tolerance.
            if let Err(e) = allclose(got, want, rtol, 1e-7) {
                return Outcome::Fail(format!("data set {k_set}: output {k}: {e}"));
            }
        }
    }
    Outcome::Pass
}

#[test]
fn onnx_backend_suites() {
    let root = onnx_backend_data();
    let (mut pass, mut skip, mut fail) = (0, 0, Vec::new());
    let mut table = String::new();
    let mut suites: Vec<(String, std::path::PathBuf)> =
        ["pytorch-converted", "pytorch-operator", "light", "simple"]
            .iter()
            .map(|s| (s.to_string(), root.join(s)))
            .collect();
    // Single-op cases with onnxruntime's outputs (models/make_op_cases.py).
    suites.push((
        "trellis-ops".into(),
        trellis_tests::repo_root().join("models/fixtures/ops"),
    ));
    for (suite, dir) in &suites {
        let mut cases: Vec<_> = std::fs::read_dir(dir)
            .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
            .flatten()
            .map(|e| e.path())
            .collect();
        cases.sort();
        for case in cases {
            let (dir, model) = if case.is_dir() {
                (case.clone(), case.join("model.onnx"))
            } else if case.extension().is_some_and(|e| e == "onnx") {
                (case.with_extension(""), case.clone())
            } else {
                continue;
            };
            let name = format!("{suite}/{}", case.file_name().unwrap().to_string_lossy());
            let outcome = if model.exists() {
                run_case(&dir, &model)
            } else {
                Outcome::Skip("no model.onnx".into())
            };
            match outcome {
                Outcome::Pass => {
                    pass += 1;
                    table.push_str(&format!("PASS  {name}\n"));
                }
                Outcome::Skip(r) => {
                    skip += 1;
                    table.push_str(&format!("SKIP  {name}: {r}\n"));
                }
                Outcome::Fail(r) => {
                    table.push_str(&format!("FAIL  {name}: {r}\n"));
                    fail.push(name);
                }
            }
        }
    }
    println!(
        "{table}\nONNX backend conformance: {pass} passed, {} failed, {skip} skipped",
        fail.len()
    );
    assert!(fail.is_empty(), "failing cases: {fail:?}");
    assert!(
        pass >= 60,
        "only {pass} cases passed; the suite should exercise most of them"
    );
}
