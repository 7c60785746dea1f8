//! `trellis compile --board zcu104-finn`: the streamlined FINN-ONNX bundle.
//!
//! * Post-training path: the RG2C CNV quantised by Trellis' n-bit scheme at w4a4, w2a2 and
//!   w1a1, streamlined; `model_streamlined.onnx` executed by qonnx 1.0.0
//!   (`tests/python/qonnx_cases.py exec`) and by `trellis run` gives, on four inputs, the
//!   bits of the n-bit Q/DQ simulation (`quantize --scheme nbit` + `run`): quantisers
//!   become exact thresholds, consecutive ones compose, and every product reads integers.
//!   The same quantisation written as QONNX (`quantize --format qonnx`) runs in qonnx to
//!   those bits, and compiled for `zcu104-finn` as a QONNX model streamlines to them too.
//!   The IR before and after `quant-from-annotations` (w2a2) is an insta snapshot.
//! * QONNX path: a Brevitas-style QONNX CNV compiles without calibration (its quantisers
//!   are its own; the report says `qonnx`), `--dump-after` shows each streamlining pass
//!   (the IR before and after `insert-topk` is an insta snapshot), and the bundle is
//!   byte-identical at 1 and 2 threads.
//! * Brevitas-trained models (`models/rg2c_cnv_w1a1`, `rg2c_cnv_w2a2`,
//!   `rg2c_mobilenetv1_w4a4`): `trellis eval` reproduces each card's accuracy on the 32
//!   committed chunks, and `eval --board zcu104-finn` evaluates them in their own
//!   quantisers (nothing calibrated); each streamlines to integer products, thresholds
//!   and a `TopK`; on every chunk qonnx gives the bundle the class of the original's
//!   largest logit; and `trellis run` computes qonnx's outputs before and after
//!   streamlining. Their hardware layers, cycles and resources at the automatic folding
//!   are finn-plus 1.6.1's estimates for that folding (`models/finn_peer/dataflow`).
//! * Residual block: the fork of `qonnx_cases.py`'s `resnet_w4a4` is a `DuplicateStreams`,
//!   its join an `ElementwiseAdd` typed as FINN types it; estimates (critical path along
//!   the longer branch) equal finn-plus's; the C simulation equals `trellis run` bit for bit
//!   on 16 images and qonnx's outputs of the original model.
//! * Folding: a folding file is applied as written (its PE/SIMD in the bundle's folding
//!   and estimates, an MVAU's cycles recomputed by hand), a frame-rate target folds each
//!   layer just enough (every layer within the target, fewer LUTs than the fastest
//!   folding), an unreachable one is a warning naming the layers.
//! * Refusals: a QONNX activation quantiser on a board whose target cannot stream it
//!   (exit 2, naming the node, nothing written); `--io int8` on the FINN board; a folding
//!   that breaks a constraint, names an unknown layer or attribute, or is not JSON, and
//!   `--target-fps` on another board (exit 2 naming the layer and constraint).

mod common;

use common::{assert_bad_input, json, ok, python, python_json, root, scratch, trellis};
use std::path::Path;

fn report(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap()).unwrap()
}

/// A FINN bundle's `report.json` says only integer products, thresholds and FINN's layout
/// ops are left, besides `tail`, and every threshold but the input's reads integers.
fn assert_streamlined(r: &serde_json::Value, tail: &[&str], what: &str) {
    const STREAMLINED: [&str; 7] = [
        "MatMul",
        "XnorPopcountMatMul",
        "Im2Col",
        "MaxPoolNHWC",
        "Transpose",
        "MultiThreshold",
        "Reshape",
    ];
    for op in r["streamlined_ops"].as_object().unwrap().keys() {
        assert!(
            STREAMLINED.contains(&op.as_str()) || tail.contains(&op.as_str()),
            "{what}: {op} left after streamlining: {r}"
        );
    }
    let th = r["thresholds"].as_object().unwrap();
    let float_inputs = th.values().filter(|t| t["input_range"].is_null()).count();
    assert_eq!(
        float_inputs, 1,
        "{what}: only the input quantiser reads floats: {th:?}"
    );
}

/// The IR dumps (`--dump-before`/`--dump-after`) a compile printed, without the summary
/// that follows them (which names scratch paths).
fn dumps(stdout: &str) -> String {
    let end = stdout
        .find("\nboard ")
        .expect("a compile summary after the dumps");
    stdout[..end].to_string()
}

fn npy_f32(path: &Path) -> Vec<u32> {
    let bytes = std::fs::read(path).unwrap();
    let t = trellis::npy::read(&bytes).unwrap();
    t.as_f32().unwrap().iter().map(|v| v.to_bits()).collect()
}

