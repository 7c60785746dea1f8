//! Accuracy of a model on a labelled folder, whatever computes it (the FP32 interpreter or
//! a target's integer arithmetic): detection through the card's decoding and NMS to Pascal
//! VOC metrics with the thesis' confidence sweep, classification to accuracy, balanced
//! accuracy and macro F1.

use crate::progress::Progress;
use crate::{Result, bad};
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use trellis_backends::Numerics;
use trellis_ir::Tensor;
use trellis_passes::quantize::Scheme;
use trellis_perception::decode::{self, Decoding, Output};
use trellis_perception::metrics::{self, Detection, GroundTruth};
use trellis_perception::preprocess::{self, PreprocessSpec, RgbImage};

/// A labelled folder.
pub enum Dataset {
    /// Images with Pascal VOC annotations (matched by file stem).
    Detection(Vec<(PathBuf, PathBuf)>),
    /// Images in one sub-folder per class; the class index of each.
    Classification(Vec<(PathBuf, usize)>),
}

impl Dataset {
    /// Whether the folder has no images.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Number of images.
    pub fn len(&self) -> usize {
        match self {
            Dataset::Detection(v) => v.len(),
            Dataset::Classification(v) => v.len(),
        }
    }
}

fn files_with(dir: &Path, ext: &str) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let rd = std::fs::read_dir(&d).map_err(|e| bad(format!("{}: {e}", d.display())))?;
        for e in rd.flatten() {
            let p = e.path();
            let Ok(ft) = e.file_type() else { continue };
            if ft.is_dir() {
                stack.push(p);
            } else if ft.is_file() && p.extension().and_then(|x| x.to_str()) == Some(ext) {
                out.push(p);
            }
        }
    }
    out.sort();
    Ok(out)
}

/// The card's class names.
pub fn classes(card: &Value) -> Result<Vec<String>> {
    card.get("classes")
        .and_then(Value::as_array)
        .map(|a| {
            a.iter()
                .filter_map(|c| c.as_str().map(String::from))
                .collect()
        })
        .filter(|v: &Vec<String>| !v.is_empty())
        .ok_or_else(|| bad("the model card has no classes"))
}

/// Opens a labelled folder for a card's task. Detection: the images under `images` (any
/// depth) and Pascal VOC files under `annotations`, matched by file stem. Classification:
/// one sub-folder of `images` per class name.
pub fn open_dataset(images: &Path, annotations: Option<&Path>, card: &Value) -> Result<Dataset> {
    let task = card
        .get("task")
        .and_then(Value::as_str)
        .unwrap_or("detection");
    if task == "classification" {
        let names = classes(card)?;
        let mut items = Vec::new();
        for (k, c) in names.iter().enumerate() {
            let d = images.join(c);
            if d.is_dir() {
                for f in
                    preprocess::image_files(&d).map_err(|e| bad(format!("{}: {e}", d.display())))?
                {
                    items.push((f, k));
                }
            }
        }
        if items.is_empty() {
            return Err(bad(format!(
                "{}: no images in class folders {}",
                images.display(),
                names.join(", ")
            )));
        }
        return Ok(Dataset::Classification(items));
    }
    let ann_dir =
        annotations.ok_or_else(|| bad("a detector needs --annotations DIR (Pascal VOC XML)"))?;
    for d in [images, ann_dir] {
        if !d.is_dir() {
            return Err(bad(format!("{} is not a folder", d.display())));
        }
    }
    let mut xml: BTreeMap<String, PathBuf> = BTreeMap::new();
    for p in files_with(ann_dir, "xml")? {
        if let Some(stem) = p.file_stem().and_then(|s| s.to_str()) {
            xml.insert(stem.to_string(), p);
        }
    }
    let files =
        preprocess::image_files(images).map_err(|e| bad(format!("{}: {e}", images.display())))?;
    let mut items = Vec::new();
    for img in files {
        let stem = img.file_stem().and_then(|s| s.to_str()).unwrap_or("");
        let ann = xml.get(stem).ok_or_else(|| {
            bad(format!(
                "{}: no annotation {stem}.xml under {}",
                img.display(),
                ann_dir.display()
            ))
        })?;
        items.push((img, ann.clone()));
    }
    if items.is_empty() {
        return Err(bad(format!("{}: no images", images.display())));
    }
    Ok(Dataset::Detection(items))
}

/// A labelled folder in `trellis quantize --eval` form: `images/` and `annotations/` for a
/// detector, class sub-folders for a classifier.
pub fn open_eval_dir(dir: &Path, card: &Value) -> Result<Dataset> {
    if card.get("task").and_then(Value::as_str) == Some("classification") {
        return open_dataset(dir, None, card);
    }
    let (i, a) = (dir.join("images"), dir.join("annotations"));
    if !i.is_dir() || !a.is_dir() {
        return Err(bad(format!(
            "{}: a detection folder needs images/ and annotations/ sub-folders",
            dir.display()
        )));
    }
    open_dataset(&i, Some(&a), card)
}

/// Per-image results of a detector, kept for curves and side-by-side comparisons.
pub struct DetectionRun {
    /// Ground truth and detections per image.
    pub images: Vec<(Vec<GroundTruth>, Vec<Detection>)>,
}

/// One inference: the model's inputs to its outputs. It may be called from several
/// threads at once (`evaluate` runs images in parallel).
pub type Infer<'a> = dyn Fn(Vec<Tensor>) -> Result<Vec<Tensor>> + Sync + 'a;

