//! `absorb-transposes`: the layout transposes the lowering left between layers go away.
//! A transpose in front of a `MultiThreshold` moves behind it (the threshold counts per
//! element, so it only needs its channel axis renamed); two transposes in a row become
//! one, or none when they undo each other; a transpose to NCHW in front of a flatten read
//! by a `MatMul` with constant weights is absorbed by reordering the weights' rows to the
//! NHWC order (FINN's `AbsorbTransposeIntoMultiThreshold`, `AbsorbConsecutiveTransposes`
//! and the CNV-to-FC flatten); and a transpose that moves only axes of size one (a 1 × 1
//! map to NCHW) in front of a reshape is dropped, the reshape reading the same elements in
//! the same order (so a flatten between two hardware layers is one FINN removes); and an
//! `Add` of two values transposed alike (a residual join) adds them before the transpose
//! (FINN's `MoveTransposePastJoinAdd`). Runs until nothing changes. Numerics: exact.

use super::{append, constant, edit_error, only_reader, rewrite_until_fixed};
use crate::{Pass, PassError};
use trellis_ir::{BinaryOp, Graph, NodeId, Op, Tensor};

const PASS: &str = "absorb-transposes";

/// Removes the transposes between NHWC layers.
pub struct AbsorbTransposes;

impl Pass for AbsorbTransposes {
    fn name(&self) -> &'static str {
        PASS
    }

    fn run(&self, g: &mut Graph) -> Result<bool, PassError> {
        rewrite_until_fixed(g, |g, n| {
            Ok(past_threshold(g, n)?
                || consecutive(g, n)?
                || into_flatten(g, n)?
                || before_reshape(g, n)?
                || past_join(g, n)?)
        })
    }
}

fn perm_of(g: &Graph, n: NodeId) -> Option<Vec<usize>> {
    match &g.node(n).op {
        Op::Transpose { perm } => Some(perm.clone()),
        _ => None,
    }
}

/// `MT(T(x))` → `T(MT'(x))`, the channel axis carried back through the permutation.
fn past_threshold(g: &mut Graph, n: NodeId) -> Result<bool, PassError> {
    let Some(perm) = perm_of(g, n) else {
        return Ok(false);
    };
    let node = g.node(n).clone();
    let Some((r, 0)) = only_reader(g, node.outputs[0]) else {
        return Ok(false);
    };
    let Op::MultiThreshold(mut mt) = g.node(r).op.clone() else {
        return Ok(false);
    };
    let rnode = g.node(r).clone();
    mt.channel_axis = perm[mt.channel_axis];
    let base = g.value(rnode.outputs[0]).name.clone();
    let quant = g.value(rnode.outputs[0]).quant.clone();
    let t = append(
        g,
        PASS,
        &format!("{base}.before_transpose"),
        Op::MultiThreshold(mt),
        vec![node.inputs[0], rnode.inputs[1]],
    )?;
    g.value_mut(t).quant = quant.clone();
    let y = append(
        g,
        PASS,
        &format!("{base}.transposed"),
        Op::Transpose { perm },
        vec![t],
    )?;
    g.value_mut(y).quant = quant;
    g.replace_uses(rnode.outputs[0], y);
    for k in [r, n] {
        let name = g.node(k).name.clone();
        g.remove_node(k).map_err(|e| edit_error(PASS, &name, e))?;
    }
    Ok(true)
}

/// `T₂(T₁(x))` → `x` when they cancel, else one transpose.
fn consecutive(g: &mut Graph, n: NodeId) -> Result<bool, PassError> {
    let Some(p2) = perm_of(g, n) else {
        return Ok(false);
    };
    let node = g.node(n).clone();
    let Some(first) = g.producer(node.inputs[0]) else {
        return Ok(false);
    };
    let Some(p1) = perm_of(g, first) else {
        return Ok(false);
    };
    let x = g.node(first).inputs[0];
    // out[i] = mid[p2[i]] = x[p1[p2[i]]]
    let composed: Vec<usize> = p2.iter().map(|&i| p1[i]).collect();
    let y = if composed.iter().enumerate().all(|(i, &p)| i == p) {
        x
    } else {
        let quant = g.value(node.outputs[0]).quant.clone();
        let base = g.value(node.outputs[0]).name.clone();
        let t = append(
            g,
            PASS,
            &format!("{base}.composed"),
            Op::Transpose { perm: composed },
            vec![x],
        )?;
        g.value_mut(t).quant = quant;
        t
    };
    g.replace_uses(node.outputs[0], y);
    g.remove_node(n)
        .map_err(|e| edit_error(PASS, &node.name, e))?;
    if g.use_count(g.node(first).outputs[0]) == 0 {
        let name = g.node(first).name.clone();
        g.remove_node(first)
            .map_err(|e| edit_error(PASS, &name, e))?;
    }
    Ok(true)
}

