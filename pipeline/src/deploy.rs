//! `trellis deploy`: one model to many boards in one run.
//!
//! The model is imported and canonicalised once. Each board's target legalises it; boards
//! whose legalised graphs are the same (every board for a model without the ops a target
//! rewrites) share one calibration run, which collects what every one of their observers
//! needs. Each bundle is then built by the same [`Pipeline::build`] `compile` runs, so it
//! is the same bytes as a separate `compile`; boards build side by side as far as memory
//! allows. A board that fails does not stop the others. With an evaluation set, every
//! board's numerics are scored on it (boards with the same numerics and graph once).

use crate::compile::{self, CompileJob, CompileOutcome, Imported, Legalised, Pipeline, Quantised};
use crate::data::Source;
use crate::progress::Progress;
use crate::quantize::{self, CalibrationOptions};
use crate::{PipelineError, Result, bad, internal};
use serde::Serialize;
use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::time::Instant;
use trellis_backends::{Numerics, Request};
use trellis_passes::NoObserver;
use trellis_passes::calibrate::{CalibrateOptions, Calibration};

/// One board of a deployment and what is asked of it.
#[derive(Clone, Debug)]
pub struct BoardPlan {
    /// A board name, or a profile file `FILE.toml`.
    pub board: String,
    /// What is asked of its target.
    pub request: Request,
    /// Its calibration options (the deployment's, with the board's overrides).
    pub calibration: CalibrationOptions,
}

/// What `trellis deploy` is asked.
#[derive(Clone, Debug)]
pub struct DeployJob {
    /// The ONNX model or model folder.
    pub model: PathBuf,
    /// `--input-shape` specifications.
    pub input_shapes: Vec<String>,
    /// A preprocessing spec file overriding the card's.
    pub preprocess: Option<PathBuf>,
    /// Calibration data.
    pub calib: Option<PathBuf>,
    /// A labelled folder to score every board's numerics on.
    pub eval: Option<PathBuf>,
    /// The boards.
    pub boards: Vec<BoardPlan>,
}

/// Every board whose target writes bundles: what `--boards all` means.
pub fn all_boards() -> Result<Vec<String>> {
    Ok(trellis_backends::boards::all()?
        .into_iter()
        .filter(|b| trellis_backends::target_of(b).emits())
        .map(|b| b.name)
        .collect())
}

/// One board's row of the comparison (`null` where a figure does not apply).
#[derive(Clone, Debug, Serialize)]
pub struct SummaryRow {
    /// Board name.
    pub board: String,
    /// Its target.
    pub target: Option<&'static str>,
    /// The precision built.
    pub precision: Option<String>,
    /// The metric scored (`map50`, `accuracy`).
    pub metric: Option<&'static str>,
    /// Its value in the board's numerics.
    pub value: Option<f64>,
    /// Its value in FP32.
    pub fp32_value: Option<f64>,
    /// `fp32_value − value`.
    pub drop: Option<f64>,
    /// Predicted frames per second (a target with a performance model).
    pub fps: Option<f64>,
    /// Bytes of the model file the board loads.
    pub size_bytes: Option<u64>,
    /// Operators left to the host CPU (boards with an accelerator).
    pub off_accelerator_ops: Option<usize>,
    /// Why the board failed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

/// `summary.json`.
#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    /// The ONNX file.
    pub model: String,
    /// One row per board, in the order asked.
    pub boards: Vec<SummaryRow>,
    /// Calibration runs made for all the boards (one per distinct legalised graph).
    pub calibration_runs: usize,
    /// Boards whose metric drops more than a point, and the command that fixes it.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<String>,
}

/// A warning per board whose headline metric on `--eval` drops more than
/// [`quantize::MAX_QUIET_DROP`], naming `compile --max-drop` for it.
fn drop_warnings(rows: &[SummaryRow], job: &DeployJob) -> Vec<String> {
    let Some(dir) = &job.eval else {
        return Vec::new();
    };
    rows.iter()
        .filter_map(|r| {
            let drop = r.drop.filter(|d| *d > quantize::MAX_QUIET_DROP)?;
            Some(format!(
                "{}: {} drops {:.1} points (more than {:.0}); `trellis compile {} --board {} --calib {} --eval {} --max-drop {:.2}` keeps the fewest layers in float that bring it within {:.0}",
                r.board,
                r.metric.unwrap_or("the metric"),
                100.0 * drop,
                100.0 * quantize::MAX_QUIET_DROP,
                job.model.display(),
                r.board,
                job.calib.as_ref().map_or("DATA".to_string(), |c| c.display().to_string()),
                dir.display(),
                quantize::MAX_QUIET_DROP,
                100.0 * quantize::MAX_QUIET_DROP,
            ))
        })
        .collect()
}

