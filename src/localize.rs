//! `trellis localize` and `trellis simulate`: the 3D fruit estimators of
//! `trellis_perception::localise` on an observation file or a simulated world.

use crate::{Failure, bad, internal};
use clap::{Args, ValueEnum};
use serde_json::{Value, json};
use std::path::PathBuf;
use trellis::progress::Progress;
use trellis::{output, plot};
use trellis_perception::localise::histogram::Kernel;
use trellis_perception::localise::objects::Centre;
use trellis_perception::localise::observation::{self, LocalizeOptions, Method, Observation};
use trellis_perception::localise::sim::{self, Metrics, SimMethod, SimOptions, World};

/// Estimator choice on the command line.
#[derive(Clone, Copy, ValueEnum)]
pub enum MethodArg {
    /// MonoVisual3DFilter (histogram filter over a voxel grid).
    Histogram,
    /// Extended Kalman filter (BVE-planned views in `simulate`).
    Ekf,
    /// Both, fused by their covariances.
    Ensemble,
}

/// Kernel choice.
#[derive(Clone, Copy, ValueEnum)]
pub enum KernelArg {
    /// One inside a box, zero outside (eq. 4.4).
    Square,
    /// Gaussian about the box centre (eq. 4.5).
    Gaussian,
}

/// Centre choice.
#[derive(Clone, Copy, ValueEnum)]
pub enum CentreArg {
    /// Probability-weighted centre (eq. 4.10).
    Weighted,
    /// k-means centre (eq. 4.9).
    Geometric,
    /// Centre of the sphere fitted to the boxes the fruit explains.
    Fit,
}

/// `trellis localize`.
#[derive(Args)]
pub struct LocalizeArgs {
    /// Observation file (JSON: camera, views with poses and detections, optional grid and
    /// number of objects).
    obs: PathBuf,
    /// Estimator.
    #[arg(long, value_enum, default_value = "histogram")]
    method: MethodArg,
    /// Histogram kernel.
    #[arg(long, value_enum, default_value = "gaussian")]
    kernel: KernelArg,
    /// Gaussian σ as a fraction of the box size (thesis: 0.5 noise-free, 0.33 with noise).
    #[arg(long, default_value_t = 0.5)]
    sigma: f64,
    /// Which centre of each fruit to report: the sphere fitted to its boxes (default), or
    /// the thesis' weighted (eq. 4.10) or k-means (eq. 4.9) centre of its grid cells.
    #[arg(long, value_enum, default_value = "fit")]
    centre: CentreArg,
    /// Grid resolution in metres (default: the file's, else 0.01).
    #[arg(long)]
    resolution: Option<f64>,
    /// Keep blobs that look like ghosts (the thesis' plain k-means).
    #[arg(long)]
    keep_ghosts: bool,
    /// Mean fruit diameter in metres, for the EKF's range from box size.
    #[arg(long, default_value_t = 0.07)]
    fruit_diameter: f64,
    /// Views in which a fruit must explain a box (capped at the views with detections).
    #[arg(long, default_value_t = 3)]
    min_views: usize,
    /// Print `{"objects": [{"position": [x, y, z], "confidence": c}, …], "elapsed_ms": t}`.
    #[arg(long)]
    json: bool,
}