/// `work(i)` for every `i < n`, in parallel on the current thread pool when `parallel`,
/// results in index order, ticking `progress` as each finishes. On failure the error of
/// the smallest failing index (whatever the thread count: items past a known failure are
/// skipped, those before it still run).
fn for_each_item<T: Send>(
    n: usize,
    parallel: bool,
    progress: &dyn Progress,
    work: &(dyn Fn(usize) -> Result<T> + Sync),
) -> Result<Vec<T>> {
    use rayon::prelude::*;
    use std::sync::atomic::{AtomicUsize, Ordering};
    let done = AtomicUsize::new(0);
    let first_failure = AtomicUsize::new(usize::MAX);
    let run = |i: usize| -> Option<Result<T>> {
        if i > first_failure.load(Ordering::Relaxed) {
            return None;
        }
        let r = work(i);
        if r.is_err() {
            first_failure.fetch_min(i, Ordering::Relaxed);
        }
        progress.tick(done.fetch_add(1, Ordering::Relaxed) + 1);
        Some(r)
    };
    let results: Vec<Option<Result<T>>> = if parallel {
        (0..n).into_par_iter().map(run).collect()
    } else {
        (0..n).map(run).collect()
    };
    results.into_iter().flatten().collect()
}

/// Runs `infer` over a dataset and returns the metrics as JSON (the model card's keys:
/// `map50`, `ap50`, `threshold`, `precision`, `recall`, `f1`, `tp`, `fp`, `fn`, `images`
/// for detection; `accuracy`, `balanced_accuracy`, `macro_f1`, `confusion`, `images` for
/// classification) and, for detection, the per-image results. With `parallel`, images are
/// decoded, preprocessed, run and decoded on every thread of the current pool at once
/// (the results, merged in input order, are the same as one at a time); without, one
/// after another, so that `infer` sees the inputs in order.
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    card: &Value,
    spec: &PreprocessSpec,
    data: &Dataset,
    output_names: &[String],
    infer: &Infer<'_>,
    parallel: bool,
    threshold: Option<f64>,
    label: &str,
    progress: &dyn Progress,
) -> Result<(Value, Option<DetectionRun>)> {
    let shape = spec.shape();
    progress.start(label, data.len());
    match data {
        Dataset::Classification(items) => {
            let names = classes(card)?;
            let out_spec = card.get("output");
            let predict = |i: usize| -> Result<(usize, usize)> {
                let (path, truth) = &items[i];
                let img = preprocess::load_image(path).map_err(|e| bad(e.to_string()))?;
                let outs = infer(vec![Tensor::from_f32(shape.clone(), spec.tensor(&img))])?;
                let y = outs
                    .first()
                    .and_then(|t| t.as_f32())
                    .ok_or_else(|| bad("the model gave no f32 output"))?;
                let pred = match out_spec.and_then(|o| o.get("kind")).and_then(Value::as_str) {
                    Some("binary-logit") => {
                        let pos = out_spec
                            .and_then(|o| o.get("positive_class"))
                            .and_then(Value::as_str)
                            .and_then(|p| names.iter().position(|n| n == p))
                            .ok_or_else(|| bad("card output.positive_class is not a class"))?;
                        let thr = out_spec
                            .and_then(|o| o.get("threshold"))
                            .and_then(Value::as_f64)
                            .unwrap_or(0.0);
                        if (y[0] as f64) > thr { pos } else { 1 - pos }
                    }
                    _ => {
                        y.iter()
                            .enumerate()
                            .fold(
                                (0, f32::NEG_INFINITY),
                                |b, (k, &v)| if v > b.1 { (k, v) } else { b },
                            )
                            .0
                    }
                };
                if pred >= names.len() {
                    return Err(bad(format!(
                        "the model predicts class {pred} of {}",
                        names.len()
                    )));
                }
                Ok((*truth, pred))
            };
            let mut confusion = vec![vec![0usize; names.len()]; names.len()];
            for (truth, pred) in for_each_item(items.len(), parallel, progress, &predict)? {
                confusion[truth][pred] += 1;
            }
            let c = metrics::classification(confusion);
            Ok((
                json!({
                    "accuracy": c.accuracy,
                    "balanced_accuracy": c.balanced_accuracy,
                    "macro_f1": c.macro_f1,
                    "confusion": c.confusion,
                    "images": items.len(),
                }),
                None,
            ))
        }
        Dataset::Detection(items) => {
            let names = classes(card)?;
            let dec = card_decoding(
                card.get("decoding")
                    .ok_or_else(|| bad("the model card has no decoding"))?,
            )?;
            let detect = |i: usize| -> Result<(Vec<GroundTruth>, Vec<Detection>)> {
                let (path, ann) = &items[i];
                let gts = metrics::read_voc(ann).map_err(|e| bad(e.to_string()))?;
                let img = preprocess::load_image(path).map_err(|e| bad(e.to_string()))?;
                // The whole image, or each tile (decoded in tile pixels, then mapped back
                // and merged with NMS over the seams).
                let [w, h] = spec.size;
                let regions: Vec<(usize, usize, RgbImage)> = match spec.tile {
                    None => vec![(0, 0, img.clone())],
                    Some(t) => {
                        trellis_perception::tiling::tiles(img.width, img.height, t.size, t.overlap)
                            .into_iter()
                            .map(|(x, y)| (x, y, img.crop(x, y, t.size, t.size)))
                            .collect()
                    }
                };
                let mut per_tile = Vec::with_capacity(regions.len());
                for (x, y, region) in &regions {
                    let outs = infer(vec![Tensor::from_f32(shape.clone(), spec.tensor(region))])?;
                    let views = output_views(&outs, output_names);
                    let d = decode::decode(
                        &dec,
                        &views,
                        names.len(),
                        (w as f64, h as f64),
                        (region.width as f64, region.height as f64),
                    )
                    .map_err(|e| bad(e.to_string()))?;
                    per_tile.push(((*x, *y), d));
                }
                let dets = if spec.tile.is_some() {
                    trellis_perception::tiling::merge(&per_tile, dec.nms())
                } else {
                    per_tile.pop().map(|p| p.1).unwrap_or_default()
                };
                let dets: Vec<Detection> = dets
                    .into_iter()
                    .map(|d| Detection {
                        label: names
                            .get(d.class)
                            .cloned()
                            .unwrap_or_else(|| d.class.to_string()),
                        score: d.score,
                        bbox: d.bbox,
                    })
                    .collect();
                Ok((gts, dets))
            };
            let images = for_each_item(items.len(), parallel, progress, &detect)?;
            let run = DetectionRun { images };
            let (summary, _, _) = detection_summary(&run, threshold);
            Ok((summary, Some(run)))
        }
    }
}