/// One board's result.
pub struct BoardResult {
    /// The board's name (its bundle goes into `DIR/<name>/`).
    pub name: String,
    /// Its bundle, or why not.
    pub outcome: Result<CompileOutcome>,
    /// Seconds its build took (quantisation, estimate, emit).
    pub seconds: f64,
}

/// What a deployment produced.
pub struct DeployOutcome {
    /// Per board, in the order asked.
    pub boards: Vec<BoardResult>,
    /// The comparison.
    pub summary: Summary,
    /// `summary.json`, `summary.md`, `summary.svg`.
    pub files: Vec<(String, Vec<u8>)>,
}

/// A failure shared by several boards, reproduced for each.
fn share(e: &PipelineError) -> PipelineError {
    if e.is_bad_input() {
        bad(e.to_string())
    } else {
        internal(e)
    }
}

/// A board ready to build.
struct Ready {
    pipeline: Pipeline,
    legal: Legalised,
    job: CompileJob,
}

/// A board's pipeline, before any work: an unknown board or a request its target refuses
/// is a mistake in the deployment, refused up front.
fn pipeline_of(plan: &BoardPlan) -> Result<Pipeline> {
    let board = trellis_backends::boards::find(&plan.board)?;
    Pipeline::for_board(board, &plan.request).map_err(|e| bad(format!("board {}: {e}", plan.board)))
}

fn prepare(pipeline: Pipeline, plan: &BoardPlan, job: &DeployJob, imp: &Imported) -> Result<Ready> {
    let legal = pipeline.legalise(imp, &plan.calibration, &mut NoObserver)?;
    let job = CompileJob {
        model: job.model.clone(),
        calib: job.calib.clone(),
        request: plan.request.clone(),
        calibration: plan.calibration.clone(),
        input_shapes: job.input_shapes.clone(),
        preprocess: job.preprocess.clone(),
        eval: None,
    };
    Ok(Ready {
        pipeline,
        legal,
        job,
    })
}

/// How many boards build at once: all of them, unless the available memory would not
/// hold that many working sets. One quantisation holds its copies of the weights (about
/// eight times the parameters) and, while its accuracy estimate compares every layer, the
/// FP32 and simulated values of every layer at once.
fn concurrency(boards: usize, imp: &Imported) -> usize {
    let (mut params, mut values) = (0u64, 0u64);
    for (_, v) in imp.graph.values() {
        match v.constant() {
            Some(t) => params += 4 * t.numel() as u64,
            None => values += 4 * v.ty.numel() as u64,
        }
    }
    let need = 8 * params + 2 * values + (64 << 20);
    let available = crate::meminfo("MemAvailable").unwrap_or(4 << 30);
    ((available / need) as usize).clamp(1, boards.max(1))
}

