//! `trellis-bench MODEL INPUT.npy THREADS ITERS`: median FP32 latency of the Trellis
//! interpreter and of tract (single-threaded, its default) on one model, measured in one
//! sitting after warm-up; prints one JSON line. `bench/run.sh` adds onnxruntime and the
//! ratios.

use std::time::Instant;
use tract_onnx::prelude::{Framework, InferenceModelExt, IntoRunnable, IntoTensor, tvec};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).expect("finite"));
    v[v.len() / 2]
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.len() != 5 {
        eprintln!("usage: trellis-bench MODEL INPUT.npy THREADS ITERS");
        std::process::exit(2);
    }
    let (model, input) = (&args[1], &args[2]);
    let threads: usize = args[3].parse().expect("THREADS is a number");
    let iters: usize = args[4].parse().expect("ITERS is a number");
    let x = trellis::npy::read(&std::fs::read(input).expect("input readable")).expect("valid npy");

    let mut g = trellis_frontend::load_file(model.as_ref(), &Default::default()).expect("imports");
    trellis_passes::canonicalize()
        .run(&mut g, &mut trellis_passes::NoObserver)
        .expect("canonicalises");
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("pool");
    let inputs = vec![x.clone()];
    let mut ours = Vec::new();
    pool.install(|| {
        for i in 0..iters + 3 {
            let t = Instant::now();
            let out = trellis_interp::run(&g, &inputs).expect("runs");
            std::hint::black_box(out);
            if i >= 3 {
                ours.push(t.elapsed().as_secs_f64() * 1e3);
            }
        }
    });

    if std::env::var("TRELLIS_PROFILE").is_ok_and(|v| v == "1") {
        pool.install(|| profile(&g, &inputs));
    }
    let plan = tract_onnx::onnx()
        .model_for_path(model)
        .expect("tract loads")
        .into_optimized()
        .expect("tract optimises")
        .into_runnable()
        .expect("tract plans");
    let arr = tract_onnx::prelude::tract_ndarray::ArrayD::from_shape_vec(
        x.shape.clone(),
        x.as_f32().expect("f32").to_vec(),
    )
    .expect("shape");
    let tin = arr.into_tensor();
    let mut theirs = Vec::new();
    for i in 0..iters + 3 {
        let t = Instant::now();
        let out = plan.run(tvec!(tin.clone().into())).expect("tract runs");
        std::hint::black_box(out);
        if i >= 3 {
            theirs.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    println!(
        "{{\"trellis_ms\": {:.3}, \"tract_ms\": {:.3}, \"threads\": {threads}, \"iters\": {iters}}}",
        median(ours),
        median(theirs)
    );
}

/// Per-op-kind and slowest-node times of one run, printed to stderr when
/// `TRELLIS_PROFILE=1`.
pub fn profile(g: &trellis_ir::Graph, inputs: &[trellis_ir::Tensor]) {
    let (_, times) = trellis_interp::run_profiled(g, inputs).expect("runs");
    for line in trellis::profile::render(g, &times, 12) {
        eprintln!("{line}");
    }
}
