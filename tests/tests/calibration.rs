//! The range observers against values computed by an independent implementation of the
//! published algorithms (tests/python/observers_reference.py: NVIDIA's histogram
//! calibrator with scipy's KL divergence, and Vitis AI's diffs search, in NumPy).

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::process::Command;
use trellis_ir::{Rounding, Tensor};
use trellis_passes::calibrate::observers::{
    DIFFS_BELOW, Histogram, diffs_batch, diffs_fix_pos, diffs_part, entropy_amax, mse_amax,
    percentile_amax,
};
use trellis_tests::{python, repo_root};

/// Batches of a named distribution (seeded).
fn batches(kind: &str, seed: u64) -> Vec<Vec<f32>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut normal = move || {
        // Box–Muller.
        let u: f64 = rng.random_range(f64::EPSILON..1.0);
        let v: f64 = rng.random_range(0.0..1.0);
        ((-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()) as f32
    };
    let sizes = [4000, 3000, 5000];
    sizes
        .iter()
        .enumerate()
        .map(|(b, &n)| {
            (0..n)
                .map(|i| match kind {
                    // Gaussian with sparse large outliers; the second batch reaches further,
                    // so the histogram grows.
                    "outliers" => {
                        let x = normal();
                        if i % 97 == 0 {
                            x * (8.0 + 6.0 * b as f32)
                        } else {
                            x
                        }
                    }
                    // A ReLU output: a spike at 0 and a long log-normal tail.
                    "relu" => {
                        let x = normal();
                        if x < 0.0 {
                            0.0
                        } else {
                            (0.7 * normal()).exp() * x
                        }
                    }
                    // Uniform in [-3, 2) (asymmetric).
                    _ => {
                        let u = (normal() * 1e3).fract().abs();
                        -3.0 + 5.0 * u
                    }
                })
                .collect()
        })
        .collect()
}

fn reference(batches: &[Vec<f32>], tag: &str) -> serde_json::Value {
    let dir = std::env::temp_dir().join(format!("trellis-observers-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut paths = Vec::new();
    for (k, b) in batches.iter().enumerate() {
        let p = dir.join(format!("b{k}.npy"));
        let t = Tensor::from_f32(vec![b.len()], b.clone());
        std::fs::write(&p, trellis::npy::write(&t).unwrap()).unwrap();
        paths.push(p);
    }
    let out = Command::new(python())
        .arg(repo_root().join("tests/python/observers_reference.py"))
        .args(&paths)
        .output()
        .unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    assert!(
        out.status.success(),
        "reference failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

fn close(got: f64, want: f64, what: &str) {
    assert!(
        (got - want).abs() <= 1e-9 * want.abs().max(1e-12),
        "{what}: trellis {got} vs reference {want}"
    );
}

#[test]
fn observers_match_the_published_algorithms() {
    for (seed, kind) in ["outliers", "relu", "uniform"].iter().enumerate() {
        let bs = batches(kind, seed as u64 + 1);
        let want = reference(&bs, kind);
        let mut h = Histogram::default();
        for b in &bs {
            h.add(b);
        }
        assert_eq!(
            h.counts.len() as u64,
            want["bins"].as_u64().unwrap(),
            "{kind}: bins"
        );
        close(
            entropy_amax(&h),
            want["entropy"].as_f64().unwrap(),
            &format!("{kind}: entropy"),
        );
        close(
            percentile_amax(&h, 99.9),
            want["percentile_99_9"].as_f64().unwrap(),
            &format!("{kind}: percentile 99.9"),
        );
        close(
            percentile_amax(&h, 99.99),
            want["percentile_99_99"].as_f64().unwrap(),
            &format!("{kind}: percentile 99.99"),
        );
        close(
            mse_amax(&h),
            want["mse"].as_f64().unwrap(),
            &format!("{kind}: mse"),
        );
        for (k, b) in bs.iter().enumerate() {
            assert_eq!(
                diffs_fix_pos(b, 5, Rounding::HalfUp) as i64,
                want["diffs"][k].as_i64().unwrap(),
                "{kind}: diffs batch {k}"
            );
            assert_eq!(
                diffs_fix_pos(b, 1, Rounding::HalfUp) as i64,
                want["diffs_scope1"][k].as_i64().unwrap(),
                "{kind}: diffs scope 1, batch {k}"
            );
        }
        // the samples as one batch: the position searched over all of them at once
        for (scope, key) in [(5, "diffs_together"), (1, "diffs_together_scope1")] {
            let parts: Vec<_> = bs
                .iter()
                .map(|b| diffs_part(b, scope, Rounding::HalfUp, DIFFS_BELOW))
                .collect();
            assert_eq!(
                diffs_batch(&parts, scope) as i64,
                want[key].as_i64().unwrap(),
                "{kind}: {key}"
            );
        }
        // a sample whose range is far below the batch's: its error at the batch's coarse
        // positions is Σx², outside the window it keeps
        let mut with_tiny = bs.clone();
        with_tiny.push(bs[0].iter().map(|v| v * 1e-4).collect());
        let want_tiny = reference(&with_tiny, &format!("{kind}_tiny"));
        let parts: Vec<_> = with_tiny
            .iter()
            .map(|b| diffs_part(b, 5, Rounding::HalfUp, DIFFS_BELOW))
            .collect();
        assert!(
            parts[3].lo > parts[0].lo + 5 + DIFFS_BELOW,
            "the tiny sample's window lies above the batch's positions"
        );
        assert_eq!(
            diffs_batch(&parts, 5) as i64,
            want_tiny["diffs_together"].as_i64().unwrap(),
            "{kind}: with a tiny sample"
        );
        // The outlier set must actually exercise the growing histogram.
        if *kind == "outliers" {
            assert!(h.counts.len() > 2048, "{}", h.counts.len());
        }
    }
}
