//! `legalize-dpu`: the DPU computes LeakyReLU with one slope, 26/256 (its shift-and-add
//! approximation of 0.1), so every LeakyReLU outside `--keep-float` takes that slope
//! before calibration, and calibration observes what the DPU will compute. **Changes
//! numerics.** Loading a DPU-quantised model runs it again.

use crate::{Pass, PassError};
use std::collections::BTreeSet;
use trellis_ir::{Graph, Op};

/// The slope of the DPU's LeakyReLU.
pub const DPU_LEAKY_ALPHA: f32 = 26.0 / 256.0;

/// The DPU legalisation pass.
pub struct LegalizeDpu {
    /// Nodes left in float (they run on the CPU with their own slope).
    pub keep_float: BTreeSet<String>,
}

impl Pass for LegalizeDpu {
    fn name(&self) -> &'static str {
        "legalize-dpu"
    }

    fn run(&self, g: &mut Graph) -> Result<bool, PassError> {
        let mut changed = false;
        for n in crate::order(g)? {
            if self.keep_float.contains(&g.node(n).name) {
                continue;
            }
            if let Op::LeakyRelu { alpha } = g.op_mut(n)
                && *alpha != DPU_LEAKY_ALPHA
            {
                *alpha = DPU_LEAKY_ALPHA;
                changed = true;
            }
        }
        Ok(changed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use trellis_ir::TensorType;

    #[test]
    fn leaky_slopes_snap_outside_keep_float() {
        let mut g = Graph::new("t");
        let x = g.add_input("x", TensorType::f32(vec![4]));
        let (_, a) = g
            .add_node(
                "a",
                Op::LeakyRelu { alpha: 0.1 },
                vec![x],
                vec!["ya".into()],
            )
            .unwrap();
        let (_, b) = g
            .add_node(
                "b",
                Op::LeakyRelu { alpha: 0.2 },
                vec![a[0]],
                vec!["yb".into()],
            )
            .unwrap();
        g.add_output(b[0]);
        let pass = LegalizeDpu {
            keep_float: ["b".to_string()].into(),
        };
        assert!(pass.run(&mut g).unwrap());
        let alphas: Vec<f32> = g
            .topo_order()
            .unwrap()
            .into_iter()
            .map(|n| match g.node(n).op {
                Op::LeakyRelu { alpha } => alpha,
                _ => f32::NAN,
            })
            .collect();
        assert_eq!(alphas, [DPU_LEAKY_ALPHA, 0.2]);
        assert!(!pass.run(&mut g).unwrap(), "a second run changes nothing");
    }
}