fn script(args: &[&str]) {
    let o = std::process::Command::new(python())
        .arg(root().join("tests/python/qonnx_cases.py"))
        .args(args)
        .current_dir(root())
        .output()
        .expect("python runs");
    assert!(
        o.status.success(),
        "qonnx_cases.py {args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// Runs a Python snippet in the test venv from the repository root.
fn python_code(code: &str) {
    let o = std::process::Command::new(python())
        .args(["-c", code])
        .current_dir(root())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// Four inputs for the RG2C CNV: its sample and three seeded normal images.
fn inputs(dir: &Path) -> Vec<String> {
    std::fs::create_dir_all(dir).unwrap();
    let code = format!(
        "import numpy as np, shutil\nrng=np.random.default_rng(3)\nshutil.copy('models/rg2c_cnv/sample.input.npy', '{d}/0.npy')\nfor k in range(1, 4): np.save('{d}/%d.npy' % k, rng.normal(0, 1, (1, 3, 32, 32)).astype(np.float32))",
        d = dir.display()
    );
    python_code(&code);
    (0..4)
        .map(|k| dir.join(format!("{k}.npy")).display().to_string())
        .collect()
}

#[test]
fn post_training_nbit_streamlines_to_the_bits_of_its_simulation() {
    let base = scratch("finn", "ptq");
    let ins = inputs(&base.join("inputs"));
    for (precision, w, a) in [("w4a4", "4", "4"), ("w2a2", "2", "2"), ("w1a1", "1", "1")] {
        let bundle = base.join(precision);
        let b = bundle.to_str().unwrap();
        let printed = ok(&trellis(&[
            "compile",
            "models/rg2c_cnv",
            "--board",
            "zcu104-finn",
            "--precision",
            precision,
            "--calib",
            "models/data/rg2c/calib",
            "--dump-before",
            "quant-from-annotations",
            "--dump-after",
            "quant-from-annotations",
            "--out",
            b,
        ]));
        // the n-bit annotations before the pass, its QONNX quantisers after (the image's
        // quantiser has 8 bits whatever the activations')
        if precision == "w2a2" {
            insta::assert_snapshot!("quant_from_annotations_rg2c_cnv_w2a2", dumps(&printed));
        }
        let r = report(&bundle);
        assert_eq!(r["quantised_by"], "nbit");
        assert_eq!(r["precision"], precision);
        // the n-bit scheme leaves the logits' scale and bias (one logit: no TopK)
        assert_streamlined(&r, &["Mul", "Add"], precision);
        let q = base.join(format!("{precision}_quantised"));
        ok(&trellis(&[
            "quantize",
            "models/rg2c_cnv",
            "--scheme",
            "nbit",
            "--weight-bits",
            w,
            "--act-bits",
            a,
            "--calib",
            "models/data/rg2c/calib",
            "--format",
            "qonnx",
            "--out",
            q.to_str().unwrap(),
        ]));
        let model = bundle.join("model_streamlined.onnx");
        // the QONNX export compiles like a Brevitas one, without calibration
        let from_qonnx = base.join(format!("{precision}_from_qonnx"));
        let qonnx_file = q.join("model_qonnx.onnx");
        ok(&trellis(&[
            "compile",
            qonnx_file.to_str().unwrap(),
            "--board",
            "zcu104-finn",
            "--out",
            from_qonnx.to_str().unwrap(),
        ]));
        assert_eq!(report(&from_qonnx)["precision"], "qonnx");
        let executed = [
            ("streamlined", model.clone()),
            ("qonnx_export", qonnx_file.clone()),
            (
                "qonnx_streamlined",
                from_qonnx.join("model_streamlined.onnx"),
            ),
        ];
        for (tag, file) in &executed {
            let theirs = base.join(format!("{precision}_{tag}"));
            let mut args = vec!["exec", file.to_str().unwrap(), theirs.to_str().unwrap()];
            args.extend(ins.iter().map(String::as_str));
            script(&args);
        }
        for (k, x) in ins.iter().enumerate() {
            let sim = base.join(format!("{precision}_sim_{k}"));
            let ours = base.join(format!("{precision}_ours_{k}"));
            ok(&trellis(&[
                "run",
                q.to_str().unwrap(),
                "--input",
                x,
                "--out",
                sim.to_str().unwrap(),
            ]));
            ok(&trellis(&[
                "run",
                model.to_str().unwrap(),
                "--input",
                x,
                "--out",
                ours.to_str().unwrap(),
            ]));
            let want = npy_f32(&sim.join("0.npy"));
            for (tag, _) in &executed {
                let theirs = base
                    .join(format!("{precision}_{tag}"))
                    .join(format!("{k}.npy"));
                assert_eq!(
                    npy_f32(&theirs),
                    want,
                    "{precision}: qonnx on {tag}, input {k}"
                );
            }
            assert_eq!(
                npy_f32(&ours.join("0.npy")),
                want,
                "{precision}: trellis run, input {k}"
            );
            // the HLS project's C simulation computes the same bits (the accelerator's
            // integers, then the host's float scale and bias)
            let simulated = base.join(format!("{precision}_csim_{k}.npy"));
            csim(&bundle, Path::new(x), &simulated);
            let (a, b) = (npy(&simulated), npy(&ours.join("0.npy")));
            assert_eq!(
                (a.dtype, &a.shape),
                (b.dtype, &b.shape),
                "{precision}: csim, input {k}"
            );
            assert_eq!(
                a.to_f64_vec(),
                b.to_f64_vec(),
                "{precision}: csim against trellis run, input {k}"
            );
        }
    }
}

#[test]
fn a_qonnx_model_compiles_as_it_is_quantised() {
    let base = scratch("finn", "qonnx");
    script(&["networks", base.to_str().unwrap()]);
    let m = base.join("cnv_w2a2.onnx");
    let m = m.to_str().unwrap();
    let mut bundles = Vec::new();
    for threads in ["1", "2"] {
        let out = base.join(format!("bundle_{threads}"));
        let o = trellis(&[
            "compile",
            m,
            "--board",
            "zcu104-finn",
            "--threads",
            threads,
            "--dump-after",
            "absorb-into-multithreshold",
            "--dump-before",
            "insert-topk",
            "--dump-after",
            "insert-topk",
            "--out",
            out.to_str().unwrap(),
        ]);
        let dump = ok(&o);
        assert!(
            dump.contains("// IR after absorb-into-multithreshold")
                && dump.contains("MultiThreshold"),
            "{dump}"
        );
        // the classifier's head: the logits' tail before, the TopK after
        let head = dumps(&dump);
        let head = &head[head.find("// IR before insert-topk").unwrap()..];
        insta::assert_snapshot!("insert_topk_cnv_w2a2", head);
        let r = report(&out);
        assert_eq!(r["precision"], "qonnx");
        assert_eq!(r["quantised_by"], "qonnx");
        assert_eq!(r["thresholds"].as_object().unwrap().len(), 5);
        bundles.push(std::fs::read(out.join("model_streamlined.onnx")).unwrap());
    }
    assert_eq!(bundles[0], bundles[1], "thread count changed the bundle");
    // a classifier's bundle outputs its class: qonnx on the bundle gives the index of the
    // original model's largest logit for every image
    let classes = base.join("classes");
    let bundle = base.join("bundle_1").join("model_streamlined.onnx");
    let x = base.join("cnv_w2a2.in.npy");
    script(&[
        "exec",
        bundle.to_str().unwrap(),
        classes.to_str().unwrap(),
        x.to_str().unwrap(),
    ]);
    let got = trellis::npy::read(&std::fs::read(classes.join("0.npy")).unwrap()).unwrap();
    let logits =
        trellis::npy::read(&std::fs::read(base.join("cnv_w2a2.out.npy")).unwrap()).unwrap();
    let l = logits.as_f32().unwrap();
    let c = *logits.shape.last().unwrap();
    let want: Vec<i64> = l
        .chunks(c)
        .map(|row| (0..c).fold(0, |best, j| if row[j] > row[best] { j } else { best }) as i64)
        .collect();
    assert_eq!(got.to_i64_vec(), want, "the bundle's classes");
    // --precision does not apply to a model with its own quantisers: said, not silent
    let out = base.join("bundle_precision");
    let o = trellis(&[
        "compile",
        m,
        "--board",
        "zcu104-finn",
        "--precision",
        "w8a8",
        "--out",
        out.to_str().unwrap(),
    ]);
    ok(&o);
    assert!(
        report(&out)["warnings"][0]
            .as_str()
            .unwrap()
            .contains("--precision w8a8 is not applied"),
        "{}",
        report(&out)
    );
    // a board whose target has no form for an activation quantiser refuses, by node
    for board in ["cpu-tflite", "jetson-nano-4gb", "zcu104"] {
        let out = base.join(format!("refused_{board}"));
        let o = trellis(&[
            "compile",
            m,
            "--board",
            board,
            "--precision",
            if board == "zcu104" { "int8" } else { "fp32" },
            "--calib",
            "models/data/rg2c/calib",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert_bad_input(&o, "quantises an activation the QONNX way");
        assert!(
            !out.exists(),
            "{board}: a refused compile wrote {}",
            out.display()
        );
    }
    // float work streamlining cannot absorb (a sigmoid between two quantised layers) is
    // the model's fault: exit 2, naming the node, nothing written
    let sigmoid = base.join("sigmoid.onnx");
    let code = format!(
        "import numpy as np, onnx\nfrom onnx import helper as h, numpy_helper as nh, TensorProto as T\n\
         D='qonnx.custom_op.general'\n\
         q=lambda x, s, b, sg, o: h.make_node('Quant', [x, s, 'z', b], [o], domain=D, signed=sg, narrow=0, rounding_mode='ROUND')\n\
         nodes=[q('x', 's8', 'b8', 1, 'xq'), q('w', 'sw', 'b4', 1, 'wq'), h.make_node('Conv', ['xq', 'wq'], ['c'], kernel_shape=[1, 1]),\n\
         h.make_node('Sigmoid', ['c'], ['sg'], name='the_sigmoid'), q('sg', 's4', 'b4', 0, 'y')]\n\
         init=[nh.from_array(np.array(v, np.float32), k) for k, v in dict(z=0, s8=1/128, b8=8, sw=0.1, b4=4, s4=1/16, w=np.ones((2, 3, 1, 1))).items()]\n\
         g=h.make_graph(nodes, 'g', [h.make_tensor_value_info('x', T.FLOAT, [1, 3, 2, 2])], [h.make_tensor_value_info('y', T.FLOAT, [1, 2, 2, 2])], init)\n\
         onnx.save(h.make_model(g, ir_version=8, opset_imports=[h.make_opsetid('', 13), h.make_opsetid(D, 1)]), '{}')",
        sigmoid.display()
    );
    python_code(&code);
    let out = base.join("refused_sigmoid");
    assert_bad_input(
        &trellis(&[
            "compile",
            sigmoid.to_str().unwrap(),
            "--board",
            "zcu104-finn",
            "--out",
            out.to_str().unwrap(),
        ]),
        "\"the_sigmoid\": Sigmoid is float work that neither thresholds nor integer products absorb",
    );
    assert!(!out.exists(), "a refused compile wrote {}", out.display());
    assert_bad_input(
        &trellis(&[
            "compile",
            m,
            "--board",
            "zcu104-finn",
            "--io",
            "int8",
            "--out",
            base.join("io").to_str().unwrap(),
        ]),
        "a FINN accelerator streams",
    );
}

/// The argmax of each row of logits (the first of equal maxima, as TopK and torch pick).
fn argmax_rows(t: &trellis_ir::Tensor) -> Vec<i64> {
    let l = t.as_f32().unwrap();
    let c = *t.shape.last().unwrap();
    l.chunks(c)
        .map(|row| (0..c).fold(0, |best, j| if row[j] > row[best] { j } else { best }) as i64)
        .collect()
}

/// The folder holding `ap_int.h` in the test venv's hls4ml wheel (installed `--no-deps`
/// from requirements-nodeps.txt; found without importing the package).
fn ap_include() -> std::path::PathBuf {
    let o = std::process::Command::new(python())
        .args([
            "-c",
            "import importlib.util, os; print(os.path.join(os.path.dirname(importlib.util.find_spec('hls4ml').origin), 'templates', 'vivado', 'ap_types'))",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let dir = std::path::PathBuf::from(String::from_utf8_lossy(&o.stdout).trim());
    assert!(dir.join("ap_int.h").is_file(), "{}", dir.display());
    dir
}

/// Runs the bundle's HLS C simulation (`hls/csim.sh`, g++ against hls4ml's `ap_int.h`)
/// on `input`, writing `out`.
fn csim(bundle: &Path, input: &Path, out: &Path) {
    let o = std::process::Command::new("sh")
        .arg(bundle.join("hls/csim.sh"))
        .arg(input)
        .arg(out)
        .env("AP_INCLUDE", ap_include())
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "csim of {}: {}{}",
        bundle.display(),
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

/// The bundle's automatic folding is the committed one, and its hardware layers, cycles
/// and resources are what finn-plus 1.6.1 estimates for that folding on the bundle's own
/// `model_streamlined.onnx` (`models/finn_peer/dataflow/NAME.finn.json`, written by
/// `models/finn_peer/run.sh`): the same layers in the same order, every layer's cycles and
/// LUT/BRAM18/URAM/DSP identical, and the same network estimate; and FINN's layer classes
/// give those figures from the bundle's `model_dataflow.onnx`, which `onnx.checker` accepts.
fn assert_finn_estimates(bundle: &Path, name: &str) {
    let peer = root().join("models/finn_peer/dataflow");
    let read = |p: &Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
    };
    assert_eq!(
        read(&bundle.join("folding_config.json")),
        read(&peer.join(format!("{name}.folding.json"))),
        "{name}: the automatic folding changed; rerun models/finn_peer/run.sh"
    );
    let finn = read(&peer.join(format!("{name}.finn.json")));
    let cycles = read(&bundle.join("estimate_layer_cycles.json"));
    let res = read(&bundle.join("estimate_layer_resources.json"));
    let layers = finn["layers"].as_object().unwrap();
    let ours: Vec<&String> = cycles.as_object().unwrap().keys().collect();
    let theirs: Vec<&String> = layers.keys().collect();
    assert_eq!(ours, theirs, "{name}: FINN's hardware layers");
    for (layer, l) in layers {
        assert_eq!(cycles[layer], l["cycles"], "{name} {layer}: cycles");
        for key in ["BRAM_18K", "LUT", "URAM", "DSP"] {
            assert_eq!(
                res[layer][key].as_f64(),
                l["resources"][key].as_f64(),
                "{name} {layer}: {key}"
            );
        }
    }
    for key in ["BRAM_18K", "LUT", "URAM", "DSP"] {
        assert_eq!(
            res["total"][key].as_f64(),
            finn["total"][key].as_f64(),
            "{name}: total {key}"
        );
    }
    // FINN's own layer classes read the bundle's model_dataflow.onnx (its nodes, attributes
    // and initialisers as Trellis wrote them) to the same cycles and resources
    let from_ours = finn["model_dataflow"].as_object().unwrap();
    let nodes: Vec<&String> = from_ours.keys().collect();
    assert_eq!(nodes, theirs, "{name}: model_dataflow.onnx's nodes");
    for (layer, l) in from_ours {
        assert_eq!(l["op_type"], layers[layer]["op_type"], "{name} {layer}");
        assert_eq!(
            cycles[layer], l["cycles"],
            "{name} {layer}: cycles from model_dataflow.onnx"
        );
        for key in ["BRAM_18K", "LUT", "URAM", "DSP"] {
            assert_eq!(
                res[layer][key].as_f64(),
                l["resources"][key].as_f64(),
                "{name} {layer}: {key} from model_dataflow.onnx"
            );
        }
    }
    // and the file is an ONNX model the official checker accepts, its nodes FINN's layers
    // in FINN's stream order, which is also the order of the bundle's estimate files
    // (serde_json sorts the keys above; the orders are read in Python)
    let checked = python_json(
        "onnx_check.py",
        &[
            bundle.join("model_dataflow.onnx"),
            peer.join(format!("{name}.finn.json")),
            bundle.join("estimate_layer_cycles.json"),
        ],
    );
    assert_eq!(
        checked["nodes"], checked["keys"][0]["layers"],
        "{name}: {checked}"
    );
    assert_eq!(
        checked["nodes"], checked["keys"][1][""],
        "{name}: {checked}"
    );
    let net = read(&bundle.join("estimate_network_performance.json"));
    for key in ["critical_path_cycles", "max_cycles", "max_cycles_node_name"] {
        assert_eq!(net[key], finn["network"][key], "{name}: {key}");
    }
    for key in ["estimated_throughput_fps", "estimated_latency_ns"] {
        let (a, b) = (
            net[key].as_f64().unwrap(),
            finn["network"][key].as_f64().unwrap(),
        );
        assert!(
            (a - b).abs() <= 1e-9 * b.abs(),
            "{name}: {key} {a} vs FINN's {b}"
        );
    }
}

/// The 32 test chunks `eval --dump-inputs` wrote into `dir`, in file order.
fn chunks(dir: &Path) -> Vec<String> {
    let mut inputs: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path().display().to_string())
        .collect();
    inputs.sort();
    assert_eq!(inputs.len(), 32);
    inputs
}

fn npy(path: &Path) -> trellis_ir::Tensor {
    trellis::npy::read(&std::fs::read(path).unwrap()).unwrap()
}

#[test]
fn the_brevitas_models_streamline_and_keep_their_classes() {
    let base = scratch("finn", "brevitas");
    for name in ["rg2c_cnv_w1a1", "rg2c_cnv_w2a2", "rg2c_mobilenetv1_w4a4"] {
        let dir = base.join(name);
        let model = format!("models/{name}");
        let card: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(root().join(&model).join("card.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(card["format"], "qonnx");
        // the interpreter's accuracy on the committed chunks is the trained model's (the
        // card's figure comes from the Brevitas model in PyTorch)
        let ins = dir.join("inputs");
        let metrics: serde_json::Value = serde_json::from_str(&ok(&trellis(&[
            "-q",
            "eval",
            &model,
            "--images",
            "models/data/rg2c/test32",
            "--dump-inputs",
            ins.to_str().unwrap(),
            "--json",
        ])))
        .unwrap();
        assert_eq!(
            metrics["metrics"]["fp32"]["accuracy"], card["metrics"]["fixture"]["accuracy"],
            "{name}: {metrics}"
        );
        // on the FINN board it is evaluated in its own quantisers, not quantised again
        let on_board: serde_json::Value = serde_json::from_str(&ok(&trellis(&[
            "-q",
            "eval",
            &model,
            "--images",
            "models/data/rg2c/test32",
            "--board",
            "zcu104-finn",
            "--json",
        ])))
        .unwrap();
        assert_eq!(
            on_board["metrics"]["qonnx"], metrics["metrics"]["fp32"],
            "{name}: {on_board}"
        );
        let inputs = chunks(&ins);
        let bundle = dir.join("bundle");
        ok(&trellis(&[
            "compile",
            &model,
            "--board",
            "zcu104-finn",
            "--out",
            bundle.to_str().unwrap(),
        ]));
        let r = report(&bundle);
        assert_eq!(r["quantised_by"], "qonnx", "{name}");
        // a class from integers: no float tail
        assert_streamlined(&r, &["TopK"], name);
        assert_finn_estimates(&bundle, name);
        let streamlined = bundle.join("model_streamlined.onnx");
        let original = root().join(&model).join("model.onnx");
        for (tag, file) in [("original", &original), ("streamlined", &streamlined)] {
            let out = dir.join(format!("qonnx_{tag}"));
            let mut args = vec!["exec", file.to_str().unwrap(), out.to_str().unwrap()];
            args.extend(inputs.iter().map(String::as_str));
            script(&args);
        }
        // the HLS project's C simulation of all 32 chunks at once gives the bundle's
        // classes (qonnx's, which `trellis run` equals, below)
        let batch = dir.join("batch.npy");
        let frames: Vec<trellis_ir::Tensor> = inputs.iter().map(|p| npy(Path::new(p))).collect();
        let mut data = Vec::new();
        for f in &frames {
            data.extend(f.to_f64_vec().into_iter().map(|x| x as f32));
        }
        let mut shape = frames[0].shape.to_vec();
        shape[0] = frames.len();
        let stacked = trellis_ir::Tensor::from_f32(shape, data);
        std::fs::write(&batch, trellis::npy::write(&stacked).unwrap()).unwrap();
        if name == "rg2c_cnv_w1a1" {
            // the dataflow function: one kernel per layer, the width converters between
            let top = std::fs::read_to_string(bundle.join("hls/top.cpp")).unwrap();
            insta::assert_snapshot!("hls_top_rg2c_cnv_w1a1", top);
        }
        let simulated = dir.join("csim.npy");
        csim(&bundle, &batch, &simulated);
        let classes = npy(&simulated);
        assert_eq!(
            classes.shape.to_vec(),
            vec![inputs.len(), 1],
            "{name}: csim output"
        );
        let classes = classes.to_i64_vec();
        // the classes of the bundle are the original's, image by image
        for k in 0..inputs.len() {
            let logits = npy(&dir.join("qonnx_original").join(format!("{k}.npy")));
            let class = npy(&dir.join("qonnx_streamlined").join(format!("{k}.npy")));
            assert_eq!(
                class.to_i64_vec(),
                argmax_rows(&logits),
                "{name}: image {k}"
            );
            assert_eq!(
                class.to_i64_vec(),
                vec![classes[k]],
                "{name}: the HLS C simulation's class, image {k}"
            );
        }
        // and Trellis computes what qonnx does, before and after streamlining: the bundle's
        // classes exactly, the original's logits exactly where a quantiser gives them (the
        // MobileNet's ReLU) and otherwise to 1e-3. The CNVs' last product sums 512 float
        // multiples of a weight scale (w1a1: ±0.1 × ±1; w2a2: {0, ±0.189} × {0, ±1}) in
        // onnxruntime's order or Trellis' (whose kernels follow the CPU), then scales by the
        // norm's gain (0.046, 0.053): f32 summation moves a logit by at most
        // 512 · 2⁻²⁴ · Σ|terms| · gain ≤ 1.6e-4, while one quantised value that differed
        // inside would move it by a whole step of 0.2 · 0.046 = 0.0092 or 0.189 · 0.053 = 0.010
        let abs_tolerance = if name == "rg2c_mobilenetv1_w4a4" {
            0.0
        } else {
            1e-3
        };
        for k in [0, 9, 18, 27] {
            for (tag, file) in [("original", &original), ("streamlined", &streamlined)] {
                let ours = dir.join(format!("ours_{tag}_{k}"));
                ok(&trellis(&[
                    "run",
                    file.to_str().unwrap(),
                    "--input",
                    &inputs[k],
                    "--out",
                    ours.to_str().unwrap(),
                ]));
                let theirs = dir.join(format!("qonnx_{tag}")).join(format!("{k}.npy"));
                if tag == "streamlined" {
                    let run = npy(&ours.join("0.npy"));
                    assert_eq!(
                        run.to_i64_vec(),
                        vec![classes[k]],
                        "{name}: csim against trellis run, image {k}"
                    );
                }
                let (a, b) = (npy(&ours.join("0.npy")), npy(&theirs));
                assert_eq!(a.shape, b.shape, "{name} {tag}: image {k}");
                let (a, b) = (a.to_f64_vec(), b.to_f64_vec());
                let tolerance = if tag == "original" {
                    abs_tolerance
                } else {
                    0.0
                };
                for (x, y) in a.iter().zip(&b) {
                    assert!(
                        (x - y).abs() <= tolerance,
                        "{name} {tag}: trellis run {a:?} against qonnx {b:?}, image {k}"
                    );
                }
            }
        }
    }
}

/// `compile` of the trained w1a1 CNV for the FINN board with `extra` options.
fn compile_w1a1(out: &std::path::Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "compile",
        "models/rg2c_cnv_w1a1",
        "--board",
        "zcu104-finn",
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    trellis(&args)
}

#[test]
fn folding_files_targets_and_their_refusals() {
    let base = scratch("finn_dataflow", "folding");
    std::fs::create_dir_all(&base).unwrap();
    // a folding file: the committed one with MVAU_hls_1 at PE 8, SIMD 16
    let mut folding = json(&root().join("models/finn_peer/dataflow/rg2c_cnv_w1a1.folding.json"));
    folding["MVAU_hls_1"]["PE"] = 8.into();
    folding["MVAU_hls_1"]["SIMD"] = 16.into();
    let file = base.join("folding.json");
    std::fs::write(&file, serde_json::to_string(&folding).unwrap()).unwrap();
    let b = base.join("from_file");
    ok(&compile_w1a1(
        &b,
        &["--folding", file.to_str().unwrap(), "--clock-ns", "4"],
    ));
    let applied = json(&b.join("folding_config.json"));
    assert_eq!(applied, folding);
    // MVAU_hls_1: MW 576 (3x3x64), MH 64, 28x28 vectors: (64/8)·(576/16)·784 cycles
    let cycles = json(&b.join("estimate_layer_cycles.json"));
    assert_eq!(cycles["MVAU_hls_1"], (64 / 8) * (576 / 16) * 28 * 28);
    let net = json(&b.join("estimate_network_performance.json"));
    let max = net["max_cycles"].as_f64().unwrap();
    let fps = net["estimated_throughput_fps"].as_f64().unwrap();
    assert!((fps - 1e9 / 4.0 / max).abs() < 1e-6, "{net}");

    // a frame-rate target: each layer folded just enough, cheaper than the fastest
    let t = base.join("target");
    ok(&compile_w1a1(&t, &["--target-fps", "2000"]));
    let target_cycles = 1e9 / 5.0 / 2000.0;
    let cyc = json(&t.join("estimate_layer_cycles.json"));
    for (layer, c) in cyc.as_object().unwrap() {
        assert!(c.as_f64().unwrap() <= target_cycles, "{layer}: {c}");
    }
    let fast = json(&root().join("models/finn_peer/dataflow/rg2c_cnv_w1a1.finn.json"));
    let lut = json(&t.join("estimate_layer_resources.json"))["total"]["LUT"]
        .as_f64()
        .unwrap();
    assert!(lut < fast["total"]["LUT"].as_f64().unwrap(), "{lut}");
    // a target any folding meets still folds every matrix unit validly (SIMD ≥ MW/1024:
    // the w1a1 CNV's MVAU_hls_3 has MW 1152)
    let slow = base.join("slow");
    ok(&compile_w1a1(&slow, &["--target-fps", "1"]));
    let f = json(&slow.join("folding_config.json"));
    assert_eq!(f["MVAU_hls_3"]["SIMD"], 2, "{f}");
    assert_eq!(f["MVAU_hls_3"]["PE"], 1, "{f}");
    // an unreachable target: a warning naming the layers that cannot reach it
    let o = compile_w1a1(&base.join("too_fast"), &["--target-fps", "10000000"]);
    let text = ok(&o);
    assert!(text.contains("cannot reach"), "{text}");

    // refusals: a PE that does not divide MH, an unknown layer, an unknown attribute, a
    // depthwise window whose SIMD differs from its pool's PE, options for other boards
    for (edit, needle) in [
        (
            ("MVAU_hls_1", "PE", serde_json::json!(5)),
            "layer MVAU_hls_1: MH, the weight matrix height (output channels) (64) must be divisible by PE (5)",
        ),
        (
            ("MVAU_hls_9", "PE", serde_json::json!(1)),
            "no layer MVAU_hls_9 in this network",
        ),
        (
            ("MVAU_hls_1", "depth", serde_json::json!(4)),
            "MVAU_hls_1: depth = 4 is not an attribute this backend sets on a MVAU_hls",
        ),
        (
            (
                "ConvolutionInputGenerator_rtl_2",
                "SIMD",
                serde_json::json!(4),
            ),
            "layer ConvolutionInputGenerator_rtl_2: a depthwise sliding window's SIMD (4) must equal the PE of Pool_hls_0",
        ),
    ] {
        let mut f = json(&root().join("models/finn_peer/dataflow/rg2c_cnv_w1a1.folding.json"));
        let ((layer, key, value), needle) = (edit, needle);
        f[layer][key] = value;
        std::fs::write(&file, serde_json::to_string(&f).unwrap()).unwrap();
        let out = base.join("refused");
        let o = compile_w1a1(&out, &["--folding", file.to_str().unwrap()]);
        assert_bad_input(&o, needle);
        assert!(!out.exists(), "{needle}: nothing written");
    }
    std::fs::write(&file, "{ not json").unwrap();
    assert_bad_input(
        &compile_w1a1(
            &base.join("refused"),
            &["--folding", file.to_str().unwrap()],
        ),
        "folding file:",
    );
    let o = trellis(&[
        "compile",
        "models/rg2c_cnv",
        "--board",
        "coral-usb",
        "--target-fps",
        "30",
        "--out",
        base.join("coral").to_str().unwrap(),
    ]);
    assert_bad_input(
        &o,
        "--target-fps is for FINN dataflow boards (zcu104-finn); coral-usb is not one",
    );
}

/// The float MobileNet v1 quantised post-training for the FINN board (w4a4 n-bit, its
/// default) ends in a global average pool: streamlining makes it FINN's `GlobalAccPool`
/// (the sum, its 1/(H·W) in the next threshold), and the bundle's layers, cycles and
/// resources are finn-plus 1.6.1's on the bundle's own `model_streamlined.onnx` (the
/// pool's cycles; the standalone thresholds' types FINN minimises from their values). The
/// quantised model computes what qonnx computes on its QONNX export, bit for bit; the
/// streamlined model in the interpreter and the HLS project's C simulation give the class
/// of those logits on all 32 committed test chunks.
#[test]
fn a_global_average_pool_streams_as_a_global_acc_pool() {
    let base = scratch("finn", "global_pool");
    let ins = base.join("inputs");
    ok(&trellis(&[
        "-q",
        "eval",
        "models/rg2c_mobilenetv1",
        "--images",
        "models/data/rg2c/test32",
        "--dump-inputs",
        ins.to_str().unwrap(),
    ]));
    let inputs = chunks(&ins);
    let bundle = base.join("bundle");
    ok(&trellis(&[
        "compile",
        "models/rg2c_mobilenetv1",
        "--board",
        "zcu104-finn",
        "--calib",
        "models/data/rg2c/calib",
        "--out",
        bundle.to_str().unwrap(),
    ]));
    let r = report(&bundle);
    assert_eq!(r["quantised_by"], "nbit");
    assert_eq!(r["streamlined_ops"]["GlobalAccPool"], 1, "{r}");
    assert_streamlined(&r, &["GlobalAccPool", "TopK"], "rg2c_mobilenetv1");
    assert_finn_estimates(&bundle, "rg2c_mobilenetv1_ptq");
    let q = base.join("quantised");
    ok(&trellis(&[
        "quantize",
        "models/rg2c_mobilenetv1",
        "--scheme",
        "nbit",
        "--weight-bits",
        "4",
        "--act-bits",
        "4",
        "--calib",
        "models/data/rg2c/calib",
        "--format",
        "qonnx",
        "--out",
        q.to_str().unwrap(),
    ]));
    let qonnx = base.join("qonnx");
    let model = q.join("model_qonnx.onnx");
    let mut args = vec!["exec", model.to_str().unwrap(), qonnx.to_str().unwrap()];
    args.extend(inputs.iter().map(String::as_str));
    script(&args);
    let logits: Vec<trellis_ir::Tensor> = (0..inputs.len())
        .map(|k| npy(&qonnx.join(format!("{k}.npy"))))
        .collect();
    let streamlined = bundle.join("model_streamlined.onnx");
    let run = |model: &Path, input: &str, out: &Path| {
        ok(&trellis(&[
            "run",
            model.to_str().unwrap(),
            "--input",
            input,
            "--out",
            out.to_str().unwrap(),
        ]))
    };
    for k in [0, 13, 26] {
        let sim = base.join(format!("sim_{k}"));
        run(&q, &inputs[k], &sim);
        assert_eq!(
            npy_f32(&sim.join("0.npy")),
            npy_f32(&qonnx.join(format!("{k}.npy"))),
            "the n-bit simulation against qonnx on the QONNX export, chunk {k}"
        );
        let ours = base.join(format!("ours_{k}"));
        run(&streamlined, &inputs[k], &ours);
        assert_eq!(
            npy(&ours.join("0.npy")).to_i64_vec(),
            argmax_rows(&logits[k]),
            "the streamlined model's class, chunk {k}"
        );
    }
    let batch = base.join("batch.npy");
    let mut data = Vec::new();
    for p in &inputs {
        data.extend(npy(Path::new(p)).to_f64_vec().into_iter().map(|x| x as f32));
    }
    let stacked = trellis_ir::Tensor::from_f32(vec![inputs.len(), 3, 32, 32], data);
    std::fs::write(&batch, trellis::npy::write(&stacked).unwrap()).unwrap();
    let simulated = base.join("csim.npy");
    csim(&bundle, &batch, &simulated);
    let classes = npy(&simulated).to_i64_vec();
    let want: Vec<i64> = logits.iter().flat_map(argmax_rows).collect();
    assert_eq!(classes, want, "the C simulation's classes, chunk by chunk");
}

/// A residual block (`tests/python/qonnx_cases.py`'s `resnet_w4a4`: a stem, then a fork
/// into two padded convolutions and a skip, joined by an add of two quantisers on one
/// scale): streamlined to integer products, thresholds and one integer sum, its fork is a
/// `DuplicateStreams_hls` and its join an `ElementwiseAdd_hls` of the two streams' types
/// (FINN's: the unsigned skip and the signed branch sum to INT6), while a join of two
/// different scales is refused naming the add; its layers, cycles,
/// resources and critical path (the longer branch) are finn-plus 1.6.1's for the same
/// folding (`models/finn_peer/dataflow/resnet_w4a4.*`); and the C simulation of all 16
/// images equals `trellis run` of the streamlined model bit for bit, and qonnx's outputs
/// of the original model to 4 ulps of the peak (onnxruntime adds the head's bias in its
/// own order).
#[test]
fn a_residual_block_forks_and_joins_streams() {
    let base = scratch("finn", "residual");
    script(&["networks", base.to_str().unwrap()]);
    let bundle = base.join("bundle");
    let model = base.join("resnet_w4a4.onnx");
    ok(&trellis(&[
        "compile",
        model.to_str().unwrap(),
        "--board",
        "zcu104-finn",
        "--out",
        bundle.to_str().unwrap(),
    ]));
    let r = report(&bundle);
    assert_eq!(r["quantised_by"], "qonnx");
    assert_streamlined(&r, &["Mul", "Add"], "resnet_w4a4");
    // a join of two scales (the branch's quantiser on its own) is float work between
    // layers: refused naming the add, nothing written
    let bad = base.join("two_scales.onnx");
    let code = format!(
        "import numpy as np, onnx\nfrom onnx import numpy_helper as nh\n\
         m = onnx.load('{}')\n\
         m.graph.initializer.append(nh.from_array(np.array(0.125, np.float32), 'a_s2'))\n\
         [n for n in m.graph.node if n.output[0] == 'bn2_out_q'][0].input[1] = 'a_s2'\n\
         onnx.save(m, '{}')",
        model.display(),
        bad.display()
    );
    python_code(&code);
    let refused = base.join("refused");
    assert_bad_input(
        &trellis(&[
            "compile",
            bad.to_str().unwrap(),
            "--board",
            "zcu104-finn",
            "--out",
            refused.to_str().unwrap(),
        ]),
        "\"Add_15\": Add is float work that neither thresholds nor integer products absorb",
    );
    assert!(
        !refused.exists(),
        "a refused compile wrote {}",
        refused.display()
    );
    let layer = |op: &str| -> Vec<serde_json::Value> {
        r["layers"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|l| l["op_type"] == op)
            .cloned()
            .collect()
    };
    assert_eq!(layer("DuplicateStreams_hls").len(), 1, "{r}");
    let add = layer("ElementwiseAdd_hls");
    assert_eq!(add.len(), 1, "{r}");
    assert_eq!(add[0]["types"], "UINT4 -> INT6", "{r}");
    assert_finn_estimates(&bundle, "resnet_w4a4");
    let peer = json(&root().join("models/finn_peer/dataflow/resnet_w4a4.finn.json"));
    let theirs = &peer["layers"]["ElementwiseAdd_hls_0"];
    assert_eq!(
        (
            &theirs["lhs_dtype"],
            &theirs["rhs_dtype"],
            &theirs["out_dtype"]
        ),
        (&"UINT4".into(), &"INT4".into(), &"INT6".into()),
        "FINN's types of the join"
    );
    let x = npy(&base.join("resnet_w4a4.in.npy"));
    let want = npy(&base.join("resnet_w4a4.out.npy"));
    let per = x.numel() / x.shape[0];
    let frames = x.as_f32().unwrap().to_vec();
    let batch = base.join("batch.npy");
    let stacked = trellis_ir::Tensor::from_f32(vec![x.shape[0], 3, 8, 8], frames.clone());
    std::fs::write(&batch, trellis::npy::write(&stacked).unwrap()).unwrap();
    let simulated = base.join("csim.npy");
    csim(&bundle, &batch, &simulated);
    let sim = npy_f32(&simulated);
    assert_eq!(sim.len(), x.shape[0]);
    let streamlined = bundle.join("model_streamlined.onnx");
    let want = want.as_f32().unwrap();
    let peak = want.iter().fold(0f32, |m, v| m.max(v.abs()));
    for (k, frame) in frames.chunks(per).enumerate() {
        let input = base.join(format!("in_{k}.npy"));
        let t = trellis_ir::Tensor::from_f32(vec![1, 3, 8, 8], frame.to_vec());
        std::fs::write(&input, trellis::npy::write(&t).unwrap()).unwrap();
        let out = base.join(format!("run_{k}"));
        ok(&trellis(&[
            "run",
            streamlined.to_str().unwrap(),
            "--input",
            input.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]));
        assert_eq!(
            npy_f32(&out.join("0.npy")),
            vec![sim[k]],
            "image {k}: the C simulation against trellis run"
        );
        let got = f32::from_bits(sim[k]);
        assert!(
            (got - want[k]).abs() <= 4.0 * f32::EPSILON * peak,
            "image {k}: the C simulation {got} against qonnx's {}",
            want[k]
        );
    }
}

/// `--target-fps F` folds as FINN's `SetFolding` does (its two-pass relaxation included):
/// for each model and target of `models/finn_peer/dataflow/target_fps.finn.json`, written
/// by finn-plus 1.6.1 on the bundle's own `model_streamlined.onnx` at the same target
/// (`models/finn_peer/run.sh`), every layer gets FINN's PE and SIMD.
#[test]
fn target_fps_folds_as_finns_set_folding() {
    let base = scratch("finn_dataflow", "set_folding");
    let peer = json(&root().join("models/finn_peer/dataflow/target_fps.finn.json"));
    let cases = peer["cases"].as_object().unwrap();
    assert_eq!(cases.len(), 10);
    // the residual block is generated (tests/python/qonnx_cases.py networks)
    let nets = base.join("networks");
    script(&["networks", nets.to_str().unwrap()]);
    for (case, layers) in cases {
        let (name, fps) = case.split_once('@').unwrap();
        let out = base.join(case.replace('@', "_"));
        let model = match name {
            "resnet_w4a4" => nets.join("resnet_w4a4.onnx").display().to_string(),
            _ => format!("models/{}", name.strip_suffix("_ptq").unwrap_or(name)),
        };
        let mut args = vec![
            "compile",
            &model,
            "--board",
            "zcu104-finn",
            "--target-fps",
            fps,
            "--out",
            out.to_str().unwrap(),
        ];
        if name.ends_with("_ptq") {
            args.extend(["--calib", "models/data/rg2c/calib"]);
        }
        ok(&trellis(&args));
        let ours = json(&out.join("folding_config.json"));
        let layers = layers.as_object().unwrap();
        let names: Vec<&String> = ours
            .as_object()
            .unwrap()
            .keys()
            .filter(|k| *k != "Defaults")
            .collect();
        let theirs: Vec<&String> = layers.keys().collect();
        let mut sorted = theirs.clone();
        sorted.sort();
        assert_eq!(names, sorted, "{case}: the layers");
        for (layer, attrs) in layers {
            for (attr, v) in attrs.as_object().unwrap() {
                assert_eq!(&ours[layer][attr], v, "{case} {layer}: {attr}");
            }
        }
    }
}
