//! `trellis quantize`: calibrate a model once, quantise it for a target scheme, and report
//! what the target's arithmetic costs against FP32, layer by layer.

use crate::data::{self, Source};
use crate::{Failure, bad, internal};
use clap::{Args, ValueEnum};
use serde_json::{Value, json};
use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::time::Instant;
use trellis::progress::Progress;
use trellis::{output, plot};
use trellis_ir::{Graph, Tensor, ValueId};
use trellis_passes::calibrate::{self, CalibrateOptions, Method};
use trellis_passes::quantize::{self, QuantizeOptions, QuantizedModel, Scheme};
use trellis_passes::{Pass, PassManager};
use trellis_perception::preprocess::PreprocessSpec;

#[derive(Clone, Copy, ValueEnum)]
enum SchemeArg {
    /// TFLite int8 (TFLite on a CPU): asymmetric activations, per-channel conv weights.
    Tflite,
    /// TFLite int8 after the Edge TPU's rewrites (LeakyReLU → MAXIMUM of x and αx, HardSwish
    /// → ADD/RELU6/MUL), so every operator maps on the TPU.
    Edgetpu,
    /// TensorRT explicit int8: symmetric activations at the Q/DQ points, per-channel weights.
    Tensorrt,
    /// Vitis AI DPU: power-of-two int8 everywhere.
    Dpu,
    /// FINN n-bit (see --weight-bits, --act-bits), simulated with Q/DQ pairs.
    Nbit,
}

#[derive(Clone, Copy, ValueEnum)]
pub(crate) enum MethodArg {
    /// Extremes seen.
    Minmax,
    /// A percentile of |x| (--percentile).
    Percentile,
    /// TensorRT's EntropyCalibration2 (KL divergence over a 2048-bin histogram).
    Entropy,
    /// The MSE-optimal symmetric clip.
    Mse,
    /// Vitis AI's power-of-two search.
    Diffs,
}

impl MethodArg {
    /// The observer.
    pub(crate) fn method(self) -> Method {
        match self {
            MethodArg::Minmax => Method::MinMax,
            MethodArg::Percentile => Method::Percentile,
            MethodArg::Entropy => Method::Entropy,
            MethodArg::Mse => Method::Mse,
            MethodArg::Diffs => Method::Diffs,
        }
    }
}

/// The calibration and accuracy-report options `quantize` and `compile` share.
#[derive(Args)]
pub(crate) struct CalibrationArgs {
    /// Range observer [default: the scheme's: minmax for tflite, edgetpu and nbit, entropy
    /// for tensorrt, diffs for dpu].
    #[arg(long, value_enum)]
    pub method: Option<MethodArg>,
    /// Percentile of |x| for --method percentile.
    #[arg(long, default_value_t = 99.99)]
    pub percentile: f64,
    /// Leave the named node in float (repeatable); on a board it runs on the CPU.
    #[arg(long = "keep-float", value_name = "NODE")]
    pub keep_float: Vec<String>,
    /// Use at most this many calibration samples.
    #[arg(long, default_value_t = 1000)]
    pub max_samples: usize,
    /// Data for the accuracy report (same forms as --calib) [default: the calibration data].
    #[arg(long, value_name = "NPY|DIR")]
    pub test: Option<PathBuf>,
    /// Samples of the test data the report uses.
    #[arg(long, default_value_t = 8)]
    pub test_samples: usize,
}

impl CalibrationArgs {
    /// Checks the numbers and the kept-float node names against `g`; returns the
    /// quantisation options for `scheme`.
    pub(crate) fn options(&self, g: &Graph, scheme: Scheme) -> Result<QuantizeOptions, Failure> {
        if !(self.percentile > 0.0 && self.percentile <= 100.0) {
            return Err(bad(anyhow::anyhow!(
                "--percentile must be in (0, 100], got {}",
                self.percentile
            )));
        }
        if self.max_samples == 0 || self.test_samples == 0 {
            return Err(bad(anyhow::anyhow!(
                "--max-samples and --test-samples must be at least 1"
            )));
        }
        let keep_float: BTreeSet<String> = self.keep_float.iter().cloned().collect();
        let unknown = quantize::unknown_nodes(g, &keep_float);
        if !unknown.is_empty() {
            return Err(bad(anyhow::anyhow!(
                "--keep-float names no node of the model: {} (see `trellis inspect --ir`)",
                unknown.join(", ")
            )));
        }
        Ok(QuantizeOptions {
            method: self
                .method
                .map_or(scheme.default_method(), MethodArg::method),
            percentile: self.percentile,
            keep_float,
        })
    }
}

