//! `trellis compile`: run a board's pipeline (canonicalise, legalise, calibrate,
//! quantise) and its backend, and write a deployment bundle.

use crate::data::{self, Source};
use crate::quantize::{CalibrationArgs, card_spec, resolve_model};
use crate::{Failure, bad, internal};
use clap::{Args, ValueEnum};
use serde_json::{Value, json};
use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use trellis::output;
use trellis::progress::Progress;
use trellis_backends::boards::{self, Board, Target};
use trellis_backends::tflite::{self, Io, LowerOptions, Precision, edgetpu};
use trellis_ir::Graph;
use trellis_passes::quantize::Scheme;

#[derive(Clone, Copy, ValueEnum)]
enum PrecisionArg {
    /// Fully integer int8 (calibrated on --calib).
    Int8,
    /// Float16 weights, float32 activations.
    Fp16,
    /// Float32.
    Fp32,
}

#[derive(Clone, Copy, ValueEnum)]
enum IoArg {
    /// Float32 inputs and outputs (QUANTIZE / DEQUANTIZE inside the model).
    Float,
    /// Int8 inputs and outputs (the application quantises).
    Int8,
}

/// Arguments of `trellis compile`.
#[derive(Args)]
pub struct CompileArgs {
    /// The ONNX model, or a model folder holding model.onnx and card.json.
    model: PathBuf,
    /// Target board (see `trellis boards`).
    #[arg(long)]
    board: String,
    /// Calibration data for int8: a .npy batch already preprocessed, or a folder of
    /// PNG/JPEG images preprocessed by --preprocess or the model card.
    #[arg(long, value_name = "NPY|DIR")]
    calib: Option<PathBuf>,
    /// Numeric form [default: the board's first precision].
    #[arg(long, value_enum)]
    precision: Option<PrecisionArg>,
    /// Input/output types of an int8 model.
    #[arg(long, value_enum, default_value = "float")]
    io: IoArg,
    #[command(flatten)]
    cal: CalibrationArgs,
    /// Static shape for a graph input, e.g. `--input-shape images=1x3x320x320`.
    #[arg(long = "input-shape", value_name = "NAME=DxDx…")]
    input_shape: Vec<String>,
    /// Preprocessing spec (JSON) for image folders; overrides the model card's.
    #[arg(long, value_name = "SPEC.json")]
    preprocess: Option<PathBuf>,
    /// Bundle folder: model.tflite, model.tflite.txt, report.json, report.txt,
    /// preprocess.json, decoding.json (when the card has one); on Edge TPU boards also
    /// edgetpu_report.txt, edgetpu.log and compile_edgetpu.sh.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Print the report as JSON.
    #[arg(long)]
    json: bool,
}

/// `trellis compile`.
pub fn run(a: CompileArgs) -> Result<(), Failure> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(a.threads.unwrap_or(0))
        .build()
        .map_err(internal)?;
    pool.install(|| compile(a))
}

fn precision_of(board: &Board, p: Option<PrecisionArg>) -> Result<Precision, Failure> {
    let p = match p {
        Some(PrecisionArg::Int8) => Precision::Int8,
        Some(PrecisionArg::Fp16) => Precision::Fp16,
        Some(PrecisionArg::Fp32) => Precision::Fp32,
        None => match board.precisions[0].as_str() {
            "fp16" => Precision::Fp16,
            "fp32" => Precision::Fp32,
            _ => Precision::Int8,
        },
    };
    if !board.precisions.iter().any(|x| x == p.name()) {
        return Err(bad(anyhow::anyhow!(
            "board {} runs {}; --precision {} is not one of them",
            board.name,
            board.precisions.join(", "),
            p.name()
        )));
    }
    Ok(p)
}

/// The board's pipeline after canonicalisation.
fn legalize(g: &mut Graph, scheme: Scheme) -> Result<Vec<&'static str>, Failure> {
    let pm = trellis_passes::legalize(scheme);
    pm.run(g, &[], &mut |_, _| {}).map_err(internal)?;
    Ok(pm.names())
}

