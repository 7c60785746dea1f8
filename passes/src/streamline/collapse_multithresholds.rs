//! `collapse-multithresholds`: a `MultiThreshold` that reads only another one's integers
//! becomes one `MultiThreshold` on the first's input: the second counts how many of its
//! thresholds `bias₁ + scale₁·count₁(x)` reaches, and `count₁(x) ≥ j` exactly when `x`
//! reaches the first's `j`-th smallest threshold, so each composed threshold is one of the
//! first's (or ±∞ where the second's is always or never reached). A max pool between them
//! first moves behind the second (`t(max(v)) = max(t(v))` for a non-decreasing `t`; ONNX
//! pads a max pool with −∞, which no threshold reaches); so does a flatten of `[N, C, 1, 1]`
//! to `[N, C]` (every value keeps its channel). This is what a quantisation that
//! annotates both a convolution's output and the ReLU after it leaves — two rounding steps
//! where FINN's layer has one. Numerics: exact.

use super::{append, constant, edit_error, only_reader, rewrite_until_fixed};
use crate::{Pass, PassError};
use trellis_ir::{Graph, NodeId, Op, Tensor};

const PASS: &str = "collapse-multithresholds";

/// Composes consecutive multi-thresholds.
pub struct CollapseMultithresholds;

impl Pass for CollapseMultithresholds {
    fn name(&self) -> &'static str {
        PASS
    }

    fn run(&self, g: &mut Graph) -> Result<bool, PassError> {
        rewrite_until_fixed(g, |g, n| {
            Ok(swap_pool(g, n)? || swap_flatten(g, n)? || compose(g, n)?)
        })
    }
}

/// `MT(MaxPool(v))` → `MaxPool(MT(v))` when `v` is another threshold's output (so that
/// the two can then compose) and the threshold's output grows with its count.
fn swap_pool(g: &mut Graph, n: NodeId) -> Result<bool, PassError> {
    let node = g.node(n).clone();
    let Op::MultiThreshold(mt) = node.op else {
        return Ok(false);
    };
    let Some(pool) = g.producer(node.inputs[0]) else {
        return Ok(false);
    };
    let pnode = g.node(pool).clone();
    if !matches!(pnode.op, Op::MaxPool(_)) || mt.out_scale <= 0.0 || mt.channel_axis != 1 {
        return Ok(false);
    }
    let v = pnode.inputs[0];
    let from_threshold = g
        .producer(v)
        .is_some_and(|p| matches!(g.node(p).op, Op::MultiThreshold(_)));
    if !from_threshold || only_reader(g, v).is_none() || only_reader(g, pnode.outputs[0]).is_none()
    {
        return Ok(false);
    }
    let base = g.value(node.outputs[0]).name.clone();
    let quant = g.value(node.outputs[0]).quant.clone();
    let t = append(
        g,
        PASS,
        &format!("{base}.before_pool"),
        node.op.clone(),
        vec![v, node.inputs[1]],
    )?;
    g.value_mut(t).quant = quant.clone();
    let pooled = append(
        g,
        PASS,
        &format!("{base}.pooled"),
        pnode.op.clone(),
        vec![t],
    )?;
    g.value_mut(pooled).quant = quant;
    g.replace_uses(node.outputs[0], pooled);
    for k in [n, pool] {
        let name = g.node(k).name.clone();
        g.remove_node(k).map_err(|e| edit_error(PASS, &name, e))?;
    }
    Ok(true)
}