/// Deploys `job`'s model to each of its boards.
pub fn deploy(job: &DeployJob, progress: &dyn Progress) -> Result<DeployOutcome> {
    if job.boards.is_empty() {
        return Err(bad("no boards to deploy to"));
    }
    let mut seen = BTreeSet::new();
    for p in &job.boards {
        if !seen.insert(p.board.as_str()) {
            return Err(bad(format!("board {} is named twice", p.board)));
        }
    }
    let pipelines: Vec<Pipeline> = job.boards.iter().map(pipeline_of).collect::<Result<_>>()?;
    let imp = compile::import(
        &job.model,
        &job.input_shapes,
        job.preprocess.as_deref(),
        &mut NoObserver,
    )?;
    let ready: Vec<Result<Ready>> = pipelines
        .into_iter()
        .zip(&job.boards)
        .map(|(p, plan)| prepare(p, plan, job, &imp))
        .collect();

    // Each built board's legalised graph as text: what makes two boards' work the same.
    let printed: Vec<Option<String>> = ready
        .iter()
        .map(|r| r.as_ref().ok().map(|r| trellis_ir::print(&r.legal.graph)))
        .collect();

    // One calibration per distinct legalised graph (and sample budget) of the integer
    // boards, collecting what each of their observers needs; `auto` holds samples out of
    // the statistics, so its boards and those naming an observer calibrate apart.
    let mut groups: BTreeMap<(&str, usize, bool), Vec<usize>> = BTreeMap::new();
    for (i, r) in ready.iter().enumerate() {
        if let (Ok(r), Some(text)) = (r, &printed[i])
            && r.pipeline.calibrates(&r.legal)
        {
            let hold_out = r.pipeline.collect(&r.legal).hold_out;
            let key = (text.as_str(), r.job.calibration.max_samples, hold_out);
            groups.entry(key).or_default().push(i);
        }
    }
    // the statistics of each group, and each integer board's group
    let mut stats: Vec<Result<(Calibration, Source)>> = Vec::with_capacity(groups.len());
    let mut group_of: BTreeMap<usize, usize> = BTreeMap::new();
    for ((_, max, _), members) in &groups {
        let first = ready[members[0]].as_ref().map_err(share)?;
        let collect = members.iter().fold(
            CalibrateOptions {
                histograms: false,
                fix_positions: false,
                batch: 1,
                hold_out: false,
            },
            |acc, &i| match &ready[i] {
                Ok(r) => {
                    let c = r.pipeline.collect(&r.legal);
                    CalibrateOptions {
                        histograms: acc.histograms || c.histograms,
                        fix_positions: acc.fix_positions || c.fix_positions,
                        batch: acc.batch.max(c.batch),
                        hold_out: acc.hold_out || c.hold_out,
                    }
                }
                Err(_) => acc,
            },
        );
        let run = first
            .pipeline
            .calibration_source(&first.legal, &imp, job.calib.as_deref())
            .and_then(|src| {
                quantize::calibrate(&first.legal.graph, &src, *max, &collect, progress)
                    .map(|cal| (cal, src))
            });
        progress.finish("calibrated");
        log::info!(
            "one calibration for {}",
            members
                .iter()
                .map(|&i| job.boards[i].board.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        );
        for &i in members {
            group_of.insert(i, stats.len());
        }
        stats.push(run);
    }

    // Quantise and estimate once per distinct pipeline (boards that differ only in
    // name, like two Coral boards, share it), as many at once as memory allows; then
    // lower and emit each board's bundle.
    let mut jobs: BTreeMap<String, Vec<usize>> = BTreeMap::new();
    for (i, r) in ready.iter().enumerate() {
        if let (Ok(r), Some(text)) = (r, &printed[i]) {
            let key = format!("{}\n{text}", r.pipeline.quantise_key(&r.legal, &r.job));
            jobs.entry(key).or_default().push(i);
        }
    }
    let shared: Vec<Vec<usize>> = jobs.into_values().collect();
    let width = concurrency(shared.len(), &imp);
    log::info!(
        "building {} boards ({} distinct quantisations, {width} at a time)",
        ready.len(),
        shared.len()
    );
    let mut quantised: Vec<Option<(Result<Quantised>, f64)>> =
        (0..ready.len()).map(|_| None).collect();
    for wave in shared.chunks(width) {
        let done: Vec<(&Vec<usize>, Result<Quantised>, f64)> = {
            use rayon::prelude::*;
            wave.par_iter()
                .map(|members| {
                    let first = members[0];
                    let r = ready[first]
                        .as_ref()
                        .expect("only built boards are grouped");
                    let names: Vec<&str> = members
                        .iter()
                        .filter_map(|&i| ready[i].as_ref().ok())
                        .map(|r| r.pipeline.board.name.as_str())
                        .collect();
                    let part = progress.part(&names.join(", "));
                    let t0 = Instant::now();
                    let q = group_of
                        .get(&first)
                        .map(|&g| stats[g].as_ref().cloned().map_err(share))
                        .transpose()
                        .and_then(|s| {
                            r.pipeline.quantise(
                                &imp,
                                r.legal.clone(),
                                s,
                                &r.job,
                                &*part,
                                &mut NoObserver,
                            )
                        });
                    part.finish(if q.is_ok() { "quantised" } else { "failed" });
                    (members, q, t0.elapsed().as_secs_f64())
                })
                .collect()
        };
        for (members, q, seconds) in done {
            for &i in members {
                let q = match &q {
                    Ok(q) => Ok(q.clone()),
                    Err(e) => Err(share(e)),
                };
                quantised[i] = Some((q, seconds));
            }
        }
    }
    let boards: Vec<BoardResult> = {
        use rayon::prelude::*;
        ready
            .into_par_iter()
            .zip(quantised)
            .enumerate()
            .map(|(i, (r, q))| {
                let t0 = Instant::now();
                let (name, outcome, before) = match r {
                    Err(e) => (job.boards[i].board.clone(), Err(e), 0.0),
                    Ok(r) => {
                        let (q, seconds) = q.expect("every board quantised");
                        let outcome =
                            q.and_then(|q| r.pipeline.emit(&imp, q, &r.job, &mut NoObserver));
                        (r.pipeline.board.name.clone(), outcome, seconds)
                    }
                };
                BoardResult {
                    name,
                    outcome,
                    seconds: before + t0.elapsed().as_secs_f64(),
                }
            })
            .collect()
    };

    // The comparison.
    let scores = match &job.eval {
        Some(dir) => Some(score_boards(&imp, dir, &boards, job, progress)?),
        None => None,
    };
    let rows: Vec<SummaryRow> = boards
        .iter()
        .enumerate()
        .map(|(i, b)| row(b, scores.as_ref().map(|s| (s, i))))
        .collect();
    let warnings = drop_warnings(&rows, job);
    let summary = Summary {
        model: imp.files.onnx.display().to_string(),
        boards: rows,
        calibration_runs: groups.len(),
        warnings,
    };
    let files = vec![
        ("summary.json".to_string(), quantize::pretty(&summary)?),
        (
            "summary.md".to_string(),
            render_markdown(&summary).into_bytes(),
        ),
        (
            "summary.svg".to_string(),
            plot_summary(&summary)?.into_bytes(),
        ),
    ];
    Ok(DeployOutcome {
        boards,
        summary,
        files,
    })
}

/// The scores of a deployment: the metric, FP32's value, and each board's value.
struct Scores {
    metric: &'static str,
    fp32: f64,
    per_board: Vec<Option<f64>>,
}

fn score_boards(
    imp: &Imported,
    dir: &std::path::Path,
    boards: &[BoardResult],
    job: &DeployJob,
    progress: &dyn Progress,
) -> Result<Scores> {
    let card = imp.files.card.as_ref().ok_or_else(|| {
        bad("--eval needs the model card: pass the model folder (model.onnx + card.json)")
    })?;
    let spec = imp
        .spec
        .as_ref()
        .ok_or_else(|| bad("--eval needs a preprocessing spec (card or --preprocess)"))?;
    let data = crate::eval::open_eval_dir(dir, card)?;
    let metric = crate::eval::headline_metric(card);
    let value = |m: &Value| m.get(metric).and_then(Value::as_f64);
    let none = BTreeSet::new();
    let fp32 = crate::eval::score(
        card,
        spec,
        &data,
        &imp.graph,
        Numerics::Fp32,
        &none,
        "fp32",
        progress,
    )?;
    let fp32 = value(&fp32).ok_or_else(|| internal(format!("no {metric} in FP32's metrics")))?;
    // Boards with the same numerics and the same graph are scored once.
    let mut memo: BTreeMap<(String, String), Option<f64>> = BTreeMap::new();
    let mut per_board = Vec::new();
    for (i, b) in boards.iter().enumerate() {
        let Ok(o) = &b.outcome else {
            per_board.push(None);
            continue;
        };
        let keep: BTreeSet<String> = job.boards[i]
            .calibration
            .keep_float
            .iter()
            .cloned()
            .collect();
        let key = (
            format!("{:?} {keep:?}", o.numerics),
            trellis_ir::print(&o.graph),
        );
        if let Some(v) = memo.get(&key) {
            per_board.push(*v);
            continue;
        }
        let m = crate::eval::score(
            card, spec, &data, &o.graph, o.numerics, &keep, &b.name, progress,
        )?;
        let v = value(&m);
        memo.insert(key, v);
        per_board.push(v);
    }
    Ok(Scores {
        metric,
        fp32,
        per_board,
    })
}

fn row(b: &BoardResult, scores: Option<(&Scores, usize)>) -> SummaryRow {
    let (value, fp32_value, metric) = match scores {
        Some((s, i)) => (s.per_board[i], Some(s.fp32), Some(s.metric)),
        None => (None, None, None),
    };
    match &b.outcome {
        Ok(o) => SummaryRow {
            board: b.name.clone(),
            target: o.report["target"].as_str().and_then(target_name),
            precision: o.report["precision"].as_str().map(String::from),
            metric,
            value,
            fp32_value,
            drop: value.zip(fp32_value).map(|(v, f)| f - v),
            fps: o.target_report.performance().map(|p| p.fps),
            size_bytes: o.target_report.model_bytes(),
            off_accelerator_ops: o.target_report.off_accelerator_ops(),
            error: None,
        },
        Err(e) => SummaryRow {
            board: b.name.clone(),
            target: None,
            precision: None,
            metric,
            value: None,
            fp32_value,
            drop: None,
            fps: None,
            size_bytes: None,
            off_accelerator_ops: None,
            error: Some(e.to_string()),
        },
    }
}

/// A target's name as the registry spells it.
fn target_name(name: &str) -> Option<&'static str> {
    trellis_backends::targets()
        .into_iter()
        .map(|t| t.name())
        .find(|&n| n == name)
}

