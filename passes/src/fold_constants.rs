//! `fold-constants`: evaluates every node whose inputs are all constants with the reference
//! interpreter and replaces its outputs by constants — except QONNX quantisers of weights,
//! which stay for streamlining (`dequantize-weights` folds them for the other targets). Numerics: exactly the interpreter's
//! FP32 result, which is what the node would have computed at run time.
//!
//! Folded constants stay in memory with the graph, so under a memory budget
//! ([`trellis_ir::budget`]) the pass refuses, before evaluating a node, a fold that would
//! take the graph's constants beyond it.

use crate::{Pass, PassError};
use trellis_ir::{Graph, NodeId, Op, TensorType};

/// Folds constant sub-graphs.
pub struct FoldConstants;

impl Pass for FoldConstants {
    fn name(&self) -> &'static str {
        "fold-constants"
    }

    fn run(&self, g: &mut Graph) -> Result<bool, PassError> {
        let mut changed = false;
        let order = crate::order(g)?;
        let budget = trellis_ir::budget::memory_budget();
        let mut held: u64 = match budget {
            Some(_) => g
                .values()
                .filter(|(_, v)| v.constant().is_some())
                .map(|(_, v)| v.ty.storage_bytes())
                .sum(),
            None => 0,
        };
        for n in order {
            let node = g.node(n).clone();
            if node.inputs.is_empty() || !node.inputs.iter().all(|&i| g.const_of(i).is_some()) {
                continue;
            }
            if matches!(node.op, Op::Quant(_) | Op::BipolarQuant) {
                continue; // a weight quantiser: streamlining reads it (`dequantize-weights` folds it elsewhere)
            }
            if let Some(budget) = budget {
                let bytes: u64 = node
                    .outputs
                    .iter()
                    .map(|&o| g.value(o).ty.storage_bytes())
                    .sum();
                held = held.saturating_add(bytes);
                if held > budget {
                    return Err(PassError::Memory(format!(
                        "folding node {:?} ({}) would hold {} of constants, more than the memory budget of {} (--max-memory)",
                        node.name,
                        node.op.kind(),
                        trellis_ir::budget::human_bytes(held),
                        trellis_ir::budget::human_bytes(budget)
                    )));
                }
            }
            replace_by_value(g, n, "fold-constants", "folded")?;
            changed = true;
        }
        g.remove_dead_nodes();
        Ok(changed)
    }
}

/// Evaluates node `n`, whose inputs are all constants, with the interpreter and makes its
/// readers read the results as constants (named `<output>.<suffix>`). The node is left dead.
pub(crate) fn replace_by_value(
    g: &mut Graph,
    n: NodeId,
    pass: &'static str,
    suffix: &str,
) -> Result<(), PassError> {
    let node = g.node(n).clone();
    let ins: Vec<_> = node
        .inputs
        .iter()
        .map(|&i| g.const_of(i).expect("constant inputs").clone())
        .collect();
    let refs: Vec<_> = ins.iter().map(|t| t.as_ref()).collect();
    let tys: Vec<TensorType> = node
        .outputs
        .iter()
        .map(|&o| g.value(o).ty.clone())
        .collect();
    let trefs: Vec<_> = tys.iter().collect();
    let outs =
        trellis_interp::eval(&node.op, &refs, &trefs).map_err(|message| PassError::Node {
            pass,
            node: node.name.clone(),
            message: message.0,
        })?;
    for (&o, t) in node.outputs.iter().zip(outs) {
        let name = g.fresh_name(&format!("{}.{suffix}", g.value(o).name));
        let c = g.add_const(name, t);
        g.replace_uses(o, c);
    }
    Ok(())
}