/// `trellis simulate`.
#[derive(Args)]
pub struct SimulateArgs {
    /// World file(s) (JSON: camera, fruits, fixed views, noise, filter and bve sections).
    /// Several worlds in a sweep become several lines of the plot.
    #[arg(required = true)]
    world: Vec<PathBuf>,
    /// Estimator: the histogram filter over the fixed views, BVE + EKF per fruit, or both
    /// and their fusion.
    #[arg(long, value_enum, default_value = "histogram")]
    method: MethodArg,
    /// Simulated runs.
    #[arg(long, default_value_t = 100)]
    runs: usize,
    /// Seed of the first run (runs are reproducible on every machine).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Thesis experiment(s) E2.1 … E2.10 for the BVE (repeatable; overrides the world's).
    #[arg(long, value_name = "E2.N")]
    experiment: Vec<String>,
    /// Histogram kernel (overrides the world's).
    #[arg(long, value_enum)]
    kernel: Option<KernelArg>,
    /// Gaussian σ as a fraction of the box size (overrides the world's).
    #[arg(long)]
    sigma: Option<f64>,
    /// Centre (overrides the world's).
    #[arg(long, value_enum)]
    centre: Option<CentreArg>,
    /// Keep ghost blobs (the thesis' plain k-means).
    #[arg(long)]
    keep_ghosts: bool,
    /// BVE initial estimate error in metres (overrides the world's).
    #[arg(long)]
    initial_error: Option<f64>,
    /// Recoverability sweep of the BVE initial error, `START:END:STEP` in metres
    /// (the thesis: 0:0.5:0.01 with 10 runs each).
    #[arg(long, value_name = "START:END:STEP")]
    sweep_initial_error: Option<String>,
    /// Write the sweep's mean Euclidean error against the initial error as SVG (and its MAPE
    /// beside it, as `<stem>_mape.svg`).
    #[arg(long, value_name = "FILE.svg", requires = "sweep_initial_error")]
    plot: Option<PathBuf>,
    /// Also write the detections of one simulated pass (run 0 of `--seed`) as an
    /// observation file for `trellis localize`.
    #[arg(long, value_name = "FILE.json")]
    emit_observation: Option<PathBuf>,
    /// Also write the fruits and leaves of that pass (for a world with a scene generator,
    /// the scene drawn for run 0 of `--seed`), in the world file's `fruits`/`leaves` form.
    #[arg(long, value_name = "FILE.json")]
    emit_scene: Option<PathBuf>,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

fn read(path: &PathBuf) -> Result<String, Failure> {
    std::fs::read_to_string(path)
        .map_err(|e| bad(anyhow::anyhow!("cannot read {}: {e}", path.display())))
}

fn kernel(k: KernelArg, sigma: f64) -> Result<Kernel, Failure> {
    if !(sigma.is_finite() && sigma > 0.0) {
        return Err(bad(anyhow::anyhow!(
            "--sigma must be positive, got {sigma}"
        )));
    }
    Ok(match k {
        KernelArg::Square => Kernel::Square,
        KernelArg::Gaussian => Kernel::Gaussian { sigma },
    })
}

fn centre(c: CentreArg) -> Centre {
    match c {
        CentreArg::Weighted => Centre::Weighted,
        CentreArg::Geometric => Centre::Geometric,
        CentreArg::Fit => Centre::Fit,
    }
}

/// `trellis localize`.
pub fn localize(a: LocalizeArgs) -> Result<(), Failure> {
    let t_parse = std::time::Instant::now();
    let text = read(&a.obs)?;
    let obs = Observation::parse(&text).map_err(|e| {
        bad(anyhow::Error::new(e).context(format!("invalid observation file {}", a.obs.display())))
    })?;
    let parse_ms = t_parse.elapsed().as_secs_f64() * 1e3;
    if a.min_views < 2 {
        return Err(bad(anyhow::anyhow!("--min-views must be at least 2")));
    }
    if let Some(r) = a.resolution
        && !(r.is_finite() && r > 0.0)
    {
        return Err(bad(anyhow::anyhow!(
            "--resolution must be a positive length, got {r}"
        )));
    }
    if !(a.fruit_diameter.is_finite() && a.fruit_diameter > 0.0) {
        return Err(bad(anyhow::anyhow!("--fruit-diameter must be positive")));
    }
    let opts = LocalizeOptions {
        method: match a.method {
            MethodArg::Histogram => Method::Histogram,
            MethodArg::Ekf => Method::Ekf,
            MethodArg::Ensemble => Method::Ensemble,
        },
        kernel: kernel(a.kernel, a.sigma)?,
        centre: centre(a.centre),
        resolution: a.resolution,
        reject_ghosts: !a.keep_ghosts,
        fruit_diameter: a.fruit_diameter,
        min_views: a.min_views,
        ..Default::default()
    };
    let t0 = std::time::Instant::now();
    let out = observation::localize(&obs, &opts).map_err(|e| bad(anyhow::Error::new(e)))?;
    let elapsed_ms = parse_ms + t0.elapsed().as_secs_f64() * 1e3;
    let rejected: Vec<&trellis_perception::localise::objects::Hypothesis> = out
        .hypotheses
        .iter()
        .filter(|h| h.reason.is_some())
        .collect();
    if a.json {
        let objects: Vec<Value> = out
            .objects
            .iter()
            .map(|o| {
                let mut j = json!({"position": [o.position.x, o.position.y, o.position.z], "confidence": o.confidence});
                if o.radius > 0.0 {
                    j["radius"] = json!(o.radius);
                }
                j
            })
            .collect();
        let mut stages = serde_json::Map::new();
        stages.insert("parse".into(), json!(parse_ms));
        for (name, ms) in &out.stages {
            stages.insert((*name).into(), json!(ms));
        }
        let rejected: Vec<Value> = rejected
            .iter()
            .map(|h| json!({"position": [h.centre.x, h.centre.y, h.centre.z], "radius": h.radius, "views": h.views, "reason": h.reason}))
            .collect();
        println!(
            "{}",
            json!({"objects": objects, "rejected": rejected, "stages_ms": stages, "elapsed_ms": elapsed_ms})
        );
        return Ok(());
    }
    println!(
        "{} object(s) from {} view(s){}",
        out.objects.len(),
        obs.views.len(),
        if out.cells > 0 {
            format!(
                ", {} grid cells, {} blob(s) rejected",
                out.cells, out.rejected_blobs
            )
        } else {
            String::new()
        }
    );
    println!(
        "{:>3}  {:>9} {:>9} {:>9}  {:>10}  {:>8}",
        "#", "x (m)", "y (m)", "z (m)", "confidence", "σ (mm)"
    );
    for (i, o) in out.objects.iter().enumerate() {
        let sd = (o.covariance.trace() / 3.0).sqrt() * 1e3;
        println!(
            "{:>3}  {:>9.4} {:>9.4} {:>9.4}  {:>10.3}  {:>8.1}",
            i, o.position.x, o.position.y, o.position.z, o.confidence, sd
        );
    }
    if !rejected.is_empty() {
        println!("rejected hypotheses:");
        for h in &rejected {
            println!(
                "     {:>9.4} {:>9.4} {:>9.4}  r {:.1} mm, {} view(s): {}",
                h.centre.x,
                h.centre.y,
                h.centre.z,
                h.radius * 1e3,
                h.views,
                h.reason.as_deref().unwrap_or("")
            );
        }
    }
    let stages: Vec<String> = std::iter::once(("parse", parse_ms))
        .chain(out.stages.iter().copied())
        .map(|(n, ms)| format!("{n} {ms:.2}"))
        .collect();
    println!("elapsed {elapsed_ms:.1} ms ({} ms)", stages.join(", "));
    Ok(())
}

fn metrics_json(m: &Metrics) -> Value {
    json!({
        "mae": m.mae, "mse": m.mse, "rmse": m.rmse, "mape": m.mape,
        "euclidean": m.euclidean, "max_euclidean": m.max_euclidean,
        "matched": m.matched, "lost": m.lost, "spurious": m.spurious,
        "findable": m.findable, "recall": m.recall,
    })
}

fn parse_sweep(s: &str) -> Result<Vec<f64>, Failure> {
    let parts: Vec<Result<f64, _>> = s.split(':').map(|p| p.trim().parse::<f64>()).collect();
    let err = || {
        bad(anyhow::anyhow!(
            "--sweep-initial-error {s:?}: expected START:END:STEP in metres, e.g. 0:0.5:0.01"
        ))
    };
    let [Ok(a), Ok(b), Ok(step)] = parts.as_slice() else {
        return Err(err());
    };
    let (a, b, step) = (*a, *b, *step);
    if !(a.is_finite() && b.is_finite() && step.is_finite() && a >= 0.0 && b >= a && step > 0.0) {
        return Err(err());
    }
    let n = ((b - a) / step + 1e-9).floor() as usize + 1;
    if n > 10_000 {
        return Err(bad(anyhow::anyhow!(
            "--sweep-initial-error {s:?} has {n} levels; at most 10000"
        )));
    }
    Ok((0..n).map(|i| a + step * i as f64).collect())
}

/// `trellis simulate`.
pub fn simulate(a: SimulateArgs) -> Result<(), Failure> {
    if a.runs == 0 || a.runs > 1_000_000 {
        return Err(bad(anyhow::anyhow!("--runs must be between 1 and 1000000")));
    }
    if let Some(e) = a.initial_error
        && !(e.is_finite() && e >= 0.0)
    {
        return Err(bad(anyhow::anyhow!(
            "--initial-error must be a non-negative length"
        )));
    }
    let method = match a.method {
        MethodArg::Histogram => SimMethod::Histogram,
        MethodArg::Ekf => SimMethod::Ekf,
        MethodArg::Ensemble => SimMethod::Ensemble,
    };
    let sweep = a
        .sweep_initial_error
        .as_deref()
        .map(parse_sweep)
        .transpose()?;
    if sweep.is_some() && method == SimMethod::Histogram {
        return Err(bad(anyhow::anyhow!(
            "--sweep-initial-error needs --method ekf or ensemble"
        )));
    }
    // every (world, experiment) pair is one configuration
    let mut configs: Vec<(String, World)> = Vec::new();
    for path in &a.world {
        let text = read(path)?;
        let mut world = World::parse(&text).map_err(|e| {
            bad(anyhow::Error::new(e).context(format!("invalid world file {}", path.display())))
        })?;
        if let Some(k) = a.kernel {
            let sigma = a.sigma.unwrap_or(match world.kernel {
                Kernel::Gaussian { sigma } => sigma,
                Kernel::Square => 0.5,
            });
            world.kernel = kernel(k, sigma)?;
        } else if let (Some(s), Kernel::Gaussian { .. }) = (a.sigma, world.kernel) {
            world.kernel = kernel(KernelArg::Gaussian, s)?;
        }
        if let Some(c) = a.centre {
            world.centre = centre(c);
        }
        let stem = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        if a.experiment.is_empty() {
            configs.push((stem, world));
        } else {
            for e in &a.experiment {
                let mut w = world.clone();
                w.set_experiment(e)
                    .map_err(|err| bad(anyhow::Error::new(err)))?;
                let label = if a.world.len() > 1 {
                    format!("{stem} {e}")
                } else {
                    e.clone()
                };
                configs.push((label, w));
            }
        }
    }
    if let Some(path) = &a.emit_observation {
        let (_, world) = &configs[0];
        if world.views.is_empty() {
            return Err(bad(anyhow::anyhow!(
                "--emit-observation needs a world with fixed views"
            )));
        }
        let obs = sim::observation_json(world, a.seed);
        let text = serde_json::to_string_pretty(&obs).map_err(internal)? + "\n";
        output::write_one(path, text.as_bytes())
            .map_err(|e| bad(anyhow::anyhow!("cannot write {}: {e}", path.display())))?;
    }
    if let Some(path) = &a.emit_scene {
        let (_, world) = &configs[0];
        let scene = sim::scene_json(world, a.seed);
        let text = serde_json::to_string_pretty(&scene).map_err(internal)? + "\n";
        output::write_one(path, text.as_bytes())
            .map_err(|e| bad(anyhow::anyhow!("cannot write {}: {e}", path.display())))?;
    }
    let base = SimOptions {
        method,
        runs: a.runs,
        seed: a.seed,
        reject_ghosts: !a.keep_ghosts,
        initial_error: a.initial_error,
    };
    let run = |world: &World, opts: &SimOptions, label: &str| {
        let p = Progress::new(opts.runs, label);
        sim::simulate(world, opts, &mut |d| p.tick(d)).map_err(|e| bad(anyhow::Error::new(e)))
    };

    if let Some(levels) = sweep {
        let mut rows = Vec::new();
        let (mut series, mut mape_series) = (Vec::new(), Vec::new());
        for (label, world) in &configs {
            let (mut points, mut mape) = (Vec::new(), Vec::new());
            for &e in &levels {
                let opts = SimOptions {
                    initial_error: Some(e),
                    ..base
                };
                let r = run(world, &opts, &format!("{label} e0={:.0} cm", e * 100.0))?;
                let m = r.ekf.expect("ekf method");
                points.push((e * 100.0, m.euclidean * 100.0));
                mape.push((e * 100.0, m.mape));
                rows.push((label.clone(), e, m));
            }
            let colour = series.len();
            series.push(plot::Series::new(label.clone(), points, colour));
            mape_series.push(plot::Series::new(label.clone(), mape, colour));
        }
        if let Some(path) = &a.plot {
            let mape_path = path.with_file_name(format!(
                "{}_mape.svg",
                path.file_stem().unwrap_or_default().to_string_lossy()
            ));
            let plots = [
                (path.clone(), "mean Euclidean error (cm)", &series),
                (mape_path, "MAPE (%)", &mape_series),
            ];
            let mut files = Vec::new();
            for (p, y, s) in plots {
                let svg = plot::line_plot(
                    "BVE + EKF recoverability",
                    "initial estimate error (cm)",
                    y,
                    s,
                    &[],
                )
                .map_err(|e| internal(anyhow::anyhow!("plot: {e}")))?;
                files.push((p, svg));
            }
            for (p, svg) in files {
                output::write_one(&p, svg.as_bytes())
                    .map_err(|e| bad(anyhow::anyhow!("cannot write {}: {e}", p.display())))?;
            }
        }
        if a.json {
            let v: Vec<Value> = rows
                .iter()
                .map(|(l, e, m)| json!({"config": l, "initial_error": e, "metrics": metrics_json(m)}))
                .collect();
            println!("{}", json!({"runs": a.runs, "seed": a.seed, "sweep": v}));
        } else {
            println!(
                "{:<16} {:>8} {:>10} {:>10} {:>9}",
                "config", "e0 (cm)", "Eucl (mm)", "RMSE (mm)", "MAPE (%)"
            );
            for (l, e, m) in &rows {
                println!(
                    "{:<16} {:>8.1} {:>10.2} {:>10.2} {:>9.3}",
                    l,
                    e * 100.0,
                    m.euclidean * 1e3,
                    m.rmse * 1e3,
                    m.mape
                );
            }
        }
        return Ok(());
    }

    let mut reports = Vec::new();
    for (label, world) in &configs {
        reports.push((label.clone(), run(world, &base, label)?));
    }
    if a.json {
        let v: Vec<Value> = reports
            .iter()
            .map(|(l, r)| {
                json!({
                    "config": l,
                    "runs": r.runs,
                    "histogram": r.histogram.as_ref().map(metrics_json),
                    "ekf": r.ekf.as_ref().map(metrics_json),
                    "ensemble": r.ensemble.as_ref().map(metrics_json),
                    "ensemble_common": r.ensemble_common.as_ref().map(metrics_json),
                    "rejected_blobs": r.rejected_blobs,
                    "bve_step_ms": r.bve_step_seconds.map(|s| s * 1e3),
                })
            })
            .collect();
        let out = if v.len() == 1 {
            v[0].clone()
        } else {
            Value::Array(v)
        };
        println!("{out}");
        return Ok(());
    }
    println!(
        "{:<16} {:<9} {:>9} {:>10} {:>11} {:>9} {:>10} {:>6} {:>4}",
        "config",
        "method",
        "MAE (mm)",
        "MSE (mm²)",
        "RMSE (mm)",
        "MAPE (%)",
        "Eucl (mm)",
        "lost",
        "spur"
    );
    for (l, r) in &reports {
        for (name, m) in [
            ("histogram", &r.histogram),
            ("ekf", &r.ekf),
            ("ensemble", &r.ensemble),
            ("ens∩hist", &r.ensemble_common),
        ] {
            if let Some(m) = m {
                println!(
                    "{:<16} {:<9} {:>9.2} {:>10.2} {:>11.2} {:>9.3} {:>10.2} {:>6} {:>4}",
                    l,
                    name,
                    m.mae * 1e3,
                    m.mse * 1e6,
                    m.rmse * 1e3,
                    m.mape,
                    m.euclidean * 1e3,
                    m.lost,
                    m.spurious
                );
            }
        }
        if r.rejected_blobs > 0 {
            println!(
                "{:<16} {} ghost/sliver blob(s) rejected over {} runs",
                "", r.rejected_blobs, r.runs
            );
        }
        if let Some(s) = r.bve_step_seconds {
            println!("{:<16} BVE step: {:.3} ms", "", s * 1e3);
        }
    }
    Ok(())
}