/// `Reshape(T(x))` → `Reshape(x)` when `T` moves only axes of size one.
fn before_reshape(g: &mut Graph, n: NodeId) -> Result<bool, PassError> {
    let Some(perm) = perm_of(g, n) else {
        return Ok(false);
    };
    let node = g.node(n).clone();
    let shape = &g.value(node.inputs[0]).ty.shape;
    let moved: Vec<usize> = perm.iter().copied().filter(|&a| shape[a] > 1).collect();
    if !moved.windows(2).all(|w| w[0] < w[1]) {
        return Ok(false);
    }
    let Some((r, 0)) = only_reader(g, node.outputs[0]) else {
        return Ok(false);
    };
    if !matches!(g.node(r).op, Op::Reshape { .. }) {
        return Ok(false);
    }
    g.set_input(r, 0, node.inputs[0]);
    g.remove_node(n)
        .map_err(|e| edit_error(PASS, &node.name, e))?;
    Ok(true)
}

/// `MatMul(Flatten(T_nchw(x)), W)` → `MatMul(Flatten(x), W')`, `W'` the rows of `W` in
/// NHWC order.
fn into_flatten(g: &mut Graph, n: NodeId) -> Result<bool, PassError> {
    if perm_of(g, n).as_deref() != Some(&[0, 3, 1, 2]) {
        return Ok(false);
    }
    let node = g.node(n).clone();
    let Some((r, 0)) = only_reader(g, node.outputs[0]) else {
        return Ok(false);
    };
    let rnode = g.node(r).clone();
    let Op::Reshape { shape } = &rnode.op else {
        return Ok(false);
    };
    let nchw = g.value(node.outputs[0]).ty.shape.clone();
    let (batch, c, h, w) = (nchw[0], nchw[1], nchw[2], nchw[3]);
    if shape != &vec![batch, c * h * w] {
        return Ok(false);
    }
    let Some((mm, 0)) = only_reader(g, rnode.outputs[0]) else {
        return Ok(false);
    };
    if g.node(mm).op != Op::MatMul {
        return Ok(false);
    }
    let mnode = g.node(mm).clone();
    let Some(wt) = g.const_of(mnode.inputs[1]).cloned() else {
        return Ok(false);
    };
    if wt.shape.len() != 2 || wt.shape[0] != c * h * w {
        return Ok(false);
    }
    let cols = wt.shape[1];
    let wv = wt.as_f32().unwrap_or_default();
    let mut w2 = vec![0f32; wv.len()];
    for ci in 0..c {
        for y in 0..h {
            for x in 0..w {
                let from = (ci * h + y) * w + x;
                let to = (y * w + x) * c + ci;
                w2[to * cols..(to + 1) * cols].copy_from_slice(&wv[from * cols..(from + 1) * cols]);
            }
        }
    }
    let quant = g.value(mnode.inputs[1]).quant.clone();
    let name = format!("{}.nhwc_rows", g.value(mnode.inputs[1]).name);
    let wc = constant(g, &name, Tensor::from_f32(wt.shape.clone(), w2));
    g.value_mut(wc).quant = quant;
    g.set_input(mm, 1, wc);
    g.set_input(r, 0, node.inputs[0]);
    g.remove_node(n)
        .map_err(|e| edit_error(PASS, &node.name, e))?;
    Ok(true)
}

/// `Add(T(x), T(y))` → `T(Add(x, y))` for one permutation `T`.
fn past_join(g: &mut Graph, n: NodeId) -> Result<bool, PassError> {
    let node = g.node(n).clone();
    if node.op != Op::Binary(BinaryOp::Add) || node.inputs.len() != 2 {
        return Ok(false);
    }
    let Some(ts) = node
        .inputs
        .iter()
        .map(|&v| g.producer(v).filter(|&p| perm_of(g, p).is_some()))
        .collect::<Option<Vec<NodeId>>>()
    else {
        return Ok(false);
    };
    let perm = perm_of(g, ts[0]).expect("a transpose");
    let (x, y) = (g.node(ts[0]).inputs[0], g.node(ts[1]).inputs[0]);
    if perm_of(g, ts[1]).as_ref() != Some(&perm) || g.value(x).ty.shape != g.value(y).ty.shape {
        return Ok(false);
    }
    let out = node.outputs[0];
    let base = g.value(out).name.clone();
    let quant = g.value(out).quant.clone();
    let sum = append(
        g,
        PASS,
        &format!("{base}.before_transpose"),
        Op::Binary(BinaryOp::Add),
        vec![x, y],
    )?;
    g.value_mut(sum).quant = quant.clone();
    let t = append(
        g,
        PASS,
        &format!("{base}.transposed"),
        Op::Transpose { perm },
        vec![sum],
    )?;
    g.value_mut(t).quant = quant;
    g.replace_uses(out, t);
    g.remove_node(n)
        .map_err(|e| edit_error(PASS, &node.name, e))?;
    for p in ts {
        if g.contains_node(p) && g.use_count(g.node(p).outputs[0]) == 0 {
            let name = g.node(p).name.clone();
            g.remove_node(p).map_err(|e| edit_error(PASS, &name, e))?;
        }
    }
    Ok(true)
}