/// The confidence threshold detectors' precision, recall and F1 are reported at unless
/// another is asked: the card's FP32-tuned one (`metrics.fp32.threshold`), else 0.5.
/// `eval`, `quantize --eval` and `deploy --eval` all use it, so one model on one data set
/// gives one P/R/F1 whichever command measures it.
pub fn default_threshold(card: &Value) -> f64 {
    card.pointer("/metrics/fp32/threshold")
        .and_then(Value::as_f64)
        .unwrap_or(0.5)
}

/// The drop of each headline metric from `base` to `other` (base − other).
pub fn drops(base: &Value, other: &Value) -> Value {
    let mut out = serde_json::Map::new();
    for k in [
        "map50",
        "f1",
        "precision",
        "recall",
        "accuracy",
        "balanced_accuracy",
        "macro_f1",
    ] {
        if let (Some(a), Some(b)) = (
            base.get(k).and_then(Value::as_f64),
            other.get(k).and_then(Value::as_f64),
        ) {
            out.insert(k.to_string(), json!(a - b));
        }
    }
    Value::Object(out)
}

/// Headline detection metrics at a threshold (or the F1-optimal one), with per-class AP
/// (all-point and 11-point).
fn detection_summary(
    run: &DetectionRun,
    threshold: Option<f64>,
) -> (Value, Vec<metrics::SweepPoint>, metrics::Report) {
    let refs: Vec<(&[GroundTruth], &[Detection])> =
        run.images.iter().map(|(g, d)| (&g[..], &d[..])).collect();
    let rep = metrics::evaluate(&refs, 0.5);
    let (points, best) = metrics::confidence_sweep(&refs, 0.5);
    let p = match threshold {
        Some(t) => metrics::at_threshold(&refs, 0.5, t),
        None => points[best],
    };
    let classes: BTreeMap<&String, Value> = rep
        .classes
        .iter()
        .filter(|(_, c)| c.positives > 0)
        .map(|(n, c)| {
            (
                n,
                json!({"ap50": c.ap, "ap50_11pt": metrics::average_precision_11(&c.curve), "positives": c.positives}),
            )
        })
        .collect();
    (
        json!({
            "map50": rep.map,
            "threshold": p.threshold,
            "precision": p.precision,
            "recall": p.recall,
            "f1": p.f1,
            "tp": p.tp,
            "fp": p.fp,
            "fn": p.fn_,
            "images": run.images.len(),
            "classes": classes,
        }),
        points,
        rep,
    )
}

/// What `trellis eval` is asked.
pub struct EvalJob {
    /// A model folder, or a folder written by `trellis quantize`.
    pub model: PathBuf,
    /// Images.
    pub images: PathBuf,
    /// Pascal VOC annotations (detectors).
    pub annotations: Option<PathBuf>,
    /// The numerics (`None`: FP32, or the quantised folder's scheme).
    pub numerics: Option<Numerics>,
    /// A board whose (integer) numerics to use instead.
    pub board: Option<String>,
    /// Calibration data for integer numerics of a float model.
    pub calib: Option<PathBuf>,
    /// Calibration samples at most.
    pub max_samples: usize,
    /// A preprocessing spec file overriding the card's or the folder's.
    pub preprocess: Option<PathBuf>,
    /// Cut images into tiles of this side.
    pub tile: Option<usize>,
    /// Tile overlap.
    pub overlap: f64,
    /// Choose the F1-optimal confidence threshold.
    pub tune_threshold: bool,
    /// The confidence threshold (`None`: the card's tuned FP32 one, else 0.5).
    pub threshold: Option<f64>,
    /// Also evaluate FP32 and report the drop.
    pub compare_fp32: bool,
    /// Write every preprocessed input here.
    pub dump_inputs: Option<PathBuf>,
    /// Score outputs computed elsewhere, read from here.
    pub outputs_from: Option<PathBuf>,
}

/// What `trellis eval` produced.
pub struct EvalOutcome {
    /// `metrics.json`.
    pub doc: Value,
    /// `metrics.json` and the plots, for `--out`.
    pub files: Vec<(String, Vec<u8>)>,
    /// The metrics table.
    pub text: String,
}