fn cell<T: std::fmt::Display>(v: Option<T>) -> String {
    v.map_or("—".to_string(), |v| v.to_string())
}

/// `summary.md`: one row per board.
pub fn render_markdown(s: &Summary) -> String {
    let mut out = format!("Deployment of {}\n\n", s.model);
    out += "| board | target | precision | metric | value | FP32 | drop | FPS | model bytes | off-accelerator ops |\n";
    out += "|---|---|---|---|---|---|---|---|---|---|\n";
    for r in &s.boards {
        if let Some(e) = &r.error {
            out += &format!(
                "| {} | failed: {} | | | | | | | | |\n",
                r.board,
                e.replace('|', "\\|")
            );
            continue;
        }
        out += &format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r.board,
            cell(r.target),
            cell(r.precision.as_deref()),
            cell(r.metric),
            cell(r.value.map(|v| format!("{v:.4}"))),
            cell(r.fp32_value.map(|v| format!("{v:.4}"))),
            cell(r.drop.map(|v| format!("{v:+.4}"))),
            cell(r.fps.map(|v| format!("{v:.1}"))),
            cell(r.size_bytes),
            cell(r.off_accelerator_ops),
        );
    }
    if s.boards.iter().all(|r| r.fps.is_none()) {
        out += "\nFPS: no board here has a prediction (their profiles give no [target.perf]), so frame rates are not predicted.\n";
    } else if s.boards.iter().any(|r| r.fps.is_none()) {
        out += "\nFPS: predicted by each board's performance model (book: Performance models); — where a board has no bundle or its profile gives no [target.perf].\n";
    } else {
        out += "\nFPS: predicted by each board's performance model from its profile (book: Performance models), batch 1.\n";
    }
    for w in &s.warnings {
        out += &format!("\nwarning: {w}\n");
    }
    out
}

