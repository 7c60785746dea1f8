//! `trellis bench`: a model's latency in the interpreter (the work is
//! `trellis_pipeline::bench`'s).

use crate::{Failure, ModelArgs};
use clap::Args;
use clap::builder::PossibleValuesParser;
use serde_json::json;
use trellis_backends::Numerics;
use trellis_pipeline::bench::{BenchJob, BenchOutcome};
use trellis_pipeline::run::{FloatForm, RunJob};

/// Arguments of `trellis bench`.
#[derive(Args)]
#[command(
    after_long_help = "Load and prepare once (import, canonicalise, a quantised folder's weights), \
run --warmup untimed runs, then --runs timed ones, one at a time, in the numerics asked. \
Latency is the interpreter's execution alone (no file reading or writing). MODEL may also \
be a compile bundle (FINN: its streamlined model; TensorRT fp32/fp16: its FP32 model in \
those numerics). peak_rss_bytes \
is the process' peak resident memory (Linux VmHWM), loading included.\n\n\
Examples:\n  trellis bench models/rg2c_cnv --threads 1\n  \
trellis bench models/rg2c_cnv --profile\n  \
trellis quantize models/rg2c_cnv --scheme tflite --calib models/data/rg2c/calib --out q\n  \
trellis bench q --board cpu-tflite --json"
)]
pub(crate) struct BenchArgs {
    #[command(flatten)]
    m: ModelArgs,
    /// Input tensor as .npy: `X.npy` binds to the first graph input, `NAME=X.npy` to a
    /// named one [default: random, in the model's input range: a random image through the
    /// card's or folder's preprocessing, else uniform in [0, 1)].
    #[arg(long, value_name = "[NAME=]FILE.npy")]
    input: Vec<String>,
    /// Numerics: fp32, fp16 (float16 storage) for a float model; tflite, edgetpu,
    /// tensorrt, dpu name a quantised folder's scheme (checked) [default: fp32, or the
    /// quantised folder's scheme].
    #[arg(long, value_parser = PossibleValuesParser::new(Numerics::NAMES))]
    precision: Option<String>,
    /// Run in a board's numerics (see `trellis boards`): its float precision on a float
    /// model, its scheme on a quantised folder of that scheme, a QONNX model's own
    /// quantisers on a board that streams them (zcu104-finn).
    #[arg(long, value_name = "NAME", conflicts_with = "precision")]
    board: Option<String>,
    /// For a quantised folder: time its Q/DQ simulation instead of the exact integer
    /// execution.
    #[arg(long)]
    qdq: bool,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Timed runs.
    #[arg(long, default_value_t = 50)]
    runs: usize,
    /// Untimed runs before them.
    #[arg(long, default_value_t = 5)]
    warmup: usize,
    /// Seed of the random inputs.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// After the timed runs, as many profiled ones: the median time of every node, by op
    /// kind and slowest first (FP32, or a quantised folder's integer execution).
    #[arg(long)]
    profile: bool,
    /// Write the inputs every run took as `<k>.npy` (k-th graph input) into DIR, to time
    /// another runtime on the same data.
    #[arg(long, value_name = "DIR")]
    save_inputs: Option<std::path::PathBuf>,
    /// Print JSON: runs, min_ms, median_ms, p90_ms, max_ms, mean_ms, throughput_per_s,
    /// peak_rss_bytes, threads, numerics, latencies_ms (and profile).
    #[arg(long)]
    json: bool,
}

/// `trellis bench`.
pub(crate) fn run(a: BenchArgs) -> Result<(), Failure> {
    let pool = trellis_pipeline::rayon_pool(a.threads)?;
    let job = BenchJob {
        run: RunJob {
            model: a.m.model.clone(),
            inputs: a.input.clone(),
            input_shapes: a.m.input_shape.clone(),
            float: FloatForm::Fp32,
            profile: a.profile,
            qdq: a.qdq,
        },
        numerics: a.precision.as_deref().and_then(Numerics::parse),
        board: a.board.clone(),
        runs: a.runs,
        warmup: a.warmup,
        seed: a.seed,
    };
    let bars = trellis::progress::Bars::default();
    let outcome = pool.install(|| trellis_pipeline::bench::bench(&job, &bars))?;
    let threads = pool.current_num_threads();
    if let Some(dir) = &a.save_inputs {
        let files = outcome
            .inputs
            .iter()
            .enumerate()
            .map(|(k, t)| trellis::npy::write(t).map(|b| (format!("{k}.npy"), b)))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| crate::internal(anyhow::anyhow!(e)))?;
        trellis::output::write_all(dir, &files)
            .map_err(|e| crate::bad(anyhow::anyhow!("cannot write {}: {e}", dir.display())))?;
    }
    if a.json {
        println!("{}", crate::pretty(&doc(&outcome, threads))?);
        return Ok(());
    }
    let s = &outcome.stats;
    let model = a.m.model.display();
    println!(
        "{model}: {} on {threads} thread{}, {} runs after {} warm-up{}",
        outcome.numerics,
        if threads == 1 { "" } else { "s" },
        s.runs,
        a.warmup,
        if outcome.random_inputs.is_empty() {
            String::new()
        } else {
            format!(" (random inputs: {})", outcome.random_inputs.join(", "))
        }
    );
    println!(
        "  latency ms: min {:.3}  median {:.3}  p90 {:.3}  max {:.3}  mean {:.3}",
        s.min_ms, s.median_ms, s.p90_ms, s.max_ms, s.mean_ms
    );
    println!("  throughput: {:.2} inferences/s", s.throughput_per_s);
    if let Some(b) = outcome.peak_rss_bytes {
        println!("  peak memory: {:.1} MiB", b as f64 / (1u64 << 20) as f64);
    }
    if let Some(p) = &outcome.profile {
        let g = &outcome.loaded.graph;
        let times: Vec<trellis_interp::NodeTime> = p
            .iter()
            .map(|n| trellis_interp::NodeTime {
                node: n.id,
                time: std::time::Duration::from_secs_f64(n.ms / 1e3),
            })
            .collect();
        for line in trellis::profile::render(g, &times, 15) {
            println!("{line}");
        }
    }
    Ok(())
}

/// The `--json` document.
fn doc(o: &BenchOutcome, threads: usize) -> serde_json::Value {
    let mut d = serde_json::to_value(&o.stats).unwrap_or_default();
    d["peak_rss_bytes"] = json!(o.peak_rss_bytes);
    d["threads"] = json!(threads);
    d["numerics"] = json!(o.numerics);
    d["random_inputs"] = json!(o.random_inputs);
    d["latencies_ms"] = json!(o.latencies_ms);
    if let Some(p) = &o.profile {
        d["profile"] = json!(p);
    }
    d
}