/// Arguments of `trellis quantize`.
#[derive(Args)]
pub struct QuantizeArgs {
    /// The ONNX model, or a model folder holding model.onnx and card.json.
    model: PathBuf,
    /// Static shape for a graph input, e.g. `--input-shape images=1x3x320x320`.
    #[arg(long = "input-shape", value_name = "NAME=DxDx…")]
    input_shape: Vec<String>,
    /// Calibration data: a .npy batch already preprocessed ([N, …] or the input shape), or
    /// a folder of PNG/JPEG images preprocessed by --preprocess or the model card.
    #[arg(long, value_name = "NPY|DIR")]
    calib: PathBuf,
    /// Target scheme.
    #[arg(long, value_enum)]
    scheme: SchemeArg,
    #[command(flatten)]
    cal: CalibrationArgs,
    /// Weight bits for --scheme nbit (1 = bipolar).
    #[arg(long, default_value_t = 4)]
    weight_bits: u8,
    /// Activation bits for --scheme nbit (1 = bipolar).
    #[arg(long, default_value_t = 4)]
    act_bits: u8,
    /// Preprocessing spec (JSON) for image folders; overrides the model card's.
    #[arg(long, value_name = "SPEC.json")]
    preprocess: Option<PathBuf>,
    /// Cut images into TILE×TILE crops before preprocessing (the thesis uses 300).
    #[arg(long)]
    tile: Option<usize>,
    /// Overlap between tiles, as a fraction of the tile.
    #[arg(long, default_value_t = 0.2)]
    overlap: f64,
    /// A labelled folder (detection: images/ + annotations/ with Pascal VOC XML;
    /// classification: one sub-folder per class) on which to measure the mAP, F1 or
    /// accuracy drop against FP32. Needs the model card.
    #[arg(long, value_name = "DIR")]
    eval: Option<PathBuf>,
    /// Output folder: model.onnx, quantized.json, quantized.txt, calibration.json,
    /// report.json, report.txt, sqnr.svg (and preprocess.json, card.json when known).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Print the report as JSON instead of the table.
    #[arg(long)]
    json: bool,
}

/// A model on disk: the ONNX file and, when it has one, its card.
pub struct ModelFiles {
    /// The ONNX file.
    pub onnx: PathBuf,
    /// The model card (`card.json`), if found.
    pub card: Option<Value>,
}

/// Resolves a model argument: a folder with model.onnx (and card.json), or an ONNX file
/// (with a card.json beside it that names it).
pub fn resolve_model(path: &Path) -> Result<ModelFiles, Failure> {
    let read_card = |p: &Path| -> Result<Option<Value>, Failure> {
        if !p.is_file() {
            return Ok(None);
        }
        let text =
            std::fs::read_to_string(p).map_err(|e| bad(anyhow::anyhow!("{}: {e}", p.display())))?;
        serde_json::from_str(&text)
            .map(Some)
            .map_err(|e| bad(anyhow::anyhow!("{}: {e}", p.display())))
    };
    if path.is_dir() {
        let onnx = path.join("model.onnx");
        if !onnx.is_file() {
            return Err(bad(anyhow::anyhow!(
                "{} is a folder without model.onnx",
                path.display()
            )));
        }
        return Ok(ModelFiles {
            onnx,
            card: read_card(&path.join("card.json"))?,
        });
    }
    let card = match path.parent() {
        Some(dir) => read_card(&dir.join("card.json"))?.filter(|c| {
            c.get("model").and_then(Value::as_str) == path.file_name().and_then(|n| n.to_str())
        }),
        None => None,
    };
    Ok(ModelFiles {
        onnx: path.to_path_buf(),
        card,
    })
}