/// `summary.svg`: accuracy against frame rate, one point per board; while no board has a
/// predicted frame rate, accuracy per board.
fn plot_summary(s: &Summary) -> Result<String> {
    let scored: Vec<&SummaryRow> = s.boards.iter().filter(|r| r.value.is_some()).collect();
    let metric = scored.first().and_then(|r| r.metric).unwrap_or("metric");
    let points: Vec<crate::plot::Point> = scored
        .iter()
        .enumerate()
        .map(|(i, r)| crate::plot::Point {
            label: r.board.clone(),
            x: r.fps.unwrap_or(i as f64),
            y: r.value.unwrap_or(0.0),
        })
        .collect();
    let by_fps = !scored.is_empty() && scored.iter().all(|r| r.fps.is_some());
    let reference = scored.first().and_then(|r| r.fp32_value);
    crate::plot::scatter(
        &format!("{metric} per board ({})", s.model),
        if by_fps {
            "predicted frames per second"
        } else {
            "board"
        },
        metric,
        &points,
        !by_fps,
        reference.map(|v| ("FP32".to_string(), v)),
    )
    .map_err(|e| internal(format!("plot: {e}")))
}

/// `base` joined with the relative `p`, with `.` dropped and each `..` cancelling the
/// folder before it (or vanishing at the root). Lexical: the paths are shown to the user,
/// and `models/deploy/../data` reads worse than `models/data`.
fn joined(base: &std::path::Path, p: &std::path::Path) -> PathBuf {
    use std::path::Component;
    let mut out = PathBuf::new();
    for c in base.join(p).components() {
        match c {
            Component::CurDir => {}
            Component::ParentDir
                if matches!(out.components().next_back(), Some(Component::Normal(_))) =>
            {
                out.pop();
            }
            Component::ParentDir if out.has_root() && out.parent().is_none() => {}
            c => out.push(c),
        }
    }
    if out.as_os_str().is_empty() {
        out.push(".");
    }
    out
}

/// A deployment file: the same content as `trellis deploy`'s flags, so a run can be kept,
/// reviewed and repeated. Relative paths are relative to the file's folder;
/// `--print-config` writes absolute ones.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeployFile {
    /// The ONNX model or model folder.
    pub model: PathBuf,
    /// `all`, or board names and profile files.
    pub boards: Boards,
    /// Calibration data.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calib: Option<PathBuf>,
    /// A labelled folder to score every board on.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eval: Option<PathBuf>,
    /// The output folder (the command line's `--out` overrides it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub out: Option<PathBuf>,
    /// A preprocessing spec file overriding the card's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub preprocess: Option<PathBuf>,
    /// `NAME=DxDx…` static input shapes.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub input_shapes: Vec<String>,
    /// Calibration defaults for every board.
    #[serde(default, skip_serializing_if = "CalibrationKeys::is_unset")]
    pub calibration: CalibrationKeys,
    /// Per-board overrides, by board name.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub board: BTreeMap<String, BoardKeys>,
}

/// `boards = "all"` or `boards = ["coral-usb", "h100"]`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(untagged)]
pub enum Boards {
    /// `"all"`: every board whose target writes bundles.
    All(String),
    /// The boards named.
    List(Vec<String>),
}

