//! `fold-quant-weights`: a QONNX quantiser of a constant weight (`Quant`, `BipolarQuant`)
//! becomes the integers it selects, an initialiser annotated with their type, and its
//! scale moves behind the product that reads it: `conv(x, q·s) = conv(x, q)·s` for a
//! scale per output channel, `x·(q·s) = (x·q)·s` for one per column. A `Gemm` reading it
//! becomes a `MatMul` (its weight transposed when `transB`), and a bias of the product an
//! `Add` after the scale. A scale of one needs no `Mul`. A `Transpose` of a quantised
//! constant (PyTorch's export of a linear layer) folds into the constant first, with the
//! quantiser's scale and zero point transposed alike (FINN's `FoldTransposeIntoQuantInit`).
//!
//! Refused, by node: a zero point other than 0 (FINN's weights are symmetric), a scale
//! that varies along the input axis, a reader other than Conv, MatMul or a Gemm with
//! `alpha = 1` and no `transA`. Numerics: the weights are exactly the quantiser's integers;
//! moving the scale behind the sum re-associates float products (the sum of integers is
//! exact).

use super::{along, constant, edit_error, integer, node_error, per_axis, scale_then_bias};
use crate::{Pass, PassError};
use trellis_interp::movement::transpose;
use trellis_interp::qonnx::round;
use trellis_ir::{DType, Graph, NodeId, Op, Tensor};

const PASS: &str = "fold-quant-weights";

/// Folds weight quantisers into integer weights and a scale.
pub struct FoldQuantWeights;

impl Pass for FoldQuantWeights {
    fn name(&self) -> &'static str {
        PASS
    }

    fn run(&self, g: &mut Graph) -> Result<bool, PassError> {
        let mut changed = fold_transposes(g)?;
        for n in crate::order(g)? {
            let node = g.node(n).clone();
            if !matches!(node.op, Op::Quant(_) | Op::BipolarQuant) || !constant_inputs(g, n) {
                continue;
            }
            let (ints, dtype, scale) = integers(g, n)?;
            let q = node.outputs[0];
            if scale.as_f32().is_some_and(|s| s.iter().all(|&v| v == 1.0)) {
                let c = constant(g, &format!("{}.int", g.value(q).name), ints);
                g.value_mut(c).quant = Some(integer(dtype));
                g.replace_uses(q, c);
            } else {
                for (r, slot) in g.uses(q) {
                    rescale_reader(g, &node.name, r, slot, &ints, dtype, &scale)?;
                }
                if g.outputs().contains(&q) {
                    return Err(node_error(
                        PASS,
                        &node.name,
                        "a quantised weight is a graph output; streamlining has no product to move its scale behind",
                    ));
                }
            }
            g.remove_node(n)
                .map_err(|e| edit_error(PASS, &node.name, e))?;
            changed = true;
        }
        Ok(changed)
    }
}

/// Whether every input of `n` is a constant.
fn constant_inputs(g: &Graph, n: NodeId) -> bool {
    g.node(n).inputs.iter().all(|&i| g.const_of(i).is_some())
}

/// Folds each `Transpose` whose input is the only use of a constant quantiser's output
/// into that quantiser: a new quantiser of the transposed constant, its scale and zero
/// point transposed too when they have the weight's rank (a scalar stays).
fn fold_transposes(g: &mut Graph) -> Result<bool, PassError> {
    let mut changed = false;
    for t in crate::order(g)? {
        let node = g.node(t).clone();
        let Op::Transpose { perm } = &node.op else {
            continue;
        };
        let Some(q) = g.producer(node.inputs[0]) else {
            continue;
        };
        let quant = g.node(q).clone();
        if !matches!(quant.op, Op::Quant(_) | Op::BipolarQuant)
            || !constant_inputs(g, q)
            || g.uses(quant.outputs[0]).len() != 1
            || g.outputs().contains(&quant.outputs[0])
        {
            continue;
        }
        let rank = perm.len();
        let mut inputs = Vec::with_capacity(quant.inputs.len());
        for (i, &v) in quant.inputs.iter().enumerate() {
            let c = g.const_of(v).expect("constant").clone();
            let moved = if i == 0 || (c.shape.len() == rank && i < 3) {
                transpose(&c, perm)
            } else if c.numel() == 1 || i >= 3 {
                inputs.push(v);
                continue;
            } else {
                return Err(node_error(
                    PASS,
                    &quant.name,
                    format!(
                        "its parameter input {i} (shape {:?}) neither is a scalar nor has the weight's rank, so the Transpose after it cannot fold into it",
                        c.shape
                    ),
                ));
            };
            let name = format!("{}.transposed", g.value(v).name);
            inputs.push(constant(g, &name, moved));
        }
        let out = super::append(
            g,
            PASS,
            &format!("{}.transposed", g.value(quant.outputs[0]).name),
            quant.op.clone(),
            inputs,
        )?;
        g.replace_uses(node.outputs[0], out);
        g.remove_node(t)
            .map_err(|e| edit_error(PASS, &node.name, e))?;
        g.remove_node(q)
            .map_err(|e| edit_error(PASS, &quant.name, e))?;
        changed = true;
    }
    Ok(changed)
}

