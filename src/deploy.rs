//! `trellis deploy`: one model to many boards in one run, and the boards compared.

use crate::{Failure, bad};
use clap::Args;
use clap::builder::PossibleValuesParser;
use std::path::{Path, PathBuf};
use trellis_passes::calibrate::Method;
use trellis_pipeline::deploy::{self, Boards, DeployFile};
use trellis_pipeline::output;
use trellis_pipeline::quantize::CalibrationOptions;

/// Arguments of `trellis deploy`.
#[derive(Args)]
pub struct DeployArgs {
    /// The ONNX model or model folder, or a deployment file `deploy.toml` (whose keys the
    /// flags below override).
    input: PathBuf,
    /// `all` (every board whose target writes bundles; one that cannot take the model is
    /// skipped with the reason, and the status is 0 when another was built), or board
    /// names and profile files separated by commas (each must build) [default: all].
    #[arg(long, value_name = "all|NAME,…")]
    boards: Option<String>,
    /// Calibration data for the integer boards: a .npy batch already preprocessed, or a
    /// folder of PNG/JPEG images preprocessed by --preprocess or the model card.
    #[arg(long, value_name = "NPY|DIR")]
    calib: Option<PathBuf>,
    /// A labelled folder (images + VOC annotations, or class sub-folders) on which every
    /// board's numerics and FP32 are scored for the comparison.
    #[arg(long, value_name = "DIR")]
    eval: Option<PathBuf>,
    /// Output folder: one bundle per board in DIR/<board>/ (what `compile --board <board>`
    /// writes) and summary.json, summary.md, summary.svg.
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Preprocessing spec (JSON) for image folders; overrides the model card's.
    #[arg(long, value_name = "SPEC.json")]
    preprocess: Option<PathBuf>,
    /// Static shape for a graph input, e.g. `--input-shape images=1x3x320x320`.
    #[arg(long = "input-shape", value_name = "NAME=DxDx…")]
    input_shape: Vec<String>,
    /// Range observer for every integer board (see `compile --help`) [default: auto].
    #[arg(long, value_parser = PossibleValuesParser::new(Method::ALL.map(Method::name)))]
    method: Option<String>,
    /// Percentile of |x| for --method percentile [default: 99.99].
    #[arg(long)]
    percentile: Option<f64>,
    /// Leave the named node in float on every board (repeatable).
    #[arg(long = "keep-float", value_name = "NODE")]
    keep_float: Vec<String>,
    /// Use at most this many calibration samples [default: 1000].
    #[arg(long)]
    max_samples: Option<usize>,
    /// Data for each bundle's quantisation report [default: the calibration data].
    #[arg(long, value_name = "NPY|DIR")]
    test: Option<PathBuf>,
    /// Samples of the test data each report uses [default: 8].
    #[arg(long)]
    test_samples: Option<usize>,
    /// Set a key of the deployment, dotted as in the file (repeatable), e.g.
    /// `--set board.jetson-nano.tensorrt=8.2.1` or `--set board.coral-usb.io=int8`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Print the deployment file for this command line (paths made absolute) and exit
    /// without deploying: keep it to repeat or review the run.
    #[arg(long)]
    print_config: bool,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Print summary.json instead of the table.
    #[arg(long)]
    json: bool,
}

/// `trellis deploy`.
pub fn run(a: DeployArgs) -> Result<(), Failure> {
    trellis_pipeline::with_threads(a.threads, || deploy(a))?
}

fn is_deploy_file(p: &Path) -> bool {
    p.extension().is_some_and(|e| e == "toml") && p.is_file()
}