/// The preprocessing spec of a model card, if it has one.
pub fn card_spec(card: Option<&Value>) -> Result<Option<PreprocessSpec>, Failure> {
    match card.and_then(|c| c.get("preprocess")) {
        None => Ok(None),
        Some(v) => serde_path_to_error::deserialize(v.clone())
            .map(Some)
            .map_err(|e| bad(anyhow::anyhow!("card.json preprocess: {e}"))),
    }
}

/// Per-value error statistics of a simulation against FP32.
#[derive(Default, Clone)]
pub(crate) struct ErrStats {
    signal: f64,
    noise: f64,
    dot: f64,
    sim_sq: f64,
    pub(crate) max_abs: f64,
    top1_same: usize,
    top1_total: usize,
}

impl ErrStats {
    fn add(&mut self, reference: &[f32], sim: &[f32]) {
        for (&r, &s) in reference.iter().zip(sim) {
            let (r, s) = (r as f64, s as f64);
            self.signal += r * r;
            self.noise += (r - s) * (r - s);
            self.dot += r * s;
            self.sim_sq += s * s;
            self.max_abs = self.max_abs.max((r - s).abs());
        }
    }

    /// SQNR in dB; `None` when the simulation is exact (a value that is zero in FP32 but
    /// not in the simulation has −∞, written as the string "-inf" in JSON).
    pub(crate) fn sqnr(&self) -> Option<f64> {
        (self.noise > 0.0).then(|| 10.0 * libm::log10(self.signal / self.noise))
    }

    pub(crate) fn cosine(&self) -> f64 {
        let d = (self.signal * self.sim_sq).sqrt();
        if d > 0.0 { self.dot / d } else { 1.0 }
    }
}

fn argmax(x: &[f32]) -> usize {
    x.iter()
        .enumerate()
        .fold(
            (0, f32::NEG_INFINITY),
            |b, (i, &v)| if v > b.1 { (i, v) } else { b },
        )
        .0
}

/// Compares the scheme's execution with FP32 on `samples`, value by value.
pub(crate) fn compare(
    fp32: &Graph,
    qg: &Graph,
    scheme: Scheme,
    keep_float: &BTreeSet<String>,
    samples: &mut dyn Iterator<Item = Result<Vec<Tensor>, String>>,
    progress: &Progress,
) -> Result<(HashMap<ValueId, ErrStats>, usize), Failure> {
    let prepared = scheme.prepare(qg);
    let mut stats: HashMap<ValueId, ErrStats> = HashMap::new();
    let mut n = 0;
    for s in samples {
        let inputs = s.map_err(|e| bad(anyhow::anyhow!("test data: {e}")))?;
        let mut reference: HashMap<ValueId, Vec<f32>> = HashMap::new();
        let fp_out = trellis_interp::run_observed(fp32, &inputs, &mut |v, t| {
            if let Some(x) = t.as_f32() {
                reference.insert(v, x.to_vec());
            }
        })
        .map_err(|e| bad(anyhow::anyhow!("FP32 run: {e}")))?;
        let outputs: BTreeSet<ValueId> = fp32.outputs().iter().copied().collect();
        let q_out = scheme
            .execute(
                &prepared,
                keep_float,
                &inputs,
                Some(&mut |v, t: &Tensor| {
                    if let (Some(r), Some(x)) = (reference.get(&v), t.as_f32()) {
                        stats.entry(v).or_default().add(r, x);
                    }
                }),
            )
            .map_err(|e| internal(anyhow::anyhow!("{} execution: {e}", scheme.name())))?;
        for ((&o, a), b) in fp32.outputs().iter().zip(&fp_out).zip(&q_out) {
            if outputs.contains(&o)
                && a.shape.len() == 2
                && a.shape[0] == 1
                && let (Some(x), Some(y)) = (a.as_f32(), b.as_f32())
            {
                let e = stats.entry(o).or_default();
                e.top1_total += 1;
                e.top1_same += usize::from(argmax(x) == argmax(y));
            }
        }
        n += 1;
        progress.tick(n);
    }
    if n == 0 {
        return Err(bad(anyhow::anyhow!("the test data gave no samples")));
    }
    Ok((stats, n))
}

/// A graph quantised for a scheme, with the calibration behind it.
pub struct Quantized {
    /// The annotated graph.
    pub graph: Graph,
    /// The statistics (ranges precomputed for the method used).
    pub calibration: calibrate::Calibration,
    /// The scheme pass's name.
    pub pass: &'static str,
}

