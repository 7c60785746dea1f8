//! `--method auto`: per value, the observer whose range costs that value's readers least.
//!
//! Every observer answers a different question — min-max keeps every outlier, percentile,
//! entropy and MSE clip — and which answer is right depends on what reads the value: a
//! clipped ReLU6 input that a saturating layer reads loses nothing, clipped box logits
//! lose detections. [`choose`] therefore scores each candidate observer by what its range
//! does to the value's *readers*: on the selection samples
//! ([`Calibration::selection`], held out of the statistics), the value is rounded onto the
//! scheme's grid for that range (everything else stays float), each reader is computed
//! with the interpreter's kernel, and the error against the reader's FP32 output is summed
//! as noise-to-signal per reader output. A value no node reads (a graph output) is scored
//! on itself. The candidate with the least total wins; ties go to the earlier candidate
//! (the scheme's own observer comes first). Values are scored independently and in
//! parallel, each in a fixed order, so the choice is the same at every thread count.

use super::{Calibration, CalibrationError, Method, Range};
use std::collections::{BTreeMap, HashMap};
use trellis_ir::{DType, Graph, NodeId, Quant, Tensor, ValueId};

/// How [`choose`] scored one value: each candidate's noise-to-signal summed over the
/// value's readers, in candidate order, and the winner.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Scored {
    /// The chosen observer.
    pub method: Method,
    /// `(observer, total noise / signal)` per candidate.
    pub scores: Vec<(Method, f64)>,
}

/// How `--method auto` chose the observers.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct AutoReport {
    /// Samples the choice was scored on.
    pub selection_samples: usize,
    /// Held-out samples among them (0: too few samples to hold any out).
    pub held_out: usize,
    /// The configuration that won: `per-value` or the observer used for every value.
    pub winner: String,
    /// Each configuration's mean output SQNR (dB) in the scheme's numerics on the selection
    /// samples, in the order they competed.
    pub sqnr_db: Vec<(String, f64)>,
    /// For a detector with a card, each configuration's detection fidelity (dB: how close
    /// its decoded detections come to FP32's, `pipeline::eval::DetectionFidelity`), which
    /// then ranks them before the SQNR.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub detection_fidelity_db: Option<Vec<(String, f64)>>,
    /// How many values the winner gives each observer, by name.
    pub observers: BTreeMap<String, usize>,
}

/// Noise and signal energy.
#[derive(Clone, Copy, Default)]
struct Energy {
    noise: f64,
    signal: f64,
}

impl Energy {
    fn add(&mut self, reference: &[f32], got: &[f32]) {
        for (&r, &g) in reference.iter().zip(got) {
            let (r, g) = (r as f64, g as f64);
            self.noise += (r - g) * (r - g);
            self.signal += r * r;
        }
    }

    fn ratio(&self) -> f64 {
        if self.signal > 0.0 {
            self.noise / self.signal
        } else {
            self.noise
        }
    }
}

/// Chooses the observer of every value calibration observed in `g` (graph inputs and f32
/// node outputs) among `candidates` on `cal.selection`, with `quant` giving the annotation
/// the scheme's pass would give a value of a range (the value is fake-quantised with it,
/// as the Q/DQ simulation does); returns each value's scores and winner, by value name.
pub fn choose(
    g: &Graph,
    cal: &Calibration,
    candidates: &[Method],
    percentile: f64,
    quant: &(dyn Fn(ValueId, Range) -> Quant + Sync),
) -> Result<BTreeMap<String, Scored>, CalibrationError> {
    if cal.selection.is_empty() || candidates.is_empty() {
        return Ok(BTreeMap::new());
    }
    let runs = fp32_runs(g, cal)?;
    score_values(g, cal, &runs, candidates, percentile, quant)
}

