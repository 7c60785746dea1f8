//! `collapse-mul-add`: consecutive multiplications and additions by constants collapse
//! into one `Mul` followed by one `Add`: `(x·a)·b = x·(a·b)`, `(x + a) + b = x + (a + b)`,
//! and `(x + b)·a = x·a + b·a` moves an addition behind the multiplication (FINN's
//! `CollapseRepeatedMul`, `CollapseRepeatedAdd`, `MoveAddPastMul`). What is left after
//! the last integer product is then one scale and one shift. Runs until nothing changes;
//! only where the constants do not widen the value's shape. Numerics: the constants are
//! combined in f32 first, which rounds differently from applying them one by one.

use super::{append, constant, edit_error, only_reader, rewrite_until_fixed};
use crate::{Pass, PassError};
use trellis_ir::{BinaryOp, Graph, NodeId, Op, Tensor, ValueId};

const PASS: &str = "collapse-mul-add";

/// Collapses chains of constant multiplications and additions.
pub struct CollapseMulAdd;

impl Pass for CollapseMulAdd {
    fn name(&self) -> &'static str {
        PASS
    }

    fn run(&self, g: &mut Graph) -> Result<bool, PassError> {
        rewrite_until_fixed(g, collapse)
    }
}

/// `(x, c, op)` of a Mul or Add by a constant.
fn by_const(g: &Graph, n: NodeId) -> Option<(ValueId, Tensor, BinaryOp)> {
    let node = g.node(n);
    let b = match node.op {
        Op::Binary(b @ (BinaryOp::Mul | BinaryOp::Add)) => b,
        _ => return None,
    };
    let (x, y) = (node.inputs[0], node.inputs[1]);
    match (g.const_of(x), g.const_of(y)) {
        (None, Some(c)) => Some((x, (**c).clone(), b)),
        (Some(c), None) => Some((y, (**c).clone(), b)),
        _ => None,
    }
}

fn combine(op: BinaryOp, a: &Tensor, b: &Tensor) -> Option<Tensor> {
    let shape = trellis_ir::broadcast_shapes(&a.shape, &b.shape)?;
    let ty = trellis_ir::TensorType::f32(shape);
    trellis_interp::eval(&Op::Binary(op), &[a, b], &[&ty])
        .ok()?
        .pop()
}

fn collapse(g: &mut Graph, n: NodeId) -> Result<bool, PassError> {
    let Some((x, a, inner)) = by_const(g, n) else {
        return Ok(false);
    };
    let y = g.node(n).outputs[0];
    let Some((r, _)) = only_reader(g, y) else {
        return Ok(false);
    };
    let Some((_, b, outer)) = by_const(g, r) else {
        return Ok(false);
    };
    let shape = g.value(x).ty.shape.clone();
    let out = g.node(r).outputs[0];
    let fits =
        |t: &Tensor| trellis_ir::broadcast_shapes(&shape, &t.shape).as_deref() == Some(&shape[..]);
    let name = g.node(r).name.clone();
    let base = g.value(out).name.clone();
    let replacement = match (inner, outer) {
        (BinaryOp::Mul, BinaryOp::Mul) | (BinaryOp::Add, BinaryOp::Add) => {
            let Some(c) = combine(inner, &a, &b).filter(|c| fits(c)) else {
                return Ok(false);
            };
            let cv = constant(g, &format!("{name}.collapsed"), c);
            append(
                g,
                PASS,
                &format!("{base}.collapsed"),
                Op::Binary(inner),
                vec![x, cv],
            )?
        }
        (BinaryOp::Add, BinaryOp::Mul) => {
            // (x + a)·b = x·b + a·b
            let Some(ab) = combine(BinaryOp::Mul, &a, &b).filter(|c| fits(c)) else {
                return Ok(false);
            };
            if !fits(&b) {
                return Ok(false);
            }
            let bv = constant(g, &format!("{name}.scale"), b);
            let abv = constant(g, &format!("{name}.shift"), ab);
            let m = append(
                g,
                PASS,
                &format!("{base}.scaled"),
                Op::Binary(BinaryOp::Mul),
                vec![x, bv],
            )?;
            append(
                g,
                PASS,
                &format!("{base}.shifted"),
                Op::Binary(BinaryOp::Add),
                vec![m, abv],
            )?
        }
        _ => return Ok(false),
    };
    g.replace_uses(out, replacement);
    for k in [r, n] {
        let kn = g.node(k).name.clone();
        g.remove_node(k).map_err(|e| edit_error(PASS, &kn, e))?;
    }
    Ok(true)
}