/// A model ready to evaluate: its graph in some numerics and a label.
struct Runner {
    label: String,
    graph: trellis_ir::Graph,
    /// Run in float16 storage (the graph's constants already rounded).
    fp16: bool,
    scheme: Option<(Scheme, std::collections::BTreeSet<String>)>,
    /// The integer execution's weights, made on the first image.
    weights: trellis_interp::quant::WeightCache,
}

impl Runner {
    fn float(label: &str, graph: &trellis_ir::Graph) -> Runner {
        Runner {
            weights: Default::default(),
            label: label.into(),
            graph: graph.clone(),
            fp16: false,
            scheme: None,
        }
    }

    fn infer(&self, x: Vec<Tensor>) -> Result<Vec<Tensor>> {
        match &self.scheme {
            None if self.fp16 => trellis_interp::fp16::run_f16_storage(&self.graph, &x)
                .map_err(|e| bad(format!("float16 run: {e}"))),
            None => trellis_interp::run(&self.graph, &x).map_err(|e| bad(format!("FP32 run: {e}"))),
            Some((s, keep)) => s
                .execute_cached(&self.graph, keep, &x, None, &self.weights)
                .map_err(|source| crate::PipelineError::Interp {
                    what: format!("{} execution", s.name()),
                    source,
                }),
        }
    }
}

/// The headline metric of a card's task: `map50` for a detector, `accuracy` for a
/// classifier.
pub fn headline_metric(card: &Value) -> &'static str {
    if card.get("task").and_then(Value::as_str) == Some("classification") {
        "accuracy"
    } else {
        "map50"
    }
}

/// The metrics of `graph` computed in `numerics` on `data`: the FP32 interpreter, float16
/// weights or storage (the graph float), or a scheme's execution (the graph annotated by
/// its pass; `keep_float` as quantised).
#[allow(clippy::too_many_arguments)]
pub fn score(
    card: &Value,
    spec: &PreprocessSpec,
    data: &Dataset,
    graph: &trellis_ir::Graph,
    numerics: Numerics,
    keep_float: &std::collections::BTreeSet<String>,
    label: &str,
    progress: &dyn Progress,
) -> Result<Value> {
    let names = output_names(graph);
    let runner = match numerics {
        Numerics::Fp32 => Runner::float(label, graph),
        Numerics::Fp16Weights => {
            let mut g = graph.clone();
            trellis_interp::fp16::round_weights(&mut g);
            Runner::float(label, &g)
        }
        Numerics::Fp16Storage => {
            let mut g = graph.clone();
            trellis_interp::fp16::round_constants(&mut g);
            Runner {
                weights: Default::default(),
                label: label.into(),
                graph: g,
                fp16: true,
                scheme: None,
            }
        }
        Numerics::Quantized(s) => Runner {
            weights: Default::default(),
            label: label.into(),
            graph: s.prepare(graph),
            fp16: false,
            scheme: Some((s, keep_float.clone())),
        },
    };
    let (metrics, _) = evaluate(
        card,
        spec,
        data,
        &names,
        &|x| runner.infer(x),
        true,
        Some(default_threshold(card)),
        &format!("eval {label}"),
        progress,
    )?;
    Ok(metrics)
}

/// The numerics `eval --board` predicts a board with: its first integer precision's (the
/// Jetsons' TensorRT int8, the FINN board's w4a4), else its default precision's.
pub fn board_numerics(board: &trellis_backends::Board) -> Numerics {
    let precision = board
        .precisions
        .iter()
        .copied()
        .find(|p| p.is_integer())
        .unwrap_or(board.default_precision());
    trellis_backends::target_of(board).numerics(board, precision)
}

/// The board `--board` names (looked up) and the numerics asked: the board's, else
/// `--precision`'s.
pub fn asked_numerics(
    board: Option<&str>,
    numerics: Option<Numerics>,
) -> Result<(Option<trellis_backends::Board>, Option<Numerics>)> {
    let board = board.map(trellis_backends::boards::find).transpose()?;
    let numerics = board.as_ref().map(board_numerics).or(numerics);
    Ok((board, numerics))
}

