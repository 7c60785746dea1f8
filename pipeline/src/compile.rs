//! One board's pipeline: import → canonicalise → legalise → calibrate → quantise → lower →
//! emit, for whatever target the board names, and the deployment bundle it writes.

use crate::data::{self, Source};
use crate::dumps::Dumps;
use crate::model;
use crate::progress::Progress;
use crate::quantize::{self, CalibrationOptions};
use crate::{Result, bad};
use serde_json::{Value, json};
use std::collections::BTreeSet;
use std::path::PathBuf;
use trellis_backends::target::{
    AccuracyEstimate, CommonReport, Db, EmitInput, Numerics, OutputAccuracy, Request, Target,
};
use trellis_backends::{Board, Precision};
use trellis_ir::Graph;
use trellis_passes::PassManager;
use trellis_passes::calibrate::Calibration;
use trellis_passes::quantize::{QuantizeOptions, Scheme};

/// What `trellis compile` is asked.
pub struct CompileJob {
    /// The ONNX model or model folder.
    pub model: PathBuf,
    /// Calibration data (integer precisions).
    pub calib: Option<PathBuf>,
    /// What is asked of the target.
    pub request: Request,
    /// Calibration and estimate options.
    pub calibration: CalibrationOptions,
    /// `--input-shape` specifications.
    pub input_shapes: Vec<String>,
    /// A preprocessing spec file overriding the card's.
    pub preprocess: Option<PathBuf>,
}

/// The bundle a compile produced.
pub struct CompileOutcome {
    /// The bundle's files.
    pub files: Vec<(String, Vec<u8>)>,
    /// `report.json`.
    pub report: Value,
    /// `report.txt`.
    pub text: String,
}

/// A board's pipeline: its target and the precision it builds.
pub struct Pipeline {
    /// The board.
    pub board: Board,
    /// Its target.
    pub target: &'static dyn Target,
    /// The precision built (checked against the board and the request).
    pub precision: Precision,
}

impl Pipeline {
    /// The pipeline for `board`, the request checked by its target before any work.
    pub fn for_board(board: Board, request: &Request) -> Result<Pipeline> {
        let target = trellis_backends::target_of(&board);
        let precision = target.check(&board, request)?;
        Ok(Pipeline {
            board,
            target,
            precision,
        })
    }

    /// The board's quantisation scheme.
    pub fn scheme(&self) -> Scheme {
        self.target.scheme(&self.board, self.precision)
    }

