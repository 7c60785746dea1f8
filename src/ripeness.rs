//! `trellis ripeness fit|eval`: the HSV ripeness (fixation) classifier of thesis §3.2.4.2
//! and §3.3.3.1, fitted from and scored on labelled boxes.

use crate::{Failure, bad, internal};
use clap::{Args, Subcommand};
use serde_json::{Value, json};
use std::path::{Path, PathBuf};
use trellis::progress::Progress;
use trellis_perception::metrics;
use trellis_perception::preprocess::{self, RgbImage};
use trellis_perception::ripeness::{self, QuadraticMap};

/// The four ripeness classes of the thesis, in index order.
pub const CLASSES: [&str; 4] = ["Green", "Turning", "Light Red", "Red"];

/// `trellis ripeness`.
#[derive(Subcommand)]
pub enum RipenessCmd {
    /// Fit the quadratic hue → class map from labelled boxes and write it as JSON.
    Fit(FitArgs),
    /// Classify labelled boxes with a fitted map and print accuracy, balanced accuracy,
    /// macro F1 and the confusion matrix.
    Eval(RipenessEvalArgs),
}

/// Where the labelled boxes come from.
#[derive(Args)]
pub struct BoxesArgs {
    /// Images (any depth).
    #[arg(long, value_name = "DIR")]
    images: PathBuf,
    /// Pascal VOC annotations whose labels are the ripeness classes, matched by file stem.
    #[arg(long, value_name = "DIR")]
    annotations: PathBuf,
    /// Mixture components fitted to each box's hues (the fruit and its background).
    #[arg(long, default_value_t = 2)]
    components: usize,
}

/// Arguments of `trellis ripeness fit`.
#[derive(Args)]
pub struct FitArgs {
    #[command(flatten)]
    boxes: BoxesArgs,
    /// Where to write the map (JSON: coefficients, classes, hue shift).
    #[arg(long, value_name = "MAP.json")]
    out: PathBuf,
    /// Also print every box's hue and class as JSON.
    #[arg(long)]
    json: bool,
}

/// Arguments of `trellis ripeness eval`.
#[derive(Args)]
pub struct RipenessEvalArgs {
    #[command(flatten)]
    boxes: BoxesArgs,
    /// A map written by `trellis ripeness fit`.
    #[arg(long, value_name = "MAP.json")]
    map: PathBuf,
    /// Print the metrics (and every box's hue, truth and prediction) as JSON.
    #[arg(long)]
    json: bool,
}

/// Every non-difficult box with a ripeness label: its dominant hue and class index.
fn labelled_hues(a: &BoxesArgs) -> Result<Vec<(f64, usize)>, Failure> {
    if !(1..=8).contains(&a.components) {
        return Err(bad(anyhow::anyhow!(
            "--components must be 1..=8, got {}",
            a.components
        )));
    }
    let card = json!({"task": "detection", "classes": CLASSES});
    let trellis_pipeline::eval::Dataset::Detection(items) =
        trellis_pipeline::eval::open_dataset(&a.images, Some(&a.annotations), &card)?
    else {
        return Err(internal(anyhow::anyhow!("expected a detection dataset")));
    };
    let bar = Progress::new(items.len(), "reading boxes");
    let mut out = Vec::new();
    for (i, (img_path, ann)) in items.iter().enumerate() {
        let img = preprocess::load_image(img_path).map_err(bad)?;
        for gt in metrics::read_voc(ann).map_err(bad)? {
            let Some(class) = CLASSES.iter().position(|c| *c == gt.label) else {
                return Err(bad(anyhow::anyhow!(
                    "{}: label {:?} is not a ripeness class ({})",
                    ann.display(),
                    gt.label,
                    CLASSES.join(", ")
                )));
            };
            if gt.difficult {
                continue;
            }
            if let Some(h) = ripeness::box_hue(&box_pixels(&img, &gt.bbox), a.components) {
                out.push((h, class));
            }
        }
        bar.tick(i + 1);
    }
    if out.is_empty() {
        return Err(bad(anyhow::anyhow!("no labelled boxes found")));
    }
    Ok(out)
}

/// The pixels inside a box (clipped to the image), as RGB triples.
fn box_pixels(img: &RgbImage, b: &[f64; 4]) -> Vec<[u8; 3]> {
    let clip = |v: f64, hi: usize| (v.max(0.0) as usize).min(hi);
    let (x0, y0) = (
        clip(b[0].floor(), img.width),
        clip(b[1].floor(), img.height),
    );
    let (x1, y1) = (clip(b[2].ceil(), img.width), clip(b[3].ceil(), img.height));
    let mut px = Vec::with_capacity((x1 - x0) * (y1 - y0));
    for y in y0..y1 {
        for x in x0..x1 {
            let i = (y * img.width + x) * 3;
            px.push([img.data[i], img.data[i + 1], img.data[i + 2]]);
        }
    }
    px
}