/// Calibration options of a deployment file (unset: the command's defaults).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationKeys {
    /// Range observer.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub method: Option<String>,
    /// Percentile for the percentile observer.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub percentile: Option<f64>,
    /// Nodes left in float.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub keep_float: Vec<String>,
    /// Calibration samples at most.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_samples: Option<usize>,
    /// Data for the accuracy estimate.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub test: Option<PathBuf>,
    /// Samples of it the estimate uses.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub test_samples: Option<usize>,
}

/// One board's overrides in a deployment file.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoardKeys {
    /// Numeric form (`int8`, `fp16`, `fp32`, `wNaM`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub precision: Option<String>,
    /// `float` or `int8` graph I/O (TFLite boards).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub io: Option<String>,
    /// The board's exact TensorRT version.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tensorrt: Option<String>,
    /// Range observer.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub method: Option<String>,
    /// Percentile for the percentile observer.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub percentile: Option<f64>,
    /// Nodes left in float (instead of the defaults').
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub keep_float: Option<Vec<String>>,
}

impl CalibrationKeys {
    /// Whether no key is set.
    pub fn is_unset(&self) -> bool {
        *self == CalibrationKeys::default()
    }

    /// These keys over `base`.
    fn apply(&self, base: &CalibrationOptions) -> Result<CalibrationOptions> {
        let mut o = base.clone();
        if let Some(m) = &self.method {
            o.method = Some(parse_method(m, "calibration.method")?);
        }
        if let Some(p) = self.percentile {
            o.percentile = p;
        }
        if !self.keep_float.is_empty() {
            o.keep_float = self.keep_float.clone();
        }
        if let Some(n) = self.max_samples {
            o.max_samples = n;
        }
        if let Some(t) = &self.test {
            o.test = Some(t.clone());
        }
        if let Some(n) = self.test_samples {
            o.test_samples = n;
        }
        Ok(o)
    }
}

fn parse_method(m: &str, key: &str) -> Result<trellis_passes::calibrate::Method> {
    trellis_passes::calibrate::Method::parse(m).ok_or_else(|| {
        let names: Vec<&str> = trellis_passes::calibrate::Method::ALL
            .iter()
            .map(|m| m.name())
            .collect();
        bad(format!(
            "{key} = {m:?} is not an observer ({})",
            names.join(", ")
        ))
    })
}