/// `MT(Flatten(v))` → `Flatten(MT(v))` when `v` is another threshold's `[N, C, 1, …]`
/// output and the flatten to `[N, C]` keeps every value's channel (a global pool's
/// quantised output, quantised again after its flatten), so that the two can then compose.
fn swap_flatten(g: &mut Graph, n: NodeId) -> Result<bool, PassError> {
    let node = g.node(n).clone();
    let Op::MultiThreshold(mt) = node.op else {
        return Ok(false);
    };
    let Some(r) = g.producer(node.inputs[0]) else {
        return Ok(false);
    };
    let rnode = g.node(r).clone();
    if !matches!(rnode.op, Op::Reshape { .. }) || mt.channel_axis != 1 {
        return Ok(false);
    }
    let v = rnode.inputs[0];
    let (from, to) = (&g.value(v).ty.shape, &g.value(node.inputs[0]).ty.shape);
    let keeps_channels =
        from.len() > 2 && to.len() == 2 && from[..2] == to[..] && from[2..].iter().all(|&d| d == 1);
    let from_threshold = g
        .producer(v)
        .is_some_and(|p| matches!(&g.node(p).op, Op::MultiThreshold(m) if m.channel_axis == 1));
    if !keeps_channels
        || !from_threshold
        || only_reader(g, v).is_none()
        || only_reader(g, rnode.outputs[0]).is_none()
    {
        return Ok(false);
    }
    let base = g.value(node.outputs[0]).name.clone();
    let quant = g.value(node.outputs[0]).quant.clone();
    let t = append(
        g,
        PASS,
        &format!("{base}.before_flatten"),
        node.op.clone(),
        vec![v, node.inputs[1]],
    )?;
    g.value_mut(t).quant = quant.clone();
    let flat = append(
        g,
        PASS,
        &format!("{base}.flattened"),
        rnode.op.clone(),
        vec![t],
    )?;
    g.value_mut(flat).quant = quant;
    g.replace_uses(node.outputs[0], flat);
    for k in [n, r] {
        let name = g.node(k).name.clone();
        g.remove_node(k).map_err(|e| edit_error(PASS, &name, e))?;
    }
    Ok(true)
}

/// `MT₂(MT₁(x))` → `MT(x)`.
fn compose(g: &mut Graph, n: NodeId) -> Result<bool, PassError> {
    let node = g.node(n).clone();
    let Op::MultiThreshold(second) = node.op else {
        return Ok(false);
    };
    let Some(p) = g.producer(node.inputs[0]) else {
        return Ok(false);
    };
    let first_node = g.node(p).clone();
    let Op::MultiThreshold(first) = first_node.op else {
        return Ok(false);
    };
    if first.channel_axis != second.channel_axis
        || first.out_scale <= 0.0
        || only_reader(g, node.inputs[0]).is_none()
    {
        return Ok(false);
    }
    let (Some(t1), Some(t2)) = (
        g.const_of(first_node.inputs[1]).cloned(),
        g.const_of(node.inputs[1]).cloned(),
    ) else {
        return Ok(false);
    };
    let (v1, v2) = (
        t1.as_f32().unwrap_or_default(),
        t2.as_f32().unwrap_or_default(),
    );
    let (n1, n2) = (t1.shape[1], t2.shape[1]);
    let channels = g.value(first_node.inputs[0]).ty.shape[first.channel_axis];
    let sets = if t1.shape[0] == 1 && t2.shape[0] == 1 {
        1
    } else {
        channels
    };
    let mut rows = Vec::with_capacity(sets * n2);
    for c in 0..sets {
        let mut r1 = v1[if t1.shape[0] == 1 { 0 } else { c } * n1..][..n1].to_vec();
        r1.sort_by(f32::total_cmp);
        let r2 = &v2[if t2.shape[0] == 1 { 0 } else { c } * n2..][..n2];
        for &th in r2 {
            // the least count of the first whose output reaches th
            let j = (0..=n1).find(|&j| first.out_bias + first.out_scale * j as f32 >= th);
            rows.push(match j {
                Some(0) => f32::NEG_INFINITY,
                Some(j) => r1[j - 1],
                None => f32::INFINITY,
            });
        }
    }
    let name = format!("{}.composed", g.value(node.inputs[1]).name);
    let tc = constant(g, &name, Tensor::from_f32(vec![sets, n2], rows));
    g.set_inputs(n, vec![first_node.inputs[0], tc]);
    g.remove_node(p)
        .map_err(|e| edit_error(PASS, &first_node.name, e))?;
    Ok(true)
}