/// Calibrates `g` on up to `max` samples of `src` (`total` for the progress bar) and runs
/// the scheme's pass.
pub fn calibrate_and_quantize(
    g: &Graph,
    src: &Source,
    max: usize,
    total: usize,
    scheme: Scheme,
    opts: &QuantizeOptions,
) -> Result<Quantized, Failure> {
    let copts = CalibrateOptions {
        histograms: opts.method.needs_histogram(),
        fix_positions: opts.method == Method::Diffs,
    };
    let bar = Progress::new(total, "calibrating");
    let mut cal = calibrate::calibrate(g, &mut src.samples(max), &copts, &mut |n| bar.tick(n))
        .map_err(bad)?;
    cal.precompute(opts.method, opts.percentile);
    let mut qg = g.clone();
    let pass: Box<dyn Pass + '_> = scheme.pass(&cal, opts.clone());
    let name = pass.name();
    PassManager::new(vec![pass])
        .run(&mut qg, &[], &mut |_, _| {})
        .map_err(internal)?;
    Ok(Quantized {
        graph: qg,
        calibration: cal,
        pass: name,
    })
}

/// An SQNR for JSON: a number, null when exact, "-inf" for a zero FP32 signal.
pub(crate) fn db_json(v: Option<f64>) -> Value {
    match v {
        Some(d) if d.is_finite() => json!(d),
        Some(_) => json!("-inf"),
        None => Value::Null,
    }
}

pub(crate) fn fmt_db(v: Option<f64>) -> String {
    v.map_or("exact".into(), |d| format!("{d:.2}"))
}

/// `trellis quantize`.
pub fn run(a: QuantizeArgs) -> Result<(), Failure> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(a.threads.unwrap_or(0))
        .build()
        .map_err(internal)?;
    pool.install(|| quantize(a))
}

