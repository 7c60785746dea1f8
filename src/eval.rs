//! Accuracy of a model on a labelled folder, whatever computes it (the FP32 interpreter or
//! a target's integer arithmetic): detection through the card's decoding and NMS to Pascal
//! VOC metrics with the thesis' confidence sweep, classification to accuracy, balanced
//! accuracy and macro F1.

use crate::{Failure, bad};
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use trellis::progress::Progress;
use trellis_ir::Tensor;
use trellis_perception::decode::{self, Decoding, Output};
use trellis_perception::metrics::{self, Detection, GroundTruth};
use trellis_perception::preprocess::{self, PreprocessSpec};

/// A labelled folder.
pub enum Dataset {
    /// Images with Pascal VOC annotations (matched by file stem).
    Detection(Vec<(PathBuf, PathBuf)>),
    /// Images in one sub-folder per class; the class index of each.
    Classification(Vec<(PathBuf, usize)>),
}

impl Dataset {
    /// Number of images.
    pub fn len(&self) -> usize {
        match self {
            Dataset::Detection(v) => v.len(),
            Dataset::Classification(v) => v.len(),
        }
    }
}

fn files_with(dir: &Path, ext: &str) -> Result<Vec<PathBuf>, Failure> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let rd = std::fs::read_dir(&d).map_err(|e| bad(anyhow::anyhow!("{}: {e}", d.display())))?;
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
pub fn classes(card: &Value) -> Result<Vec<String>, Failure> {
    card.get("classes")
        .and_then(Value::as_array)
        .map(|a| {
            a.iter()
                .filter_map(|c| c.as_str().map(String::from))
                .collect()
        })
        .filter(|v: &Vec<String>| !v.is_empty())
        .ok_or_else(|| bad(anyhow::anyhow!("the model card has no classes")))
}

/// Opens a labelled folder for a card's task: a detection folder holds `images/` and
/// `annotations/` (any depth, matched by stem); a classification folder one sub-folder
/// per class name.
pub fn open_dataset(dir: &Path, card: &Value) -> Result<Dataset, Failure> {
    let task = card
        .get("task")
        .and_then(Value::as_str)
        .unwrap_or("detection");
    if task == "classification" {
        let names = classes(card)?;
        let mut items = Vec::new();
        for (k, c) in names.iter().enumerate() {
            let d = dir.join(c);
            if d.is_dir() {
                for f in preprocess::image_files(&d)
                    .map_err(|e| bad(anyhow::anyhow!("{}: {e}", d.display())))?
                {
                    items.push((f, k));
                }
            }
        }
        if items.is_empty() {
            return Err(bad(anyhow::anyhow!(
                "{}: no images in class folders {}",
                dir.display(),
                names.join(", ")
            )));
        }
        return Ok(Dataset::Classification(items));
    }
    let (img_dir, ann_dir) = (dir.join("images"), dir.join("annotations"));
    if !img_dir.is_dir() || !ann_dir.is_dir() {
        return Err(bad(anyhow::anyhow!(
            "{}: a detection folder needs images/ and annotations/ sub-folders",
            dir.display()
        )));
    }
    let mut xml: BTreeMap<String, PathBuf> = BTreeMap::new();
    for p in files_with(&ann_dir, "xml")? {
        if let Some(stem) = p.file_stem().and_then(|s| s.to_str()) {
            xml.insert(stem.to_string(), p);
        }
    }
    let images = preprocess::image_files(&img_dir)
        .map_err(|e| bad(anyhow::anyhow!("{}: {e}", img_dir.display())))?;
    let mut items = Vec::new();
    for img in images {
        let stem = img.file_stem().and_then(|s| s.to_str()).unwrap_or("");
        let ann = xml.get(stem).ok_or_else(|| {
            bad(anyhow::anyhow!(
                "{}: no annotation {stem}.xml under {}",
                img.display(),
                ann_dir.display()
            ))
        })?;
        items.push((img, ann.clone()));
    }
    if items.is_empty() {
        return Err(bad(anyhow::anyhow!("{}: no images", img_dir.display())));
    }
    Ok(Dataset::Detection(items))
}

/// Per-image results of a detector, kept for curves and side-by-side comparisons.
pub struct DetectionRun {
    /// Ground truth and detections per image.
    pub images: Vec<(Vec<GroundTruth>, Vec<Detection>)>,
}

