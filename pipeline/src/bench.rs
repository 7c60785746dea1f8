//! `trellis bench`: a model's latency in the interpreter, in the manner of TFLite's
//! `benchmark_model`, `trtexec` and `onnxruntime_perf_test`: load and prepare once, warm
//! up, then time each run; min, median, p90 and max latency, throughput and the process'
//! peak resident memory, and a per-node profile on request.
//!
//! Inputs are the user's `.npy` files, or random ones in the model's input range: a random
//! RGB image through the model's preprocessing (the card's, or a quantised folder's
//! `preprocess.json`) where its output shape is the input's, else uniform values in
//! `[0, 1)` (floats) or `[0, 127]` (integers), from a fixed seed.

use crate::model::Loaded;
use crate::run::{self, RunJob};
use crate::{Result, bad};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::cell::RefCell;
use std::collections::BTreeMap;
use std::time::Instant;
use trellis_backends::Numerics;
use trellis_ir::{Tensor, ValueId};
use trellis_perception::preprocess::{PreprocessSpec, RgbImage};

/// What `trellis bench` is asked.
pub struct BenchJob {
    /// The model, its inputs (may leave some or all unbound) and float form, as `run`
    /// takes them.
    pub run: RunJob,
    /// Numerics asked by name (`--precision`), checked against the model.
    pub numerics: Option<Numerics>,
    /// A board whose numerics to run in (`--board`), checked against the model.
    pub board: Option<String>,
    /// Timed runs.
    pub runs: usize,
    /// Untimed runs first.
    pub warmup: usize,
    /// Seed of the random inputs.
    pub seed: u64,
}

/// Latency statistics over the timed runs, in milliseconds.
#[derive(Clone, Debug, Serialize)]
pub struct Stats {
    /// Timed runs.
    pub runs: usize,
    /// Fastest run.
    pub min_ms: f64,
    /// Median (the mean of the middle two for an even count).
    pub median_ms: f64,
    /// 90th percentile (nearest rank).
    pub p90_ms: f64,
    /// Slowest run.
    pub max_ms: f64,
    /// Mean.
    pub mean_ms: f64,
    /// Inferences per second at the median latency, one at a time.
    pub throughput_per_s: f64,
}

impl Stats {
    /// The statistics of `ms` (at least one sample).
    pub fn of(ms: &[f64]) -> Stats {
        let mut s = ms.to_vec();
        s.sort_by(f64::total_cmp);
        let n = s.len();
        let median = if n % 2 == 1 {
            s[n / 2]
        } else {
            (s[n / 2 - 1] + s[n / 2]) / 2.0
        };
        let rank = (0.9 * n as f64).ceil() as usize;
        Stats {
            runs: n,
            min_ms: s[0],
            median_ms: median,
            p90_ms: s[rank.clamp(1, n) - 1],
            max_ms: s[n - 1],
            mean_ms: s.iter().sum::<f64>() / n as f64,
            throughput_per_s: if median > 0.0 { 1e3 / median } else { 0.0 },
        }
    }
}

/// One node's time in the profile: the median over the profiled runs.
#[derive(Clone, Debug, Serialize)]
pub struct NodeProfile {
    /// The node's id in the graph as run.
    #[serde(skip)]
    pub id: trellis_ir::NodeId,
    /// The node.
    pub node: String,
    /// Its op kind.
    pub op: &'static str,
    /// Median milliseconds.
    pub ms: f64,
}

/// What `trellis bench` measured.
pub struct BenchOutcome {
    /// The numerics it ran in (`fp32`, `tflite`, …).
    pub numerics: String,
    /// Every timed run's milliseconds, in order.
    pub latencies_ms: Vec<f64>,
    /// Their statistics.
    pub stats: Stats,
    /// The process' peak resident set (Linux' `VmHWM`: loading included), if known.
    pub peak_rss_bytes: Option<u64>,
    /// Inputs made up (names), not read from files.
    pub random_inputs: Vec<String>,
    /// The graph inputs every run took, in order.
    pub inputs: Vec<Tensor>,
    /// Per-node medians, in execution order, when profiled.
    pub profile: Option<Vec<NodeProfile>>,
    /// The model as run (for rendering the profile).
    pub loaded: Loaded,
}