fn quantize(a: QuantizeArgs) -> Result<(), Failure> {
    let files = resolve_model(&a.model)?;
    let model = crate::open_path(&files.onnx)?;
    let shapes = crate::parse_shapes(&a.input_shape)?;
    let opts = trellis_frontend::ImportOptions {
        input_shapes: shapes.clone(),
        ..Default::default()
    };
    let mut g = crate::import(&model, &files.onnx, opts)?;
    crate::canonicalize(&mut g, &[])?;
    let [input] = g.inputs() else {
        return Err(bad(anyhow::anyhow!(
            "quantize needs a model with one input; this one has {}",
            g.inputs().len()
        )));
    };
    let in_shape = g.value(*input).ty.shape.clone();
    let scheme = match a.scheme {
        SchemeArg::Tflite => Scheme::Tflite,
        SchemeArg::Edgetpu => Scheme::Edgetpu,
        SchemeArg::Tensorrt => Scheme::Tensorrt,
        SchemeArg::Dpu => Scheme::Dpu,
        SchemeArg::Nbit => {
            for (flag, b) in [("--weight-bits", a.weight_bits), ("--act-bits", a.act_bits)] {
                if !(1..=8).contains(&b) {
                    return Err(bad(anyhow::anyhow!("{flag} must be 1..=8, got {b}")));
                }
            }
            Scheme::Nbit {
                weight_bits: a.weight_bits,
                act_bits: a.act_bits,
            }
        }
    };
    trellis_passes::legalize(scheme)
        .run(&mut g, &[], &mut |_, _| {})
        .map_err(internal)?;
    let qopts = a.cal.options(&g, scheme)?;
    let (method, keep_float) = (qopts.method, qopts.keep_float.clone());
    let mut spec = match &a.preprocess {
        Some(p) => Some(data::read_spec(p)?),
        None => card_spec(files.card.as_ref())?,
    };
    if let (Some(t), Some(s)) = (a.tile, spec.as_mut()) {
        s.tile = Some(trellis_perception::preprocess::Tiling {
            size: t,
            overlap: a.overlap,
        });
    }
    let calib = Source::open(&a.calib, &in_shape, spec.as_ref(), "--calib")?;

    // Calibrate and quantise.
    let t0 = Instant::now();
    let total = calib.count()?.min(a.cal.max_samples);
    let Quantized {
        graph: qg,
        calibration: cal,
        pass: pass_name,
    } = calibrate_and_quantize(&g, &calib, a.cal.max_samples, total, scheme, &qopts)?;
    // Calibration time: statistics, range search and the scheme pass.
    let calib_secs = t0.elapsed().as_secs_f64();

    // Report.
    let test_owned;
    let test_src = match &a.cal.test {
        Some(p) => {
            test_owned = Source::open(p, &in_shape, spec.as_ref(), "--test")?;
            &test_owned
        }
        None => &calib,
    };
    let test_total = test_src.count()?.min(a.cal.test_samples);
    let bar = Progress::new(test_total, "comparing");
    let (stats, n_test) = compare(
        &g,
        &qg,
        scheme,
        &keep_float,
        &mut test_src.samples(a.cal.test_samples),
        &bar,
    )?;
    let float_nodes: Vec<String> = match scheme.numerics() {
        Some(n) => trellis_interp::quant::float_nodes(&qg, n, &keep_float)
            .into_iter()
            .map(|id| qg.node(id).name.clone())
            .collect(),
        None => Vec::new(),
    };
    let order = g.topo_order().unwrap_or_default();
    let mut layers = Vec::new();
    for &n in &order {
        let node = g.node(n);
        for &o in &node.outputs {
            // A producer whose activation the target fuses holds the activation's result:
            // its own FP32 value is not what it stores, so only the activation is reported.
            let fused = scheme.numerics().is_some()
                && quantize::absorbs_activation(&node.op)
                && matches!(&g.uses(o)[..], [(r, _)] if quantize::is_fusable_activation(&g.node(*r).op));
            if fused {
                continue;
            }
            if let Some(s) = stats.get(&o) {
                layers.push((node.name.clone(), node.op.kind().to_string(), o, s.sqnr()));
            }
        }
    }
    let mut worst: Vec<&(String, String, ValueId, Option<f64>)> = layers
        .iter()
        .filter(|l| l.3.is_some_and(f64::is_finite))
        .collect();
    worst.sort_by(|x, y| x.3.partial_cmp(&y.3).unwrap().then(x.0.cmp(&y.0)));
    worst.truncate(5);
    let outputs: Vec<Value> = g
        .outputs()
        .iter()
        .map(|&o| {
            let s = stats.get(&o).cloned().unwrap_or_default();
            let mut v = json!({
                "name": g.value(o).name,
                "sqnr_db": db_json(s.sqnr()),
                "cosine": s.cosine(),
                "max_abs_error": s.max_abs,
            });
            if s.top1_total > 0 {
                v["top1_agreement"] = json!(s.top1_same as f64 / s.top1_total as f64);
            }
            v
        })
        .collect();
    let report = json!({
        "model": files.onnx.display().to_string(),
        "scheme": scheme.name(),
        "pass": pass_name,
        "method": method.name(),
        "percentile": (method == Method::Percentile).then_some(a.cal.percentile),
        "numerics": match scheme.numerics() {
            Some(trellis_interp::quant::Numerics::Tflite) => "TFLite int8 reference kernels (exact integer simulation)",
            Some(trellis_interp::quant::Numerics::Dpu) => "DPU power-of-two fixed point (exact integer simulation)",
            None => "Q/DQ simulation (quantise ties-to-even, clamp, dequantise)",
        },
        "calibration": {"samples": cal.samples},
        "test_samples": n_test,
        "outputs": outputs,
        "layers": layers.iter().map(|(node, op, v, db)| json!({
            "node": node, "op": op, "value": g.value(*v).name, "sqnr_db": db_json(*db),
        })).collect::<Vec<_>>(),
        "worst_layers": worst.iter().map(|l| json!({"node": l.0, "sqnr_db": l.3})).collect::<Vec<_>>(),
        "float_nodes": float_nodes,
        "keep_float": keep_float,
    });

    let mut report = report;
    if let Some(dir) = &a.eval {
        let card = files.card.as_ref().ok_or_else(|| {
            bad(anyhow::anyhow!(
                "--eval needs the model card: pass the model folder (model.onnx + card.json)"
            ))
        })?;
        let spec = spec.as_ref().ok_or_else(|| {
            bad(anyhow::anyhow!(
                "--eval needs a preprocessing spec (card or --preprocess)"
            ))
        })?;
        let dataset = crate::eval::open_eval_dir(dir, card)?;
        let names: Vec<String> = g
            .outputs()
            .iter()
            .map(|&o| g.value(o).name.clone())
            .collect();
        let (fp, _) = crate::eval::evaluate(
            card,
            spec,
            &dataset,
            &names,
            &mut |x| trellis_interp::run(&g, &x).map_err(|e| bad(anyhow::anyhow!("FP32 run: {e}"))),
            "eval fp32",
        )?;
        let prepared = scheme.prepare(&qg);
        let (qm, _) = crate::eval::evaluate(
            card,
            spec,
            &dataset,
            &names,
            &mut |x| {
                scheme
                    .execute(&prepared, &keep_float, &x, None)
                    .map_err(|e| internal(anyhow::anyhow!("{} execution: {e}", scheme.name())))
            },
            &format!("eval {}", scheme.name()),
        )?;
        report["eval"] = json!({
            "data": dir.display().to_string(),
            "fp32": fp,
            scheme.name(): qm,
            "drop": crate::eval::drops(&fp, &qm),
        });
    }

    // Artefacts.
    let record = QuantizedModel::from_graph(&qg, "model.onnx", scheme, &qopts, shapes);
    let onnx_bytes = std::fs::read(&files.onnx)
        .map_err(|e| bad(anyhow::anyhow!("{}: {e}", files.onnx.display())))?;
    let table = cal.table(method, a.cal.percentile);
    let series = vec![plot::Series {
        label: format!("{} / {}", scheme.name(), method.name()),
        points: layers
            .iter()
            .enumerate()
            .filter_map(|(i, l)| l.3.map(|d| (i as f64, d)))
            .collect(),
    }];
    let svg = plot::line_plot(
        &format!("Per-layer SQNR vs FP32: {}", model_label(&files.onnx)),
        "layer (topological order)",
        "SQNR (dB)",
        &series,
    )
    .map_err(|e| internal(anyhow::anyhow!("plot: {e}")))?;
    let text = render(&report);
    let pretty = |v: &Value| serde_json::to_string_pretty(v).map(|s| s + "\n");
    let mut out_files: Vec<(String, Vec<u8>)> = vec![
        ("model.onnx".into(), onnx_bytes),
        (
            "quantized.json".into(),
            pretty(&serde_json::to_value(&record).map_err(internal)?)
                .map_err(internal)?
                .into_bytes(),
        ),
        ("quantized.txt".into(), trellis_ir::print(&qg).into_bytes()),
        (
            "calibration.json".into(),
            pretty(&serde_json::to_value(&table).map_err(internal)?)
                .map_err(internal)?
                .into_bytes(),
        ),
        (
            "report.json".into(),
            pretty(&report).map_err(internal)?.into_bytes(),
        ),
        ("report.txt".into(), text.clone().into_bytes()),
        ("sqnr.svg".into(), svg.into_bytes()),
    ];
    if let Some(s) = &spec {
        out_files.push((
            "preprocess.json".into(),
            pretty(&serde_json::to_value(s).map_err(internal)?)
                .map_err(internal)?
                .into_bytes(),
        ));
    }
    if let Some(c) = &files.card {
        out_files.push((
            "card.json".into(),
            pretty(c).map_err(internal)?.into_bytes(),
        ));
    }
    output::write_all(&a.out, &out_files)
        .map_err(|e| bad(anyhow::anyhow!("cannot write {}: {e}", a.out.display())))?;
    if a.json {
        let mut r = report;
        r["calibration"]["seconds"] = json!(calib_secs);
        println!("{}", serde_json::to_string_pretty(&r).map_err(internal)?);
    } else {
        print!("{text}");
        println!("calibrated in {calib_secs:.2} s; wrote {}", a.out.display());
    }
    Ok(())
}

