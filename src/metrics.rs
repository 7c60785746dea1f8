//! `trellis metrics`: Pascal VOC metrics of detections produced elsewhere (on the board, say)
//! against VOC annotations, the workflow of the metrics tool the thesis used.

use crate::{Failure, bad};
use clap::Args;
use serde_json::{Map, Value, json};
use std::path::PathBuf;
use trellis_perception::metrics;

/// `trellis metrics`.
#[derive(Args)]
pub struct MetricsArgs {
    /// Folder of `<image>.txt` files, one `label score xmin ymin xmax ymax` line (absolute
    /// pixels) per detection; an image without a file has no detections.
    #[arg(long, value_name = "DIR")]
    detections: PathBuf,
    /// Folder of Pascal VOC `<image>.xml` annotations.
    #[arg(long, value_name = "DIR")]
    annotations: PathBuf,
    /// IoU a detection needs to match a ground truth.
    #[arg(long, default_value_t = 0.5)]
    iou: f64,
    /// Print `{"mAP", "precision", "recall", "f1", "classes": {label: {"ap", "precision",
    /// "recall", "tp", "fp", "fn"}}}`.
    #[arg(long)]
    json: bool,
}

/// `trellis metrics`.
pub fn run(a: MetricsArgs) -> Result<(), Failure> {
    if !(a.iou.is_finite() && a.iou > 0.0 && a.iou <= 1.0) {
        return Err(bad(anyhow::anyhow!(
            "--iou must be in (0, 1], got {}",
            a.iou
        )));
    }
    let images = metrics::load_dirs(&a.detections, &a.annotations).map_err(bad)?;
    let refs: Vec<(&[metrics::GroundTruth], &[metrics::Detection])> = images
        .iter()
        .map(|(_, g, d)| (g.as_slice(), d.as_slice()))
        .collect();
    let r = metrics::evaluate(&refs, a.iou);
    if a.json {
        let mut classes = Map::new();
        for (label, c) in &r.classes {
            classes.insert(
                label.clone(),
                json!({"ap": c.ap, "precision": c.precision, "recall": c.recall, "tp": c.tp, "fp": c.fp, "fn": c.fn_}),
            );
        }
        println!(
            "{}",
            json!({"mAP": r.map, "precision": r.precision, "recall": r.recall, "f1": r.f1, "classes": Value::Object(classes)})
        );
        return Ok(());
    }
    println!("{} image(s), IoU ≥ {}", images.len(), a.iou);
    println!(
        "{:<24} {:>8} {:>10} {:>8} {:>6} {:>6} {:>6}",
        "class", "AP", "precision", "recall", "TP", "FP", "FN"
    );
    for (label, c) in &r.classes {
        println!(
            "{:<24} {:>8.4} {:>10.4} {:>8.4} {:>6} {:>6} {:>6}",
            label, c.ap, c.precision, c.recall, c.tp, c.fp, c.fn_
        );
    }
    println!(
        "mAP {:.4}  precision {:.4}  recall {:.4}  F1 {:.4}",
        r.map, r.precision, r.recall, r.f1
    );
    Ok(())
}
