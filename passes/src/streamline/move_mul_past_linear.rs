//! `move-mul-past-linear`: a `Mul` by a constant moves behind the linear operation that
//! reads it, so that the operation reads the integers before the scale: a scalar past
//! `Conv` and `MatMul` (`(x·a)·W = (x·W)·a`; a convolution's bias becomes an `Add` after
//! it), past `Reshape` and `Transpose`; a scalar or per-channel positive factor past
//! `MaxPool` (`max(a·x) = a·max(x)` for `a > 0`); a scalar or per-channel factor of any
//! sign past `AveragePool` and `GlobalAveragePool` (a channel's mean of `a·x` is `a` times
//! its mean; padding adds zeros, which scale to zeros); and past the `Add` that joins two
//! values scaled by the same scalar (`a·x + a·y = a·(x + y)`, a residual branch meeting its
//! skip). A scale read by several nodes (the fork of a residual block) is first given to
//! each reader as its own copy, so that each moves on. Repeats until nothing moves, so a scale
//! travels past a pool and then a convolution. FINN's `MoveScalarMulPastMatMul`,
//! `MoveScalarMulPastConv`, `MoveMulPastMaxPool`, `MoveScalarLinearPastInvariants` and
//! `MoveLinearPastEltwiseAdd`.
//!
//! Numerics: exact past the pool, the reshapes and the fork; past a product it
//! re-associates float multiplications (the product of integers is then exact, the scale
//! rounds once), and past a join it rounds one product of the sum instead of two (exact
//! when the scale is a power of two).

use super::{
    along, append, constant, edit_error, only_reader, per_axis, rewrite_until_fixed,
    scale_then_bias,
};
use crate::{Pass, PassError};
use trellis_ir::{BinaryOp, Graph, NodeId, Op, Tensor, ValueId};

const PASS: &str = "move-mul-past-linear";

/// Moves constant multiplications behind linear operations.
pub struct MoveMulPastLinear;

impl Pass for MoveMulPastLinear {
    fn name(&self) -> &'static str {
        PASS
    }

    fn run(&self, g: &mut Graph) -> Result<bool, PassError> {
        rewrite_until_fixed(g, |g, n| {
            Ok(split_fork(g, n)? || past_join(g, n)? || try_move(g, n)?)
        })
    }
}

/// The scalar of a `Mul` by a constant that is one number (or the same number everywhere).
fn scalar_of(c: &Tensor) -> Option<f32> {
    let v = c.as_f32()?;
    let first = *v.first()?;
    v.iter()
        .all(|a| a.to_bits() == first.to_bits())
        .then_some(first)
}

/// A scalar `Mul` read by several nodes: every reader but the first gets its own copy.
fn split_fork(g: &mut Graph, n: NodeId) -> Result<bool, PassError> {
    let Some((x, c)) = mul_by_const(g, n) else {
        return Ok(false);
    };
    let node = g.node(n).clone();
    let y = node.outputs[0];
    let uses = g.uses(y).to_vec();
    if uses.len() < 2 || g.outputs().contains(&y) || scalar_of(&c).is_none() {
        return Ok(false);
    }
    if g.value(y).ty.shape != g.value(x).ty.shape {
        return Ok(false);
    }
    for (k, &(r, slot)) in uses.iter().enumerate().skip(1) {
        let cv = constant(g, &format!("{}.fork{k}", node.name), c.clone());
        let copy = append(
            g,
            PASS,
            &format!("{}.fork{k}", g.value(y).name),
            Op::Binary(BinaryOp::Mul),
            vec![x, cv],
        )?;
        g.set_input(r, slot, copy);
    }
    Ok(true)
}