/// Every value of every selection sample, as FP32 computes it.
fn fp32_runs(
    g: &Graph,
    cal: &Calibration,
) -> Result<Vec<HashMap<ValueId, Tensor>>, CalibrationError> {
    let mut runs = Vec::with_capacity(cal.selection.len());
    for (index, inputs) in cal.selection.iter().enumerate() {
        let mut env = HashMap::new();
        trellis_interp::run_observed(g, inputs, &mut |v, t| {
            env.insert(v, t.clone());
        })
        .map_err(|source| CalibrationError::Run { index, source })?;
        runs.push(env);
    }
    Ok(runs)
}

/// Scores `candidates` for every observed value one at a time (the others in float) and
/// returns each value's scores and winner, by value name.
fn score_values(
    g: &Graph,
    cal: &Calibration,
    runs: &[HashMap<ValueId, Tensor>],
    candidates: &[Method],
    percentile: f64,
    quant: &(dyn Fn(ValueId, Range) -> Quant + Sync),
) -> Result<BTreeMap<String, Scored>, CalibrationError> {
    use rayon::prelude::*;
    let order = g.topo_order().map_err(|n| CalibrationError::Sample {
        index: 0,
        message: format!("node {:?} lies on a cycle", g.node(n).name),
    })?;
    let mut values: Vec<ValueId> = g.inputs().to_vec();
    values.extend(order.iter().flat_map(|&n| g.node(n).outputs.clone()));
    let values: Vec<ValueId> = values
        .into_iter()
        .filter(|&v| g.value(v).ty.dtype == DType::F32 && cal.values.contains_key(&g.value(v).name))
        .collect();
    let scored: Vec<Option<(String, Scored)>> = values
        .par_iter()
        .map(|&v| {
            score(g, cal, runs, v, candidates, percentile, quant)
                .map(|s| s.map(|s| (g.value(v).name.clone(), s)))
        })
        .collect::<Result<_, _>>()?;
    Ok(scored.into_iter().flatten().collect())
}

