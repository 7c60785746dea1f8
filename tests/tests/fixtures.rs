//! Every committed model fixture, run by the reference interpreter, against two independent
//! implementations: onnxruntime's outputs (saved by models/generate.py) and tract-onnx run
//! in-process. Tolerance: max |diff| ≤ 1e-4 × the output's largest magnitude.
//! Also: results are the same bits whatever the thread count and whatever instruction-set
//! level the kernels run at (every level this CPU offers).

use tract_onnx::prelude::{Framework, InferenceModelExt, IntoRunnable, IntoTensor, tvec};
use trellis_frontend::ImportOptions;
use trellis_interp::isa;
use trellis_ir::Tensor;
use trellis_tests::{max_abs_diff, read_npy, repo_root, same_bits};

const FIXTURES: [(&str, usize); 4] = [
    ("mobilenet_v2_050", 1),
    ("mobilenet_v3_small", 1),
    ("tiny_resnet", 1),
    ("retinanet_core", 2),
];

fn run_trellis(name: &str, threads: usize) -> Vec<Tensor> {
    let path = repo_root().join(format!("models/fixtures/{name}.onnx"));
    let mut g = trellis_frontend::load_file(&path, &ImportOptions::default()).expect("imports");
    trellis_passes::canonicalize()
        .run(&mut g, &mut trellis_passes::NoObserver)
        .expect("canonicalises");
    let x = read_npy(&repo_root().join(format!("models/fixtures/{name}.input.npy")));
    let pool = rayon_pool(threads);
    pool.install(|| trellis_interp::run(&g, &[x]))
        .expect("runs")
}

fn rayon_pool(threads: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
}

fn run_tract(name: &str) -> Vec<Tensor> {
    let path = repo_root().join(format!("models/fixtures/{name}.onnx"));
    let model = tract_onnx::onnx()
        .model_for_path(&path)
        .expect("tract loads")
        .into_optimized()
        .expect("tract optimises")
        .into_runnable()
        .expect("tract plans");
    let x = read_npy(&repo_root().join(format!("models/fixtures/{name}.input.npy")));
    let input = tract_onnx::prelude::tract_ndarray::ArrayD::from_shape_vec(
        x.shape.clone(),
        x.as_f32().unwrap().to_vec(),
    )
    .unwrap();
    let outs = model
        .run(tvec!(input.into_tensor().into()))
        .expect("tract runs");
    outs.iter()
        .map(|o| {
            let v = o.to_plain_array_view::<f32>().expect("f32 output");
            Tensor::from_f32(v.shape().to_vec(), v.iter().copied().collect())
        })
        .collect()
}

fn check(name: &str, k: usize, got: &Tensor, want: &Tensor, peer: &str) {
    assert_eq!(got.shape, want.shape, "{name} output {k} shape vs {peer}");
    let (diff, mag) = max_abs_diff(got, want);
    println!(
        "{name} output {k}: max |trellis − {peer}| = {diff:.3e} (magnitude {mag:.3e}, ratio {:.2e})",
        diff / mag
    );
    assert!(
        mag > 0.0,
        "{name}: {peer}'s output is all zeros; the fixture proves nothing"
    );
    assert!(
        diff <= 1e-4 * mag,
        "{name} output {k}: trellis differs from {peer} by {diff} (magnitude {mag})"
    );
}

#[test]
fn fixtures_match_onnxruntime() {
    for (name, n_out) in FIXTURES {
        let outs = run_trellis(name, 2);
        assert_eq!(outs.len(), n_out);
        for (k, got) in outs.iter().enumerate() {
            let want =
                read_npy(&repo_root().join(format!("models/fixtures/{name}.output_{k}.npy")));
            check(name, k, got, &want, "onnxruntime");
        }
    }
}

#[test]
fn fixtures_match_tract() {
    for (name, _) in FIXTURES {
        let ours = run_trellis(name, 2);
        let theirs = run_tract(name);
        assert_eq!(ours.len(), theirs.len());
        for (k, (got, want)) in ours.iter().zip(&theirs).enumerate() {
            check(name, k, got, want, "tract");
        }
    }
}

/// The same bits at 1, 2 and 3 threads and at every instruction-set level this CPU runs
/// (`TRELLIS_ISA`'s levels; an AVX-512 machine checks all three), for every fixture.
#[test]
fn results_do_not_depend_on_threads_or_instruction_set() {
    let levels = isa::available();
    println!(
        "instruction-set levels on this CPU: {}",
        levels
            .iter()
            .map(|l| l.name())
            .collect::<Vec<_>>()
            .join(", ")
    );
    for (name, _) in FIXTURES {
        let best = isa::with_cap(isa::detected(), || run_trellis(name, 2));
        let mut runs = vec![];
        for &level in &levels {
            for threads in [1, 2, 3] {
                runs.push((
                    level,
                    threads,
                    isa::with_cap(level, || run_trellis(name, threads)),
                ));
            }
        }
        for (level, threads, outs) in runs {
            assert_eq!(outs.len(), best.len());
            for (k, (a, b)) in outs.iter().zip(&best).enumerate() {
                assert!(
                    same_bits(a, b),
                    "{name} output {k}: {level} at {threads} threads differs from {} at 2",
                    isa::detected()
                );
            }
        }
    }
}

/// Calibration relies on `run_observed`: it must report every graph input and node output
/// exactly once, and the graph outputs it reports must be the values `run` returns.
#[test]
fn observer_sees_every_value_once() {
    let path = repo_root().join("models/fixtures/tiny_resnet.onnx");
    let mut g = trellis_frontend::load_file(&path, &ImportOptions::default()).unwrap();
    trellis_passes::canonicalize()
        .run(&mut g, &mut trellis_passes::NoObserver)
        .unwrap();
    let x = read_npy(&repo_root().join("models/fixtures/tiny_resnet.input.npy"));
    let mut seen = std::collections::BTreeMap::new();
    let outs = trellis_interp::run_observed(&g, std::slice::from_ref(&x), &mut |v, t| {
        assert!(
            seen.insert(v, t.clone()).is_none(),
            "value {v:?} reported twice"
        );
    })
    .unwrap();
    let mut expected: std::collections::BTreeSet<_> = g.inputs().iter().copied().collect();
    for n in g.topo_order().unwrap() {
        expected.extend(g.node(n).outputs.iter().copied());
    }
    assert_eq!(
        seen.keys()
            .copied()
            .collect::<std::collections::BTreeSet<_>>(),
        expected
    );
    for (o, t) in g.outputs().iter().zip(&outs) {
        assert_eq!(&seen[o], t, "observed output differs from the returned one");
    }
    assert_eq!(seen[&g.inputs()[0]], x);
    // Observed intermediates are the values before any later in-place reuse: the first
    // convolution's output has negative entries (its ReLU has not overwritten them).
    let first_conv = g.topo_order().unwrap()[0];
    let v = g.node(first_conv).outputs[0];
    assert!(
        seen[&v].as_f32().unwrap().iter().any(|&e| e < 0.0),
        "pre-activation values are reported"
    );
}
