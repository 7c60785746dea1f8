//! `trellis`: deploy detectors and classifiers to the boards agricultural robots carry.
//!
//! Exit status: 0 on success, 2 on bad input (malformed model, unsupported op, wrong
//! shapes, missing or hostile files), 1 on an internal failure.

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use serde_json::json;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use trellis::{npy, output};
use trellis_frontend::{ImportOptions, OnnxModel};
use trellis_ir::{Graph, Op, Tensor};

mod compile;
mod data;
mod eval;
mod localize;
mod metrics;
mod quantize;
mod ripeness;

#[derive(Parser)]
#[command(
    name = "trellis",
    version,
    about = "Deploy ONNX detectors and classifiers to harvesting-robot boards",
    long_about = "Trellis imports an ONNX model into one IR, runs it in each board's exact numerics \
with a reference interpreter, and (in later releases) emits the artefact each board loads.\n\n\
Exit status: 0 success, 2 bad input, 1 internal error.",
    after_long_help = "Environment:\n  TRELLIS_ISA=avx512|avx2|portable  cap the instruction set of the interpreter's kernels \
(default: the best the CPU offers). Every level computes the same bits; the cap exists to prove it."
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Summarise a model: inputs, outputs, opset, ops by kind, parameters and MACs per node.
    Inspect(InspectArgs),
    /// Run a model with the FP32 reference interpreter and write its outputs as .npy files.
    Run(RunArgs),
    /// Estimate 3D fruit positions from camera poses and detection boxes (histogram
    /// filter, EKF, or their ensemble).
    Localize(localize::LocalizeArgs),
    /// Simulate a bounding-box camera over a world of fruits and report the estimators'
    /// errors (MAE, MSE, RMSE, MAPE, Euclidean).
    Simulate(localize::SimulateArgs),
    /// Accuracy of a model on labelled images in FP32 or a target's int8 arithmetic:
    /// mAP, precision, recall, F1 (detectors) or accuracy, balanced accuracy, macro F1
    /// (classifiers), with PR and F1-vs-threshold curves.
    Eval(Box<eval::EvalArgs>),
    /// Pascal VOC metrics (mAP@IoU, precision, recall, F1) of detection files against VOC
    /// annotations.
    Metrics(metrics::MetricsArgs),
    /// Calibrate a model and quantise it for a target (tflite, tensorrt, dpu, nbit); write
    /// the quantised model, the calibration table and an accuracy report against FP32.
    Quantize(Box<quantize::QuantizeArgs>),
    /// Compile a model for a board: run its pipeline (legalise, calibrate, quantise) and
    /// backend, and write a deployment bundle (artefact, preprocessing, decoding, report;
    /// the predicted Edge TPU partition on Coral boards).
    Compile(Box<compile::CompileArgs>),
    /// The HSV ripeness classifier (thesis §3.2.4.2): fit its hue → class map from
    /// labelled boxes, or score it.
    Ripeness {
        #[command(subcommand)]
        cmd: ripeness::RipenessCmd,
    },
    /// List the boards Trellis deploys to, with their target and precisions.
    Boards {
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// List the ONNX ops Trellis imports.
    Ops {
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Args)]
struct ModelArgs {
    /// The ONNX model, or a folder written by `trellis quantize` (then the model runs in
    /// its target's arithmetic); `inspect` also reads .tflite files and TensorRT
    /// calibration caches (.cache).
    model: PathBuf,
    /// Static shape for a graph input, e.g. `--input-shape images=1x3x320x320`.
    /// A dynamic batch defaults to 1; other dynamic dims must be given.
    #[arg(long = "input-shape", value_name = "NAME=DxDx…")]
    input_shape: Vec<String>,
}

