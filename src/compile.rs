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
use trellis_backends::tensorrt::{self, TensorrtOptions, TrtVersion};
use trellis_backends::tflite::{self, Io, LowerOptions, edgetpu};
use trellis_backends::{Artefact, Precision};
use trellis_ir::Graph;
use trellis_passes::calibrate::Calibration;
use trellis_passes::quantize::{QuantizeOptions, Scheme};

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
    /// Bundle folder. TFLite boards: model.tflite, model.tflite.txt (on Edge TPU boards
    /// also edgetpu_report.txt, edgetpu.log, compile_edgetpu.sh). TensorRT boards:
    /// model_fp32.onnx, model_fp16.onnx (fp16), model_qdq.onnx + .txt and
    /// calibration.cache (int8; the cache for TensorRT ≤ 10), build_engine.sh. Always
    /// report.json, report.txt, preprocess.json and decoding.json (when the card has them).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// TensorRT version on the board, e.g. 8.2.1 or 10.16.1 [default: the board's]. The
    /// calibration cache is only read by the exact version it is stamped with.
    #[arg(long, value_name = "X.Y.Z")]
    tensorrt: Option<String>,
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
    if !matches!(
        board.target,
        Target::Edgetpu | Target::Tflite | Target::Tensorrt
    ) {
        return Err(bad(anyhow::anyhow!(
            "board {} targets {:?}, whose backend is not built yet; boards with a backend: coral-devboard, coral-usb, cpu-tflite, jetson-nano-2gb, jetson-nano-4gb, jetson-tx2, rtx3090, h100",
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
    let trt_versions = match (&a.tensorrt, board.target) {
        (Some(v), Target::Tensorrt) => vec![TrtVersion::parse(v).map_err(bad)?],
        (Some(_), _) => {
            return Err(bad(anyhow::anyhow!(
                "--tensorrt applies to TensorRT boards; {} is not one",
                board.name
            )));
        }
        (None, _) => board.tensorrt_versions(),
    };
    if board.target == Target::Tensorrt && io == Io::Int8 {
        return Err(bad(anyhow::anyhow!(
            "--io int8 is for TFLite boards; TensorRT engines take float32 inputs (int8 is inside, between the Q/DQ pairs)"
        )));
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
    let (graph, accuracy, calibration) = match precision {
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
            (q.graph, acc, Some(q.calibration))
        }
        _ => (
            g.clone(),
            json!({"note": format!("{} keeps float arithmetic; compare with the FP32 interpreter{}", precision.name(),
                if board.target == Target::Tensorrt && precision == Precision::Fp16 { " (`trellis run --fp16` computes the float16 model)" } else { "" })}),
            None,
        ),
    };
    let mut report = json!({
        "board": board.name,
        "target": format!("{:?}", board.target).to_lowercase(),
        "model": files.onnx.display().to_string(),
        "precision": precision.name(),
        "scheme": scheme.name(),
        "passes": passes,
        "accuracy_estimate": accuracy,
        "keep_float": keep_float,
    });
    let b = Built {
        board: &board,
        precision,
        graph: &graph,
        calibration: calibration.as_ref(),
        qopts: &qopts,
    };
    let (mut out, outputs_io) = if board.target == Target::Tensorrt {
        tensorrt_bundle(&b, &trt_versions, &mut report)?
    } else {
        tflite_bundle(&b, io, &mut report)?
    };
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
            "outputs": outputs_io,
            "note": if board.target == Target::Tensorrt { "outputs are in the ONNX layout the decoding describes" } else { "outputs are stored as `shape`; perm_from_onnx maps them to the ONNX layout the decoding describes" },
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

/// What the shared part of `compile` hands a backend.
struct Built<'a> {
    board: &'a Board,
    precision: Precision,
    /// The graph to lower: annotated for int8, float otherwise.
    graph: &'a Graph,
    calibration: Option<&'a Calibration>,
    qopts: &'a QuantizeOptions,
}

/// Bundle files, and the outputs' layout for decoding.json.
type BundleFiles = (Vec<(String, Vec<u8>)>, Value);

/// Adds `fields` (an object) to `report`.
fn merge(report: &mut Value, fields: Value) {
    if let (Some(r), Value::Object(f)) = (report.as_object_mut(), fields) {
        r.extend(f);
    }
}

fn files_of(artefacts: Vec<Artefact>) -> Vec<(String, Vec<u8>)> {
    artefacts.into_iter().map(|x| (x.name, x.bytes)).collect()
}

/// The TFLite (and Edge TPU) bundle.
fn tflite_bundle(b: &Built, io: Io, report: &mut Value) -> Result<BundleFiles, Failure> {
    let lopts = LowerOptions {
        precision: b.precision,
        io,
        keep_float: b.qopts.keep_float.clone(),
        // The target, not the board: boards of one target get the same bytes.
        description: format!(
            "Trellis {} {:?} {}",
            env!("CARGO_PKG_VERSION"),
            b.board.target,
            b.precision.name()
        )
        .to_lowercase(),
    };
    let (artefacts, lowered) = tflite::emit(b.graph, &lopts).map_err(bad)?;
    let tfl_bytes = artefacts[0].bytes.len();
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
    let fields = json!({
        "io": match io { Io::Float => "float", Io::Int8 => "int8" },
        "artefact": {"file": "model.tflite", "bytes": tfl_bytes},
        "inputs": io_json(&lowered.inputs),
        "outputs": io_json(&lowered.outputs),
        "operators": op_counts,
        "parameter_bytes": param_bytes,
        "where": {"cpu": "everything (TFLite)"},
    });
    merge(report, fields);
    let mut out = files_of(artefacts);
    if b.board.target == Target::Edgetpu {
        let cache = b
            .board
            .limits
            .get("parameter_cache_bytes")
            .and_then(|v| v.as_integer())
            .unwrap_or(8 << 20) as u64;
        let r = edgetpu::analyse(&lowered.model, tfl_bytes as u64, cache);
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
    Ok((out, io_json(&lowered.outputs)))
}

/// The layout of ONNX graph values for report.json and decoding.json.
fn onnx_io(g: &Graph, values: &[trellis_ir::ValueId]) -> Value {
    Value::Array(
        values
            .iter()
            .map(|&v| {
                let val = g.value(v);
                let dtype = trellis_onnx::export::onnx_dtype(val.ty.dtype)
                    .map_or_else(|| val.ty.dtype.to_string(), trellis_onnx::dump::type_name);
                json!({"name": val.name, "shape": val.ty.shape, "dtype": dtype})
            })
            .collect(),
    )
}

/// The TensorRT bundle.
fn tensorrt_bundle(
    b: &Built,
    versions: &[TrtVersion],
    report: &mut Value,
) -> Result<BundleFiles, Failure> {
    let cache_scales = match b.calibration {
        Some(cal) if b.precision == Precision::Int8 => {
            trellis_passes::quantize::tensorrt::cache_scales(b.graph, cal, b.qopts)
        }
        _ => Vec::new(),
    };
    let opts = TensorrtOptions {
        precision: b.precision,
        versions: versions.to_vec(),
        cache_scales,
        producer_version: env!("CARGO_PKG_VERSION").into(),
        doc: format!(
            "Trellis {} tensorrt {}",
            env!("CARGO_PKG_VERSION"),
            b.precision.name()
        ),
    };
    let (artefacts, e) = tensorrt::emit(b.graph, &opts).map_err(bad)?;
    let mut warnings: Vec<String> = Vec::new();
    if b.precision == Precision::Int8 && !b.board.flag("fast_int8", true) {
        warnings.push(format!(
            "{}'s GPU (compute capability {}) has no int8 instructions: TensorRT builds the int8 engine but runs its layers in float16/float32, so expect float16 speed; fp16 is this board's fast precision",
            b.board.name,
            b.board
                .limits
                .get("compute_capability")
                .and_then(|v| v.as_str())
                .unwrap_or("?")
        ));
    }
    let worst = report["accuracy_estimate"]["outputs"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|o| o["sqnr_db"].as_f64())
        .fold(f64::INFINITY, f64::min);
    if worst < 20.0 && b.qopts.method == trellis_passes::calibrate::Method::Entropy {
        warnings.push(format!(
            "the entropy observer (TensorRT's calibrator, the default) leaves an output at {worst:.1} dB SQNR; on networks with saturating activations it clips too much: compare --method percentile, mse or minmax"
        ));
    }
    let sizes: serde_json::Map<String, Value> = artefacts
        .iter()
        .map(|x| (x.name.clone(), json!(x.bytes.len())))
        .collect();
    let g = b.graph;
    let mut fields = json!({
        "tensorrt": versions.iter().map(|v| v.to_string()).collect::<Vec<_>>(),
        "opset": e.opset,
        "artefacts": sizes,
        "inputs": onnx_io(g, g.inputs()),
        "outputs": onnx_io(g, g.outputs()),
        "build": {
            "script": "build_engine.sh",
            "modes": e.modes,
            "default": b.precision.name(),
        },
        "warnings": warnings,
        "where": {"gpu": "everything (TensorRT)"},
    });
    if b.precision == Precision::Int8 {
        fields["qdq"] = json!({
            "activation_pairs": e.activation_pairs,
            "quantized_weights": e.quantized_weights,
            "placement": "Q/DQ on the inputs of Conv/ConvTranspose/Gemm/MatMul, on the skip branch of residual Adds, around Concat and average pools; the head's tail in float",
        });
        if let Some(v) = e.cache_version {
            fields["calibration_cache"] = json!({
                "file": "calibration.cache",
                "header": tensorrt::cache::header(v),
                "tensorrt": v.to_string(),
                "tensors": e.cache_tensors,
                "note": "implicit quantisation: TensorRT chooses per layer where to use these scales, so the Q/DQ simulation predicts model_qdq.onnx exactly and this path only approximately",
            });
        }
    }
    merge(report, fields);
    Ok((files_of(artefacts), onnx_io(g, g.outputs())))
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

/// A JSON object's entries as `key value{unit}`, comma-separated; None for a non-object.
fn key_values(v: &Value, unit: &str) -> Option<String> {
    let list: Vec<String> = v
        .as_object()?
        .iter()
        .map(|(k, v)| format!("{k} {v}{unit}"))
        .collect();
    Some(list.join(", "))
}

fn render(r: &Value) -> String {
    let mut s = String::new();
    let get = |k: &str| r[k].as_str().unwrap_or("").to_string();
    let trt = get("target") == "tensorrt";
    if trt {
        let versions: Vec<String> = r["tensorrt"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(|v| v.as_str().map(String::from))
            .collect();
        s += &format!(
            "board {} (tensorrt {}), {} {}, ONNX opset {}\n",
            get("board"),
            versions.join(", "),
            get("model"),
            get("precision"),
            r["opset"]
        );
        if let Some(list) = key_values(&r["artefacts"], " B") {
            s += &format!("  {list}\n");
        }
        for (label, key) in [("input", "inputs"), ("output", "outputs")] {
            for i in r[key].as_array().into_iter().flatten() {
                s += &format!(
                    "{label} {}: {} {}\n",
                    i["name"].as_str().unwrap_or(""),
                    i["dtype"].as_str().unwrap_or(""),
                    i["shape"]
                );
            }
        }
        if let Some(q) = r.get("qdq") {
            s += &format!(
                "Q/DQ: {} activation pairs, {} int8 weight tensors\n",
                q["activation_pairs"], q["quantized_weights"]
            );
        }
        if let Some(c) = r.get("calibration_cache") {
            s += &format!(
                "calibration.cache: {}, {} tensors\n",
                c["header"].as_str().unwrap_or(""),
                c["tensors"]
            );
        }
    } else {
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
        if let Some(list) = key_values(&r["operators"], "") {
            s += &format!("  {list}\n");
        }
        if let Some(list) = key_values(&r["parameter_bytes"], " B") {
            s += &format!("parameters: {list}\n");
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
    for w in r["warnings"].as_array().into_iter().flatten() {
        s += &format!("warning: {}\n", w.as_str().unwrap_or(""));
    }
    if let Some(bld) = r.get("build") {
        let modes: Vec<&str> = bld["modes"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(Value::as_str)
            .collect();
        s += &format!(
            "on the board: ./build_engine.sh [{}] (default {})\n",
            modes.join("|"),
            bld["default"].as_str().unwrap_or("")
        );
    }
    s
}