/// The integers a constant quantiser selects (qonnx's steps without the final rescale),
/// their type, and the scale.
fn integers(g: &Graph, n: NodeId) -> Result<(Tensor, DType, Tensor), PassError> {
    let node = g.node(n);
    let c = |i: usize| g.const_of(node.inputs[i]).expect("constant").clone();
    let x = c(0);
    let xs = x
        .as_f32()
        .ok_or_else(|| node_error(PASS, &node.name, "the weight is not f32"))?;
    let scale = c(1);
    let spread = |t: &Tensor| -> Vec<f32> {
        trellis_interp::movement::broadcast_to(t, &x.shape)
            .as_f32()
            .map(|v| v.to_vec())
            .unwrap_or_default()
    };
    let s = spread(&scale);
    let (vals, dtype) = match &node.op {
        Op::Quant(q) => {
            let z = spread(&c(2));
            if z.iter().any(|&v| v != 0.0) {
                return Err(node_error(
                    PASS,
                    &node.name,
                    "the weight quantiser has a non-zero zero point; FINN's weights are symmetric",
                ));
            }
            let bits = c(3).to_f64_vec()[0] as u32;
            let (lo, hi) = q.range(bits);
            let bipolar = bits == 1 && q.signed;
            let v = xs
                .iter()
                .zip(&s)
                .map(|(&v, &s)| {
                    let y = v / s;
                    if bipolar {
                        if y >= 0.0 { 1.0 } else { -1.0 }
                    } else {
                        // + 0: a weight rounded to zero is +0, not −0
                        round(q.rounding, y.clamp(lo as f32, hi as f32)) + 0.0
                    }
                })
                .collect();
            let dtype = if bipolar {
                DType::Bipolar
            } else {
                DType::int(bits as u8, q.signed).expect("1 to 32 bits")
            };
            (v, dtype)
        }
        _ => (
            xs.iter()
                .map(|&v| if v >= 0.0 { 1.0 } else { -1.0 })
                .collect(),
            DType::Bipolar,
        ),
    };
    Ok((
        Tensor::from_f32(x.shape.clone(), vals),
        dtype,
        (*scale).clone(),
    ))
}

/// Makes product `r` read the integer weights at `slot` and puts the scale behind it.
fn rescale_reader(
    g: &mut Graph,
    quant: &str,
    r: NodeId,
    slot: usize,
    ints: &Tensor,
    dtype: DType,
    scale: &Tensor,
) -> Result<(), PassError> {
    let node = g.node(r).clone();
    let refuse = |why: &str| {
        node_error(
            PASS,
            quant,
            format!(
                "the quantised weight feeds {:?} ({}) {why}; streamlining moves a weight scale behind Conv, MatMul and Gemm (alpha 1, no transA) weights only",
                node.name,
                node.op.kind()
            ),
        )
    };
    if slot != 1 {
        return Err(refuse("as its data input"));
    }
    let out = node.outputs[0];
    let rank = g.value(out).ty.rank();
    let (weights, s, bias) = match &node.op {
        Op::Conv(_) => {
            let s = per_axis(scale, &ints.shape, 0)
                .ok_or_else(|| refuse("with a scale that varies along its input channels"))?;
            (ints.clone(), s, node.inputs.get(2).copied())
        }
        Op::MatMul if ints.shape.len() == 2 => {
            let s = per_axis(scale, &ints.shape, 1)
                .ok_or_else(|| refuse("with a scale that varies along its rows"))?;
            (ints.clone(), s, None)
        }
        Op::Gemm(gm) if gm.alpha == 1.0 && !gm.trans_a && ints.shape.len() == 2 => {
            let axis = if gm.trans_b { 0 } else { 1 };
            let s = per_axis(scale, &ints.shape, axis)
                .ok_or_else(|| refuse("with a scale that varies along its inner dimension"))?;
            let w = if gm.trans_b {
                transpose(ints, &[1, 0])
            } else {
                ints.clone()
            };
            let bias = match node.inputs.get(2) {
                Some(&c) if gm.beta != 1.0 => {
                    let t = g
                        .const_of(c)
                        .ok_or_else(|| refuse("with a computed bias"))?;
                    let v: Vec<f32> = t
                        .as_f32()
                        .unwrap_or_default()
                        .iter()
                        .map(|v| v * gm.beta)
                        .collect();
                    Some(constant(
                        g,
                        &format!("{}.bias", node.name),
                        Tensor::from_f32(t.shape.clone(), v),
                    ))
                }
                other => other.copied(),
            };
            *g.op_mut(r) = Op::MatMul;
            (w, s, bias)
        }
        _ => return Err(refuse("")),
    };
    let wname = format!("{}.int", g.value(node.inputs[1]).name);
    let w = constant(g, &wname, weights);
    g.value_mut(w).quant = Some(integer(dtype));
    g.set_inputs(r, vec![node.inputs[0], w]);
    let channel_axis = if matches!(node.op, Op::Conv(_)) {
        1
    } else {
        rank - 1
    };
    let bias = match bias {
        Some(b) => {
            let bt = g
                .const_of(b)
                .ok_or_else(|| refuse("with a computed bias"))?
                .clone();
            let out_shape = g.value(out).ty.shape.clone();
            let bv = if matches!(node.op, Op::Conv(_)) {
                bt.as_f32().map(|v| v.to_vec())
            } else {
                per_axis(&bt, &out_shape, rank - 1)
            }
            .ok_or_else(|| refuse("with a bias that is not one number per output"))?;
            Some(along(bv, rank, channel_axis))
        }
        None => None,
    };
    let (scale_name, bias_name) = (
        format!("{}.weight_scale", node.name),
        format!("{}.bias", node.name),
    );
    scale_then_bias(
        g,
        PASS,
        out,
        (&scale_name, along(s, rank, channel_axis)),
        bias.map(|b| (bias_name.as_str(), b)),
    )?;
    Ok(())
}