#[derive(Args)]
struct InspectArgs {
    #[command(flatten)]
    m: ModelArgs,
    /// Print JSON instead of text.
    #[arg(long)]
    json: bool,
    /// Print the graph as Graphviz DOT instead of the summary.
    #[arg(long, conflicts_with = "json")]
    dot: bool,
    /// Print the canonical IR text after the summary.
    #[arg(long)]
    ir: bool,
    /// Show the graph as imported, before canonicalisation (BatchNorm folding, no-op removal).
    #[arg(long)]
    raw: bool,
    /// Print the IR after the named pass of the canonicalisation pipeline (repeatable).
    #[arg(long = "dump-after", value_name = "PASS")]
    dump_after: Vec<String>,
    /// For a .tflite file: predict the Edge TPU compiler's partition instead of dumping.
    #[arg(long)]
    edgetpu: bool,
    /// Edge TPU parameter cache assumed by --edgetpu, in bytes.
    #[arg(long, default_value_t = 8 << 20)]
    cache_bytes: u64,
    /// Print the ONNX file's canonical protobuf dump (nodes, attributes, initialisers)
    /// without importing it: reads any ONNX, e.g. a bundle's model_qdq.onnx.
    #[arg(long, conflicts_with_all = ["json", "dot", "ir"])]
    proto: bool,
}

#[derive(Args)]
struct RunArgs {
    #[command(flatten)]
    m: ModelArgs,
    /// Input tensor as .npy: `X.npy` binds to the first graph input, `NAME=X.npy` to a named one.
    #[arg(long, required = true, value_name = "[NAME=]FILE.npy")]
    input: Vec<String>,
    /// Directory for the outputs: `<k>.npy` for the k-th graph output (0-based).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Print the outputs written (path, name, type) and the run time as JSON.
    #[arg(long)]
    json: bool,
    /// Time every node and print where the time goes (per op kind, slowest nodes).
    #[arg(long)]
    profile: bool,
    /// Round convolution and matrix weights and biases to float16 first: what a model with
    /// float16 weights and float32 arithmetic (`trellis compile --precision fp16`) computes.
    #[arg(long, conflicts_with = "fp16")]
    fp16_weights: bool,
    /// Run in float16 storage: every constant, graph input and node output rounded to
    /// float16, arithmetic inside each node in float32 — what a float16 ONNX model
    /// (`trellis compile --precision fp16` for a TensorRT board) computes.
    #[arg(long)]
    fp16: bool,
}

/// A failure with its exit status.
struct Failure {
    code: u8,
    err: anyhow::Error,
}

fn bad(err: impl Into<anyhow::Error>) -> Failure {
    Failure {
        code: 2,
        err: err.into(),
    }
}

fn internal(err: impl Into<anyhow::Error>) -> Failure {
    Failure {
        code: 1,
        err: err.into(),
    }
}

/// Whether a panic payload is the standard library's "failed printing to stdout" after the
/// reader of a pipe went away (`trellis … | head`).
fn is_broken_pipe(payload: &dyn std::any::Any) -> bool {
    let msg = payload
        .downcast_ref::<String>()
        .map(String::as_str)
        .or_else(|| payload.downcast_ref::<&str>().copied())
        .unwrap_or("");
    msg.contains("Broken pipe")
}

fn main() -> ExitCode {
    // a closed pipe ends the command quietly, like any Unix filter; other panics keep the
    // default report
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        if !is_broken_pipe(info.payload()) {
            default_hook(info);
        }
    }));
    let cli = Cli::parse();
    if let Err(e) = trellis_interp::isa::env_cap() {
        eprintln!("error: {e}");
        return ExitCode::from(2);
    }
    let result = std::panic::catch_unwind(|| match cli.cmd {
        Cmd::Inspect(a) => inspect(a),
        Cmd::Run(a) => run(a),
        Cmd::Localize(a) => localize::localize(a),
        Cmd::Simulate(a) => localize::simulate(a),
        Cmd::Metrics(a) => metrics::run(a),
        Cmd::Quantize(a) => quantize::run(*a),
        Cmd::Compile(a) => compile::run(*a),
        Cmd::Eval(a) => eval::run(*a),
        Cmd::Ripeness { cmd } => ripeness::run(cmd),
        Cmd::Boards { json } => list_boards(json),
        Cmd::Ops { json } => {
            list_ops(json);
            Ok(())
        }
    });
    match result {
        Ok(Ok(())) => ExitCode::SUCCESS,
        Ok(Err(f)) => {
            eprintln!("error: {:#}", f.err);
            ExitCode::from(f.code)
        }
        Err(payload) if is_broken_pipe(payload.as_ref()) => ExitCode::from(141),
        Err(_) => {
            eprintln!(
                "error: internal failure (a bug in Trellis); please report it with the model that caused it"
            );
            ExitCode::from(1)
        }
    }
}

