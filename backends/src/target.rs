//! The [`Target`] trait: everything a board's target decides, behind one interface.
//!
//! A target owns, for a board and a precision: its legalisation passes (run after
//! canonicalisation, before calibration), its quantisation scheme and default observer,
//! its lowering passes (after quantisation), the interpreter [`Numerics`] that predict
//! the board, and [`Target::emit`], which writes the bundle's artefacts and a typed
//! [`TargetReport`]. The pipeline (`trellis-pipeline`) runs the stages in that order for
//! whatever target [`crate::target_of`] gives; nothing above this crate names a target.

use crate::{Artefact, Board, Precision, Profile};
use serde::Serialize;
use std::collections::BTreeSet;
use trellis_ir::Graph;
use trellis_passes::Pass;
use trellis_passes::calibrate::{Calibration, Method};
use trellis_passes::quantize::{QuantizeOptions, Scheme};

/// What a user asks of a compile beyond the model and the board. Each field applies to
/// some targets; a target refuses a field it does not take, by name.
#[derive(Clone, Debug, Default)]
pub struct Request {
    /// Numeric form (`None`: the board's first precision).
    pub precision: Option<Precision>,
    /// Int8 graph inputs and outputs instead of float ones (TFLite int8 models).
    pub int8_io: bool,
    /// The exact version of the board's runtime, overriding the profile's (TensorRT
    /// boards: `--tensorrt X.Y.Z`).
    pub runtime_version: Option<String>,
    /// DPU boards: leave an activation whose producer's raw output is read elsewhere on the
    /// CPU instead of duplicating the producer (`--no-duplicate`).
    pub no_duplicate: bool,
    /// FINN boards: a folding file in FINN's `folding_config.json` format (`--folding`).
    pub folding: Option<std::path::PathBuf>,
    /// FINN boards: fold for this many frames per second (`--target-fps`).
    pub target_fps: Option<f64>,
    /// FINN boards: the clock period in nanoseconds (`--clock-ns`) [default: the board's].
    pub clock_ns: Option<f64>,
}

impl Request {
    /// Refuses the dataflow options (`--folding`, `--target-fps`, `--clock-ns`) on a board
    /// that is not a dataflow accelerator.
    pub fn refuse_dataflow(&self, board: &Board) -> Result<(), TargetError> {
        for (set, flag) in [
            (self.folding.is_some(), "--folding"),
            (self.target_fps.is_some(), "--target-fps"),
            (self.clock_ns.is_some(), "--clock-ns"),
        ] {
            if set {
                return Err(TargetError::Request(format!(
                    "{flag} is for FINN dataflow boards (zcu104-finn); {} is not one",
                    board.name
                )));
            }
        }
        Ok(())
    }
}

/// How the interpreter computes what a board computes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Numerics {
    /// The FP32 reference.
    Fp32,
    /// float16 weights, float32 arithmetic (TFLite's float16 models).
    Fp16Weights,
    /// float16 storage: every tensor rounded to float16 (a float16 ONNX model, a TensorRT
    /// fp16 engine).
    Fp16Storage,
    /// A quantisation scheme's exact integer execution or Q/DQ simulation.
    Quantized(Scheme),
}

impl Numerics {
    /// The names [`Numerics::parse`] takes.
    pub const NAMES: [&'static str; 6] = ["fp32", "fp16", "tflite", "edgetpu", "tensorrt", "dpu"];

    /// The name `eval` reports the numerics under (`fp32`, `fp16`, or the scheme's name).
    pub fn label(self) -> &'static str {
        match self {
            Numerics::Fp32 => "fp32",
            Numerics::Fp16Weights | Numerics::Fp16Storage => "fp16",
            Numerics::Quantized(s) => s.name(),
        }
    }

    /// The numerics `eval --precision NAME` names: `fp32`, `fp16` (float16 storage) or a
    /// quantisation scheme (`tflite`, `edgetpu`, `tensorrt`, `dpu`).
    pub fn parse(name: &str) -> Option<Numerics> {
        Some(match name {
            "fp32" => Numerics::Fp32,
            "fp16" => Numerics::Fp16Storage,
            _ => Numerics::Quantized(Scheme::parse(name).filter(|s| s.is_int8())?),
        })
    }
}

