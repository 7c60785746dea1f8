//! `check-streamlined`: the streamlined graph may hold only multi-thresholds, products of
//! integers with integer weights, pools, reshapes and sums of integers, and — after the last
//! product — a tail of constant `Mul`/`Add`/`Sub`/`Div` that reaches only graph outputs
//! (a classifier's scale). Any other node is float work streamlining could not absorb:
//! the pass fails naming the first, its op, and why, so that the model can be changed (a
//! missing activation quantiser, a float operation between two quantised layers) — the
//! first that is not a constant scale or bias, since such a one is left only because
//! something after it stopped its move.

use super::{integer_ranges, node_error};
use crate::{Pass, PassError};
use std::collections::BTreeSet;
use trellis_ir::{BinaryOp, Graph, NodeId, Op};

const PASS: &str = "check-streamlined";

/// Refuses float work left after streamlining.
pub struct CheckStreamlined;

/// A node of the output tail: a constant Mul/Add/Sub/Div.
fn tail_op(g: &Graph, n: NodeId) -> bool {
    let node = g.node(n);
    matches!(
        node.op,
        Op::Binary(BinaryOp::Mul | BinaryOp::Add | BinaryOp::Sub | BinaryOp::Div)
    ) && node
        .inputs
        .iter()
        .filter(|&&i| g.const_of(i).is_some())
        .count()
        == 1
}

impl Pass for CheckStreamlined {
    fn name(&self) -> &'static str {
        PASS
    }

    fn run(&self, g: &mut Graph) -> Result<bool, PassError> {
        let order = crate::order(g)?;
        // the tail: constant scalings every reader of which is in the tail or an output
        let mut tail: BTreeSet<NodeId> = BTreeSet::new();
        for &n in order.iter().rev() {
            let out = g.node(n).outputs[0];
            if tail_op(g, n) && g.uses(out).iter().all(|(r, _)| tail.contains(r)) {
                tail.insert(n);
            }
        }
        let ranges = integer_ranges(g);
        // a scale left over stands in front of what stopped it: name that first
        let mut offenders = Vec::new();
        for n in order {
            let node = g.node(n);
            let why = match &node.op {
                Op::MultiThreshold(_)
                | Op::MaxPool(_)
                | Op::GlobalAccPool
                | Op::Reshape { .. }
                | Op::Transpose { .. } => None,
                Op::Conv(_) | Op::MatMul | Op::Reduce { .. } => (!ranges.contains_key(&node.outputs[0])).then_some(
                    "multiplies values that are not integers (a missing activation or weight quantiser in front of it, or partial sums beyond 2^24)",
                ),
                Op::Binary(BinaryOp::Add) if ranges.contains_key(&node.outputs[0]) => None,
                _ if tail.contains(&n) => None,
                _ => Some("is float work that neither thresholds nor integer products absorb"),
            };
            if let Some(why) = why {
                offenders.push((n, why));
            }
        }
        let first = offenders
            .iter()
            .find(|(n, _)| !tail_op(g, *n))
            .or(offenders.first());
        if let Some(&(n, why)) = first {
            let node = g.node(n);
            return Err(node_error(
                PASS,
                &node.name,
                format!("{} {why}", node.op.kind()),
            ));
        }
        Ok(false)
    }
}
