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
            crate::fold_constants::replace_by_value(g, n, "dequantize-weights", "dequantized")?;
            changed = true;
        }
        if changed {
            g.remove_dead_nodes();
            crate::fold_batchnorm::FoldBatchNorm.run(g)?;
        }
        Ok(changed)
    }
}