fn list_boards(json: bool) -> Result<(), Failure> {
    let boards = trellis_backends::boards::all().map_err(internal)?;
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(&boards).map_err(internal)?
        );
        return Ok(());
    }
    for b in &boards {
        println!(
            "{:<16} {:<9} {:<22} {}",
            b.name,
            b.scheme().name(),
            b.precisions.join(","),
            b.description
        );
    }
    Ok(())
}

fn parse_shapes(specs: &[String]) -> Result<BTreeMap<String, Vec<usize>>, Failure> {
    let mut out = BTreeMap::new();
    for s in specs {
        let (name, dims) = s.split_once('=').ok_or_else(|| {
            bad(anyhow::anyhow!(
                "--input-shape {s:?}: expected NAME=DxDx…, e.g. images=1x3x320x320"
            ))
        })?;
        let dims: Result<Vec<usize>, _> = dims
            .split(['x', 'X', ','])
            .map(|d| d.trim().parse::<usize>())
            .collect();
        match dims {
            Ok(d) if !d.is_empty() && !d.contains(&0) => {
                out.insert(name.to_string(), d);
            }
            _ => {
                return Err(bad(anyhow::anyhow!(
                    "--input-shape {s:?}: dimensions must be positive integers separated by 'x'"
                )));
            }
        }
    }
    Ok(out)
}

fn open_path(path: &Path) -> Result<OnnxModel, Failure> {
    OnnxModel::open(path)
        .map_err(|e| bad(anyhow::Error::new(e).context(format!("cannot load {}", path.display()))))
}

/// `dir/name` for a file name recorded in an artefact, refusing anything that is not a
/// plain name (absolute paths, separators, `..`).
fn confined(dir: &Path, name: &str) -> Result<PathBuf, Failure> {
    let p = Path::new(name);
    let plain = p.components().count() == 1
        && matches!(p.components().next(), Some(std::path::Component::Normal(_)));
    if !plain {
        return Err(bad(anyhow::anyhow!(
            "{}: {name:?} is not a plain file name inside the folder",
            dir.display()
        )));
    }
    Ok(dir.join(p))
}

fn import(model: &OnnxModel, path: &Path, opts: ImportOptions) -> Result<Graph, Failure> {
    model.import(&opts).map_err(|e| {
        bad(anyhow::Error::new(e).context(format!("cannot import {}", path.display())))
    })
}

fn canonicalize(g: &mut Graph, dump_after: &[String]) -> Result<(), Failure> {
    let pm = trellis_passes::canonicalize();
    pm.run(g, dump_after, &mut |name, g| {
        println!("// IR after {name}");
        print!("{}", trellis_ir::print(g));
    })
    .map_err(|e| match e {
        trellis_passes::PassError::UnknownPass(..) => bad(e),
        _ => internal(e),
    })
}

