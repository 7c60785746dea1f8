//! The ONNX exporter against onnxruntime: every single-op case in
//! `models/fixtures/ops` is imported, written back at opsets 13 and 17, checked by
//! `onnx.checker` (full check) and run by onnxruntime, whose outputs must equal the
//! outputs onnxruntime gave on the original model (stored with the case). The exporter is
//! thus checked against an independent implementation on every op form the importer
//! reads; cases with no form at an opset must be refused by name, and only those listed.

use std::collections::BTreeMap;
use std::process::Command;
use trellis_frontend::{ImportOptions, load_file};
use trellis_onnx::export::{ExportOptions, export};
use trellis_tests::{python, repo_root};

/// Cases the exporter refuses (matched by a part of the case name), with the reason's
/// key words: half-pixel-symmetric resizing exists only from opset 18.
const REFUSED: &[(&str, &str)] = &[(
    "half_pixel_symmetric",
    "half_pixel_symmetric exists from opset 18",
)];

#[test]
fn every_op_case_round_trips_through_onnxruntime() {
    let cases_dir = repo_root().join("models/fixtures/ops");
    let out = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("onnx_export");
    let _ = std::fs::remove_dir_all(&out);
    std::fs::create_dir_all(&out).unwrap();
    let mut cases: Vec<String> = std::fs::read_dir(&cases_dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    cases.sort();
    assert!(cases.len() > 100, "op cases missing");
    let mut list = String::new();
    let mut refused: Vec<(String, i64, String)> = Vec::new();
    let mut written = 0;
    let mut not_imported = 0;
    for c in &cases {
        // Cases the importer refuses (its own tests cover them) have nothing to export.
        let Ok(g) = load_file(
            &cases_dir.join(c).join("model.onnx"),
            &ImportOptions::default(),
        ) else {
            not_imported += 1;
            continue;
        };
        for opset in [13, 17] {
            let o = ExportOptions {
                opset,
                ..Default::default()
            };
            match export(&g, &o) {
                Ok(bytes) => {
                    let p = out.join(format!("{c}_opset{opset}.onnx"));
                    std::fs::write(&p, bytes).unwrap();
                    list += &format!("{} {}\n", p.display(), cases_dir.join(c).display());
                    written += 1;
                }
                Err(e) => refused.push((c.clone(), opset, e.to_string())),
            }
        }
    }
    for (c, opset, e) in &refused {
        eprintln!("refused: {c} at opset {opset}: {e}");
        assert!(
            REFUSED
                .iter()
                .any(|(part, why)| c.contains(part) && e.contains(why)),
            "{c} at opset {opset} was refused: {e}"
        );
    }
    let lp = out.join("list.txt");
    std::fs::write(&lp, list).unwrap();
    let o = Command::new(python())
        .arg(repo_root().join("tests/python/onnx_roundtrip.py"))
        .arg(&lp)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut failures = Vec::new();
    let mut worst: BTreeMap<String, f64> = BTreeMap::new();
    let mut seen = 0;
    for line in String::from_utf8_lossy(&o.stdout).lines() {
        let r: serde_json::Value = serde_json::from_str(line).unwrap();
        seen += 1;
        let case = r["case"].as_str().unwrap().to_string();
        if let Some(e) = r["error"].as_str() {
            failures.push(format!("{case}: {e}"));
            continue;
        }
        for out in r["outputs"].as_array().unwrap() {
            let (d, peak) = (
                out["max_abs"].as_f64().unwrap(),
                out["peak"].as_f64().unwrap(),
            );
            // The same onnxruntime kernels on the same op: equal up to the order of a
            // float reduction the exporter may have regrouped (a constant folded).
            let bound = 1e-6 * peak.max(1.0);
            let w = worst.entry(case.clone()).or_default();
            *w = w.max(d / peak.max(1.0));
            if d > bound {
                failures.push(format!("{case}: differs by {d:e} (peak {peak:e})"));
            }
        }
    }
    assert_eq!(seen, written, "the checker skipped cases");
    assert!(
        failures.is_empty(),
        "{} failures:\n{}",
        failures.len(),
        failures.join("\n")
    );
    let max = worst.values().cloned().fold(0.0, f64::max);
    eprintln!("{not_imported} cases are refused by the importer");
    eprintln!(
        "{written} exported op cases agree with onnxruntime on the originals (largest relative difference {max:e})"
    );
}