fn read_map(path: &Path) -> Result<QuadraticMap, Failure> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| bad(anyhow::anyhow!("--map {}: {e}", path.display())))?;
    let v: Value = serde_json::from_str(&text)
        .map_err(|e| bad(anyhow::anyhow!("--map {}: {e}", path.display())))?;
    let c: Vec<f64> = v
        .get("coefficients")
        .and_then(Value::as_array)
        .map(|a| a.iter().filter_map(Value::as_f64).collect())
        .unwrap_or_default();
    match c[..] {
        [a, b, c] if [a, b, c].iter().all(|x| x.is_finite()) => Ok(QuadraticMap {
            coefficients: [a, b, c],
        }),
        _ => Err(bad(anyhow::anyhow!(
            "--map {}: \"coefficients\" must be three finite numbers [a, b, c]",
            path.display()
        ))),
    }
}

/// `trellis ripeness`.
pub fn run(cmd: RipenessCmd) -> Result<(), Failure> {
    match cmd {
        RipenessCmd::Fit(a) => {
            let boxes = labelled_hues(&a.boxes)?;
            let (h, c): (Vec<f64>, Vec<usize>) = boxes.iter().copied().unzip();
            let map = QuadraticMap::fit(&h, &c).ok_or_else(|| {
                bad(anyhow::anyhow!(
                    "the boxes' hues do not determine a quadratic (fewer than three distinct hues)"
                ))
            })?;
            let doc = json!({
                "coefficients": map.coefficients,
                "classes": CLASSES,
                "hue_shift": ripeness::HUE_SHIFT,
                "components": a.boxes.components,
                "boxes": boxes.len(),
                "formula": "class = round(a·h² + b·h + c), clamped to 0..3; h = dominant mixture mean of (OpenCV hue + hue_shift) mod 180",
            });
            let text = serde_json::to_string_pretty(&doc).map_err(internal)? + "\n";
            trellis::output::write_one(&a.out, text.as_bytes())
                .map_err(|e| bad(anyhow::anyhow!("cannot write {}: {e}", a.out.display())))?;
            if a.json {
                let mut d = doc;
                d["hues"] = json!(h);
                d["truth"] = json!(c);
                println!("{}", serde_json::to_string_pretty(&d).map_err(internal)?);
            } else {
                let [qa, qb, qc] = map.coefficients;
                println!(
                    "fitted on {} boxes: class ≈ {qa:.6e}·h² + {qb:.6e}·h + {qc:.6e}; wrote {}",
                    boxes.len(),
                    a.out.display()
                );
            }
            Ok(())
        }
        RipenessCmd::Eval(a) => {
            let map = read_map(&a.map)?;
            let boxes = labelled_hues(&a.boxes)?;
            let mut confusion = vec![vec![0usize; CLASSES.len()]; CLASSES.len()];
            let mut pred = Vec::with_capacity(boxes.len());
            for &(h, c) in &boxes {
                let p = map.classify(h, CLASSES.len());
                confusion[c][p] += 1;
                pred.push(p);
            }
            let m = metrics::classification(confusion);
            let doc = json!({
                "boxes": boxes.len(),
                "accuracy": m.accuracy,
                "balanced_accuracy": m.balanced_accuracy,
                "macro_f1": m.macro_f1,
                "confusion": m.confusion,
                "classes": CLASSES,
            });
            if a.json {
                let mut d = doc;
                d["hues"] = json!(boxes.iter().map(|b| b.0).collect::<Vec<_>>());
                d["truth"] = json!(boxes.iter().map(|b| b.1).collect::<Vec<_>>());
                d["predicted"] = json!(pred);
                println!("{}", serde_json::to_string_pretty(&d).map_err(internal)?);
            } else {
                println!(
                    "{} boxes: accuracy {:.4}, balanced accuracy {:.4}, macro F1 {:.4}",
                    boxes.len(),
                    m.accuracy,
                    m.balanced_accuracy,
                    m.macro_f1
                );
                println!(
                    "confusion (rows truth, columns predicted; {}):",
                    CLASSES.join(", ")
                );
                for (name, row) in CLASSES.iter().zip(&m.confusion) {
                    println!("  {name:<10} {row:?}");
                }
            }
            Ok(())
        }
    }
}
