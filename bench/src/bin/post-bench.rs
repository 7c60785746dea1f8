//! Post-processing against the network it follows: card-driven decoding + NMS of 1000
//! tiles and Pascal VOC metrics over them, next to the FP32 interpreter's time for one
//! tile of the same model, measured in the same process.
//!
//! Usage: `post-bench MODEL_DIR IMAGE ANNOTATION [TILES] [THREADS]`
//! Prints one JSON object.

use std::path::Path;
use std::time::Instant;
use trellis_ir::Tensor;
use trellis_perception::decode::{self, Decoding, Output};
use trellis_perception::metrics::{self, Detection, GroundTruth};
use trellis_perception::preprocess::{self, PreprocessSpec};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let dir = Path::new(&args[1]);
    let image = Path::new(&args[2]);
    let ann = Path::new(&args[3]);
    let tiles: usize = args.get(4).map_or(1000, |s| s.parse().unwrap());
    let threads: usize = args.get(5).map_or(1, |s| s.parse().unwrap());
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    let card: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("card.json")).unwrap()).unwrap();
    let spec: PreprocessSpec = serde_json::from_value(card["preprocess"].clone()).unwrap();
    let dec: Decoding = serde_json::from_value(card["decoding"].clone()).unwrap();
    let classes: Vec<String> = card["classes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c.as_str().unwrap().to_string())
        .collect();
    let model = trellis_frontend::OnnxModel::open(&dir.join("model.onnx")).unwrap();
    let mut g = model.import(&Default::default()).unwrap();
    trellis_passes::canonicalize()
        .run(&mut g, &mut trellis_passes::NoObserver)
        .unwrap();
    let img = preprocess::load_image(image).unwrap();
    let x = Tensor::from_f32(spec.shape(), spec.tensor(&img));
    let names: Vec<String> = g
        .outputs()
        .iter()
        .map(|&o| g.value(o).name.clone())
        .collect();
    // The network: median of 5 runs after a warm-up.
    let (outs, net_ms) = pool.install(|| {
        let outs = trellis_interp::run(&g, std::slice::from_ref(&x)).unwrap();
        let mut t = Vec::new();
        for _ in 0..5 {
            let s = Instant::now();
            trellis_interp::run(&g, std::slice::from_ref(&x)).unwrap();
            t.push(s.elapsed().as_secs_f64() * 1e3);
        }
        t.sort_by(f64::total_cmp);
        (outs, t[2])
    });
    let views: Vec<Output<'_>> = outs
        .iter()
        .zip(&names)
        .map(|(t, n)| Output {
            name: n,
            shape: &t.shape,
            data: t.as_f32().unwrap(),
        })
        .collect();
    let [w, h] = spec.size;
    let gts = metrics::read_voc(ann).unwrap();
    // Decode + NMS of `tiles` tiles (the same raw outputs each time: decoding does the
    // same work whatever the values).
    let s = Instant::now();
    let mut per_tile: Vec<Vec<Detection>> = Vec::with_capacity(tiles);
    for _ in 0..tiles {
        let d = decode::decode(
            &dec,
            &views,
            classes.len(),
            (w as f64, h as f64),
            (img.width as f64, img.height as f64),
        )
        .unwrap();
        per_tile.push(
            d.into_iter()
                .map(|d| Detection {
                    label: classes[d.class].clone(),
                    score: d.score,
                    bbox: d.bbox,
                })
                .collect(),
        );
    }
    let decode_ms = s.elapsed().as_secs_f64() * 1e3;
    let candidates = per_tile[0].len();
    // Metrics over all tiles, each with the image's ground truth, and the 1 % sweep.
    let s = Instant::now();
    let refs: Vec<(&[GroundTruth], &[Detection])> =
        per_tile.iter().map(|d| (&gts[..], &d[..])).collect();
    let rep = metrics::evaluate(&refs, 0.5);
    let (_, best) = metrics::confidence_sweep(&refs, 0.5);
    let metrics_ms = s.elapsed().as_secs_f64() * 1e3;
    println!(
        "{}",
        serde_json::json!({
            "model": dir.display().to_string(),
            "tiles": tiles,
            "threads": threads,
            "detections_per_tile": candidates,
            "network_ms_per_tile": net_ms,
            "decode_nms_ms_per_tile": decode_ms / tiles as f64,
            "metrics_ms_total": metrics_ms,
            "post_share_of_network": (decode_ms + metrics_ms) / tiles as f64 / net_ms,
            "map50": rep.map,
            "best_threshold_index": best,
        })
    );
}
