//! `remove-noops`: removes ops that return their input unchanged: `Identity`, a `Reshape`
//! or `Expand` to the same shape, a `Transpose` by the identity permutation, a `Cast` to
//! the same type, a `Slice` taking everything, a `Pad` of zeros, a `Resize` to the same
//! shape with unit scales, a `Concat` of one input.

use crate::{Pass, PassError};
use trellis_ir::{Graph, Op};

/// Removes no-op nodes.
pub struct RemoveNoops;

fn is_noop(g: &Graph, n: trellis_ir::NodeId) -> bool {
    let node = g.node(n);
    if node.inputs.is_empty() || node.outputs.len() != 1 {
        return false;
    }
    let x = &g.value(node.inputs[0]).ty;
    let y = &g.value(node.outputs[0]).ty;
    if x != y {
        return false;
    }
    match &node.op {
        Op::Identity | Op::Reshape { .. } | Op::Expand { .. } | Op::Cast { .. } => true,
        Op::Transpose { perm } => perm.iter().enumerate().all(|(i, &p)| i == p),
        Op::Slice { axes } => axes.iter().all(|a| a.step == 1 && a.start == 0),
        Op::Pad { pads, .. } => pads.iter().all(|&p| p == 0),
        Op::Resize(r) => r.scales.iter().all(|&s| s == 1.0),
        Op::Concat { .. } => node.inputs.len() == 1,
        Op::Tile { repeats } => repeats.iter().all(|&r| r == 1),
        _ => false,
    }
}

impl Pass for RemoveNoops {
    fn name(&self) -> &'static str {
        "remove-noops"
    }

    fn run(&self, g: &mut Graph) -> Result<bool, PassError> {
        let mut changed = false;
        for n in crate::order(g)? {
            if !is_noop(g, n) {
                continue;
            }
            let (x, y) = (g.node(n).inputs[0], g.node(n).outputs[0]);
            // A graph output fed straight by a graph input keeps its node, so both
            // interface names survive.
            if g.outputs().contains(&y) && g.inputs().contains(&x) {
                continue;
            }
            g.replace_uses(y, x);
            changed = true;
        }
        g.remove_dead_nodes();
        Ok(changed)
    }
}