/// A target: one family of boards with one artefact format and one numerics.
pub trait Target: Sync {
    /// The name profiles give as `kind` and reports print (`edgetpu`, `tflite`, …).
    fn name(&self) -> &'static str;
    /// Whether `emit` writes bundles yet (a target may exist for its numerics first).
    fn emits(&self) -> bool {
        true
    }
    /// Whether the target takes the quantisers and thresholds of QONNX and FINN-ONNX
    /// models on activations (a dataflow target streamlines them into its thresholds);
    /// the pipeline refuses a graph that still holds one after legalisation elsewhere.
    fn reads_qonnx(&self) -> bool {
        false
    }
    /// Whether the target can emit `precision`.
    fn supports(&self, precision: Precision) -> bool;
    /// The precisions it emits, for messages (`int8, fp16, fp32`).
    fn precision_forms(&self) -> &'static str;
    /// Checks the target's part of a profile beyond what its types say.
    fn validate(&self, _profile: &Profile) -> Result<(), TargetError> {
        Ok(())
    }
    /// The quantisation scheme the board computes at `precision` (the scheme its
    /// toolchain would quantise with, also for a float precision).
    fn scheme(&self, board: &Board, precision: Precision) -> Scheme;
    /// The observer the target's own toolchain uses by default.
    fn default_method(&self, board: &Board, precision: Precision) -> Method {
        self.scheme(board, precision).default_method()
    }
    /// The legalisation passes, after canonicalisation and before calibration (nodes in
    /// `keep_float` stay as they are where a rewrite would change their numerics).
    fn legalize(
        &self,
        board: &Board,
        precision: Precision,
        _request: &Request,
        keep_float: &BTreeSet<String>,
    ) -> Vec<Box<dyn Pass>> {
        trellis_passes::legalize(self.scheme(board, precision), keep_float)
    }
    /// The lowering passes, after quantisation and before `emit`.
    fn lower(&self, _board: &Board, _precision: Precision) -> Vec<Box<dyn Pass>> {
        Vec::new()
    }
    /// The interpreter numerics that predict the board's outputs at `precision`.
    fn numerics(&self, board: &Board, precision: Precision) -> Numerics;
    /// Checks a request before any work is done; returns the precision to build.
    fn check(&self, board: &Board, request: &Request) -> Result<Precision, TargetError>;
    /// Writes the bundle.
    fn emit(&self, input: &EmitInput<'_>) -> Result<Bundle, TargetError>;
}

/// The precision a request asks for, checked against what the board runs.
pub fn requested_precision(board: &Board, request: &Request) -> Result<Precision, TargetError> {
    let p = request.precision.unwrap_or(board.default_precision());
    if !board.precisions.contains(&p) {
        return Err(TargetError::Request(format!(
            "board {} runs {}; --precision {p} is not one of them",
            board.name,
            board
                .precisions
                .iter()
                .map(|p| p.name())
                .collect::<Vec<_>>()
                .join(", ")
        )));
    }
    Ok(p)
}

/// What the pipeline hands a target to emit.
pub struct EmitInput<'a> {
    /// The board.
    pub board: &'a Board,
    /// The user's request.
    pub request: &'a Request,
    /// The checked precision.
    pub precision: Precision,
    /// The graph to write: annotated by the scheme's pass for an integer precision,
    /// float otherwise; legalised and lowered.
    pub graph: &'a Graph,
    /// The statistics behind the annotations (integer precisions).
    pub calibration: Option<&'a Calibration>,
    /// The quantisation options used.
    pub quantize: &'a QuantizeOptions,
    /// What the pipeline reports for every target (the accuracy estimate among it).
    pub common: &'a CommonReport,
}