/// The accuracy estimate of the int8 simulation against FP32 on the test data.
fn estimate(
    g: &Graph,
    qg: &Graph,
    keep_float: &BTreeSet<String>,
    src: &Source,
    samples: usize,
    scheme: Scheme,
) -> Result<Value, Failure> {
    let total = src.count()?.min(samples);
    let bar = Progress::new(total, "estimating");
    let (stats, n) =
        crate::quantize::compare(g, qg, scheme, keep_float, &mut src.samples(samples), &bar)?;
    let outputs: Vec<Value> = g
        .outputs()
        .iter()
        .map(|&o| {
            let s = stats.get(&o).cloned().unwrap_or_default();
            json!({
                "name": g.value(o).name,
                "sqnr_db": crate::quantize::db_json(s.sqnr()),
                "cosine": s.cosine(),
                "max_abs_error": s.max_abs,
            })
        })
        .collect();
    Ok(json!({"samples": n, "outputs": outputs}))
}

fn io_json(v: &[tflite::lower::IoInfo]) -> Value {
    Value::Array(
        v.iter()
            .map(|i| {
                json!({
                    "name": i.name,
                    "shape": i.shape,
                    "onnx_shape": i.ir_shape,
                    "perm_from_onnx": i.perm,
                    "dtype": i.ty.name(),
                    "quantization": i.quant.map(|(s, z)| json!({"scale": s, "zero_point": z})),
                })
            })
            .collect(),
    )
}

