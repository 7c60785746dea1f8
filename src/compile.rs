//! `trellis compile`: a board's pipeline and backend, written as a deployment bundle.

use crate::quantize::CalibrationArgs;
use crate::{DumpArgs, Failure, bad};
use clap::{Args, ValueEnum};
use std::path::PathBuf;
use trellis_backends::{Precision, Request};
use trellis_pipeline::compile::{CompileJob, Pipeline};
use trellis_pipeline::output;

#[derive(Clone, Copy, ValueEnum)]
enum IoArg {
    /// Float32 inputs and outputs (QUANTIZE / DEQUANTIZE inside the model).
    Float,
    /// Int8 inputs and outputs (the application quantises).
    Int8,
}

/// Arguments of `trellis compile`.
#[derive(Args)]
pub struct CompileArgs {
    /// The ONNX model, or a model folder holding model.onnx and card.json.
    model: PathBuf,
    /// Target board: a name from `trellis boards`, or a profile file FILE.toml.
    #[arg(long)]
    board: String,
    /// Calibration data for integer precisions: a .npy batch already preprocessed, or a
    /// folder of PNG/JPEG images preprocessed by --preprocess or the model card.
    #[arg(long, value_name = "NPY|DIR")]
    calib: Option<PathBuf>,
    /// Numeric form: int8, fp16 or fp32 (wNaM on FINN boards) [default: the board's first
    /// precision].
    #[arg(long, value_parser = parse_precision)]
    precision: Option<Precision>,
    /// Input/output types of an int8 model (TFLite boards).
    #[arg(long, value_enum, default_value = "float")]
    io: IoArg,
    #[command(flatten)]
    cal: CalibrationArgs,
    /// A labelled folder (detection: images/ + annotations/ with Pascal VOC XML;
    /// classification: one sub-folder per class) on which the board's numerics are scored
    /// against FP32 (mAP, F1 or accuracy; a drop above one point is a warning naming the
    /// layers and flags), and on which --max-drop meets its budget. Needs the model card.
    #[arg(long, value_name = "DIR")]
    eval: Option<PathBuf>,
    /// Static shape for a graph input, e.g. `--input-shape images=1x3x320x320`.
    #[arg(long = "input-shape", value_name = "NAME=DxDx…")]
    input_shape: Vec<String>,
    /// Preprocessing spec (JSON) for image folders; overrides the model card's.
    #[arg(long, value_name = "SPEC.json")]
    preprocess: Option<PathBuf>,
    /// Bundle folder. TFLite boards: model.tflite, model.tflite.txt (on Edge TPU boards
    /// also edgetpu_report.txt, edgetpu.log, compile_edgetpu.sh). TensorRT boards:
    /// model_fp32.onnx, model_fp16.onnx (fp16), model_qdq.onnx + .txt and
    /// calibration.cache (int8; the cache for TensorRT ≤ 10), build_engine.sh. DPU boards:
    /// model_int.xmodel (+ .txt dump), arch.json, compile_dpu.sh. FINN boards:
    /// model_streamlined.onnx, model_dataflow.onnx, folding_config.json,
    /// specialize_layers_config.json, estimate_*.json and the HLS project hls/. Always
    /// report.json, report.txt, preprocess.json and decoding.json (when the card has them).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// TensorRT version on the board, e.g. 8.2.1 or 10.16.1 [default: the board's]. The
    /// calibration cache is only read by the exact version it is stamped with.
    #[arg(long = "tensorrt", value_name = "X.Y.Z")]
    runtime_version: Option<String>,
    /// DPU boards: leave a ReLU whose producer's raw output is also read elsewhere on the
    /// CPU, instead of duplicating the producer so the ReLU fuses into the copy (the FPN's
    /// P6 on a RetinaNet); the partition then shows the CPU split.
    #[arg(long)]
    no_duplicate: bool,
    /// FINN boards: PE/SIMD per layer from a folding file in FINN's folding_config.json
    /// format (layer names as the bundle's folding_config.json has them) instead of
    /// automatic folding.
    #[arg(long, value_name = "FILE.json", conflicts_with = "target_fps")]
    folding: Option<PathBuf>,
    /// FINN boards: fold each layer just enough for this frame rate (FINN's SetFolding);
    /// the report says when it does not fit the board [default: the fastest folding that
    /// fits the board's resources].
    #[arg(long, value_name = "FPS")]
    target_fps: Option<f64>,
    /// FINN boards: clock period in nanoseconds for the frame-rate estimate and synthesis
    /// [default: the board's, 5.0 on zcu104-finn].
    #[arg(long, value_name = "NS")]
    clock_ns: Option<f64>,
    #[command(flatten)]
    dumps: DumpArgs,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Print the report as JSON.
    #[arg(long)]
    json: bool,
}

fn parse_precision(s: &str) -> Result<Precision, String> {
    Precision::parse(s).map_err(|e| e.to_string())
}

/// `trellis compile`.
pub fn run(a: CompileArgs) -> Result<(), Failure> {
    trellis_pipeline::with_threads(a.threads, || compile(a))?
}

fn compile(a: CompileArgs) -> Result<(), Failure> {
    let board =
        trellis_backends::boards::find(&a.board).map_err(trellis_pipeline::PipelineError::from)?;
    let request = Request {
        precision: a.precision,
        int8_io: matches!(a.io, IoArg::Int8),
        runtime_version: a.runtime_version.clone(),
        no_duplicate: a.no_duplicate,
        folding: a.folding.clone(),
        target_fps: a.target_fps,
        clock_ns: a.clock_ns,
    };
    let pipeline = Pipeline::for_board(board, &request)?;
    output::check_replaceable(&a.out)
        .map_err(|e| bad(anyhow::anyhow!("cannot write {}: {e}", a.out.display())))?;
    let job = CompileJob {
        model: a.model.clone(),
        calib: a.calib.clone(),
        request,
        calibration: a.cal.options(),
        input_shapes: a.input_shape.clone(),
        preprocess: a.preprocess.clone(),
        eval: a.eval.clone(),
    };
    let mut dumps = a.dumps.dumps();
    let outcome = pipeline.run(&job, &trellis::progress::Bars::default(), &mut dumps);
    print!("{}", dumps.take());
    let outcome = outcome?;
    output::write_bundle(&a.out, &outcome.files)
        .map_err(|e| bad(anyhow::anyhow!("cannot write {}: {e}", a.out.display())))?;
    if a.json {
        println!("{}", crate::pretty(&outcome.report)?);
    } else {
        print!("{}", outcome.text);
        println!("wrote {}", a.out.display());
    }
    Ok(())
}
