//! `dequantize-weights`: evaluates the QONNX quantisers of constant weights (`Quant`,
//! `BipolarQuant`) into the float weights they give, for targets that quantise a model
//! themselves; then folds a BatchNorm into the product those weights now feed, as
//! canonicalisation would have had the weights been constants. Numerics: the weights are
//! exactly the quantiser's output.

use crate::{Pass, PassError};
use trellis_ir::{Graph, Op};

/// Folds weight quantisers into float weights.
pub struct DequantizeWeights;

impl Pass for DequantizeWeights {
    fn name(&self) -> &'static str {
        "dequantize-weights"
    }

    fn run(&self, g: &mut Graph) -> Result<bool, PassError> {
        let mut changed = false;
        for n in crate::order(g)? {
            let node = g.node(n).clone();
            if !matches!(node.op, Op::Quant(_) | Op::BipolarQuant)
                || !node.inputs.iter().all(|&i| g.const_of(i).is_some())
            {
                continue;
            }
            let ins: Vec<_> = node
                .inputs
                .iter()
                .map(|&i| g.const_of(i).expect("constant").clone())
                .collect();
            let refs: Vec<_> = ins.iter().map(|t| t.as_ref()).collect();
            let ty = g.value(node.outputs[0]).ty.clone();
            let out =
                trellis_interp::eval(&node.op, &refs, &[&ty]).map_err(|e| PassError::Node {
                    pass: "dequantize-weights",
                    node: node.name.clone(),
                    message: e.0,
                })?;
            let name = g.fresh_name(&format!("{}.dequantized", g.value(node.outputs[0]).name));
            let c = g.add_const(name, out.into_iter().next().expect("one output"));
            g.replace_uses(node.outputs[0], c);
            changed = true;
        }
        if changed {
            g.remove_dead_nodes();
            crate::fold_batchnorm::FoldBatchNorm.run(g)?;
        }
        Ok(changed)
    }
}