/// The deployment this command line describes: the file's keys, the flags over them,
/// then `--set`.
fn deployment(a: &DeployArgs) -> Result<DeployFile, Failure> {
    let mut f = if is_deploy_file(&a.input) {
        DeployFile::read(&a.input)?
    } else {
        DeployFile {
            model: a.input.clone(),
            boards: Boards::All("all".into()),
            calib: None,
            eval: None,
            out: None,
            preprocess: None,
            input_shapes: Vec::new(),
            calibration: Default::default(),
            board: Default::default(),
        }
    };
    if let Some(b) = &a.boards {
        let names: Vec<String> = b
            .split(',')
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .map(String::from)
            .collect();
        f.boards = match names.as_slice() {
            [one] if one == "all" => Boards::All("all".into()),
            _ => Boards::List(names),
        };
    }
    let or = |flag: &Option<PathBuf>, key: &mut Option<PathBuf>| {
        if flag.is_some() {
            key.clone_from(flag);
        }
    };
    or(&a.calib, &mut f.calib);
    or(&a.eval, &mut f.eval);
    or(&a.out, &mut f.out);
    or(&a.preprocess, &mut f.preprocess);
    or(&a.test, &mut f.calibration.test);
    if !a.input_shape.is_empty() {
        f.input_shapes.clone_from(&a.input_shape);
    }
    let c = &mut f.calibration;
    if a.method.is_some() {
        c.method.clone_from(&a.method);
    }
    if a.percentile.is_some() {
        c.percentile = a.percentile;
    }
    if !a.keep_float.is_empty() {
        c.keep_float.clone_from(&a.keep_float);
    }
    if a.max_samples.is_some() {
        c.max_samples = a.max_samples;
    }
    if a.test_samples.is_some() {
        c.test_samples = a.test_samples;
    }
    Ok(f.set(&a.set)?)
}

fn deploy(a: DeployArgs) -> Result<(), Failure> {
    let file = deployment(&a)?;
    if a.print_config {
        print!("{}", file.absolute()?.to_toml()?);
        return Ok(());
    }
    let out = file.out.clone().ok_or_else(|| {
        bad(anyhow::anyhow!(
            "no output folder: pass --out DIR (or set `out` in the deployment file)"
        ))
    })?;
    let job = file.job(&CalibrationOptions::default())?;
    // boards named by profile file are checked when written (their name is inside)
    for b in job.boards.iter().filter(|b| !b.board.ends_with(".toml")) {
        let dir = out.join(&b.board);
        output::check_replaceable(&dir)
            .map_err(|e| bad(anyhow::anyhow!("cannot write {}: {e}", dir.display())))?;
    }
    let started = std::time::Instant::now();
    let bars = trellis::progress::Bars::default();
    let outcome = deploy::deploy(&job, &bars)?;
    drop(bars);
    for b in &outcome.boards {
        if let Ok(o) = &b.outcome {
            let dir = out.join(&b.name);
            output::write_bundle(&dir, &o.files)
                .map_err(|e| bad(anyhow::anyhow!("cannot write {}: {e}", dir.display())))?;
            log::info!(
                "{}: bundle written to {} ({:.1} s)",
                b.name,
                dir.display(),
                b.seconds
            );
        }
    }
    // 0 when every board built; else 1 if any failure is Trellis' own, 2 if all are the
    // input's. With `all`, which names no board, a board that cannot take the model (a
    // FINN dataflow and a detector's float resize) is skipped, not failed, as long as one
    // board was built.
    let failures: Vec<_> = outcome
        .boards
        .iter()
        .filter_map(|b| b.outcome.as_ref().err().map(|e| (b, e)))
        .collect();
    let every = matches!(&file.boards, Boards::All(s) if s == "all");
    let built = outcome.boards.len() - failures.len();
    let code = match () {
        _ if failures.is_empty() => 0,
        _ if failures.iter().any(|(_, e)| !e.is_bad_input()) => 1,
        _ if every && built > 0 => 0,
        _ => 2,
    };
    output::write_all(&out, &outcome.files)
        .map_err(|e| bad(anyhow::anyhow!("cannot write {}: {e}", out.display())))?;
    if a.json {
        println!("{}", crate::pretty(&outcome.summary)?);
    } else {
        print!("{}", deploy::render_markdown(&outcome.summary));
        println!(
            "{} of {} boards built ({} calibration run{}) in {:.1} s; wrote {}",
            outcome.boards.iter().filter(|b| b.outcome.is_ok()).count(),
            outcome.boards.len(),
            outcome.summary.calibration_runs,
            if outcome.summary.calibration_runs == 1 {
                ""
            } else {
                "s"
            },
            started.elapsed().as_secs_f64(),
            out.display()
        );
    }
    for (b, e) in &failures {
        if code == 0 {
            eprintln!("skipped: {}: {e}", b.name);
        } else {
            eprintln!("error: {}: {e}", b.name);
        }
    }
    match code {
        0 => Ok(()),
        code => Err(Failure {
            code,
            err: anyhow::anyhow!(
                "{} of {} boards failed",
                failures.len(),
                outcome.boards.len()
            ),
        }),
    }
}