/// A target's bundle: its files, its typed report and its warnings.
pub struct Bundle {
    /// The artefacts, in the order they are listed.
    pub artefacts: Vec<Artefact>,
    /// The target's part of the report.
    pub report: Box<dyn TargetReport>,
    /// Warnings (also in the report).
    pub warnings: Vec<String>,
    /// The graph outputs as the artefact stores them (`decoding.json`'s `outputs`).
    pub outputs: serde_json::Value,
    /// How those outputs relate to the layout a model card's decoding describes.
    pub outputs_note: &'static str,
    /// Whether the artefact takes its image input channels-last (NHWC) where the ONNX
    /// model took it channels-first: the bundle's `preprocess.json` then says NHWC.
    pub input_channels_last: bool,
}

/// A target's part of the compile report.
pub trait TargetReport: Send + Sync {
    /// Its fields of `report.json`, beside the [`CommonReport`]'s.
    fn fields(&self) -> serde_json::Map<String, serde_json::Value>;
    /// `report.txt`, the common part included.
    fn render(&self, common: &CommonReport) -> String;
    /// Bytes of the model file the board loads.
    fn model_bytes(&self) -> Option<u64> {
        None
    }
    /// The performance prediction, where the target has a performance model.
    fn performance(&self) -> Option<&Performance> {
        None
    }
    /// Operators that run off the board's accelerator (on its host CPU); `None` when the
    /// board has no accelerator to leave.
    fn off_accelerator_ops(&self) -> Option<usize> {
        None
    }
}

/// One op's predicted time (`report.json`'s `performance.per_op`).
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct OpTime {
    /// The IR node (or a runtime step the target adds, such as `<output>_fix2float`).
    pub name: String,
    /// Where it runs, in the target's words (`dpu-conv`, `fused`, `cpu`, …).
    pub engine: String,
    /// Milliseconds per frame.
    pub ms: f64,
    /// `compute`, `memory` or `overhead`.
    pub bound_by: String,
}

/// A target's performance prediction, in the keys every target's report uses
/// (`report.json`'s `performance`).
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct Performance {
    /// One frame, milliseconds.
    pub latency_ms: f64,
    /// Frames per second with the board fully busy.
    pub fps: f64,
    /// What limits the frame rate (the target's words: `dpu-compute`, `cpu`, …).
    pub bound_by: String,
    /// Every op, in graph order.
    pub per_op: Vec<OpTime>,
    /// Parts of the frame time by where they run (`dpu_ms`, `cpu_ms`, …).
    #[serde(default)]
    pub split_ms: std::collections::BTreeMap<String, f64>,
    /// The model's assumptions, in one line.
    #[serde(default)]
    pub assumptions: String,
}

/// What bounds one op's time (`OpTime::bound_by`): its fixed `overhead` when that exceeds
/// both, else the larger of `compute` and `memory` (ties count as compute).
pub fn op_bound(compute: f64, memory: f64, overhead: f64) -> &'static str {
    if overhead > compute.max(memory) {
        "overhead"
    } else if compute >= memory {
        "compute"
    } else {
        "memory"
    }
}

impl Performance {
    /// The prediction and its `top` costliest ops as text (`report.txt`, `inspect --perf`).
    pub fn render(&self, top: usize) -> String {
        let mut s = format!(
            "performance (predicted): {:.2} ms per frame, {:.1} FPS, bound by {}\n",
            self.latency_ms, self.fps, self.bound_by
        );
        let mut ops: Vec<&OpTime> = self.per_op.iter().filter(|o| o.ms > 0.0).collect();
        ops.sort_by(|a, b| b.ms.total_cmp(&a.ms).then(a.name.cmp(&b.name)));
        for o in ops.iter().take(top) {
            s += &format!(
                "  {:<48} {:<16} {:>8.3} ms ({})\n",
                o.name, o.engine, o.ms, o.bound_by
            );
        }
        s
    }
}

/// Checks that each `(name, value)` of a profile's `[target.perf]` is a positive, finite
/// rate (zero allowed where `zero_ok` names the field).
pub fn check_rates(rates: &[(&str, f64)], zero_ok: &[&str]) -> Result<(), TargetError> {
    for &(name, v) in rates {
        let ok = v.is_finite() && (v > 0.0 || (v == 0.0 && zero_ok.contains(&name)));
        if !ok {
            return Err(TargetError::Request(format!(
                "[target.perf] {name} = {v}: a rate must be a positive, finite number"
            )));
        }
    }
    Ok(())
}