/// `Add(Mul(x, a), Mul(y, a))` → `Mul(Add(x, y), a)` for one scalar `a`.
fn past_join(g: &mut Graph, n: NodeId) -> Result<bool, PassError> {
    let node = g.node(n).clone();
    if node.op != Op::Binary(BinaryOp::Add) || node.inputs.len() != 2 {
        return Ok(false);
    }
    let scaled: Vec<(ValueId, f32)> = node
        .inputs
        .iter()
        .filter_map(|&v| {
            let p = g.producer(v)?;
            let (x, c) = mul_by_const(g, p)?;
            (g.value(x).ty.shape == g.value(v).ty.shape).then_some((x, scalar_of(&c)?))
        })
        .collect();
    let [(x, a), (y, b)] = scaled[..] else {
        return Ok(false);
    };
    if a.to_bits() != b.to_bits() {
        return Ok(false);
    }
    let out = node.outputs[0];
    let base = g.value(out).name.clone();
    let sum = append(
        g,
        PASS,
        &format!("{base}.unscaled"),
        Op::Binary(BinaryOp::Add),
        vec![x, y],
    )?;
    let sc = constant(
        g,
        &format!("{}.moved_scale", node.name),
        Tensor::from_f32(vec![], vec![a]),
    );
    let scaled = append(
        g,
        PASS,
        &format!("{base}.scaled"),
        Op::Binary(BinaryOp::Mul),
        vec![sum, sc],
    )?;
    g.replace_uses(out, scaled);
    g.remove_node(n)
        .map_err(|e| edit_error(PASS, &node.name, e))?;
    for v in node.inputs {
        if let Some(p) = g.producer(v).filter(|_| g.use_count(v) == 0) {
            let name = g.node(p).name.clone();
            g.remove_node(p).map_err(|e| edit_error(PASS, &name, e))?;
        }
    }
    Ok(true)
}

/// The data input and the constant of a `Mul` by a constant.
pub(crate) fn mul_by_const(g: &Graph, n: NodeId) -> Option<(ValueId, Tensor)> {
    let node = g.node(n);
    if node.op != Op::Binary(BinaryOp::Mul) {
        return None;
    }
    let (a, b) = (node.inputs[0], node.inputs[1]);
    match (g.const_of(a), g.const_of(b)) {
        (None, Some(c)) => Some((a, (**c).clone())),
        (Some(c), None) => Some((b, (**c).clone())),
        _ => None,
    }
}

fn try_move(g: &mut Graph, n: NodeId) -> Result<bool, PassError> {
    let Some((x, c)) = mul_by_const(g, n) else {
        return Ok(false);
    };
    let node = g.node(n).clone();
    let y = node.outputs[0];
    // the product must keep x's shape (the constant only scales it)
    if g.value(y).ty.shape != g.value(x).ty.shape {
        return Ok(false);
    }
    let Some((r, slot)) = only_reader(g, y) else {
        return Ok(false);
    };
    let reader = g.node(r).clone();
    let scalar = c.numel() == 1
        || per_axis(&c, &g.value(x).ty.shape, 1.min(g.value(x).ty.rank() - 1))
            .is_some_and(|v| v.iter().all(|a| a.to_bits() == v[0].to_bits()));
    let c = if scalar && c.numel() > 1 {
        let first = c.as_f32().map_or(1.0, |v| v[0]);
        Tensor::from_f32(vec![], vec![first])
    } else {
        c
    };
    let shape = g.value(x).ty.shape.clone();
    let factor: Tensor = match &reader.op {
        Op::Conv(_) | Op::MatMul if slot == 0 && scalar => c.clone(),
        Op::Reshape { .. } | Op::Transpose { .. } if scalar => c.clone(),
        Op::AveragePool { .. } | Op::GlobalAveragePool if shape.len() == 4 => {
            match per_axis(&c, &shape, 1) {
                Some(_) if scalar => c.clone(),
                Some(v) => along(v, 4, 1),
                None => return Ok(false),
            }
        }
        Op::MaxPool(_) if shape.len() == 4 => match per_axis(&c, &shape, 1) {
            Some(v) if v.iter().all(|&a| a > 0.0) => {
                if scalar {
                    c.clone()
                } else {
                    along(v, 4, 1)
                }
            }
            _ => return Ok(false),
        },
        _ => return Ok(false),
    };
    // the reader reads x; its output gets the factor (and a convolution's bias after it)
    let bias = match reader.op {
        Op::Conv(_) => reader.inputs.get(2).copied(),
        _ => None,
    };
    if let Some(b) = bias {
        if g.const_of(b).is_none() {
            return Ok(false);
        }
        g.set_inputs(r, vec![x, reader.inputs[1]]);
    } else {
        g.set_input(r, slot, x);
    }
    let out = reader.outputs[0];
    let rank = g.value(out).ty.rank();
    let bias = bias.map(|b| {
        let bt = g
            .const_of(b)
            .expect("checked")
            .as_f32()
            .unwrap_or_default()
            .to_vec();
        along(bt, rank, 1)
    });
    let (scale_name, bias_name) = (
        format!("{}.moved_scale", node.name),
        format!("{}.bias", reader.name),
    );
    scale_then_bias(
        g,
        PASS,
        out,
        (&scale_name, factor),
        bias.map(|b| (bias_name.as_str(), b)),
    )?;
    g.remove_node(n)
        .map_err(|e| edit_error(PASS, &node.name, e))?;
    Ok(true)
}
