//! `localise-bench OBS.json MIN MAX RES KERNEL SIGMA THREADS ITERS`: median milliseconds per
//! view of the MonoVisual3DFilter on an axis-aligned grid, one JSON line.
//! `localise-bench --bve WORLD.json EXPERIMENT RUNS`: mean milliseconds per BVE step.
//! `bench/localise.sh` runs these beside the NumPy peer and prints the ratios.

use rand::SeedableRng;
use std::time::Instant;
use trellis_perception::localise::histogram::{Grid, HistogramFilter, Kernel};
use trellis_perception::localise::observation::Observation;
use trellis_perception::localise::sim::{self, World};

fn triple(s: &str) -> [f64; 3] {
    let v: Vec<f64> = s.split(',').map(|x| x.parse().expect("a number")).collect();
    [v[0], v[1], v[2]]
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.get(1).map(String::as_str) == Some("--bve") {
        let text = std::fs::read_to_string(&args[2]).expect("world readable");
        let mut w = World::parse(&text).expect("valid world");
        w.set_experiment(&args[3]).expect("experiment");
        let runs: u64 = args[4].parse().expect("RUNS");
        let s = w.bve.clone().expect("bve section");
        let (mut secs, mut steps) = (0.0, 0);
        for seed in 0..runs {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let r = sim::run_bve(&s, &w.fruits[0], s.initial_error, &mut rng);
            secs += r.optimiser_seconds;
            steps += s.iterations;
        }
        println!(
            "{{\"experiment\": \"{}\", \"ms_per_step\": {:.4}}}",
            args[3],
            secs * 1e3 / steps as f64
        );
        return;
    }
    if args.len() != 9 {
        eprintln!("usage: localise-bench OBS.json MIN MAX RES KERNEL SIGMA THREADS ITERS");
        std::process::exit(2);
    }
    let obs =
        Observation::parse(&std::fs::read_to_string(&args[1]).expect("readable")).expect("valid");
    let grid = Grid::axis_aligned(
        triple(&args[2]),
        triple(&args[3]),
        args[4].parse().expect("RES"),
    )
    .expect("grid");
    let sigma: f64 = args[6].parse().expect("SIGMA");
    let kernel = match args[5].as_str() {
        "square" => Kernel::Square,
        _ => Kernel::Gaussian { sigma },
    };
    let threads: usize = args[7].parse().expect("THREADS");
    let iters: usize = args[8].parse().expect("ITERS");
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("pool");
    let views: Vec<_> = obs.views.iter().filter(|v| !v.boxes.is_empty()).collect();
    let cells = grid.len();
    let mut samples = Vec::new();
    pool.install(|| {
        for i in 0..iters + 1 {
            let mut f = HistogramFilter::new(grid.clone(), kernel).expect("filter");
            let t = Instant::now();
            for v in &views {
                f.update(&obs.intrinsics, &v.pose, &v.boxes);
            }
            let dt = t.elapsed().as_secs_f64() / views.len() as f64;
            std::hint::black_box(f.probabilities());
            if i > 0 {
                samples.push(dt);
            }
        }
    });
    samples.sort_by(f64::total_cmp);
    println!(
        "{{\"cells\": {cells}, \"kernel\": \"{}\", \"threads\": {threads}, \"ms_per_view\": {:.3}}}",
        args[5],
        samples[samples.len() / 2] * 1e3
    );
}