/// The preprocessing of the model, folder or bundle at `path`, if it has one.
fn spec_of(path: &std::path::Path, loaded: &Loaded) -> Option<PreprocessSpec> {
    let dir = loaded.folder.as_ref().map_or(path, |f| f.dir.as_path());
    let p = dir.join("preprocess.json");
    if p.is_file() {
        return crate::data::read_spec(&p).ok();
    }
    if loaded.folder.is_some() {
        return None;
    }
    let card = crate::model::resolve(path).ok()?.card;
    crate::model::card_spec(card.as_ref()).ok().flatten()
}

/// A random tensor for input `v`, in the model's input range.
fn random_input(
    rng: &mut ChaCha8Rng,
    spec: Option<&PreprocessSpec>,
    loaded: &Loaded,
    v: ValueId,
) -> Tensor {
    let ty = &loaded.graph.value(v).ty;
    let shape = ty.shape.clone();
    let n: usize = shape.iter().product();
    if ty.dtype.is_float() {
        if let Some(spec) = spec
            && spec.validate().is_ok()
            && n > 0
            && n.is_multiple_of(spec.shape().iter().product::<usize>())
            && spec.shape()[1..] == shape[1..]
        {
            let [w, h] = spec.size;
            let mut data = Vec::with_capacity(n);
            while data.len() < n {
                let img = RgbImage {
                    width: w,
                    height: h,
                    data: (0..w * h * 3).map(|_| rng.random::<u8>()).collect(),
                };
                data.extend(spec.tensor(&img));
            }
            return Tensor::from_f32(shape, data).cast(ty.dtype);
        }
        let data = (0..n).map(|_| rng.random::<f32>()).collect();
        return Tensor::from_f32(shape, data).cast(ty.dtype);
    }
    let data = (0..n)
        .map(|_| f32::from(rng.random_range(0u8..128)))
        .collect();
    Tensor::from_f32(shape, data).cast(ty.dtype)
}

/// A `compile` bundle's model in the numerics that predict its board, with their label: a
/// FINN bundle's streamlined model (its thresholds compute the accelerator's integers), a
/// TensorRT bundle's FP32 model in FP32 or float16 storage; `None` when `dir` is not a
/// bundle; refused, with what to time instead, for a bundle the interpreter cannot read
/// (a `.tflite`, an xmodel's DPU program, a Q/DQ model).
fn bundle_model(
    dir: &std::path::Path,
) -> Result<Option<(std::path::PathBuf, run::FloatForm, String)>> {
    let report = dir.join("report.json");
    if !dir.is_dir()
        || !report.is_file()
        || dir.join("quantized.json").is_file()
        || dir.join("model.onnx").is_file()
    {
        return Ok(None);
    }
    let text =
        std::fs::read_to_string(&report).map_err(|e| bad(format!("{}: {e}", report.display())))?;
    let r: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| bad(format!("{}: {e}", report.display())))?;
    let field = |k: &str| r.get(k).and_then(serde_json::Value::as_str).unwrap_or("?");
    let (target, precision, model, scheme) = (
        field("target"),
        field("precision"),
        field("model"),
        field("scheme"),
    );
    let found = |file: &str, float, label: String| {
        let p = dir.join(file);
        if p.is_file() {
            Ok(Some((p, float, label)))
        } else {
            Err(bad(format!(
                "{} is a {target} bundle without its {file}",
                dir.display()
            )))
        }
    };
    match (target, precision) {
        ("finn", _) => found(
            "model_streamlined.onnx",
            run::FloatForm::Fp32,
            format!("finn {precision} (streamlined thresholds)"),
        ),
        ("tensorrt", "fp32") => found(
            "model_fp32.onnx",
            run::FloatForm::Fp32,
            "tensorrt fp32".into(),
        ),
        ("tensorrt", "fp16") => found(
            "model_fp32.onnx",
            run::FloatForm::Fp16Storage,
            "tensorrt fp16 (float16 storage)".into(),
        ),
        _ => Err(bad(format!(
            "{} is a {target} {precision} bundle, which holds no model the interpreter times in its board's numerics; time the prediction of its numerics on the quantised folder instead: `trellis quantize {model} --scheme {scheme} --calib DATA --out Q`, then `trellis bench Q{}`",
            dir.display(),
            if scheme == "tensorrt" { " --qdq" } else { "" }
        ))),
    }
}

