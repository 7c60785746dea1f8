//! `trellis eval`: the accuracy of a model on a labelled folder, in FP32 or in a board's or
//! a scheme's arithmetic.

use crate::{DumpArgs, Failure, bad};
use clap::builder::PossibleValuesParser;
use std::path::PathBuf;
use trellis_backends::Numerics;
use trellis_pipeline::eval::EvalJob;

/// Arguments of `trellis eval`.
#[derive(clap::Args)]
pub struct EvalArgs {
    /// A model folder (model.onnx + card.json), or a folder written by `trellis quantize`
    /// (evaluated in its scheme's arithmetic).
    model: PathBuf,
    /// Images: any depth for a detector; one sub-folder per class for a classifier.
    #[arg(long, value_name = "DIR")]
    images: PathBuf,
    /// Pascal VOC annotations, matched to images by file stem (detectors).
    #[arg(long, value_name = "DIR")]
    annotations: Option<PathBuf>,
    /// Numerics: fp32 (the reference interpreter), fp16 (float16 storage: a float16 ONNX
    /// model, a TensorRT fp16 engine), tflite, edgetpu (TFLite int8 after the Edge TPU's
    /// rewrites), tensorrt (int8 Q/DQ), dpu (power-of-two int8) [default: fp32, or the
    /// quantised folder's scheme]. The int8 ones calibrate first on --calib unless MODEL
    /// is a quantised folder.
    #[arg(long, value_parser = PossibleValuesParser::new(Numerics::NAMES))]
    precision: Option<String>,
    /// Evaluate in a board's numerics (see `trellis boards`; a name or FILE.toml);
    /// calibrates on --calib unless MODEL is a quantised folder of the same scheme, or a
    /// QONNX model on a board that streams its quantisers (`zcu104-finn`: evaluated in them).
    #[arg(long, value_name = "NAME", conflicts_with = "precision")]
    board: Option<String>,
    /// Calibration images or .npy batch for an int8 --precision.
    #[arg(long, value_name = "NPY|DIR")]
    calib: Option<PathBuf>,
    /// Calibration samples to use at most.
    #[arg(long, default_value_t = 1000)]
    max_samples: usize,
    /// Preprocessing spec (JSON), overriding the card's or the quantised folder's.
    #[arg(long, value_name = "SPEC.json")]
    preprocess: Option<PathBuf>,
    /// Cut each image into TILE×TILE tiles, run each, and merge the detections with NMS
    /// over the seams (the thesis uses 300).
    #[arg(long)]
    tile: Option<usize>,
    /// Overlap between tiles, as a fraction of the tile.
    #[arg(long, default_value_t = 0.2)]
    overlap: f64,
    /// Choose the confidence threshold that maximises F1 (0 to 100 % in 1 % steps, the
    /// thesis' sweep) instead of --threshold.
    #[arg(long)]
    tune_threshold: bool,
    /// Confidence threshold for precision, recall and F1 [default: the card's tuned FP32
    /// threshold, else 0.5].
    #[arg(long)]
    threshold: Option<f64>,
    /// Also evaluate FP32 and show the drop in each metric.
    #[arg(long, value_name = "fp32")]
    compare: Option<String>,
    /// Folder for metrics.json and the plots (pr_curves.svg, f1_threshold.svg).
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Print metrics.json instead of the table.
    #[arg(long)]
    json: bool,
    /// Also write every preprocessed input (each tile) the evaluation runs, in order, as
    /// DIR/input_00000.npy … (ONNX layout): the inputs to run on a board or in another
    /// runtime for --outputs-from.
    #[arg(long, value_name = "DIR")]
    dump_inputs: Option<PathBuf>,
    /// Score outputs computed elsewhere instead of running the model: DIR/output_K_J.npy is
    /// output J (ONNX layout, f32) for input K of --dump-inputs' order.
    #[arg(long, value_name = "DIR", conflicts_with = "compare")]
    outputs_from: Option<PathBuf>,
    #[command(flatten)]
    dumps: DumpArgs,
}

/// `trellis eval`.
pub fn run(a: EvalArgs) -> Result<(), Failure> {
    trellis_pipeline::with_threads(a.threads, || eval(a))?
}

fn eval(a: EvalArgs) -> Result<(), Failure> {
    if let Some(c) = &a.compare
        && c != "fp32"
    {
        return Err(bad(anyhow::anyhow!("--compare takes fp32, got {c:?}")));
    }
    let job = EvalJob {
        model: a.model.clone(),
        images: a.images.clone(),
        annotations: a.annotations.clone(),
        numerics: a.precision.as_deref().and_then(Numerics::parse),
        board: a.board.clone(),
        calib: a.calib.clone(),
        max_samples: a.max_samples,
        preprocess: a.preprocess.clone(),
        tile: a.tile,
        overlap: a.overlap,
        tune_threshold: a.tune_threshold,
        threshold: a.threshold,
        compare_fp32: a.compare.is_some(),
        dump_inputs: a.dump_inputs.clone(),
        outputs_from: a.outputs_from.clone(),
    };
    let mut dumps = a.dumps.dumps();
    let outcome =
        trellis_pipeline::eval::eval(&job, &trellis::progress::Bars::default(), &mut dumps);
    print!("{}", dumps.take());
    let outcome = outcome?;
    if let Some(out) = &a.out {
        trellis_pipeline::output::write_all(out, &outcome.files)
            .map_err(|e| bad(anyhow::anyhow!("cannot write {}: {e}", out.display())))?;
    }
    if a.json {
        println!("{}", crate::pretty(&outcome.doc)?);
        return Ok(());
    }
    print!("{}", outcome.text);
    if let Some(out) = &a.out {
        println!("wrote {}", out.display());
    }
    Ok(())
}
