//! `trellis-bench MODEL INPUT.npy THREADS ITERS`: median FP32 latency of tract
//! (single-threaded, its default; THREADS is recorded, not used) on one model after 3
//! warm-up runs; prints one JSON line. `bench/run.sh` measures Trellis with `trellis bench`
//! and onnxruntime beside it, in alternating rounds, and prints the ratios.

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
        "{{\"tract_ms\": {:.3}, \"threads\": {threads}, \"iters\": {iters}}}",
        median(theirs)
    );
}