fn needs_quantizing(job: &BenchJob, scheme: &str) -> crate::PipelineError {
    let what = job.board.as_deref().unwrap_or("--precision");
    bad(format!(
        "{what} runs in {scheme} integer numerics, which a float model has only once quantised: run `trellis quantize {} --scheme {scheme} --calib DATA --out Q`, then `trellis bench Q`",
        job.run.model.display()
    ))
}

/// The run job for the numerics asked: the float form for a float model, the folder's
/// scheme for a quantised one (checked against the board's or `--precision`'s), and
/// the scheme a QONNX model must carry its own quantisers for (a board that streams
/// them). A model folder runs its `model.onnx`.
fn resolve(job: &BenchJob) -> Result<(RunJob, Option<&'static str>, Option<String>)> {
    if let Some((model, float, label)) = bundle_model(&job.run.model)? {
        if job.numerics.is_some() || job.board.is_some() || job.run.qdq {
            return Err(bad(format!(
                "{} is a compile bundle: it runs in its board's numerics ({label}); --precision, --board and --qdq apply to a model or a quantised folder",
                job.run.model.display()
            )));
        }
        let run = RunJob {
            model,
            inputs: job.run.inputs.clone(),
            input_shapes: job.run.input_shapes.clone(),
            float,
            profile: job.run.profile,
            qdq: false,
        };
        return Ok((run, None, Some(label)));
    }
    let (board, numerics) = crate::eval::asked_numerics(job.board.as_deref(), job.numerics)?;
    let folder = crate::model::quantized_folder(&job.run.model)?;
    let model = if folder.is_none() && job.run.model.is_dir() {
        crate::model::resolve(&job.run.model)?.onnx
    } else {
        job.run.model.clone()
    };
    let mut run = RunJob {
        model,
        inputs: job.run.inputs.clone(),
        input_shapes: job.run.input_shapes.clone(),
        float: job.run.float,
        profile: job.run.profile,
        qdq: job.run.qdq,
    };
    let asked = job.board.clone().unwrap_or_else(|| "--precision".into());
    let mut own = None;
    match (numerics, &folder) {
        (None, _) => {}
        (Some(Numerics::Quantized(s)), Some(f)) if f.record.scheme == s => {}
        (Some(Numerics::Quantized(s)), Some(f)) => {
            return Err(bad(format!(
                "{asked} runs in {} numerics but {} is quantised for {}",
                s.name(),
                job.run.model.display(),
                f.record.scheme.name()
            )));
        }
        (Some(n), Some(f)) => {
            return Err(bad(format!(
                "{asked} runs in {} but {} is quantised for {} (bench the float model for float numerics)",
                n.label(),
                job.run.model.display(),
                f.record.scheme.name()
            )));
        }
        (Some(Numerics::Fp32), None) => run.float = run::FloatForm::Fp32,
        (Some(Numerics::Fp16Storage), None) => run.float = run::FloatForm::Fp16Storage,
        (Some(Numerics::Fp16Weights), None) => run.float = run::FloatForm::Fp16Weights,
        (Some(Numerics::Quantized(s)), None) => {
            if board
                .as_ref()
                .is_some_and(|b| trellis_backends::target_of(b).reads_qonnx())
            {
                own = Some(s.name());
            } else {
                return Err(needs_quantizing(job, s.name()));
            }
        }
    }
    Ok((run, own, None))
}