fn inspect(a: InspectArgs) -> Result<(), Failure> {
    if is_tflite(&a.m.model) {
        return inspect_tflite(&a);
    }
    let p = &a.m.model;
    let is_cache = p.extension().is_some_and(|e| e == "cache");
    if a.proto || is_cache {
        let bytes = std::fs::read(p)
            .map_err(|e| bad(anyhow::anyhow!("cannot read {}: {e}", p.display())))?;
        let name = p
            .file_name()
            .map_or(String::new(), |n| n.to_string_lossy().into_owned());
        let name = if is_cache {
            name
        } else {
            format!("{name}.onnx")
        };
        let text = trellis_backends::tensorrt::dump(&name, &bytes).map_err(|e| {
            bad(anyhow::Error::new(e).context(format!("cannot read {}", p.display())))
        })?;
        print!("{text}");
        return Ok(());
    }
    let record = quantize::quantized_record(&a.m.model)?;
    let onnx = record.as_ref().map_or(a.m.model.clone(), |r| r.0.clone());
    let model = open_path(&onnx)?;
    let mut shapes = parse_shapes(&a.m.input_shape)?;
    if let Some((_, rec)) = &record {
        shapes.extend(rec.input_shapes.clone());
    }
    let opts = ImportOptions {
        input_shapes: shapes,
        ..Default::default()
    };
    let mut g = import(&model, &onnx, opts)?;
    if !a.raw || record.is_some() {
        canonicalize(&mut g, &a.dump_after)?;
    }
    if let Some((_, rec)) = &record {
        quantize::apply_record(&mut g, rec, &a.m.model)?;
    }
    if a.dot {
        print!("{}", dot(&g));
        return Ok(());
    }
    let summary = summarize(&g, &model, &onnx);
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&summary).map_err(internal)?
        );
    } else {
        print!("{}", render_summary(&summary));
    }
    if a.ir {
        print!("{}", trellis_ir::print(&g));
    }
    Ok(())
}

/// Whether a path is a TFLite flatbuffer (by extension or file identifier).
fn is_tflite(p: &Path) -> bool {
    if p.extension().is_some_and(|e| e == "tflite") {
        return true;
    }
    let mut head = [0u8; 8];
    std::fs::File::open(p)
        .and_then(|mut f| std::io::Read::read_exact(&mut f, &mut head))
        .is_ok()
        && &head[4..8] == b"TFL3"
}

/// `trellis inspect model.tflite`: the canonical dump, or the Edge TPU prediction.
fn inspect_tflite(a: &InspectArgs) -> Result<(), Failure> {
    use trellis_backends::tflite;
    let p = &a.m.model;
    let bytes = std::fs::read(p).map_err(|e| bad(anyhow::anyhow!("{}: {e}", p.display())))?;
    let m = tflite::model::read(&bytes)
        .map_err(|e| bad(anyhow::Error::new(e).context(format!("cannot read {}", p.display()))))?;
    let name = p
        .file_name()
        .map_or("model.tflite".into(), |n| n.to_string_lossy().into_owned());
    if a.edgetpu {
        let r = tflite::edgetpu::analyse(&m, bytes.len() as u64, a.cache_bytes);
        if a.json {
            println!("{}", serde_json::to_string_pretty(&r).map_err(internal)?);
        } else {
            print!("{}", r.summary(&name));
            println!();
            print!("{}", r.log(&name));
        }
        return Ok(());
    }
    if a.json {
        return Err(bad(anyhow::anyhow!(
            "--json for a .tflite file goes with --edgetpu; the dump itself is text"
        )));
    }
    print!("{}", tflite::model::dump(&m));
    Ok(())
}

fn shape_str(s: &[usize]) -> String {
    s.iter()
        .map(|d| d.to_string())
        .collect::<Vec<_>>()
        .join("x")
}

fn summarize(g: &Graph, model: &OnnxModel, path: &Path) -> serde_json::Value {
    let io = |vs: &[trellis_ir::ValueId]| -> Vec<serde_json::Value> {
        vs.iter()
            .map(|&v| {
                let val = g.value(v);
                json!({"name": val.name, "dtype": val.ty.dtype.to_string(), "shape": val.ty.shape})
            })
            .collect()
    };
    let mut by_kind: BTreeMap<&str, usize> = BTreeMap::new();
    let mut nodes = Vec::new();
    let order = g.topo_order().unwrap_or_default();
    for &n in &order {
        let node = g.node(n);
        *by_kind.entry(node.op.kind()).or_default() += 1;
        let c = trellis_ir::node_cost(g, n);
        let out = g.value(node.outputs[0]);
        nodes.push(json!({
            "name": node.name, "op": node.op.kind(), "output": out.name,
            "shape": out.ty.shape, "params": c.params, "macs": c.macs, "flops": c.flops,
        }));
    }
    let total = trellis_ir::graph_cost(g);
    let mut warnings = Vec::new();
    if model.opset() < 9 {
        warnings.push(format!(
            "opset {} predates 9; Trellis reads it on a best-effort basis",
            model.opset()
        ));
    }
    for &n in &order {
        let node = g.node(n);
        if matches!(node.op, Op::BatchNorm { .. }) {
            warnings.push(format!(
                "node {:?}: BatchNorm without a preceding convolution stays unfolded",
                node.name
            ));
        }
    }
    json!({
        "model": path.display().to_string(),
        "graph": g.name,
        "opset": model.opset(),
        "producer": model.producer(),
        "inputs": io(g.inputs()),
        "outputs": io(g.outputs()),
        "ops": by_kind,
        "nodes": nodes,
        "total": {"nodes": order.len(), "params": total.params, "macs": total.macs, "flops": total.flops},
        "warnings": warnings,
    })
}