fn compile(a: CompileArgs) -> Result<(), Failure> {
    let board = boards::find(&a.board).map_err(bad)?;
    if !matches!(board.target, Target::Edgetpu | Target::Tflite) {
        return Err(bad(anyhow::anyhow!(
            "board {} targets {:?}, whose backend is not built yet; boards with a backend: coral-devboard, coral-usb, cpu-tflite",
            board.name,
            board.target
        )));
    }
    let precision = precision_of(&board, a.precision)?;
    let io = match a.io {
        IoArg::Float => Io::Float,
        IoArg::Int8 => Io::Int8,
    };
    if io == Io::Int8 && precision != Precision::Int8 {
        return Err(bad(anyhow::anyhow!("--io int8 needs --precision int8")));
    }
    let files = resolve_model(&a.model)?;
    let model = crate::open_path(&files.onnx)?;
    let shapes = crate::parse_shapes(&a.input_shape)?;
    let opts = trellis_frontend::ImportOptions {
        input_shapes: shapes,
        ..Default::default()
    };
    let mut g = crate::import(&model, &files.onnx, opts)?;
    crate::canonicalize(&mut g, &[])?;
    let mut passes: Vec<&str> = trellis_passes::canonicalize().names();
    // The Edge TPU boards add their own rewrites (operators the TPU maps).
    let scheme = board.scheme();
    passes.extend(legalize(&mut g, scheme)?);
    let qopts = a.cal.options(&g, scheme)?;
    let keep_float = qopts.keep_float.clone();
    let spec = match &a.preprocess {
        Some(p) => Some(data::read_spec(p)?),
        None => card_spec(files.card.as_ref())?,
    };
    // Calibrate and quantise (int8).
    let (graph, accuracy) = match precision {
        Precision::Int8 => {
            let calib_path = a.calib.as_ref().ok_or_else(|| {
                bad(anyhow::anyhow!(
                    "--precision int8 needs calibration data: --calib NPY|DIR"
                ))
            })?;
            let [input] = g.inputs() else {
                return Err(bad(anyhow::anyhow!(
                    "int8 calibration needs a model with one input; this one has {}",
                    g.inputs().len()
                )));
            };
            let in_shape = g.value(*input).ty.shape.clone();
            let calib = Source::open(calib_path, &in_shape, spec.as_ref(), "--calib")?;
            let total = calib.count()?.min(a.cal.max_samples);
            let q = crate::quantize::calibrate_and_quantize(
                &g,
                &calib,
                a.cal.max_samples,
                total,
                scheme,
                &qopts,
            )?;
            passes.push(q.pass);
            let test_owned;
            let test = match &a.cal.test {
                Some(p) => {
                    test_owned = Source::open(p, &in_shape, spec.as_ref(), "--test")?;
                    &test_owned
                }
                None => &calib,
            };
            let mut acc = estimate(&g, &q.graph, &keep_float, test, a.cal.test_samples, scheme)?;
            acc["method"] = json!(qopts.method.name());
            acc["calibration_samples"] = json!(q.calibration.samples);
            (q.graph, acc)
        }
        _ => (
            g.clone(),
            json!({"note": format!("{} keeps float arithmetic; compare with the FP32 interpreter", precision.name())}),
        ),
    };
    let lopts = LowerOptions {
        precision,
        io,
        keep_float: keep_float.clone(),
        // The target, not the board: boards of one target get the same bytes.
        description: format!(
            "Trellis {} {:?} {}",
            env!("CARGO_PKG_VERSION"),
            board.target,
            precision.name()
        )
        .to_lowercase(),
    };
    let (artefacts, lowered) = tflite::emit(&graph, &lopts).map_err(bad)?;
    let tfl = &artefacts[0].bytes;
    let mut op_counts: BTreeMap<String, usize> = BTreeMap::new();
    for o in &lowered.model.operators {
        *op_counts
            .entry(lowered.model.opcode_of(o).name())
            .or_default() += 1;
    }
    let mut param_bytes: BTreeMap<String, usize> = BTreeMap::new();
    for t in &lowered.model.tensors {
        if t.buffer != 0 {
            *param_bytes.entry(t.ty.name()).or_default() +=
                lowered.model.buffers[t.buffer as usize].len();
        }
    }
    let mut report = json!({
        "board": board.name,
        "target": format!("{:?}", board.target).to_lowercase(),
        "model": files.onnx.display().to_string(),
        "precision": precision.name(),
        "scheme": scheme.name(),
        "io": match io { Io::Float => "float", Io::Int8 => "int8" },
        "passes": passes,
        "artefact": {"file": "model.tflite", "bytes": tfl.len()},
        "inputs": io_json(&lowered.inputs),
        "outputs": io_json(&lowered.outputs),
        "operators": op_counts,
        "parameter_bytes": param_bytes,
        "accuracy_estimate": accuracy,
        "keep_float": keep_float,
        "where": {"cpu": "everything (TFLite)"},
    });
    let mut out: Vec<(String, Vec<u8>)> = artefacts
        .iter()
        .map(|x| (x.name.clone(), x.bytes.clone()))
        .collect();
    if board.target == Target::Edgetpu {
        let cache = board
            .limits
            .get("parameter_cache_bytes")
            .and_then(|v| v.as_integer())
            .unwrap_or(8 << 20) as u64;
        let r = edgetpu::analyse(&lowered.model, tfl.len() as u64, cache);
        let summary = r.summary("model.tflite");
        report["edgetpu"] = json!({
            "tpu_operations": r.tpu_ops,
            "cpu_operations": r.cpu_ops,
            "subgraphs": r.subgraphs,
            "parameter_bytes": r.parameter_bytes,
            "on_chip_bytes": r.on_chip_bytes,
            "off_chip_bytes": r.off_chip_bytes,
            "cache_bytes": r.cache_bytes,
            "uncertain_operations": r.uncertain,
            "cpu": r.ops.iter().filter(|p| !p.tpu).map(|p| json!({
                "index": p.index, "op": p.op, "status": p.status, "rule": p.detail,
            })).collect::<Vec<_>>(),
            "compiler_command": "edgetpu_compiler -s -o . model.tflite",
            "note": "predicted from the documented rules; the TPU model (model_edgetpu.tflite) comes only from Google's edgetpu_compiler",
        });
        report["where"] = json!({
            "edgetpu": r.tpu_ops,
            "cpu": r.cpu_ops,
        });
        out.push(("edgetpu_report.txt".into(), summary.into_bytes()));
        out.push(("edgetpu.log".into(), r.log("model.tflite").into_bytes()));
        out.push((
            "compile_edgetpu.sh".into(),
            COMPILE_EDGETPU.as_bytes().to_vec(),
        ));
    }
    let pretty = |v: &Value| serde_json::to_string_pretty(v).map(|s| s + "\n");
    if let Some(s) = &spec {
        out.push((
            "preprocess.json".into(),
            pretty(&serde_json::to_value(s).map_err(internal)?)
                .map_err(internal)?
                .into_bytes(),
        ));
    }
    if let Some(card) = &files.card
        && let Some(dec) = card.get("decoding")
    {
        let d = json!({
            "task": card.get("task"),
            "classes": card.get("classes"),
            "decoding": dec,
            "outputs": io_json(&lowered.outputs),
            "note": "outputs are stored as `shape`; perm_from_onnx maps them to the ONNX layout the decoding describes",
        });
        out.push((
            "decoding.json".into(),
            pretty(&d).map_err(internal)?.into_bytes(),
        ));
    }
    let text = render(&report);
    out.push((
        "report.json".into(),
        pretty(&report).map_err(internal)?.into_bytes(),
    ));
    out.push(("report.txt".into(), text.clone().into_bytes()));
    output::write_bundle(&a.out, &out)
        .map_err(|e| bad(anyhow::anyhow!("cannot write {}: {e}", a.out.display())))?;
    if a.json {
        println!("{}", pretty(&report).map_err(internal)?.trim_end());
    } else {
        print!("{text}");
        println!("wrote {}", a.out.display());
    }
    Ok(())
}

