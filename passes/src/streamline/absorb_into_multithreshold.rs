//! `absorb-into-multithreshold`: the chain of per-channel operations in front of a
//! `MultiThreshold` — `Mul`, `Div`, `Add` and `Sub` by constants and `Relu`, each read only
//! by the next — folds into its thresholds, so the thresholds read the chain's source
//! directly. FINN's `AbsorbAddIntoMultiThreshold`, `AbsorbMulIntoMultiThreshold`,
//! `AbsorbSignBiasIntoMultiThreshold` and `RoundAndClipThresholds` in one exact step.
//!
//! The chain is a monotone function `f_c` per channel. Where the source holds integers
//! (a product of integers, a threshold's output: see `integer_range`), each new threshold
//! is the least integer `v` of the source's range with `f_c(v) ≥ T`, found by evaluating
//! `f_c` in f32 exactly as the chain's kernels do — so the thresholds are integers,
//! clipped to the range (one past its top when no integer reaches `T`), and the rewrite
//! gives the same count as the chain on every integer the source can hold. Elsewhere the
//! least f32 is searched, exact on every f32. A channel whose chain decreases (a negative
//! BatchNorm scale) has its product's output channel negated, weights and all, so that it
//! increases. A chain that is not monotone, or decreases in front of anything but a
//! product of constant weights, stays as it is (`check-streamlined` names it).

use super::{edit_error, integer_range, least_f32, least_int, node_error, only_reader, per_axis};
use crate::{Pass, PassError};
use trellis_ir::{BinaryOp, Graph, NodeId, Op, Tensor, UnaryOp, ValueId};

const PASS: &str = "absorb-into-multithreshold";

/// Folds per-channel operations into the thresholds after them.
pub struct AbsorbIntoMultithreshold;

/// One operation of the chain, per channel.
#[derive(Clone)]
enum Step {
    Mul(Vec<f32>),
    Div(Vec<f32>),
    Add(Vec<f32>),
    Sub(Vec<f32>),
    Relu,
}

impl Step {
    fn apply(&self, c: usize, v: f32) -> f32 {
        match self {
            Step::Mul(k) => v * k[c],
            Step::Div(k) => v / k[c],
            Step::Add(k) => v + k[c],
            Step::Sub(k) => v - k[c],
            Step::Relu => v.max(0.0),
        }
    }
}

impl Pass for AbsorbIntoMultithreshold {
    fn name(&self) -> &'static str {
        PASS
    }

    fn run(&self, g: &mut Graph) -> Result<bool, PassError> {
        let mut changed = false;
        for n in crate::order(g)? {
            if matches!(g.node(n).op, Op::MultiThreshold(_)) {
                changed |= absorb(g, n)?;
            }
        }
        Ok(changed)
    }
}

/// The chain in front of `v` (outermost last) and its source.
fn chain(g: &Graph, mut v: ValueId, axis: usize) -> (Vec<(NodeId, Step)>, ValueId) {
    let mut steps = Vec::new();
    let shape = g.value(v).ty.shape.clone();
    while let Some(p) = g.producer(v) {
        let node = g.node(p);
        if g.value(node.outputs[0]).ty.shape != shape {
            break;
        }
        let step = match &node.op {
            Op::Unary(UnaryOp::Relu) => Some((node.inputs[0], Step::Relu)),
            Op::Binary(b @ (BinaryOp::Mul | BinaryOp::Add | BinaryOp::Sub | BinaryOp::Div)) => {
                let (x, c, swapped) = match (g.const_of(node.inputs[0]), g.const_of(node.inputs[1]))
                {
                    (None, Some(c)) => (node.inputs[0], c, false),
                    (Some(c), None) => (node.inputs[1], c, true),
                    _ => break,
                };
                let Some(k) = per_axis(c, &shape, axis) else {
                    break;
                };
                match (b, swapped) {
                    (BinaryOp::Mul, _) => Some((x, Step::Mul(k))),
                    (BinaryOp::Add, _) => Some((x, Step::Add(k))),
                    (BinaryOp::Sub, false) => Some((x, Step::Sub(k))),
                    (BinaryOp::Div, false) => Some((x, Step::Div(k))),
                    _ => None,
                }
            }
            _ => None,
        };
        let Some((x, step)) = step else { break };
        if g.value(x).ty.shape != shape || only_reader(g, node.outputs[0]).is_none() {
            break;
        }
        steps.push((p, step));
        v = x;
    }
    (steps, v)
}