fn human(n: u64) -> String {
    let f = n as f64;
    if f >= 1e9 {
        format!("{:.2} G", f / 1e9)
    } else if f >= 1e6 {
        format!("{:.2} M", f / 1e6)
    } else if f >= 1e3 {
        format!("{:.1} k", f / 1e3)
    } else {
        n.to_string()
    }
}

fn render_summary(s: &serde_json::Value) -> String {
    use std::fmt::Write;
    let mut o = String::new();
    let u = |v: &serde_json::Value| v.as_u64().unwrap_or(0);
    let _ = writeln!(o, "model    {}", s["model"].as_str().unwrap_or(""));
    let _ = writeln!(
        o,
        "graph    {}  (opset {}, producer {:?})",
        s["graph"].as_str().unwrap_or(""),
        s["opset"],
        s["producer"].as_str().unwrap_or("")
    );
    for (label, key) in [("input ", "inputs"), ("output", "outputs")] {
        for v in s[key].as_array().into_iter().flatten() {
            let shape: Vec<usize> = serde_json::from_value(v["shape"].clone()).unwrap_or_default();
            let _ = writeln!(
                o,
                "{label}   {} {}[{}]",
                v["name"].as_str().unwrap_or(""),
                v["dtype"].as_str().unwrap_or(""),
                shape_str(&shape)
            );
        }
    }
    let t = &s["total"];
    let _ = writeln!(o, "nodes    {}", u(&t["nodes"]));
    let _ = writeln!(
        o,
        "params   {} ({} as f32)",
        u(&t["params"]),
        human(u(&t["params"]) * 4) + "B"
    );
    let _ = writeln!(o, "MACs     {} ({})", u(&t["macs"]), human(u(&t["macs"])));
    let _ = writeln!(o, "FLOPs    {} ({})", u(&t["flops"]), human(u(&t["flops"])));
    let _ = writeln!(o, "\nops by kind");
    for (k, v) in s["ops"].as_object().into_iter().flatten() {
        let _ = writeln!(o, "  {k:<20} {}", v);
    }
    let _ = writeln!(
        o,
        "\n  {:<40} {:<18} {:<18} {:>10} {:>14}",
        "node", "op", "output shape", "params", "MACs"
    );
    for n in s["nodes"].as_array().into_iter().flatten() {
        let shape: Vec<usize> = serde_json::from_value(n["shape"].clone()).unwrap_or_default();
        let _ = writeln!(
            o,
            "  {:<40} {:<18} {:<18} {:>10} {:>14}",
            n["name"].as_str().unwrap_or(""),
            n["op"].as_str().unwrap_or(""),
            shape_str(&shape),
            u(&n["params"]),
            u(&n["macs"])
        );
    }
    let warnings = s["warnings"].as_array().cloned().unwrap_or_default();
    if !warnings.is_empty() {
        let _ = writeln!(o, "\nwarnings");
        for w in warnings {
            let _ = writeln!(o, "  {}", w.as_str().unwrap_or(""));
        }
    }
    o
}