/// `trellis eval`: the metrics of a model in some numerics on a labelled folder.
pub fn eval(
    job: &EvalJob,
    progress: &dyn Progress,
    dumps: &mut crate::dumps::Dumps,
) -> Result<EvalOutcome> {
    use trellis_passes::quantize::QuantizeOptions;
    if let Some(t) = job.threshold
        && !(0.0..=1.0).contains(&t)
    {
        return Err(bad(format!("--threshold must be in [0, 1], got {t}")));
    }
    let folder = crate::model::quantized_folder(&job.model)?;
    // The numerics: a board's, a precision's, or the quantised folder's.
    let (board, asked) = asked_numerics(job.board.as_deref(), job.numerics)?;
    let numerics = asked.unwrap_or_else(|| {
        folder
            .as_ref()
            .map_or(Numerics::Fp32, |f| Numerics::Quantized(f.record.scheme))
    });
    let mut pipeline = trellis_passes::canonicalize().names();
    if let Numerics::Quantized(scheme) = numerics {
        let keep = folder
            .as_ref()
            .map(|f| f.record.keep_float.clone())
            .unwrap_or_default();
        pipeline.extend(
            trellis_passes::legalize(scheme, &keep)
                .iter()
                .map(|p| p.name()),
        );
        if folder.as_ref().is_none_or(|f| f.record.scheme != scheme) && job.outputs_from.is_none() {
            pipeline.extend(scheme.pass_names());
        }
    }
    dumps.check(&pipeline)?;
    let (onnx, card_path, spec_path) = match &folder {
        Some(f) => (
            f.onnx.clone(),
            job.model.join("card.json"),
            Some(job.model.join("preprocess.json")),
        ),
        None => {
            let f = crate::model::resolve(&job.model)?;
            (f.onnx, job.model.join("card.json"), None)
        }
    };
    let card: Value = {
        let text = std::fs::read_to_string(&card_path).map_err(|e| {
            bad(format!(
                "{}: {e} (eval needs the model card for its decoding and classes)",
                card_path.display()
            ))
        })?;
        serde_json::from_str(&text).map_err(|e| bad(format!("{}: {e}", card_path.display())))?
    };
    let mut spec = match (job.preprocess.clone(), spec_path.filter(|p| p.is_file())) {
        (Some(p), _) | (None, Some(p)) => crate::data::read_spec(&p)?,
        (None, None) => crate::model::card_spec(Some(&card))?
            .ok_or_else(|| bad("the model card has no preprocess section"))?,
    };
    if let Some(t) = job.tile {
        spec.tile = Some(trellis_perception::preprocess::Tiling {
            size: t,
            overlap: job.overlap,
        });
    }
    spec.validate().map_err(|e| bad(e.to_string()))?;
    let model = crate::model::open(&onnx)?;
    let opts = trellis_frontend::ImportOptions {
        input_shapes: folder
            .as_ref()
            .map(|f| f.record.input_shapes.clone())
            .unwrap_or_default(),
        ..Default::default()
    };
    let mut fp32 = crate::model::import(&model, &onnx, &opts)?;
    crate::model::canonicalize(&mut fp32, dumps)?;
    // a QONNX model on a board that streams its quantisers (FINN) runs as it is: its own
    // quantisers are the board's numerics (the streamlined bundle computes the same), so
    // nothing is quantised again
    let own = folder.is_none()
        && matches!(numerics, Numerics::Quantized(_))
        && board
            .as_ref()
            .is_some_and(|b| trellis_backends::target_of(b).reads_qonnx())
        && crate::compile::carries_quantisers(&fp32);
    let numerics = if own {
        log::info!("the model carries its own quantisers: evaluated in them, not calibrated");
        Numerics::Fp32
    } else {
        numerics
    };
    let names = output_names(&fp32);
    let target = match numerics {
        Numerics::Fp16Storage | Numerics::Fp16Weights => {
            if folder.is_some() {
                return Err(bad(
                    "--precision fp16 evaluates a float model, not a quantised folder",
                ));
            }
            let mut g = fp32.clone();
            trellis_interp::fp16::round_constants(&mut g);
            Runner {
                weights: Default::default(),
                label: "fp16".into(),
                graph: g,
                fp16: true,
                scheme: None,
            }
        }
        Numerics::Fp32 => Runner::float(if own { "qonnx" } else { "fp32" }, &fp32),
        Numerics::Quantized(w) if folder.as_ref().is_some_and(|f| f.record.scheme == w) => {
            let f = folder.as_ref().expect("checked");
            let mut g = fp32.clone();
            f.apply(&mut g, dumps)?;
            Runner {
                weights: Default::default(),
                fp16: false,
                label: w.name().into(),
                graph: w.prepare(&g),
                scheme: Some((w, f.record.keep_float.clone())),
            }
        }
        Numerics::Quantized(scheme) if job.outputs_from.is_none() => {
            let calib = job.calib.as_ref().ok_or_else(|| {
                bad(format!(
                    "{} numerics need --calib DATA (or a folder written by `trellis quantize`)",
                    scheme.name()
                ))
            })?;
            let shape = fp32.value(fp32.inputs()[0]).ty.shape.clone();
            let src = crate::data::Source::open(calib, &shape, Some(&spec), "--calib")?;
            let opts = QuantizeOptions {
                method: scheme.default_method(),
                ..Default::default()
            };
            let mut legal = fp32.clone();
            crate::model::run_passes(
                &mut legal,
                trellis_passes::PassManager::new(trellis_passes::legalize(
                    scheme,
                    &Default::default(),
                )),
                dumps,
            )?;
            let fidelity = DetectionFidelity::of(Some(&card), Some(&spec), output_names(&legal))?;
            let g = crate::quantize::calibrate_and_quantize(
                &legal,
                &src,
                job.max_samples,
                scheme,
                &opts,
                fidelity.as_ref(),
                progress,
                dumps,
            )?
            .graph;
            Runner {
                weights: Default::default(),
                fp16: false,
                label: scheme.name().into(),
                graph: scheme.prepare(&g),
                scheme: Some((scheme, Default::default())),
            }
        }
        Numerics::Quantized(scheme) => Runner::float(scheme.name(), &fp32),
    };
    let data = open_dataset(&job.images, job.annotations.as_deref(), &card)?;
    let threshold = if job.tune_threshold {
        None
    } else {
        Some(job.threshold.unwrap_or_else(|| default_threshold(&card)))
    };
    let mut results: Vec<(String, Value, Option<DetectionRun>)> = Vec::new();
    let mut runners = vec![&target];
    let fp32_runner;
    if job.compare_fp32 && (target.scheme.is_some() || target.fp16) {
        fp32_runner = Runner::float("fp32", &fp32);
        runners.insert(0, &fp32_runner);
    }
    if let Some(d) = &job.dump_inputs {
        std::fs::create_dir_all(d)
            .map_err(|e| bad(format!("cannot create {}: {e}", d.display())))?;
    }
    let external;
    if job.outputs_from.is_some() {
        external = Runner::float("external", &fp32);
        runners = vec![&external];
    }
    // inputs dumped or outputs read by index need the inferences in order
    let parallel = job.dump_inputs.is_none() && job.outputs_from.is_none();
    let mut throughput = serde_json::Map::new();
    for r in runners {
        let k = std::sync::atomic::AtomicUsize::new(0);
        let started = std::time::Instant::now();
        let (m, det) = evaluate(
            &card,
            &spec,
            &data,
            &names,
            &|x| {
                let idx = k.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                if let (Some(d), Some(t)) = (&job.dump_inputs, x.first())
                    && std::ptr::eq(r, &target)
                {
                    let bytes = crate::npy::write(t).map_err(crate::internal)?;
                    crate::output::write_one(&d.join(format!("input_{idx:05}.npy")), &bytes)
                        .map_err(|e| bad(format!("cannot write into {}: {e}", d.display())))?;
                }
                match &job.outputs_from {
                    Some(d) => (0..names.len())
                        .map(|j| {
                            let p = d.join(format!("output_{idx:05}_{j}.npy"));
                            let bytes = std::fs::read(&p)
                                .map_err(|e| bad(format!("{}: {e}", p.display())))?;
                            crate::npy::read(&bytes)
                                .map_err(|e| bad(format!("{}: {e}", p.display())))
                        })
                        .collect(),
                    None => r.infer(x),
                }
            },
            parallel,
            threshold,
            &format!("eval {}", r.label),
            progress,
        )?;
        let seconds = started.elapsed().as_secs_f64();
        throughput.insert(
            r.label.clone(),
            json!({
                "seconds": seconds,
                "images_per_s": data.len() as f64 / seconds.max(1e-9),
                "inferences_per_s": k.into_inner() as f64 / seconds.max(1e-9),
            }),
        );
        results.push((r.label.clone(), m, det));
    }
    // Detection: headline metrics at the chosen threshold; curves.
    let mut files: Vec<(String, Vec<u8>)> = Vec::new();
    let mut report = serde_json::Map::new();
    let mut f1_series = Vec::new();
    let mut pr_series = Vec::new();
    let mut markers = Vec::new();
    let class_names = classes(&card).unwrap_or_default();
    for (k, (label, m, det)) in results.iter().enumerate() {
        let m = match det {
            Some(d) => {
                let (summary, points, rep) = detection_summary(d, threshold);
                // One colour per numerics on the F1 plot; on the PR plot one colour per
                // class and one line style per numerics.
                f1_series.push(crate::plot::Series::new(
                    format!("F1 ({label})"),
                    points.iter().map(|p| (p.threshold, p.f1)).collect(),
                    k,
                ));
                let chosen = summary["threshold"].as_f64().unwrap_or(0.5);
                if threshold.is_none() || k == 0 {
                    markers.push(crate::plot::Marker {
                        x: chosen,
                        label: if threshold.is_some() {
                            format!("threshold {chosen:.2}")
                        } else {
                            format!("{label}: {chosen:.2}")
                        },
                    });
                }
                for (c, cr) in rep.classes {
                    if cr.positives > 0 {
                        let colour = class_names.iter().position(|n| *n == c).unwrap_or(0);
                        pr_series.push(crate::plot::Series {
                            label: format!("{c} ({label})"),
                            points: cr.curve.clone(),
                            colour,
                            style: crate::plot::LineStyle::nth(k),
                        });
                    }
                }
                summary
            }
            None => m.clone(),
        };
        report.insert(label.clone(), m);
    }
    let mut doc = json!({
        "model": job.model.display().to_string(),
        "images": job.images.display().to_string(),
        "precision": target.label,
        "threshold": if job.tune_threshold { json!("tuned") } else { json!(threshold) },
        "metrics": report,
    });
    if results.len() == 2 {
        doc["drop"] = drops(&doc["metrics"]["fp32"], &doc["metrics"][&target.label]);
    }
    files.push(("metrics.json".into(), crate::quantize::pretty(&doc)?));
    // timings go to the terminal and --json only: the written metrics stay the same bytes
    doc["throughput"] = Value::Object(throughput);
    if !pr_series.is_empty() {
        let plot = |title: &str,
                    x: &str,
                    y: &str,
                    s: &[crate::plot::Series],
                    m: &[crate::plot::Marker]| {
            crate::plot::line_plot(title, x, y, s, m)
                .map_err(|e| crate::internal(format!("plot: {e}")))
        };
        let pr = plot(
            "Precision–recall (IoU 0.5)",
            "recall",
            "precision",
            &pr_series,
            &[],
        )?;
        let f1 = plot(
            "F1 vs confidence threshold",
            "threshold",
            "F1",
            &f1_series,
            &markers,
        )?;
        files.push(("pr_curves.svg".into(), pr.into_bytes()));
        files.push(("f1_threshold.svg".into(), f1.into_bytes()));
    }
    let text = render(&doc);
    Ok(EvalOutcome { doc, files, text })
}