/// Serialises a typed report into `report.json` fields (through `serde_json::Value`, so
/// keys come out sorted and numbers as every report prints them).
pub fn fields_of(r: &impl Serialize) -> serde_json::Map<String, serde_json::Value> {
    match serde_json::to_value(r) {
        Ok(serde_json::Value::Object(m)) => m,
        _ => serde_json::Map::new(),
    }
}

/// The part of the compile report every target shares.
#[derive(Clone, Debug, Serialize)]
pub struct CommonReport {
    /// Board name.
    pub board: String,
    /// Target name.
    pub target: &'static str,
    /// The ONNX file.
    pub model: String,
    /// Precision built.
    pub precision: String,
    /// Quantisation scheme of the board.
    pub scheme: &'static str,
    /// Every pass that ran, in order.
    pub passes: Vec<String>,
    /// The interpreter's estimate of the board's accuracy against FP32.
    pub accuracy_estimate: AccuracyEstimate,
    /// Nodes kept in float.
    pub keep_float: BTreeSet<String>,
    /// What the target's legalisation changed in the FP32 function (a LeakyReLU's slope
    /// snapped to what the accelerator computes) and what that alone costs.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub legalisation: Option<LegalisationCost>,
    /// Concatenations whose inputs' ranges one int8 scale cannot carry (`separate-scales`:
    /// those in the head's tail run in float, each input at its own scale).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub separated_scales: Vec<trellis_passes::quantize::separate_scales::Separation>,
}

/// The FP32 cost of a legalisation that changes numerics: the parameters it changed and
/// the legalised FP32 model's outputs against the original's.
#[derive(Clone, Debug, Serialize)]
pub struct LegalisationCost {
    /// `node: before -> after`, for every node whose parameters changed.
    pub changed: Vec<String>,
    /// Test samples compared.
    pub samples: usize,
    /// Per graph output, the legalised FP32 model against the original FP32 model.
    pub outputs: Vec<OutputAccuracy>,
}

/// The int8 simulation against FP32 on the test data, or a note for float precisions.
#[derive(Clone, Debug, Serialize)]
#[serde(untagged)]
pub enum AccuracyEstimate {
    /// Measured on test samples.
    Measured {
        /// Samples compared.
        samples: usize,
        /// Per graph output.
        outputs: Vec<OutputAccuracy>,
        /// The range observer.
        method: &'static str,
        /// Calibration samples.
        calibration_samples: usize,
        /// How `auto` chose the observers, when it did.
        #[serde(skip_serializing_if = "Option::is_none")]
        auto: Option<trellis_passes::calibrate::auto::AutoReport>,
    },
    /// Float arithmetic: nothing to estimate.
    Float {
        /// What to compare with instead.
        note: String,
    },
}

impl AccuracyEstimate {
    /// The lowest SQNR over the outputs, if measured and finite.
    pub fn worst_sqnr(&self) -> Option<f64> {
        match self {
            AccuracyEstimate::Measured { outputs, .. } => outputs
                .iter()
                .filter_map(|o| o.sqnr_db.0.filter(|d| d.is_finite()))
                .reduce(f64::min),
            AccuracyEstimate::Float { .. } => None,
        }
    }
}

/// One output's agreement with FP32.
#[derive(Clone, Debug, Serialize)]
pub struct OutputAccuracy {
    /// Output name.
    pub name: String,
    /// Signal-to-quantisation-noise ratio.
    pub sqnr_db: Db,
    /// Cosine similarity.
    pub cosine: f64,
    /// Largest absolute error.
    pub max_abs_error: f64,
}

/// An SQNR: a number, `null` when the simulation is exact, `"-inf"` for a zero signal.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Db(pub Option<f64>);

impl Serialize for Db {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self.0 {
            Some(d) if d.is_finite() => s.serialize_f64(d),
            Some(_) => s.serialize_str("-inf"),
            None => s.serialize_none(),
        }
    }
}