/// The process' peak resident set in bytes (Linux), else `None`.
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Loads and prepares the model once, warms up, times `job.runs` runs (in the current
/// rayon pool), then, when profiling, as many profiled runs (timed apart, so the
/// profiler's own cost stays out of the latencies); `progress` counts the runs.
pub fn bench(job: &BenchJob, progress: &dyn crate::progress::Progress) -> Result<BenchOutcome> {
    if job.runs == 0 {
        return Err(bad("--runs must be at least 1"));
    }
    const MAX_RUNS: usize = 1_000_000;
    if job.runs > MAX_RUNS || job.warmup > MAX_RUNS {
        return Err(bad(format!(
            "--runs and --warmup take at most {MAX_RUNS} runs"
        )));
    }
    let rng = RefCell::new(ChaCha8Rng::seed_from_u64(job.seed));
    let random = RefCell::new(Vec::new());
    let spec: RefCell<Option<Option<PreprocessSpec>>> = RefCell::new(None);
    let fill = |loaded: &Loaded, v: ValueId| {
        let mut spec = spec.borrow_mut();
        let spec = spec.get_or_insert_with(|| spec_of(&job.run.model, loaded));
        random.borrow_mut().push(loaded.graph.value(v).name.clone());
        random_input(&mut rng.borrow_mut(), spec.as_ref(), loaded, v)
    };
    let profile = job.run.profile;
    let (run_job, own, bundle) = resolve(job)?;
    if profile && run_job.float == run::FloatForm::Fp16Storage {
        return Err(bad(
            "--profile times the FP32 interpreter; float16 storage runs unprofiled",
        ));
    }
    let prepared = run::prepare(&run_job, Some(&fill))?;
    if let Some(scheme) = own
        && !crate::compile::carries_quantisers(&prepared.loaded.graph)
    {
        return Err(needs_quantizing(job, scheme));
    }
    let own = own.is_some();
    let total = job.warmup + job.runs * if profile { 2 } else { 1 };
    let mut done = 0;
    let mut tick = || {
        done += 1;
        progress.tick(done);
    };
    progress.start("bench", total);
    for _ in 0..job.warmup {
        prepared.execute(false)?;
        tick();
    }
    let mut latencies_ms = Vec::with_capacity(job.runs);
    for _ in 0..job.runs {
        let t = Instant::now();
        prepared.execute(false)?;
        latencies_ms.push(t.elapsed().as_secs_f64() * 1e3);
        tick();
    }
    let profile = if profile {
        let mut per_node: BTreeMap<usize, (trellis_ir::NodeId, Vec<f64>)> = BTreeMap::new();
        for _ in 0..job.runs {
            let (_, times) = prepared.execute(true)?;
            for (k, t) in times.unwrap_or_default().into_iter().enumerate() {
                per_node
                    .entry(k)
                    .or_insert((t.node, Vec::new()))
                    .1
                    .push(t.time.as_secs_f64() * 1e3);
            }
            tick();
        }
        let g = &prepared.loaded.graph;
        Some(
            per_node
                .into_values()
                .map(|(n, ms)| NodeProfile {
                    id: n,
                    node: g.node(n).name.clone(),
                    op: g.node(n).op.kind(),
                    ms: Stats::of(&ms).median_ms,
                })
                .collect(),
        )
    } else {
        None
    };
    let stats = Stats::of(&latencies_ms);
    let numerics = match bundle {
        Some(label) => label,
        None if own => "qonnx".to_string(),
        None => prepared.numerics(),
    };
    progress.finish(&format!(
        "{} runs, median {:.3} ms",
        stats.runs, stats.median_ms
    ));
    Ok(BenchOutcome {
        numerics,
        latencies_ms,
        stats,
        peak_rss_bytes: peak_rss_bytes(),
        random_inputs: random.into_inner(),
        inputs: prepared.inputs.clone(),
        profile,
        loaded: prepared.loaded,
    })
}

#[cfg(test)]
mod tests {
    use super::Stats;

    #[test]
    fn statistics_follow_their_definitions() {
        // nearest-rank p90 of ten samples is the ninth; the median of an even count is
        // the mean of the middle two
        let ms: Vec<f64> = (1..=10).rev().map(f64::from).collect();
        let s = Stats::of(&ms);
        assert_eq!((s.min_ms, s.max_ms), (1.0, 10.0));
        assert_eq!(s.median_ms, 5.5);
        assert_eq!(s.p90_ms, 9.0);
        assert_eq!(s.mean_ms, 5.5);
        assert!((s.throughput_per_s - 1e3 / 5.5).abs() < 1e-9);
        let one = Stats::of(&[4.0]);
        assert_eq!((one.median_ms, one.p90_ms), (4.0, 4.0));
        let odd = Stats::of(&[3.0, 1.0, 2.0]);
        assert_eq!((odd.median_ms, odd.p90_ms), (2.0, 3.0));
    }
}