impl DeployFile {
    /// Reads and validates a deployment file; errors name the key.
    pub fn read(path: &std::path::Path) -> Result<DeployFile> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| bad(format!("cannot read {}: {e}", path.display())))?;
        Self::parse(&text, path)
    }

    /// Parses the text of the deployment file at `path` (which names it in errors and
    /// anchors its relative paths).
    pub fn parse(text: &str, path: &std::path::Path) -> Result<DeployFile> {
        let de =
            toml::Deserializer::parse(text).map_err(|e| bad(format!("{}: {e}", path.display())))?;
        let mut f: DeployFile = serde_path_to_error::deserialize(de)
            .map_err(|e| bad(format!("{}: {e}", path.display())))?;
        let base = path.parent().unwrap_or(std::path::Path::new("."));
        f.rebase(base);
        Ok(f)
    }

    /// Relative paths taken relative to `base`.
    fn rebase(&mut self, base: &std::path::Path) {
        let fix = |p: &mut PathBuf| {
            if p.is_relative() {
                *p = joined(base, p);
            }
        };
        fix(&mut self.model);
        for p in [
            &mut self.calib,
            &mut self.eval,
            &mut self.out,
            &mut self.preprocess,
            &mut self.calibration.test,
        ]
        .into_iter()
        .flatten()
        {
            fix(p);
        }
        for b in self.boards_mut() {
            if b.ends_with(".toml") && std::path::Path::new(b.as_str()).is_relative() {
                *b = joined(base, std::path::Path::new(b.as_str()))
                    .display()
                    .to_string();
            }
        }
    }

    fn boards_mut(&mut self) -> Vec<&mut String> {
        match &mut self.boards {
            Boards::All(_) => Vec::new(),
            Boards::List(v) => v.iter_mut().collect(),
        }
    }

    /// The file as TOML.
    pub fn to_toml(&self) -> Result<String> {
        toml::to_string(self).map_err(internal)
    }

    /// The file with every path made absolute (against the current folder), as
    /// `--print-config` writes it: the file then means the same wherever it is kept.
    pub fn absolute(&self) -> Result<DeployFile> {
        let cwd = std::env::current_dir()
            .map_err(|e| bad(format!("cannot read the current folder: {e}")))?;
        let mut f = self.clone();
        f.rebase(&cwd);
        Ok(f)
    }

    /// Applies `KEY=VALUE` assignments (`--set`), keys dotted as in the file
    /// (`calibration.method=entropy`, `board.jetson-nano.tensorrt=8.2.1`); a value is read
    /// as TOML, or as a string when it is not TOML. The result is validated as a file is,
    /// with errors naming the key.
    pub fn set(&self, assignments: &[String]) -> Result<DeployFile> {
        if assignments.is_empty() {
            return Ok(self.clone());
        }
        let mut table = toml::Table::try_from(self).map_err(internal)?;
        for a in assignments {
            let (key, value) = a
                .split_once('=')
                .ok_or_else(|| bad(format!("--set {a:?}: expected KEY=VALUE")))?;
            let path: Vec<&str> = key.trim().split('.').collect();
            if path.iter().any(|k| k.is_empty()) {
                return Err(bad(format!("--set {a:?}: {key:?} is not a dotted key")));
            }
            let value = value.trim();
            let parsed = toml::from_str::<toml::Table>(&format!("v = {value}"))
                .ok()
                .and_then(|mut t| t.remove("v"))
                .unwrap_or_else(|| toml::Value::String(value.to_string()));
            let (last, parents) = path.split_last().expect("a key has one part at least");
            let mut at = &mut table;
            for (depth, k) in parents.iter().enumerate() {
                let entry = at
                    .entry(k.to_string())
                    .or_insert_with(|| toml::Value::Table(toml::Table::new()));
                at = entry.as_table_mut().ok_or_else(|| {
                    bad(format!(
                        "--set {a:?}: {} is not a table",
                        path[..=depth].join(".")
                    ))
                })?;
            }
            at.insert(last.to_string(), parsed);
        }
        serde_path_to_error::deserialize(table).map_err(|e| bad(format!("--set: {e}")))
    }

    /// The deployment the file describes, over the command's calibration defaults.
    pub fn job(&self, defaults: &CalibrationOptions) -> Result<DeployJob> {
        let names = match &self.boards {
            Boards::All(s) if s == "all" => all_boards()?,
            Boards::All(s) => vec![s.clone()],
            Boards::List(v) => v.clone(),
        };
        let calibration = self.calibration.apply(defaults)?;
        for name in self.board.keys() {
            if !names.iter().any(|n| n == name) {
                return Err(bad(format!(
                    "board.{name}: the deployment has no board {name:?} (boards: {})",
                    names.join(", ")
                )));
            }
        }
        let mut boards = Vec::new();
        for name in names {
            let keys = self.board.get(&name).cloned().unwrap_or_default();
            let key = |k: &str| format!("board.{name}.{k}");
            let mut cal = calibration.clone();
            if let Some(m) = &keys.method {
                cal.method = Some(parse_method(m, &key("method"))?);
            }
            if let Some(p) = keys.percentile {
                cal.percentile = p;
            }
            if let Some(k) = &keys.keep_float {
                cal.keep_float = k.clone();
            }
            let precision = keys
                .precision
                .as_deref()
                .map(|p| {
                    trellis_backends::Precision::parse(p)
                        .map_err(|e| bad(format!("{} = {p:?}: {e}", key("precision"))))
                })
                .transpose()?;
            let int8_io = match keys.io.as_deref() {
                None | Some("float") => false,
                Some("int8") => true,
                Some(other) => {
                    return Err(bad(format!(
                        "{} = {other:?} is not float or int8",
                        key("io")
                    )));
                }
            };
            boards.push(BoardPlan {
                board: name,
                request: Request {
                    precision,
                    int8_io,
                    runtime_version: keys.tensorrt.clone(),
                    no_duplicate: false,
                    ..Default::default()
                },
                calibration: cal,
            });
        }
        Ok(DeployJob {
            model: self.model.clone(),
            input_shapes: self.input_shapes.clone(),
            preprocess: self.preprocess.clone(),
            calib: self.calib.clone(),
            eval: self.eval.clone(),
            boards,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn file(text: &str) -> Result<DeployFile> {
        use std::sync::atomic::{AtomicUsize, Ordering};
        static N: AtomicUsize = AtomicUsize::new(0);
        let n = N.fetch_add(1, Ordering::Relaxed);
        let dir = std::env::temp_dir().join(format!("trellis-deploy-{}-{n}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("deploy.toml");
        std::fs::write(&path, text).unwrap();
        let f = DeployFile::read(&path);
        std::fs::remove_dir_all(&dir).unwrap();
        f
    }

    /// The example of the book's CLI reference is a valid deployment file.
    #[test]
    fn the_books_example_is_valid() {
        let book = include_str!("../../book/src/cli.md");
        let start = book.find("```toml\nmodel = ").expect("the example") + 8;
        let text = &book[start..start + book[start..].find("```").unwrap()];
        let f = file(text).unwrap();
        let job = f.job(&CalibrationOptions::default()).unwrap();
        let names: Vec<&str> = job.boards.iter().map(|b| b.board.as_str()).collect();
        assert_eq!(
            names,
            ["coral-usb", "cpu-tflite", "jetson-nano-4gb", "h100"]
        );
        let h100 = &job.boards[3];
        assert_eq!(
            h100.calibration.method,
            Some(trellis_passes::calibrate::Method::Percentile)
        );
        assert_eq!(h100.calibration.max_samples, 256);
        assert_eq!(job.boards[0].calibration.method, None, "the scheme's own");
    }

    /// Relative paths are the file's folder's; `--print-config` makes them absolute and the
    /// TOML round-trips.
    #[test]
    fn paths_are_the_files_and_the_toml_round_trips() {
        let f = file(
            "model = \"m\"\nboards = [\"coral-usb\", \"my/board.toml\"]\ncalib = \"/abs/c\"\n",
        )
        .unwrap();
        assert!(
            f.model.is_absolute() && f.model.ends_with("m"),
            "{:?}",
            f.model
        );
        assert_eq!(f.calib.as_deref(), Some(std::path::Path::new("/abs/c")));
        let Boards::List(b) = &f.boards else { panic!() };
        assert_eq!(b[0], "coral-usb", "a board name is not a path");
        assert!(std::path::Path::new(&b[1]).is_absolute(), "{b:?}");
        let text = f.to_toml().unwrap();
        let back: DeployFile = toml::from_str(&text).unwrap();
        assert_eq!(back, f);
        assert!(
            !text.contains("[calibration]"),
            "unset keys are left out: {text}"
        );
    }

    /// `..` cancels the folder before it; `.` goes; a leading `..` stays.
    #[test]
    fn joined_paths_are_lexically_clean() {
        let j = |b: &str, p: &str| joined(Path::new(b), Path::new(p));
        assert_eq!(
            j("models/deploy", "../data/x"),
            PathBuf::from("models/data/x")
        );
        assert_eq!(
            j("models/deploy", "./../../target"),
            PathBuf::from("target")
        );
        assert_eq!(j("models/deploy", "../../.."), PathBuf::from(".."));
        assert_eq!(j("/a", "../../b"), PathBuf::from("/b"));
        assert_eq!(j("a", ".."), PathBuf::from("."));
    }

    /// The deployment files shipped in models/deploy/ are valid, point at files that exist,
    /// and keep in float only nodes their model has.
    #[test]
    fn the_shipped_deployment_files_are_valid() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/deploy");
        let mut seen = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            let f = DeployFile::read(&path).unwrap();
            let job = f.job(&CalibrationOptions::default()).unwrap();
            assert!(!job.boards.is_empty(), "{}", path.display());
            for p in [Some(&job.model), job.calib.as_ref(), job.eval.as_ref()]
                .into_iter()
                .flatten()
            {
                assert!(
                    p.exists(),
                    "{}: {} does not exist",
                    path.display(),
                    p.display()
                );
            }
            let files = crate::model::resolve(&job.model).unwrap();
            let onnx = crate::model::open(&files.onnx).unwrap();
            let g = crate::model::import(&onnx, &files.onnx, &Default::default()).unwrap();
            let nodes: BTreeSet<&str> = g.dag().node_weights().map(|n| n.name.as_str()).collect();
            for b in &job.boards {
                for k in &b.calibration.keep_float {
                    assert!(
                        nodes.contains(k.as_str()),
                        "{}: no node {k}",
                        path.display()
                    );
                }
            }
            seen += 1;
        }
        assert!(seen >= 2, "the SSD's and the RetinaNet's files");
    }

    /// `--set` writes any dotted key, reads values as TOML (strings otherwise), and is
    /// validated as a file is.
    #[test]
    fn set_assigns_dotted_keys() {
        let f = file("model = \"m\"\nboards = \"all\"\n").unwrap();
        let g = f
            .set(&[
                "board.h100.tensorrt=11.4.0".into(),
                "board.h100.keep_float=[\"a\", \"b\"]".into(),
                "calibration.max_samples=16".into(),
                "boards=[\"h100\"]".into(),
            ])
            .unwrap();
        assert_eq!(g.board["h100"].tensorrt.as_deref(), Some("11.4.0"));
        assert_eq!(
            g.board["h100"].keep_float,
            Some(vec!["a".into(), "b".into()])
        );
        assert_eq!(g.calibration.max_samples, Some(16));
        assert_eq!(g.boards, Boards::List(vec!["h100".into()]));
        let err = |a: &str| f.set(&[a.into()]).unwrap_err().to_string();
        assert!(err("calibration.max_samples=many").contains("calibration.max_samples"));
        assert!(err("board.h100.colour=red").contains("unknown field `colour`"));
        assert!(err("calibration").contains("KEY=VALUE"));
        assert!(err("a..b=1").contains("not a dotted key"));
    }
}