impl CommonReport {
    /// The accuracy section of `report.txt`: the legalisation's own cost, if any, and the
    /// integer simulation against FP32 (nothing for float precisions).
    pub fn render_accuracy(&self) -> String {
        let mut s = String::new();
        if let Some(l) = &self.legalisation {
            // the changes grouped (19 LeakyReLUs with one slope make one line)
            let mut groups: Vec<(&str, usize)> = vec![];
            for c in &l.changed {
                let change = c.split_once(": ").map_or(c.as_str(), |(_, ch)| ch);
                match groups.iter_mut().find(|(g, _)| *g == change) {
                    Some((_, k)) => *k += 1,
                    None => groups.push((change, 1)),
                }
            }
            let text: Vec<String> = groups.iter().map(|(g, k)| format!("{k} x {g}")).collect();
            s += &format!(
                "legalisation changed {} node(s) of the FP32 model: {}\n",
                l.changed.len(),
                text.join("; ")
            );
            s += &format!(
                "  its cost alone (legalised FP32 vs FP32 on {} samples):\n",
                l.samples
            );
            for o in &l.outputs {
                s += &format!(
                    "  {:<24} SQNR {}, cosine {:.5}\n",
                    o.name,
                    db_text(o.sqnr_db),
                    o.cosine
                );
            }
        }
        for sep in &self.separated_scales {
            s += &format!(
                "{}: {}\n",
                if sep.separated { "note" } else { "warning" },
                sep.describe()
            );
        }
        s + &self.render_simulation()
    }

    fn render_simulation(&self) -> String {
        let AccuracyEstimate::Measured {
            samples,
            outputs,
            auto,
            ..
        } = &self.accuracy_estimate
        else {
            return String::new();
        };
        let mut s = String::new();
        if let Some(a) = auto {
            let list = |v: &[(String, f64)]| {
                v.iter()
                    .map(|(l, d)| format!("{l} {d:.1} dB"))
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            let fidelity = a
                .detection_fidelity_db
                .as_deref()
                .map_or(String::new(), |f| {
                    format!("; detection fidelity: {}", list(f))
                });
            s += &format!(
                "observer auto: {} (output SQNR on {} samples: {}{fidelity})\n",
                a.winner,
                a.selection_samples,
                list(&a.sqnr_db)
            );
        }
        s += &format!("accuracy estimate (int8 vs FP32 on {samples} samples):\n");
        for o in outputs {
            s += &format!(
                "  {:<24} SQNR {}, cosine {:.5}\n",
                o.name,
                db_text(o.sqnr_db),
                o.cosine
            );
        }
        s
    }
}

fn db_text(d: Db) -> String {
    match d.0 {
        Some(d) if d.is_finite() => format!("{d:.2} dB"),
        Some(_) => "\"-inf\"".into(),
        None => "exact".into(),
    }
}

/// Why a target cannot build what is asked. Always the user's input: exit 2.
#[derive(Debug, thiserror::Error)]
pub enum TargetError {
    /// The TFLite writer refused the graph.
    #[error(transparent)]
    Tflite(#[from] crate::tflite::TfliteError),
    /// The TensorRT writer refused the graph or an option.
    #[error(transparent)]
    Tensorrt(#[from] crate::tensorrt::TensorrtError),
    /// A request the board or its target cannot honour.
    #[error("{0}")]
    Request(String),
    /// The graph cannot be walked (a cycle).
    #[error(transparent)]
    Pass(#[from] trellis_passes::PassError),
    /// The target has no writer yet.
    #[error(
        "board {board} targets {target}, whose backend is not built yet; boards with a backend: {with}"
    )]
    NotBuilt {
        /// The board.
        board: String,
        /// Its target.
        target: &'static str,
        /// Built-in boards whose target emits.
        with: String,
    },
}

/// The [`TargetError::NotBuilt`] of a board.
pub fn not_built(board: &Board, target: &'static str) -> TargetError {
    let with = crate::boards::builtin()
        .unwrap_or_default()
        .into_iter()
        .filter(|b| crate::target_of(b).emits())
        .map(|b| b.name)
        .collect::<Vec<_>>()
        .join(", ");
    TargetError::NotBuilt {
        board: board.name.clone(),
        target,
        with,
    }
}