fn absorb(g: &mut Graph, n: NodeId) -> Result<bool, PassError> {
    let node = g.node(n).clone();
    let Op::MultiThreshold(mt) = node.op else {
        return Ok(false);
    };
    let axis = mt.channel_axis;
    let (steps, src) = chain(g, node.inputs[0], axis);
    let range = integer_range(g, src);
    let t = g
        .const_of(node.inputs[1])
        .ok_or_else(|| node_error(PASS, &node.name, "its thresholds are computed"))?
        .clone();
    let channels = g.value(src).ty.shape[axis];
    let (sets, nt) = (t.shape[0], t.shape[1]);
    let tv = t.as_f32().unwrap_or_default();
    // already integer thresholds on an integer source with nothing to absorb: done
    if steps.is_empty()
        && (range.is_none() || tv.iter().all(|x| x.fract() == 0.0 || x.is_infinite()))
    {
        return Ok(false);
    }
    let f = |c: usize, v: f32| steps.iter().rev().fold(v, |acc, (_, s)| s.apply(c, acc));
    let mut rows = Vec::with_capacity(channels * nt);
    let mut negate = Vec::new();
    for c in 0..channels {
        let row = &tv[(if sets == 1 { 0 } else { c }) * nt..][..nt];
        match range {
            Some((lo, hi)) => {
                let (flo, fhi) = (f(c, lo as f32), f(c, hi as f32));
                let down = flo > fhi;
                if down {
                    negate.push(c);
                }
                // the source's value is s·v with s = −1 for a decreasing channel
                let h = |v: i64| f(c, if down { -v as f32 } else { v as f32 });
                let (a, b) = if down { (-hi, -lo) } else { (lo, hi) };
                if !monotone_int(a, b, &h) {
                    return Ok(false);
                }
                rows.extend(row.iter().map(|&th| least_int(a, b, |v| h(v) >= th) as f32));
            }
            None => {
                // a float source: the chain must not decrease anywhere it is defined
                if steps
                    .iter()
                    .any(|(_, s)| matches!(s, Step::Mul(k) | Step::Div(k) if k[c] <= 0.0))
                {
                    return Ok(false);
                }
                rows.extend(
                    row.iter()
                        .map(|&th| least_f32(|v| f(c, v) >= th).unwrap_or(f32::INFINITY)),
                );
            }
        }
    }
    if !negate.is_empty() && !negate_channels(g, src, &negate)? {
        return Ok(false);
    }
    let tc = super::constant(
        g,
        &format!("{}.absorbed", g.value(node.inputs[1]).name),
        Tensor::from_f32(vec![channels, nt], rows),
    );
    g.set_inputs(n, vec![src, tc]);
    for (p, _) in steps {
        let name = g.node(p).name.clone();
        g.remove_node(p).map_err(|e| edit_error(PASS, &name, e))?;
    }
    Ok(true)
}

/// Whether `h` is non-decreasing on `a..=b`, checked at the ends and at 64 points between
/// (the chain is monotone by construction; this guards against a NaN or an overflow).
fn monotone_int(a: i64, b: i64, h: &impl Fn(i64) -> f32) -> bool {
    let mut prev = h(a);
    for i in 1..=64 {
        let v = a + (b - a) * i / 64;
        let y = h(v);
        if y.is_nan() || y < prev {
            return false;
        }
        prev = y;
    }
    true
}

/// Negates output channels `chans` of the product with constant weights that produces
/// `src` (its only reader being the chain). Returns false when `src` is not such a product.
fn negate_channels(g: &mut Graph, src: ValueId, chans: &[usize]) -> Result<bool, PassError> {
    let Some(p) = g.producer(src) else {
        return Ok(false);
    };
    if only_reader(g, src).is_none() {
        return Ok(false); // another reader needs the channel's sign as it is
    }
    let node = g.node(p).clone();
    let Some(w) = g
        .const_of(node.inputs.get(1).copied().unwrap_or(src))
        .cloned()
    else {
        return Ok(false);
    };
    let Some(wv) = w.as_f32() else {
        return Ok(false);
    };
    let mut nw = wv.to_vec();
    match node.op {
        Op::Conv(_) if node.inputs.len() == 2 => {
            let per = nw.len() / w.shape[0];
            for &c in chans {
                nw[c * per..(c + 1) * per]
                    .iter_mut()
                    .for_each(|x| *x = 0.0 - *x);
            }
        }
        Op::MatMul if w.shape.len() == 2 => {
            let n = w.shape[1];
            for row in nw.chunks_mut(n) {
                for &c in chans {
                    row[c] = 0.0 - row[c];
                }
            }
        }
        _ => return Ok(false),
    }
    let old = g.value(node.inputs[1]).quant.clone();
    let dtype = match old.as_ref().map(|q| q.dtype) {
        Some(trellis_ir::DType::Bipolar) => Some(trellis_ir::DType::Bipolar),
        Some(_) => {
            let lo = nw.iter().copied().fold(f32::INFINITY, f32::min) as f64;
            let hi = nw.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
            super::int_type(lo, hi)
        }
        None => None,
    };
    let name = format!("{}.sign_folded", g.value(node.inputs[1]).name);
    let c = super::constant(g, &name, Tensor::from_f32(w.shape.clone(), nw));
    g.value_mut(c).quant = dtype.map(super::integer);
    g.set_input(p, 1, c);
    Ok(true)
}