fn model_label(p: &Path) -> String {
    let dir = p
        .parent()
        .and_then(|d| d.file_name())
        .and_then(|d| d.to_str());
    match (dir, p.file_name().and_then(|f| f.to_str())) {
        (Some(d), Some("model.onnx")) => d.to_string(),
        (_, Some(f)) => f.to_string(),
        _ => p.display().to_string(),
    }
}

/// The human report.
fn render(r: &Value) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let db = |v: &Value| fmt_db(v.as_f64());
    let _ = writeln!(
        s,
        "{} quantised with scheme {} ({}), observer {}",
        r["model"].as_str().unwrap_or(""),
        r["scheme"].as_str().unwrap_or(""),
        r["numerics"].as_str().unwrap_or(""),
        r["method"].as_str().unwrap_or("")
    );
    let _ = writeln!(
        s,
        "calibration: {} samples; report on {} samples",
        r["calibration"]["samples"], r["test_samples"]
    );
    let _ = writeln!(s, "\noutputs:");
    let _ = writeln!(
        s,
        "  {:<28} {:>9} {:>9} {:>12} {:>7}",
        "name", "SQNR dB", "cosine", "max |err|", "top-1"
    );
    for o in r["outputs"].as_array().into_iter().flatten() {
        let top1 = o
            .get("top1_agreement")
            .and_then(Value::as_f64)
            .map_or("-".to_string(), |t| format!("{:.1}%", 100.0 * t));
        let _ = writeln!(
            s,
            "  {:<28} {:>9} {:>9.5} {:>12.5} {:>7}",
            o["name"].as_str().unwrap_or(""),
            db(&o["sqnr_db"]),
            o["cosine"].as_f64().unwrap_or(0.0),
            o["max_abs_error"].as_f64().unwrap_or(0.0),
            top1
        );
    }
    let _ = writeln!(
        s,
        "\nworst layers (SQNR of each node's output, end to end):"
    );
    for l in r["worst_layers"].as_array().into_iter().flatten() {
        let _ = writeln!(
            s,
            "  {:<40} {:>9} dB",
            l["node"].as_str().unwrap_or(""),
            db(&l["sqnr_db"])
        );
    }
    if let Some(e) = r.get("eval") {
        let scheme = r["scheme"].as_str().unwrap_or("");
        let _ = writeln!(s, "\naccuracy on {}:", e["data"].as_str().unwrap_or(""));
        let _ = writeln!(
            s,
            "  {:<18} {:>9} {:>9} {:>9}",
            "metric", "fp32", scheme, "drop"
        );
        for (k, d) in e["drop"].as_object().into_iter().flatten() {
            let _ = writeln!(
                s,
                "  {:<18} {:>9.4} {:>9.4} {:>+9.4}",
                k,
                e["fp32"][k].as_f64().unwrap_or(0.0),
                e[scheme][k].as_f64().unwrap_or(0.0),
                d.as_f64().unwrap_or(0.0)
            );
        }
    }
    let floats: Vec<&str> = r["float_nodes"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(Value::as_str)
        .collect();
    let _ = writeln!(
        s,
        "\nnodes computed in float: {}",
        if floats.is_empty() {
            "none".to_string()
        } else {
            floats.join(", ")
        }
    );
    s
}

/// If `path` is a folder written by `trellis quantize`, its ONNX file and record.
pub fn quantized_record(path: &Path) -> Result<Option<(PathBuf, QuantizedModel)>, Failure> {
    let rec_path = path.join("quantized.json");
    if !(path.is_dir() && rec_path.is_file()) {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&rec_path)
        .map_err(|e| bad(anyhow::anyhow!("{}: {e}", rec_path.display())))?;
    let mut de = serde_json::Deserializer::from_str(&text);
    let rec: QuantizedModel = serde_path_to_error::deserialize(&mut de)
        .map_err(|e| bad(anyhow::anyhow!("{}: {e}", rec_path.display())))?;
    let onnx = crate::confined(path, &rec.model)?;
    Ok(Some((onnx, rec)))
}

/// Applies a record to the canonicalised graph of its model, naming the record on failure.
pub fn apply_record(g: &mut Graph, rec: &QuantizedModel, dir: &Path) -> Result<(), Failure> {
    trellis_passes::legalize(rec.scheme)
        .run(g, &[], &mut |_, _| {})
        .map_err(internal)?;
    rec.apply(g).map_err(|e| {
        bad(anyhow::anyhow!(
            "{}: {e}",
            dir.join("quantized.json").display()
        ))
    })
}