/// Runs `infer` over a dataset and returns the metrics as JSON (the model card's keys:
/// `map50`, `ap50`, `threshold`, `precision`, `recall`, `f1`, `tp`, `fp`, `fn`, `images`
/// for detection; `accuracy`, `balanced_accuracy`, `macro_f1`, `confusion`, `images` for
/// classification) and, for detection, the per-image results.
pub fn evaluate(
    card: &Value,
    spec: &PreprocessSpec,
    data: &Dataset,
    output_names: &[String],
    infer: &mut dyn FnMut(Vec<Tensor>) -> Result<Vec<Tensor>, Failure>,
    label: &str,
) -> Result<(Value, Option<DetectionRun>), Failure> {
    let shape = spec.shape();
    let bar = Progress::new(data.len(), label);
    match data {
        Dataset::Classification(items) => {
            let names = classes(card)?;
            let mut confusion = vec![vec![0usize; names.len()]; names.len()];
            let out_spec = card.get("output");
            for (i, (path, truth)) in items.iter().enumerate() {
                let img = preprocess::load_image(path).map_err(bad)?;
                let outs = infer(vec![Tensor::from_f32(shape.clone(), spec.tensor(&img))])?;
                let y = outs
                    .first()
                    .and_then(|t| t.as_f32())
                    .ok_or_else(|| bad(anyhow::anyhow!("the model gave no f32 output")))?;
                let pred = match out_spec.and_then(|o| o.get("kind")).and_then(Value::as_str) {
                    Some("binary-logit") => {
                        let pos = out_spec
                            .and_then(|o| o.get("positive_class"))
                            .and_then(Value::as_str)
                            .and_then(|p| names.iter().position(|n| n == p))
                            .ok_or_else(|| {
                                bad(anyhow::anyhow!("card output.positive_class is not a class"))
                            })?;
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
                    return Err(bad(anyhow::anyhow!(
                        "the model predicts class {pred} of {}",
                        names.len()
                    )));
                }
                confusion[*truth][pred] += 1;
                bar.tick(i + 1);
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
            let dec: Decoding = serde_path_to_error::deserialize(
                card.get("decoding")
                    .cloned()
                    .ok_or_else(|| bad(anyhow::anyhow!("the model card has no decoding")))?,
            )
            .map_err(|e| bad(anyhow::anyhow!("card.json decoding: {e}")))?;
            let mut images = Vec::new();
            for (i, (path, ann)) in items.iter().enumerate() {
                let gts = metrics::read_voc(ann).map_err(bad)?;
                let img = preprocess::load_image(path).map_err(bad)?;
                let outs = infer(vec![Tensor::from_f32(shape.clone(), spec.tensor(&img))])?;
                let views: Vec<Output<'_>> = outs
                    .iter()
                    .zip(output_names)
                    .map(|(t, n)| Output {
                        name: n,
                        shape: &t.shape,
                        data: t.as_f32().unwrap_or(&[]),
                    })
                    .collect();
                let [w, h] = spec.size;
                let dets = decode::decode(
                    &dec,
                    &views,
                    names.len(),
                    (w as f64, h as f64),
                    (img.width as f64, img.height as f64),
                )
                .map_err(bad)?;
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
                images.push((gts, dets));
                bar.tick(i + 1);
            }
            let refs: Vec<(&[GroundTruth], &[Detection])> =
                images.iter().map(|(g, d)| (&g[..], &d[..])).collect();
            let rep = metrics::evaluate(&refs, 0.5);
            let (points, best) = metrics::confidence_sweep(&refs, 0.5);
            let b = points[best];
            let ap50: BTreeMap<&String, f64> = rep
                .classes
                .iter()
                .filter(|(_, c)| c.positives > 0)
                .map(|(n, c)| (n, c.ap))
                .collect();
            Ok((
                json!({
                    "map50": rep.map,
                    "ap50": ap50,
                    "threshold": b.threshold,
                    "precision": b.precision,
                    "recall": b.recall,
                    "f1": b.f1,
                    "tp": b.tp,
                    "fp": b.fp,
                    "fn": b.fn_,
                    "images": items.len(),
                }),
                Some(DetectionRun { images }),
            ))
        }
    }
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
