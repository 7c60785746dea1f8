//! `legalize-tflite`: rewrites ops that have no int8 TFLite kernel into ones that do,
//! before calibration (so every new intermediate gets its own range):
//!
//! - `HardSigmoid(x)` with slope 1/6 (MobileNetV3's) becomes
//!   `Mul(Clip(Add(x, β·6), 0, 6), 1/6)` — ADD with a fused RELU6, then MUL, as
//!   Keras' hard sigmoid converts; every piece maps on the Edge TPU.
//! - A `Mean` reduction over H and W of an NCHW tensor, keeping them, becomes
//!   `GlobalAveragePool` (AVERAGE_POOL_2D, which int8 TFLite and the Edge TPU run).
//!
//! Numerics: FP32 results move in the last bits only (`x/6` as a multiply by the f32
//! nearest 1/6).

use crate::{Pass, PassError};
use trellis_ir::{BinaryOp, Graph, Op, ReduceOp, Tensor};

/// The TFLite legalisation pass.
pub struct LegalizeTflite;

impl Pass for LegalizeTflite {
    fn name(&self) -> &'static str {
        "legalize-tflite"
    }

    fn run(&self, g: &mut Graph) -> Result<bool, PassError> {
        let mut changed = false;
        for n in crate::order(g)? {
            let node = g.node(n).clone();
            let err = |message: String| PassError::Node {
                pass: "legalize-tflite",
                node: node.name.clone(),
                message,
            };
            match node.op {
                Op::HardSigmoid { alpha, beta } if (alpha - 1.0 / 6.0).abs() < 1e-6 => {
                    let x = node.inputs[0];
                    let y = node.outputs[0];
                    let rank = g.value(x).ty.rank();
                    let scalar = |v: f32| Tensor::from_f32(vec![1; rank], vec![v]);
                    let c_off = g.add_const(
                        g.fresh_name(&format!("{}.offset", node.name)),
                        scalar(beta * 6.0),
                    );
                    let c_scale = g.add_const(
                        g.fresh_name(&format!("{}.scale", node.name)),
                        scalar(1.0 / 6.0),
                    );
                    let base = g.value(y).name.clone();
                    let (_, a) = g
                        .add_node(
                            g.fresh_name(&format!("{}/add", node.name)),
                            Op::Binary(BinaryOp::Add),
                            vec![x, c_off],
                            vec![g.fresh_name(&format!("{base}.shifted"))],
                        )
                        .map_err(|e| err(e.to_string()))?;
                    let (_, c) = g
                        .add_node(
                            g.fresh_name(&format!("{}/relu6", node.name)),
                            Op::Clip { min: 0.0, max: 6.0 },
                            vec![a[0]],
                            vec![g.fresh_name(&format!("{base}.relu6"))],
                        )
                        .map_err(|e| err(e.to_string()))?;
                    let (_, m) = g
                        .add_node(
                            g.fresh_name(&format!("{}/scale", node.name)),
                            Op::Binary(BinaryOp::Mul),
                            vec![c[0], c_scale],
                            vec![g.fresh_name(&format!("{base}.scaled"))],
                        )
                        .map_err(|e| err(e.to_string()))?;
                    g.replace_uses(y, m[0]);
                    g.remove_node(n).map_err(|e| err(e.to_string()))?;
                    changed = true;
                }
                Op::Reduce {
                    op: ReduceOp::Mean,
                    ref axes,
                    keep_dims: true,
                } if axes == &[2, 3] && g.value(node.inputs[0]).ty.rank() == 4 => {
                    *g.op_mut(n) = Op::GlobalAveragePool;
                    changed = true;
                }
                _ => {}
            }
        }
        Ok(changed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use trellis_ir::{TensorType, verify};

    /// The rewritten hard sigmoid equals `clip(x/6 + 1/2, 0, 1)` on a ramp through both
    /// corners.
    #[test]
    fn hard_sigmoid_becomes_add_relu6_mul() {
        let mut g = Graph::new("hs");
        let x = g.add_input("x", TensorType::f32(vec![1, 2, 1, 5]));
        let op = Op::HardSigmoid {
            alpha: 1.0 / 6.0,
            beta: 0.5,
        };
        let (_, y) = g.add_node("hs", op, vec![x], vec!["y".into()]).unwrap();
        g.add_output(y[0]);
        assert!(LegalizeTflite.run(&mut g).unwrap());
        verify(&g).unwrap();
        let text = trellis_ir::print(&g);
        assert!(!text.contains("HardSigmoid"), "{text}");
        let xs: Vec<f32> = (0..10).map(|i| i as f32 - 5.0).collect();
        let out =
            trellis_interp::run(&g, &[Tensor::from_f32(vec![1, 2, 1, 5], xs.clone())]).unwrap();
        for (a, x) in out[0].as_f32().unwrap().iter().zip(&xs) {
            let want = (x / 6.0 + 0.5).clamp(0.0, 1.0);
            assert!((a - want).abs() < 1e-6, "{x}: {a} vs {want}");
        }
        assert_eq!(g.value(g.outputs()[0]).name, "y");
    }

    #[test]
    fn spatial_mean_becomes_global_pool() {
        let mut g = Graph::new("mean");
        let x = g.add_input("x", TensorType::f32(vec![1, 3, 4, 4]));
        let op = Op::Reduce {
            op: ReduceOp::Mean,
            axes: vec![2, 3],
            keep_dims: true,
        };
        let (_, y) = g.add_node("m", op, vec![x], vec!["y".into()]).unwrap();
        g.add_output(y[0]);
        assert!(LegalizeTflite.run(&mut g).unwrap());
        assert!(trellis_ir::print(&g).contains("GlobalAveragePool"));
    }
}
