//! `trellis`: deploy detectors and classifiers to the boards agricultural robots carry.
//!
//! The command line is argument parsing and printing; the work is `trellis-pipeline`'s.
//! Exit status: 0 on success, 2 on bad input (malformed model, unsupported op, wrong
//! shapes, missing or hostile files), 1 on an internal failure.

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use serde_json::json;
use std::path::PathBuf;
use std::process::ExitCode;
use trellis::npy;
use trellis_frontend::ImportOptions;
use trellis_pipeline::dumps::Dumps;
use trellis_pipeline::{PipelineError, inspect as insp, model};

mod bench;
mod compile;
mod deploy;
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
with a reference interpreter, and emits the artefact each board loads.\n\n\
Exit status: 0 success, 2 bad input, 1 internal error.",
    after_long_help = "Environment:\n  TRELLIS_ISA=avx512|avx2|portable  cap the instruction set of the interpreter's kernels \
(default: the best the CPU offers). Every level computes the same bits; the cap exists to prove it.\n  \
TRELLIS_BOARDS=DIR  a folder of extra board profiles (*.toml), validated as the built-in ones."
)]
struct Cli {
    /// No progress bars and no log messages but errors.
    #[arg(
        short,
        long,
        global = true,
        conflicts_with = "verbose",
        help_heading = "Global options"
    )]
    quiet: bool,
    /// Log what each step does (-v), and how (-vv); RUST_LOG=target=level overrides.
    #[arg(short, long, global = true, action = clap::ArgAction::Count, help_heading = "Global options")]
    verbose: u8,
    /// Memory budget for models and runs: SIZE (`512M`, `8G`, binary units), a share of
    /// physical memory (`50%`) or `none`. A model whose initialisers, constants or run
    /// (constants + peak activations + kernel scratch) would exceed it is refused with
    /// exit 2 and the figure it needs, before the memory is taken [default: 75% of
    /// physical memory].
    #[arg(long, global = true, value_name = "SIZE", value_parser = trellis::parse_memory, help_heading = "Global options")]
    max_memory: Option<trellis::MemoryLimit>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Summarise a model: inputs, outputs, opset, ops by kind, parameters and MACs per node.
    Inspect(InspectArgs),
    /// Run a model with the FP32 reference interpreter and write its outputs as .npy files.
    Run(RunArgs),
    /// Time a model in the interpreter: load and prepare once, warm up, then time each
    /// run (min, median, p90, max latency, throughput, peak memory; --profile per node).
    Bench(Box<bench::BenchArgs>),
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
    /// Deploy one model to many boards in one run: import and calibrate once, build every
    /// board's bundle (each what `compile` writes), and compare the boards' accuracy,
    /// speed and size in summary.json, summary.md and summary.svg.
    Deploy(Box<deploy::DeployArgs>),
    /// The HSV ripeness classifier (thesis §3.2.4.2): fit its hue → class map from
    /// labelled boxes, or score it.
    Ripeness {
        #[command(subcommand)]
        cmd: ripeness::RipenessCmd,
    },
    /// List the boards Trellis deploys to, with their target and precisions
    /// (TRELLIS_BOARDS adds profiles).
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
    /// List the passes: every pass Trellis has, or the pipeline a board runs.
    Passes {
        /// The board whose pipeline to list (a name, or a profile FILE.toml).
        #[arg(long)]
        board: Option<String>,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Print a shell completion script, e.g. `trellis completions bash >
    /// ~/.local/share/bash-completion/completions/trellis`.
    Completions {
        /// The shell.
        shell: clap_complete::Shell,
    },
    /// Write the manual pages (trellis.1 and one per command, e.g. trellis-deploy.1), or
    /// print trellis.1 without --out.
    Man {
        /// Folder for the pages (e.g. ~/.local/share/man/man1).
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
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

/// `--dump-before` / `--dump-after`, shared by the commands that run passes.
#[derive(Args, Clone)]
pub(crate) struct DumpArgs {
    /// Print the IR before the named pass (repeatable; the pass must be in this
    /// command's pipeline: `trellis passes --board NAME`).
    #[arg(long = "dump-before", value_name = "PASS")]
    pub dump_before: Vec<String>,
    /// Print the IR after the named pass (repeatable).
    #[arg(long = "dump-after", value_name = "PASS")]
    pub dump_after: Vec<String>,
}

impl DumpArgs {
    pub(crate) fn dumps(&self) -> Dumps {
        Dumps::new(&self.dump_before, &self.dump_after)
    }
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
    #[command(flatten)]
    dumps: DumpArgs,
    /// For a .tflite file: predict the Edge TPU compiler's partition instead of dumping.
    #[arg(long = "edgetpu")]
    partition: bool,
    /// Edge TPU parameter cache assumed by --edgetpu, in bytes.
    #[arg(long, default_value_t = 8 << 20)]
    cache_bytes: u64,
    /// Print the ONNX file's canonical protobuf dump (nodes, attributes, initialisers)
    /// without importing it: reads any ONNX, e.g. a bundle's model_qdq.onnx.
    #[arg(long, conflicts_with_all = ["json", "dot", "ir"])]
    proto: bool,
    /// For a bundle folder written by `compile` (or a board's folder of `deploy`): print
    /// its performance prediction (latency, FPS, what bounds it, the costliest ops; all
    /// ops with --json).
    #[arg(long, conflicts_with_all = ["dot", "ir", "proto", "partition"])]
    perf: bool,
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
    /// Time every node and print where the time goes (per op kind, slowest nodes): FP32,
    /// or a quantised folder's exact integer execution.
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
    /// For a quantised folder: run its Q/DQ simulation (float between quantise-dequantise
    /// pairs: what its model_qdq.onnx computes in onnxruntime) instead of the scheme's
    /// exact integer execution.
    #[arg(long)]
    qdq: bool,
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

impl From<PipelineError> for Failure {
    fn from(e: PipelineError) -> Self {
        Failure {
            code: if e.is_bad_input() { 2 } else { 1 },
            // The message already holds its causes.
            err: anyhow::anyhow!("{e}"),
        }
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
    trellis::progress::init(cli.quiet, cli.verbose);
    let limit = cli.max_memory.unwrap_or(trellis::MemoryLimit::Share(75));
    trellis_ir::budget::set_memory_budget(limit.bytes(trellis_pipeline::meminfo("MemTotal")));
    if let Err(e) = trellis_interp::isa::env_cap() {
        eprintln!("error: {e}");
        return ExitCode::from(2);
    }
    let result = std::panic::catch_unwind(|| match cli.cmd {
        Cmd::Inspect(a) => inspect(a),
        Cmd::Run(a) => run(a),
        Cmd::Bench(a) => bench::run(*a),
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
        Cmd::Passes { board, json } => list_passes(board.as_deref(), json),
        Cmd::Deploy(a) => deploy::run(*a),
        Cmd::Completions { shell } => {
            clap_complete::generate(
                shell,
                &mut <Cli as clap::CommandFactory>::command(),
                "trellis",
                &mut std::io::stdout(),
            );
            Ok(())
        }
        Cmd::Man { out } => man(out.as_deref()),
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

/// `trellis man`: the command's pages rendered by clap_mangen from its own definition.
fn man(out: Option<&std::path::Path>) -> Result<(), Failure> {
    let mut cmd = <Cli as clap::CommandFactory>::command();
    // gives each subcommand its full usage name ("trellis deploy")
    cmd.build();
    let render = |c: &clap::Command| -> Result<Vec<u8>, Failure> {
        let mut page = Vec::new();
        clap_mangen::Man::new(c.clone())
            .render(&mut page)
            .map_err(internal)?;
        Ok(page)
    };
    let Some(dir) = out else {
        use std::io::Write;
        std::io::stdout()
            .write_all(&render(&cmd)?)
            .map_err(internal)?;
        return Ok(());
    };
    let mut files = vec![("trellis.1".to_string(), render(&cmd)?)];
    for sub in cmd.get_subcommands() {
        let name = format!("trellis-{}", sub.get_name());
        let sub = sub.clone().display_name(&name);
        files.push((format!("{name}.1"), render(&sub)?));
    }
    trellis::output::write_all(dir, &files)
        .map_err(|e| bad(anyhow::anyhow!("cannot write {}: {e}", dir.display())))?;
    println!("wrote {} pages to {}", files.len(), dir.display());
    Ok(())
}

/// Pretty JSON of a value.
fn pretty(v: &impl serde::Serialize) -> Result<String, Failure> {
    serde_json::to_string_pretty(v).map_err(internal)
}

fn list_boards(json: bool) -> Result<(), Failure> {
    let boards = trellis_backends::boards::all().map_err(PipelineError::from)?;
    if json {
        println!("{}", pretty(&boards)?);
        return Ok(());
    }
    for b in &boards {
        let scheme = trellis_backends::target_of(b).scheme(b, b.default_precision());
        let precisions: Vec<String> = b.precisions.iter().map(|p| p.name()).collect();
        println!(
            "{:<16} {:<9} {:<22} {}",
            b.name,
            scheme.name(),
            precisions.join(","),
            b.description
        );
    }
    Ok(())
}

fn list_passes(board: Option<&str>, json: bool) -> Result<(), Failure> {
    let names: Vec<&str> = match board {
        Some(b) => {
            let board = trellis_backends::boards::find(b).map_err(PipelineError::from)?;
            let request = trellis_backends::Request::default();
            let p = trellis_pipeline::compile::Pipeline::for_board(board, &request)?;
            p.passes(&Default::default())
        }
        None => trellis_passes::PASSES.iter().map(|p| p.name).collect(),
    };
    let infos: Vec<&trellis_passes::PassInfo> = names
        .iter()
        .filter_map(|n| trellis_passes::pass_info(n))
        .collect();
    if json {
        println!("{}", pretty(&infos)?);
        return Ok(());
    }
    for p in infos {
        let stage = serde_json::to_value(p.stage).map_err(internal)?;
        println!(
            "{:<18} {:<13} {}{}",
            p.name,
            stage.as_str().unwrap_or(""),
            p.summary,
            if p.changes_numerics {
                " (changes numerics)"
            } else {
                ""
            }
        );
    }
    Ok(())
}

fn inspect(a: InspectArgs) -> Result<(), Failure> {
    if a.perf {
        let p = insp::bundle_performance(&a.m.model)?;
        if a.json {
            println!("{}", pretty(&serde_json::to_value(&p).map_err(internal)?)?);
        } else {
            print!("{}", p.render(15));
        }
        return Ok(());
    }
    let view = insp::ArtefactView {
        partition: a.partition,
        cache_bytes: a.cache_bytes,
        json: a.json,
        proto: a.proto,
    };
    if let Some(text) = insp::artefact_text(&a.m.model, view)? {
        print!("{text}");
        return Ok(());
    }
    let opts = ImportOptions {
        input_shapes: model::parse_shapes(&a.m.input_shape)?,
        ..Default::default()
    };
    let mut dumps = a.dumps.dumps();
    let mut pipeline = trellis_passes::canonicalize().names();
    if let Some(f) = model::quantized_folder(&a.m.model)? {
        pipeline.extend(
            trellis_passes::legalize(f.record.scheme, &f.record.keep_float)
                .iter()
                .map(|p| p.name()),
        );
    }
    dumps.check(&pipeline)?;
    let loaded = model::load(&a.m.model, opts, a.raw, &mut dumps)?;
    print!("{}", dumps.take());
    let g = &loaded.graph;
    if a.dot {
        print!("{}", insp::dot(g)?);
        return Ok(());
    }
    let summary = insp::summarize(g, &loaded.model, &loaded.onnx)?;
    if a.json {
        println!("{}", pretty(&summary)?);
    } else {
        print!("{}", insp::render_summary(&summary));
    }
    if a.ir {
        print!("{}", trellis_ir::print(g));
    }
    Ok(())
}

fn run(a: RunArgs) -> Result<(), Failure> {
    use trellis_pipeline::run::{FloatForm, RunJob};
    let job = RunJob {
        model: a.m.model.clone(),
        inputs: a.input.clone(),
        input_shapes: a.m.input_shape.clone(),
        float: if a.fp16 {
            FloatForm::Fp16Storage
        } else if a.fp16_weights {
            FloatForm::Fp16Weights
        } else {
            FloatForm::Fp32
        },
        profile: a.profile,
        qdq: a.qdq,
    };
    let pool = trellis_pipeline::rayon_pool(a.threads)?;
    let (graph, outputs, elapsed_ms, times) = if trellis_pipeline::run::is_xmodel(&a.m.model) {
        let (g, o, ms) = pool.install(|| trellis_pipeline::run::run_xmodel(&job))?;
        (g, o, ms, None)
    } else {
        let o = pool.install(|| trellis_pipeline::run::run(&job))?;
        (o.loaded.graph, o.outputs, o.run_ms, o.times)
    };
    let g = &graph;
    let files: Vec<(String, Vec<u8>)> = outputs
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
    trellis::output::write_all(&a.out, &files)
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
    let threads = pool.current_num_threads();
    if a.json {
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
        return Ok(());
    }
    for (w, &o) in written.iter().zip(g.outputs()) {
        println!(
            "{}  {}  {}",
            w["path"].as_str().unwrap_or(""),
            g.value(o).name,
            g.value(o).ty
        );
    }
    println!("ran in {elapsed_ms:.1} ms on {threads} threads");
    if let Some(times) = &times {
        for line in trellis::profile::render(g, times, 15) {
            println!("{line}");
        }
    }
    Ok(())
}

fn list_ops(json: bool) {
    let qonnx = trellis_frontend::qonnx::SUPPORTED;
    if json {
        let v = serde_json::json!({
            "ai.onnx": trellis_frontend::supported_ops(),
            trellis_frontend::qonnx::DOMAINS[0]: qonnx,
        });
        println!("{}", serde_json::to_string_pretty(&v).unwrap_or_default());
    } else {
        for op in trellis_frontend::supported_ops() {
            println!("{op}");
        }
        for op in qonnx {
            println!("{op} ({})", trellis_frontend::qonnx::DOMAINS.join(", "));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::Cli;
    use clap::CommandFactory;

    /// The book's section for `trellis NAME…`: from its heading (`## \`trellis NAME`) to
    /// the next heading of the same level.
    fn section<'a>(book: &'a str, path: &str) -> Option<&'a str> {
        let start = book.match_indices("\n## ").map(|(i, _)| i + 1).find(|&i| {
            let line = book[i..].lines().next().unwrap_or("");
            line.contains(&format!("`trellis {path}`"))
                || line.contains(&format!("`trellis {path} "))
        })?;
        let rest = &book[start + 3..];
        let end = rest.find("\n## ").map_or(rest.len(), |e| e + 1);
        Some(&rest[..end])
    }

    /// Every command, sub-command and long option clap defines is in the book's CLI
    /// reference, each option in its command's section (the global ones in the
    /// introduction), so the reference cannot fall behind the binary.
    #[test]
    fn the_book_documents_every_command_and_option() {
        let book = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/book/src/cli.md"))
            .expect("book/src/cli.md");
        let intro = &book[..book.find("\n## ").unwrap_or(book.len())];
        let cli = Cli::command();
        let mut missing = Vec::new();
        for arg in cli.get_arguments() {
            if let Some(long) = arg.get_long()
                && !intro.contains(&format!("`--{long}"))
            {
                missing.push(format!("--{long} (global, in the introduction)"));
            }
        }
        let mut commands: Vec<(String, &clap::Command)> = Vec::new();
        for c in cli.get_subcommands() {
            let subs: Vec<&clap::Command> = c.get_subcommands().collect();
            if subs.is_empty() {
                commands.push((c.get_name().to_string(), c));
            }
            for s in subs {
                commands.push((format!("{} {}", c.get_name(), s.get_name()), s));
            }
        }
        for (path, c) in commands {
            if path == "help" {
                continue;
            }
            let Some(text) = section(&book, &path) else {
                missing.push(format!("a section for `trellis {path}`"));
                continue;
            };
            for arg in c.get_arguments().filter(|a| !a.is_global_set()) {
                if let Some(long) = arg.get_long()
                    && long != "help"
                    && !text.contains(&format!("--{long}"))
                {
                    missing.push(format!("trellis {path} --{long}"));
                }
            }
        }
        assert!(
            missing.is_empty(),
            "book/src/cli.md lacks:\n  {}",
            missing.join("\n  ")
        );
    }
}

/// mimalloc keeps the pages of freed activations for the next node's outputs, where the
/// system allocator handed large blocks back to the kernel and every inference paid the
/// page faults again (a fifth of the integer interpreter's time; book: Benchmarks).
#[global_allocator]
static ALLOC: mimalloc::MiMalloc = mimalloc::MiMalloc;