/// The metrics table: one column per numerics, a drop column when comparing.
pub fn render(doc: &Value) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let m = doc["metrics"].as_object().cloned().unwrap_or_default();
    // FP32 first, then the target.
    let mut cols: Vec<&String> = m.keys().collect();
    cols.sort_by_key(|c| (c.as_str() != "fp32", c.as_str()));
    let detector = m.values().any(|v| v.get("map50").is_some());
    let _ = writeln!(
        s,
        "{} on {}{}",
        doc["model"].as_str().unwrap_or(""),
        doc["images"].as_str().unwrap_or(""),
        if detector {
            format!(" (threshold: {})", doc["threshold"])
        } else {
            String::new()
        }
    );
    let mut header = format!("  {:<20}", "metric");
    for c in &cols {
        header += &format!(" {c:>10}");
    }
    if doc.get("drop").is_some() {
        header += &format!(" {:>10}", "drop");
    }
    let _ = writeln!(s, "{header}");
    let keys = [
        "map50",
        "threshold",
        "precision",
        "recall",
        "f1",
        "tp",
        "fp",
        "fn",
        "accuracy",
        "balanced_accuracy",
        "macro_f1",
        "images",
    ];
    for k in keys {
        if cols.iter().all(|c| m[*c].get(k).is_none()) {
            continue;
        }
        let mut line = format!("  {k:<20}");
        for c in &cols {
            line += &match m[*c].get(k) {
                Some(v) if v.is_u64() => format!(" {:>10}", v.as_u64().unwrap_or(0)),
                Some(v) => format!(" {:>10.4}", v.as_f64().unwrap_or(f64::NAN)),
                None => format!(" {:>10}", "-"),
            };
        }
        if let Some(d) = doc.get("drop").and_then(|d| d.get(k)) {
            line += &format!(" {:>+10.4}", d.as_f64().unwrap_or(0.0));
        }
        let _ = writeln!(s, "{line}");
    }
    // Per class: AP@0.5 in every column (and its drop), then the 11-point APs.
    if let Some(first) = cols.first()
        && let Some(classes) = m[*first].get("classes").and_then(Value::as_object)
    {
        let mut header = format!("\n  {:<20}", "class");
        for c in &cols {
            header += &format!(" {:>12}", format!("AP {c}"));
        }
        if cols.len() == 2 {
            header += &format!(" {:>10}", "drop");
        }
        for c in &cols {
            header += &format!(" {:>12}", format!("11-pt {c}"));
        }
        let _ = writeln!(s, "{header}");
        let ap = |c: &str, class: &str, key: &str| {
            m[c].get("classes")
                .and_then(|v| v.get(class))
                .and_then(|v| v.get(key))
                .and_then(Value::as_f64)
        };
        for class in classes.keys() {
            let mut line = format!("  {class:<20}");
            for c in &cols {
                line += &ap(c, class, "ap50")
                    .map_or(format!(" {:>12}", "-"), |v| format!(" {v:>12.4}"));
            }
            if let [a, b] = cols[..] {
                line += &match (ap(a, class, "ap50"), ap(b, class, "ap50")) {
                    (Some(x), Some(y)) => format!(" {:>+10.4}", x - y),
                    _ => format!(" {:>10}", "-"),
                };
            }
            for c in &cols {
                line += &ap(c, class, "ap50_11pt")
                    .map_or(format!(" {:>12}", "-"), |v| format!(" {v:>12.4}"));
            }
            let _ = writeln!(s, "{line}");
        }
    }
    if let Some(c) = m.values().next().and_then(|v| v.get("confusion")) {
        let _ = writeln!(s, "\n  confusion (rows truth, columns predicted): {c}");
    }
    if let Some(t) = doc.get("throughput").and_then(Value::as_object) {
        let parts: Vec<String> = cols
            .iter()
            .filter_map(|c| t.get(*c).map(|v| (c, v)))
            .map(|(c, v)| {
                format!(
                    "{c} {:.1} images/s ({:.1} inferences/s, {:.2} s)",
                    v["images_per_s"].as_f64().unwrap_or(0.0),
                    v["inferences_per_s"].as_f64().unwrap_or(0.0),
                    v["seconds"].as_f64().unwrap_or(0.0)
                )
            })
            .collect();
        if !parts.is_empty() {
            let _ = writeln!(s, "\n  throughput: {}", parts.join("; "));
        }
    }
    s
}

