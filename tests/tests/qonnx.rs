//! QONNX against qonnx's own executor (qonnx 1.0.0, `execute_onnx`).
//!
//! `tests/python/qonnx_cases.py make` builds every QONNX node form Trellis imports — `Quant`
//! in each rounding mode, signedness, narrow range and width (1, 2, 4, 8 bits), per-channel
//! scales and zero points, `BipolarQuant`, `Trunc` v1 and v2, `MultiThreshold` in every
//! layout with per-channel and global thresholds — and a small Brevitas-style network, with
//! inputs on rounding ties, and records qonnx's outputs. Trellis imports each file and its
//! interpreter must give the same bits on the quantiser and threshold cases (both compute
//! in f32 in the same order) and, on the network, whose convolutions onnxruntime sums in
//! another order, the same quantised values wherever no float sum lands within rounding
//! distance of a tie. Each imported graph is then written back as QONNX by Trellis'
//! exporter and executed by qonnx again: the outputs must not change. Quantisers of weights
//! stay nodes after import (streamlining needs their integers and scales). Malformed and
//! unsupported QONNX nodes are refused with an error naming what is wrong.

use std::path::{Path, PathBuf};
use trellis_frontend::{ImportOptions, load_file};
use trellis_ir::Op;
use trellis_onnx::export::{ExportOptions, export};
use trellis_tests::{qonnx_cases, read_npy, same_bits};

fn cases(dir: &Path) -> Vec<String> {
    let list = std::fs::read_to_string(dir.join("cases.json")).unwrap();
    serde_json::from_str(&list).unwrap()
}

/// Elements of `got` that differ from `want` (by value: −0 equals 0).
fn mismatches(got: &trellis_ir::Tensor, want: &trellis_ir::Tensor) -> Vec<(usize, f32, f32)> {
    assert_eq!(got.shape, want.shape);
    let (g, w) = (got.as_f32().unwrap(), want.as_f32().unwrap());
    g.iter()
        .zip(w)
        .enumerate()
        .filter(|(_, (a, b))| a != b && !(a.is_nan() && b.is_nan()))
        .map(|(i, (a, b))| (i, *a, *b))
        .collect()
}

#[test]
fn trellis_and_qonnx_execute_every_qonnx_form_alike_before_and_after_export() {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("qonnx_cases");
    let _ = std::fs::remove_dir_all(&dir);
    let made: usize = qonnx_cases(&["make", dir.to_str().unwrap()])
        .parse()
        .unwrap();
    let names = cases(&dir);
    assert_eq!(made, names.len());
    assert!(names.len() > 150, "cases missing: {}", names.len());
    let mut kinds = std::collections::BTreeSet::new();
    let mut failures = Vec::new();
    for name in &names {
        let g = load_file(&dir.join(format!("{name}.onnx")), &ImportOptions::default())
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        for n in g.topo_order().unwrap() {
            kinds.insert(g.node(n).op.kind());
        }
        let x = read_npy(&dir.join(format!("{name}.in.npy")));
        let want = read_npy(&dir.join(format!("{name}.out.npy")));
        let got = trellis_interp::run(&g, &[x]).unwrap_or_else(|e| panic!("{name}: {e}"));
        let network = name.starts_with("network");
        if network {
            // a quantiser of constants is not folded at import: streamlining reads its
            // weights as integers and a scale
            let weight_quants = g
                .topo_order()
                .unwrap()
                .into_iter()
                .filter(|&n| {
                    let node = g.node(n);
                    matches!(node.op, Op::Quant(_) | Op::BipolarQuant)
                        && g.const_of(node.inputs[0]).is_some()
                })
                .count();
            assert_eq!(weight_quants, 3, "{name}: the three weight quantisers");
            // onnxruntime's convolutions sum in their own order: quantised outputs must
            // still agree on all but a vanishing share of elements
            let bad = mismatches(&got[0], &want);
            if !bad.is_empty() {
                failures.push(format!("{name}: {} elements differ: {bad:?}", bad.len()));
            }
        } else if !same_bits(&got[0], &want) {
            let bad = mismatches(&got[0], &want);
            failures.push(format!(
                "{name}: {} elements differ (first {:?})",
                bad.len(),
                bad.first()
            ));
        }
        let bytes = export(
            &g,
            &ExportOptions {
                opset: 13,
                finn_datatypes: true,
                ..Default::default()
            },
        )
        .unwrap_or_else(|e| panic!("{name}: export: {e}"));
        std::fs::write(dir.join(format!("{name}.trellis.onnx")), bytes).unwrap();
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    for k in [
        "Quant",
        "BipolarQuant",
        "Trunc",
        "MultiThreshold",
        "Im2Col",
        "MaxPoolNHWC",
        "XnorPopcountMatMul",
        "TopK",
        "Conv",
        "MatMul",
    ] {
        assert!(kinds.contains(k), "no case imports a {k}");
    }
    let ran: usize = qonnx_cases(&["run", dir.to_str().unwrap()])
        .parse()
        .unwrap();
    assert_eq!(ran, names.len());
    for name in &names {
        let before = read_npy(&dir.join(format!("{name}.out.npy")));
        let after = read_npy(&dir.join(format!("{name}.trellis.out.npy")));
        assert!(
            same_bits(&before, &after),
            "{name}: qonnx gives other outputs on Trellis' export: {:?}",
            mismatches(&after, &before).first()
        );
    }
    let refused: std::collections::BTreeMap<String, String> =
        serde_json::from_str(&std::fs::read_to_string(dir.join("refused.json")).unwrap()).unwrap();
    assert!(refused.len() >= 10);
    for (name, phrase) in &refused {
        match load_file(&dir.join(format!("{name}.onnx")), &ImportOptions::default()) {
            Ok(_) => panic!("{name}: imported, but must be refused ({phrase})"),
            Err(e) => assert!(e.to_string().contains(phrase.as_str()), "{name}: {e}"),
        }
    }
}