const COMPILE_EDGETPU: &str = "#!/bin/sh
# Compiles model.tflite for the Edge TPU with Google's compiler (x86-64 Debian/Ubuntu,
# apt package `edgetpu-compiler` from packages.cloud.google.com). It writes
# model_edgetpu.tflite and model_edgetpu.log here; compare its operation table with
# edgetpu_report.txt, which Trellis predicted from the documented rules.
set -eu
cd \"$(dirname \"$0\")\"
edgetpu_compiler -s -o . model.tflite
";

fn render(r: &Value) -> String {
    let mut s = String::new();
    let get = |k: &str| r[k].as_str().unwrap_or("").to_string();
    s += &format!(
        "board {} ({}), {} {}, I/O {}\n",
        get("board"),
        get("target"),
        get("model"),
        get("precision"),
        get("io")
    );
    s += &format!(
        "model.tflite: {} bytes, {} operators\n",
        r["artefact"]["bytes"],
        r["operators"]
            .as_object()
            .map_or(0, |m| m.values().filter_map(Value::as_u64).sum::<u64>())
    );
    if let Some(ops) = r["operators"].as_object() {
        let list: Vec<String> = ops.iter().map(|(k, v)| format!("{k} {v}")).collect();
        s += &format!("  {}\n", list.join(", "));
    }
    if let Some(p) = r["parameter_bytes"].as_object() {
        let list: Vec<String> = p.iter().map(|(k, v)| format!("{k} {v} B")).collect();
        s += &format!("parameters: {}\n", list.join(", "));
    }
    for (label, key) in [("input", "inputs"), ("output", "outputs")] {
        for i in r[key].as_array().into_iter().flatten() {
            s += &format!(
                "{label} {}: {} {} (ONNX {}, perm {})\n",
                i["name"].as_str().unwrap_or(""),
                i["dtype"].as_str().unwrap_or(""),
                i["shape"],
                i["onnx_shape"],
                i["perm_from_onnx"]
            );
        }
    }
    if let Some(outs) = r["accuracy_estimate"]["outputs"].as_array() {
        s += &format!(
            "accuracy estimate (int8 vs FP32 on {} samples):\n",
            r["accuracy_estimate"]["samples"]
        );
        for o in outs {
            let db = match &o["sqnr_db"] {
                Value::Number(n) => format!("{:.2} dB", n.as_f64().unwrap_or(0.0)),
                Value::Null => "exact".into(),
                v => v.to_string(),
            };
            s += &format!(
                "  {:<24} SQNR {db}, cosine {:.5}\n",
                o["name"].as_str().unwrap_or(""),
                o["cosine"].as_f64().unwrap_or(0.0)
            );
        }
    }
    if let Some(e) = r.get("edgetpu") {
        s += &format!(
            "Edge TPU (predicted): {} operations on the TPU, {} on the CPU, {} subgraph(s); parameters {} on chip, {} streamed\n",
            e["tpu_operations"],
            e["cpu_operations"],
            e["subgraphs"],
            edgetpu::size(e["on_chip_bytes"].as_u64().unwrap_or(0)),
            edgetpu::size(e["off_chip_bytes"].as_u64().unwrap_or(0)),
        );
        let cpu = e["cpu"].as_array().cloned().unwrap_or_default();
        if cpu.len() > 12 {
            s += &format!(
                "  first 12 of {} CPU operations (all in edgetpu.log):\n",
                cpu.len()
            );
        }
        for c in cpu.iter().take(12) {
            s += &format!(
                "  CPU: #{} {} — {}{}\n",
                c["index"],
                c["op"].as_str().unwrap_or(""),
                c["status"].as_str().unwrap_or(""),
                match c["rule"].as_str() {
                    Some(r) if !r.is_empty() => format!(" ({r})"),
                    _ => String::new(),
                }
            );
        }
        s += "  the TPU binary: run compile_edgetpu.sh (edgetpu_compiler -s -o . model.tflite)\n";
    }
    s
}