/// A card's `decoding` section.
fn card_decoding(dec: &Value) -> Result<Decoding> {
    serde_path_to_error::deserialize(dec.clone())
        .map_err(|e| bad(format!("card.json decoding: {e}")))
}

/// Output tensors as the decoder reads them, named in order.
fn output_views<'a>(outs: &'a [Tensor], names: &'a [String]) -> Vec<Output<'a>> {
    outs.iter()
        .zip(names)
        .map(|(t, n)| Output {
            name: n,
            shape: &t.shape,
            data: t.as_f32().unwrap_or(&[]),
        })
        .collect()
}

/// The names of a graph's outputs, in order.
pub fn output_names(g: &trellis_ir::Graph) -> Vec<String> {
    g.outputs()
        .iter()
        .map(|&o| g.value(o).name.clone())
        .collect()
}

/// How far a quantised detector's detections are from its own FP32 detections on the same
/// input, without labels: what `--method auto` ranks observer configurations by for a
/// detector with a card. Output SQNR is dominated by the thousands of background anchors
/// whose logits nothing reads after the sigmoid, so an observer that clips the few large
/// activations a confident detection is made of can win on SQNR and lose points of mAP
/// (YOLOv4-tiny under percentile: +2.8 dB output SQNR, −6.3 mAP points on its test split).
/// Both outputs are decoded with the card's decoding and NMS; each FP32 detection, in
/// descending score, takes the unmatched detection of its class that overlaps it most, and
/// costs `|s − s'| + s·(1 − IoU)` when that IoU is at least 0.5, `s` when none does; every
/// detection left unmatched costs its score. The error is the total cost over the total
/// FP32 score, so a detection weighs what it scores.
pub struct DetectionFidelity {
    decoding: Decoding,
    classes: usize,
    size: (f64, f64),
    outputs: Vec<String>,
}

