//! The determinism matrix: every artefact of every target with a backend, every
//! `report.json`, the quantised folder of every scheme, `metrics.json` and the deploy
//! comparison, written at 1, 2 and 4 worker threads and five times at each — and every
//! file of every run byte for byte the first run's.
//!
//! The model is the RG2C CNV classifier (32×32 input, calibrated on four images): small
//! enough for 15 runs per cell, large enough that its convolutions split across threads.

use std::collections::BTreeMap;
use std::path::Path;

mod common;
use common::{ok, trellis};

/// Every file under `dir` (recursively), by path relative to it, with its bytes.
fn tree(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap_or_else(|e| panic!("{}: {e}", d.display())) {
            let p = e.expect("a folder entry").path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p
                    .strip_prefix(dir)
                    .expect("inside")
                    .to_string_lossy()
                    .into_owned();
                out.insert(rel, std::fs::read(&p).expect("read a file"));
            }
        }
    }
    out
}

const MODEL: &str = "models/rg2c_cnv";
const CALIB: &str = "models/data/rg2c/calib";
const THREADS: [&str; 3] = ["1", "2", "4"];
const RUNS: usize = 5;

/// Runs `args` (with `--threads T --out DIR` appended) 5 times at each thread count and
/// asserts every output folder is the first one, file for file; returns the file names.
fn matrix(cell: &str, args: &[&str]) -> Vec<String> {
    let mut first: Option<BTreeMap<String, Vec<u8>>> = None;
    for threads in THREADS {
        for run in 0..RUNS {
            let out = common::scratch("determinism", &format!("{cell}-{threads}-{run}"));
            let _ = std::fs::remove_dir_all(&out);
            let mut a: Vec<&str> = args.to_vec();
            let o = out.to_str().expect("utf-8 path").to_string();
            a.extend(["--threads", threads, "--out", &o]);
            ok(&trellis(&a));
            let files = tree(&out);
            match &first {
                None => first = Some(files),
                Some(f) => {
                    assert_eq!(
                        f.keys().collect::<Vec<_>>(),
                        files.keys().collect::<Vec<_>>(),
                        "{cell}: the files written at {threads} threads (run {run}) differ"
                    );
                    for (name, bytes) in f {
                        assert!(
                            &files[name] == bytes,
                            "{cell}: {name} at {threads} threads (run {run}) differs from the first run's"
                        );
                    }
                }
            }
            std::fs::remove_dir_all(&out).expect("remove a run's folder");
        }
    }
    first.expect("ran").into_keys().collect()
}

#[test]
fn every_target_writes_the_same_bytes_at_any_thread_count() {
    let base = ["--calib", CALIB, "--max-samples", "4"];
    let compile = |board: &str, extra: &[&str]| -> Vec<String> {
        let mut a = vec!["-q", "compile", MODEL, "--board", board];
        a.extend(base);
        a.extend(extra);
        matrix(&format!("compile-{board}"), &a)
    };
    let tflite = compile("cpu-tflite", &[]);
    assert!(tflite.contains(&"model.tflite".to_string()), "{tflite:?}");
    let edgetpu = compile("coral-devboard", &[]);
    assert!(
        edgetpu.contains(&"edgetpu_report.txt".to_string()),
        "{edgetpu:?}"
    );
    // TensorRT 8 (implicit int8: the calibration cache) and 10/11 (explicit Q/DQ)
    let jetson = compile("jetson-nano-4gb", &["--precision", "int8"]);
    assert!(
        jetson.contains(&"calibration.cache".to_string()),
        "{jetson:?}"
    );
    let h100 = compile("h100", &[]);
    assert!(h100.contains(&"model_qdq.onnx".to_string()), "{h100:?}");
    // the DPU: the xmodel (protobuf with maps) and the partition and performance reports
    let zcu104 = compile("zcu104", &[]);
    assert!(
        zcu104.contains(&"model_int.xmodel".to_string()),
        "{zcu104:?}"
    );
    for scheme in ["tflite", "edgetpu", "tensorrt", "dpu", "nbit"] {
        let mut a = vec![
            "-q", "quantize", MODEL, "--scheme", scheme, "--format", "qdq",
        ];
        a.extend(base);
        a.extend(["--test-samples", "2"]);
        let files = matrix(&format!("quantize-{scheme}"), &a);
        assert!(files.contains(&"report.json".to_string()), "{files:?}");
        assert!(files.contains(&"quantized.json".to_string()), "{files:?}");
    }
    let mut a = vec!["-q", "eval", MODEL, "--images", "models/data/rg2c/test32"];
    a.extend(["--precision", "tflite"]);
    a.extend(base);
    let files = matrix("eval", &a);
    assert!(files.contains(&"metrics.json".to_string()), "{files:?}");
    let mut a = vec![
        "-q",
        "deploy",
        MODEL,
        "--boards",
        "cpu-tflite,h100,jetson-tx2",
    ];
    a.extend(base);
    let files = matrix("deploy", &a);
    assert!(files.contains(&"summary.json".to_string()), "{files:?}");
    assert!(
        files.contains(&"h100/model_qdq.onnx".to_string()),
        "{files:?}"
    );
}