fn dot(g: &Graph) -> String {
    use std::fmt::Write;
    let mut o = String::from(
        "digraph trellis {\n  rankdir=TB;\n  node [shape=box, fontname=\"monospace\"];\n",
    );
    let order = g.topo_order().unwrap_or_default();
    let esc = |s: &str| s.replace('\\', "\\\\").replace('"', "\\\"");
    for &i in g.inputs() {
        let v = g.value(i);
        let _ = writeln!(
            o,
            "  \"v:{}\" [label=\"{}\\n{}\", shape=ellipse];",
            esc(&v.name),
            esc(&v.name),
            v.ty
        );
    }
    for &n in &order {
        let node = g.node(n);
        let _ = writeln!(
            o,
            "  \"n:{}\" [label=\"{}\\n{}\"];",
            esc(&node.name),
            esc(&node.name),
            node.op.kind()
        );
    }
    for &n in &order {
        let node = g.node(n);
        for &i in &node.inputs {
            let v = g.value(i);
            let src = match g.producer(i) {
                Some(p) => format!("n:{}", esc(&g.node(p).name)),
                None if g.inputs().contains(&i) => format!("v:{}", esc(&v.name)),
                None => continue, // constants are not drawn
            };
            let _ = writeln!(
                o,
                "  \"{src}\" -> \"n:{}\" [label=\"{}\"];",
                esc(&node.name),
                v.ty
            );
        }
    }
    for &out in g.outputs() {
        let v = g.value(out);
        let _ = writeln!(
            o,
            "  \"out:{}\" [label=\"{}\", shape=ellipse];",
            esc(&v.name),
            esc(&v.name)
        );
        if let Some(p) = g.producer(out) {
            let _ = writeln!(
                o,
                "  \"n:{}\" -> \"out:{}\";",
                esc(&g.node(p).name),
                esc(&v.name)
            );
        }
    }
    o.push_str("}\n");
    o
}