impl DetectionFidelity {
    /// For a detector's card (its decoding and classes), its preprocessing spec and graph
    /// output names; `None` without a card, for a classifier, or without a spec.
    pub fn of(
        card: Option<&Value>,
        spec: Option<&PreprocessSpec>,
        outputs: Vec<String>,
    ) -> Result<Option<DetectionFidelity>> {
        let (Some(card), Some(spec)) = (card, spec) else {
            return Ok(None);
        };
        let Some(dec) = card.get("decoding") else {
            return Ok(None);
        };
        if card.get("task").and_then(Value::as_str) != Some("detection") {
            return Ok(None);
        }
        let [w, h] = spec.size;
        Ok(Some(DetectionFidelity {
            decoding: card_decoding(dec)?,
            classes: classes(card)?.len(),
            size: (w as f64, h as f64),
            outputs,
        }))
    }

    /// One input's outputs decoded with the card's decoding and NMS, in descending score.
    pub fn detections(&self, outs: &[Tensor]) -> Result<Vec<decode::Detection>> {
        let views = output_views(outs, &self.outputs);
        let mut d = decode::decode(&self.decoding, &views, self.classes, self.size, self.size)
            .map_err(|e| bad(e.to_string()))?;
        // descending score, then position: the same order whatever NMS returned
        d.sort_by(|a, b| {
            b.score
                .total_cmp(&a.score)
                .then(a.class.cmp(&b.class))
                .then(a.bbox.map(f64::to_bits).cmp(&b.bbox.map(f64::to_bits)))
        });
        Ok(d)
    }

    /// `(cost, FP32 score)` of one input's quantised outputs `got` against its FP32
    /// detections `want` ([`DetectionFidelity::detections`]); sum them over inputs and
    /// divide for the error.
    pub fn cost(&self, want: &[decode::Detection], got: &[Tensor]) -> Result<(f64, f64)> {
        Ok(match_cost(want, &self.detections(got)?))
    }
}

/// `(cost, total score of want)` of detections `have` against `want`, both in descending
/// score ([`DetectionFidelity`]'s rule).
fn match_cost(want: &[decode::Detection], have: &[decode::Detection]) -> (f64, f64) {
    let mut taken = vec![false; have.len()];
    let (mut cost, mut weight) = (0.0, 0.0);
    for d in want {
        weight += d.score;
        let best = have
            .iter()
            .enumerate()
            .filter(|(j, q)| !taken[*j] && q.class == d.class)
            .map(|(j, q)| (j, decode::iou(&d.bbox, &q.bbox)))
            .fold(None, |b: Option<(usize, f64)>, (j, iou)| match b {
                Some((_, bi)) if bi >= iou => b,
                _ => Some((j, iou)),
            });
        match best {
            Some((j, iou)) if iou >= 0.5 => {
                taken[j] = true;
                cost += (d.score - have[j].score).abs() + d.score * (1.0 - iou);
            }
            _ => cost += d.score,
        }
    }
    cost += have
        .iter()
        .zip(&taken)
        .filter(|(_, t)| !**t)
        .map(|(q, _)| q.score)
        .sum::<f64>();
    (cost, weight)
}

#[cfg(test)]
mod fidelity_tests {
    use super::match_cost;
    use trellis_perception::decode::Detection;

    fn det(class: usize, score: f64, x0: f64) -> Detection {
        Detection {
            class,
            score,
            bbox: [x0, 0.0, x0 + 10.0, 10.0],
        }
    }

    /// The same detections cost nothing; a score that moves costs the move; a box shifted
    /// by a fifth of its width (IoU 8/12) costs its score times 1 − IoU; a detection lost,
    /// of another class, or overlapping less than half costs its score, and so does one
    /// that appears.
    #[test]
    fn each_detection_costs_what_it_scores() {
        let want = [det(0, 0.9, 0.0), det(1, 0.5, 100.0)];
        assert_eq!(match_cost(&want, &want), (0.0, 1.4));
        let (c, w) = match_cost(&want, &[det(0, 0.8, 0.0), det(1, 0.5, 100.0)]);
        assert!((c - 0.1).abs() < 1e-12 && w == 1.4, "{c}");
        let (c, _) = match_cost(&want, &[det(0, 0.9, 2.0), det(1, 0.5, 100.0)]);
        assert!((c - 0.9 * (1.0 - 8.0 / 12.0)).abs() < 1e-12, "{c}");
        let (c, _) = match_cost(&want, &[det(0, 0.9, 0.0)]);
        assert!((c - 0.5).abs() < 1e-12, "{c}");
        let (c, _) = match_cost(&want, &[det(1, 0.9, 0.0), det(1, 0.5, 100.0)]);
        assert!((c - 1.8).abs() < 1e-12, "lost and appeared: {c}");
        let (c, _) = match_cost(&want, &[det(0, 0.9, 6.0), det(1, 0.5, 100.0)]);
        assert!((c - 1.8).abs() < 1e-12, "IoU 4/16 is no match: {c}");
        // two candidates: the one overlapping most is taken
        let (c, _) = match_cost(&want[..1], &[det(0, 0.9, 3.0), det(0, 0.9, 1.0)]);
        let iou = 9.0 / 11.0;
        assert!((c - (0.9 * (1.0 - iou) + 0.9)).abs() < 1e-12, "{c}");
    }
}