    /// The passes the pipeline runs, in order, for `keep_float`.
    pub fn passes(&self, keep_float: &BTreeSet<String>) -> Vec<&'static str> {
        let mut names = trellis_passes::canonicalize().names();
        names.extend(self.legalize(keep_float).names());
        if self.precision.is_integer() {
            let cal = Calibration::default();
            names.push(self.scheme().pass(&cal, Default::default()).name());
        }
        names.extend(self.lower().names());
        names
    }

    fn legalize(&self, keep_float: &BTreeSet<String>) -> PassManager<'static> {
        PassManager::new(
            self.target
                .legalize(&self.board, self.precision, keep_float),
        )
    }

    fn lower(&self) -> PassManager<'static> {
        PassManager::new(self.target.lower(&self.board, self.precision))
    }

    /// Runs the pipeline on `job`, showing every pass to `dumps`.
    pub fn run(
        &self,
        job: &CompileJob,
        progress: &dyn Progress,
        dumps: &mut Dumps,
    ) -> Result<CompileOutcome> {
        let keep: BTreeSet<String> = job.calibration.keep_float.iter().cloned().collect();
        dumps.check(&self.passes(&keep))?;
        let files = model::resolve(&job.model)?;
        let onnx = model::open(&files.onnx)?;
        let opts = trellis_frontend::ImportOptions {
            input_shapes: model::parse_shapes(&job.input_shapes)?,
            ..Default::default()
        };
        let mut g = model::import(&onnx, &files.onnx, &opts)?;
        let mut passes: Vec<&str> = model::canonicalize(&mut g, dumps)?;
        passes.extend(model::run_passes(&mut g, self.legalize(&keep), dumps)?);
        let scheme = self.scheme();
        let default_method = self.target.default_method(&self.board, self.precision);
        let qopts = job.calibration.resolve(&g, default_method)?;
        let spec = match &job.preprocess {
            Some(p) => Some(data::read_spec(p)?),
            None => model::card_spec(files.card.as_ref())?,
        };
        // Calibrate and quantise (integer precisions).
        let (mut graph, accuracy, calibration) = if self.precision.is_integer() {
            let calib_path = job.calib.as_ref().ok_or_else(|| {
                bad(format!(
                    "--precision {} needs calibration data: --calib NPY|DIR",
                    self.precision
                ))
            })?;
            let [input] = g.inputs() else {
                return Err(bad(format!(
                    "{} calibration needs a model with one input; this one has {}",
                    self.precision,
                    g.inputs().len()
                )));
            };
            let in_shape = g.value(*input).ty.shape.clone();
            let calib = Source::open(calib_path, &in_shape, spec.as_ref(), "--calib")?;
            let max = job.calibration.max_samples;
            let q =
                quantize::calibrate_and_quantize(&g, &calib, max, scheme, &qopts, progress, dumps)?;
            passes.push(q.pass);
            let test = job.calibration.test_source(&in_shape, spec.as_ref())?;
            let acc = estimate(
                &g,
                &q.graph,
                &qopts,
                test.as_ref().unwrap_or(&calib),
                job.calibration.test_samples,
                scheme,
                q.calibration.samples,
                progress,
            )?;
            (q.graph, acc, Some(q.calibration))
        } else {
            let numerics = self.target.numerics(&self.board, self.precision);
            let note = format!(
                "{} keeps float arithmetic; compare with the FP32 interpreter{}",
                self.precision,
                if numerics == Numerics::Fp16Storage {
                    " (`trellis run --fp16` computes the float16 model)"
                } else {
                    ""
                }
            );
            (g.clone(), AccuracyEstimate::Float { note }, None)
        };
        passes.extend(model::run_passes(&mut graph, self.lower(), dumps)?);
        let common = CommonReport {
            board: self.board.name.clone(),
            target: self.target.name(),
            model: files.onnx.display().to_string(),
            precision: self.precision.name(),
            scheme: scheme.name(),
            passes: passes.iter().map(|p| p.to_string()).collect(),
            accuracy_estimate: accuracy,
            keep_float: qopts.keep_float.clone(),
        };
        let bundle = self.target.emit(&EmitInput {
            board: &self.board,
            request: &job.request,
            precision: self.precision,
            graph: &graph,
            calibration: calibration.as_ref(),
            quantize: &qopts,
            common: &common,
        })?;
        let mut report = trellis_backends::target::fields_of(&common);
        report.extend(bundle.report.fields());
        let report = Value::Object(report);
        let text = bundle.report.render(&common);
        let mut out: Vec<(String, Vec<u8>)> = bundle
            .artefacts
            .into_iter()
            .map(|a| (a.name, a.bytes))
            .collect();
        if let Some(s) = &spec {
            out.push(("preprocess.json".into(), quantize::pretty(s)?));
        }
        if let Some(card) = &files.card
            && let Some(dec) = card.get("decoding")
        {
            let d = json!({
                "task": card.get("task"),
                "classes": card.get("classes"),
                "decoding": dec,
                "outputs": bundle.outputs,
                "note": bundle.outputs_note,
            });
            out.push(("decoding.json".into(), quantize::pretty(&d)?));
        }
        out.push(("report.json".into(), quantize::pretty(&report)?));
        out.push(("report.txt".into(), text.clone().into_bytes()));
        Ok(CompileOutcome {
            files: out,
            report,
            text,
        })
    }
}

/// The accuracy estimate of the integer simulation against FP32 on the test data.
#[allow(clippy::too_many_arguments)]
fn estimate(
    g: &Graph,
    qg: &Graph,
    qopts: &QuantizeOptions,
    src: &Source,
    samples: usize,
    scheme: Scheme,
    calibration_samples: usize,
    progress: &dyn Progress,
) -> Result<AccuracyEstimate> {
    progress.start("estimating", src.count()?.min(samples));
    let (stats, n) = quantize::compare(
        g,
        qg,
        scheme,
        &qopts.keep_float,
        &mut src.samples(samples),
        progress,
    )?;
    let outputs = g
        .outputs()
        .iter()
        .map(|&o| {
            let s = stats.get(&o).cloned().unwrap_or_default();
            OutputAccuracy {
                name: g.value(o).name.clone(),
                sqnr_db: Db(s.sqnr()),
                cosine: s.cosine(),
                max_abs_error: s.max_abs,
            }
        })
        .collect();
    Ok(AccuracyEstimate::Measured {
        samples: n,
        outputs,
        method: qopts.method.name(),
        calibration_samples,
    })
}