/// One value's scores, or `None` when no candidate gives it a range.
fn score(
    g: &Graph,
    cal: &Calibration,
    runs: &[HashMap<ValueId, Tensor>],
    v: ValueId,
    candidates: &[Method],
    percentile: f64,
    quant: &(dyn Fn(ValueId, Range) -> Quant + Sync),
) -> Result<Option<Scored>, CalibrationError> {
    let name = &g.value(v).name;
    let mut readers: Vec<NodeId> = g.uses(v).iter().map(|&(n, _)| n).collect();
    readers.sort();
    readers.dedup();
    let mut scores: Vec<(Method, f64)> = Vec::new();
    let mut done: Vec<(Range, f64)> = Vec::new();
    for &m in candidates {
        let Some(r) = cal.compute_range(name, m, percentile) else {
            continue;
        };
        // candidates that agree on the range score alike
        if let Some(&(_, s)) = done.iter().find(|(d, _)| *d == r) {
            scores.push((m, s));
            continue;
        }
        let q = quant(v, r);
        let mut total = 0.0;
        for (index, env) in runs.iter().enumerate() {
            let Some(x) = env.get(&v) else { continue };
            let Some(xs) = x.as_f32() else { continue };
            let rounded = trellis_interp::quant::qdq::fake_quantize(x, &q);
            if readers.is_empty() {
                let mut e = Energy::default();
                e.add(xs, rounded.as_f32().unwrap());
                total += e.ratio();
            }
            for &n in &readers {
                let node = g.node(n);
                let inputs: Vec<&Tensor> = node
                    .inputs
                    .iter()
                    .map(|&i| {
                        if i == v {
                            Some(&rounded)
                        } else if let Some(c) = g.value(i).constant() {
                            Some(&**c)
                        } else {
                            env.get(&i)
                        }
                    })
                    .collect::<Option<_>>()
                    .ok_or_else(|| CalibrationError::Sample {
                        index,
                        message: format!("node {:?}: an input was not computed", node.name),
                    })?;
                let types: Vec<&trellis_ir::TensorType> =
                    node.outputs.iter().map(|&o| &g.value(o).ty).collect();
                let outs = trellis_interp::eval(&node.op, &inputs, &types).map_err(|e| {
                    CalibrationError::Sample {
                        index,
                        message: format!("node {:?}: {}", node.name, e.0),
                    }
                })?;
                for (o, t) in node.outputs.iter().zip(&outs) {
                    if let (Some(reference), Some(got)) =
                        (env.get(o).and_then(Tensor::as_f32), t.as_f32())
                    {
                        let mut e = Energy::default();
                        e.add(reference, got);
                        total += e.ratio();
                    }
                }
            }
        }
        done.push((r, total));
        scores.push((m, total));
    }
    let Some(&(first, _)) = scores.first() else {
        return Ok(None);
    };
    let method = scores
        .iter()
        .fold((first, f64::INFINITY), |best, &(m, s)| {
            if s < best.1 { (m, s) } else { best }
        })
        .0;
    Ok(Some(Scored { method, scores }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use trellis_ir::{Op, TensorType, UnaryOp};

    fn symmetric(_: ValueId, r: Range) -> Quant {
        Quant::i8(trellis_ir::QuantParams::PerTensor {
            scale: r.amax().max(1e-12) / 127.0,
            zero_point: 0,
        })
    }

    /// `x → relu → y` and `z → relu → w`. x's one large negative outlier is zeroed by its
    /// reader, so clipping it costs nothing while keeping it coarsens every small value; z's
    /// two positive outliers pass the ReLU, so clipping them is what costs.
    #[test]
    fn each_value_gets_the_observer_its_reader_prefers() {
        let mut g = Graph::new("t");
        let relu = |g: &mut Graph, input: &str, out: &str| {
            let x = g.add_input(input, TensorType::f32(vec![1, 4096]));
            let (_, y) = g
                .add_node(
                    format!("relu_{out}"),
                    Op::Unary(UnaryOp::Relu),
                    vec![x],
                    vec![out.into()],
                )
                .unwrap();
            g.add_output(y[0]);
        };
        relu(&mut g, "x", "y");
        relu(&mut g, "z", "w");
        let small: Vec<f32> = (0..4096)
            .map(|i| ((i % 200) as f32 - 100.0) / 100.0)
            .collect();
        let (mut x, mut z) = (small.clone(), small);
        x[7] = -500.0;
        z[7] = 100.0;
        z[99] = 100.0;
        let sample = vec![
            Tensor::from_f32(vec![1, 4096], x),
            Tensor::from_f32(vec![1, 4096], z),
        ];
        let collect = super::super::CalibrateOptions {
            histograms: true,
            fix_positions: false,
            batch: 1,
            hold_out: true,
        };
        let mut it = std::iter::once(Ok(sample));
        let cal = super::super::calibrate(&g, &mut it, &collect, &mut |_| {}).unwrap();
        assert_eq!(cal.held_out, 0, "one sample: the selection repeats it");
        let cands = [Method::MinMax, Method::Percentile, Method::Mse];
        let runs = fp32_runs(&g, &cal).unwrap();
        let got = score_values(&g, &cal, &runs, &cands, 99.9, &symmetric).unwrap();
        let score = |v: &str, m: Method| got[v].scores.iter().find(|s| s.0 == m).unwrap().1;
        // x: the 99.9th percentile clips the outlier; through the ReLU that is nearly free
        assert_eq!(got["x"].method, Method::Percentile, "{:?}", got["x"]);
        assert!(score("x", Method::Percentile) < score("x", Method::MinMax) / 100.0);
        // z: the percentile clips the outliers the ReLU passes on; min-max keeps them
        assert_ne!(got["z"].method, Method::Percentile, "{:?}", got["z"]);
        assert!(score("z", Method::Percentile) > 10.0 * score("z", Method::MinMax));
        // a graph output read by nothing is scored on itself
        assert_eq!(got["w"].scores.len(), 3, "{:?}", got["w"]);
    }
}
