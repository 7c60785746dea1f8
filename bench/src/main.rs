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
        .run(&mut g, &[], &mut |_, _| {})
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

/// Per-op-kind time of one run (time between successive observer calls is charged to the
/// node whose output arrives), printed to stderr when `TRELLIS_PROFILE=1`.
pub fn profile(g: &trellis_ir::Graph, inputs: &[trellis_ir::Tensor]) {
    use std::collections::BTreeMap;
    let mut by_value = BTreeMap::new();
    let mut last = Instant::now();
    trellis_interp::run_observed(g, inputs, &mut |v, _| {
        let now = Instant::now();
        by_value.insert(v, now - last);
        last = Instant::now();
    })
    .expect("runs");
    let mut by_kind: BTreeMap<&str, f64> = BTreeMap::new();
    for n in g.topo_order().expect("acyclic") {
        let node = g.node(n);
        if let Some(d) = by_value.get(&node.outputs[0]) {
            *by_kind.entry(node.op.kind()).or_default() += d.as_secs_f64() * 1e3;
        }
    }
    for (k, ms) in by_kind {
        eprintln!("  {k:<20} {ms:8.2} ms");
    }
    let mut nodes: Vec<_> = g
        .topo_order()
        .expect("acyclic")
        .into_iter()
        .filter_map(|n| by_value.get(&g.node(n).outputs[0]).map(|d| (*d, n)))
        .collect();
    nodes.sort_by_key(|e| std::cmp::Reverse(e.0));
    for (d, n) in nodes.into_iter().take(12) {
        let node = g.node(n);
        let c = trellis_ir::node_cost(g, n);
        let ms = d.as_secs_f64() * 1e3;
        eprintln!(
            "  {:>7.2} ms {:>6.1} GMAC/s  {} {} -> {}",
            ms,
            c.macs as f64 / ms / 1e6,
            node.name,
            node.op,
            g.value(node.outputs[0]).ty
        );
    }
}