fn run(a: RunArgs) -> Result<(), Failure> {
    let record = quantize::quantized_record(&a.m.model)?;
    let onnx = record.as_ref().map_or(a.m.model.clone(), |r| r.0.clone());
    if record.is_some() && a.profile {
        return Err(bad(anyhow::anyhow!(
            "--profile times the FP32 interpreter; give the ONNX model, not a quantised folder"
        )));
    }
    let model = open_path(&onnx)?;
    let names = model.input_names();
    // Bind inputs to names; an unnamed one goes to the first graph input.
    let mut bound: BTreeMap<String, Tensor> = BTreeMap::new();
    for spec in &a.input {
        let (name, file) = match spec.split_once('=') {
            Some((n, f)) => (n.to_string(), f.to_string()),
            None => {
                let first = names.first().ok_or_else(|| {
                    bad(anyhow::anyhow!(
                        "the model has no inputs to bind {spec:?} to"
                    ))
                })?;
                (first.clone(), spec.clone())
            }
        };
        if !names.contains(&name) {
            return Err(bad(anyhow::anyhow!(
                "--input {spec}: the model has no input {name:?} (inputs: {})",
                names.join(", ")
            )));
        }
        let bytes = std::fs::read(&file)
            .map_err(|e| bad(anyhow::anyhow!("--input {spec}: cannot read {file}: {e}")))?;
        let t =
            npy::read(&bytes).map_err(|e| bad(anyhow::anyhow!("--input {spec}: {file}: {e}")))?;
        if bound.insert(name.clone(), t).is_some() {
            return Err(bad(anyhow::anyhow!("input {name:?} is given twice")));
        }
    }
    let hints = bound
        .iter()
        .map(|(n, t)| (n.clone(), t.shape.clone()))
        .collect();
    let mut shapes = parse_shapes(&a.m.input_shape)?;
    if let Some((_, rec)) = &record {
        shapes.extend(rec.input_shapes.clone());
    }
    let opts = ImportOptions {
        input_shapes: shapes,
        shape_hints: hints,
    };
    let mut g = import(&model, &onnx, opts)?;
    canonicalize(&mut g, &[])?;
    if let Some((_, rec)) = &record {
        quantize::apply_record(&mut g, rec, &a.m.model)?;
    }
    if a.fp16_weights || a.fp16 {
        if record.is_some() {
            return Err(bad(anyhow::anyhow!(
                "--fp16 and --fp16-weights apply to a float model, not a quantised folder"
            )));
        }
        if a.fp16 {
            trellis_interp::fp16::round_constants(&mut g);
        } else {
            trellis_interp::fp16::round_weights(&mut g);
        }
    }
    let prepared = record.as_ref().map(|(_, rec)| rec.scheme.prepare(&g));
    let mut inputs = Vec::new();
    for &i in g.inputs() {
        let val = g.value(i);
        let t = bound.remove(&val.name).ok_or_else(|| {
            bad(anyhow::anyhow!(
                "input {:?} ({}) is not given; pass --input {}=FILE.npy",
                val.name,
                val.ty,
                val.name
            ))
        })?;
        let t = if t.dtype != val.ty.dtype && t.dtype.is_float() && val.ty.dtype.is_float() {
            t.cast(val.ty.dtype)
        } else {
            t
        };
        if t.ty() != val.ty {
            return Err(bad(anyhow::anyhow!(
                "input {:?} must be {} but the .npy holds {}",
                val.name,
                val.ty,
                t.ty()
            )));
        }
        inputs.push(t);
    }
    let threads = a.threads.unwrap_or(0);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(internal)?;
    let started = std::time::Instant::now();
    let (outs, times) = pool
        .install(|| {
            if let (Some((_, rec)), Some(p)) = (&record, &prepared) {
                rec.scheme
                    .execute(p, &rec.keep_float, &inputs, None)
                    .map(|o| (o, None))
            } else if a.fp16 {
                trellis_interp::fp16::run_f16_storage(&g, &inputs).map(|o| (o, None))
            } else if a.profile {
                trellis_interp::run_profiled(&g, &inputs).map(|(o, t)| (o, Some(t)))
            } else {
                trellis_interp::run(&g, &inputs).map(|o| (o, None))
            }
        })
        .map_err(|e| internal(anyhow::Error::new(e).context("the interpreter failed")))?;
    let elapsed_ms = started.elapsed().as_secs_f64() * 1e3;
    let files: Vec<(String, Vec<u8>)> = outs
        .iter()
        .enumerate()
        .map(|(k, t)| {
            let t = if t.dtype.is_float() {
                t.cast(trellis_ir::DType::F32)
            } else {
                t.clone()
            };
            npy::write(&t).map(|b| (format!("{k}.npy"), b))
        })
        .collect::<Result<_, _>>()
        .map_err(|e| internal(anyhow::anyhow!(e)))?;
    output::write_all(&a.out, &files)
        .with_context(|| format!("cannot write outputs to {}", a.out.display()))
        .map_err(internal)?;
    let written: Vec<serde_json::Value> = g
        .outputs()
        .iter()
        .enumerate()
        .map(|(k, &o)| {
            let v = g.value(o);
            json!({"path": a.out.join(format!("{k}.npy")).display().to_string(), "name": v.name,
                   "dtype": v.ty.dtype.to_string(), "shape": v.ty.shape})
        })
        .collect();
    if a.json {
        let threads = pool.current_num_threads();
        let mut doc = json!({"outputs": written, "run_ms": elapsed_ms, "threads": threads});
        if let Some(times) = &times {
            doc["profile"] = times
                .iter()
                .map(|t| {
                    let node = g.node(t.node);
                    json!({"node": node.name, "op": node.op.kind(), "ms": t.time.as_secs_f64() * 1e3})
                })
                .collect();
        }
        println!("{doc}");
    } else {
        for (w, &o) in written.iter().zip(g.outputs()) {
            println!(
                "{}  {}  {}",
                w["path"].as_str().unwrap_or(""),
                g.value(o).name,
                g.value(o).ty
            );
        }
        println!(
            "ran in {elapsed_ms:.1} ms on {} threads",
            pool.current_num_threads()
        );
        if let Some(times) = &times {
            for line in trellis::profile::render(&g, times, 15) {
                println!("{line}");
            }
        }
    }
    Ok(())
}

fn list_ops(json: bool) {
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(&trellis_frontend::SUPPORTED_OPS).unwrap_or_default()
        );
    } else {
        for op in trellis_frontend::SUPPORTED_OPS {
            println!("{op}");
        }
    }
}
