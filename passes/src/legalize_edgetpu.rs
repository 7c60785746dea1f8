//! `legalize-edgetpu`: rewrites activations the Edge TPU compiler does not map into
//! operators it does, before calibration (after `legalize-tflite`):
//!
//! - `LeakyRelu(x)` with slope α in [0, 1] becomes `Max(x, Mul(x, α))` — MUL and MAXIMUM
//!   are in the Edge TPU's table, LEAKY_RELU is not, and its first occurrence would end
//!   the TPU segment (YOLOv4-tiny has one after every convolution);
//! - `HardSwish(x)` becomes `Mul(x, Mul(Clip(Add(x, 3), 0, 6), 1/6))` (HARD_SWISH is not
//!   in the table either).
//!
//! Numerics: FP32 results move in the last bits only. In int8 the rewritten forms round
//! at each new intermediate (`α·x` shares the input's parameters, as MAXIMUM needs).

use crate::{Pass, PassError};
use trellis_ir::{BinaryOp, Graph, NodeId, Op, Tensor, UnaryOp, ValueId};

/// The Edge TPU legalisation pass.
pub struct LegalizeEdgetpu;

/// Adds a node, naming it and its output after `base`.
fn node(
    g: &mut Graph,
    base: &str,
    suffix: &str,
    op: Op,
    inputs: Vec<ValueId>,
) -> Result<ValueId, trellis_ir::IrError> {
    let name = g.fresh_name(&format!("{base}/{suffix}"));
    let out = g.fresh_name(&format!("{base}.{suffix}"));
    Ok(g.add_node(name, op, inputs, vec![out])?.1[0])
}

fn scalar(g: &mut Graph, base: &str, what: &str, rank: usize, v: f32) -> ValueId {
    let name = g.fresh_name(&format!("{base}.{what}"));
    g.add_const(name, Tensor::from_f32(vec![1; rank], vec![v]))
}

fn rewrite(g: &mut Graph, n: NodeId) -> Result<bool, trellis_ir::IrError> {
    let nd = g.node(n).clone();
    let x = nd.inputs[0];
    let rank = g.value(x).ty.rank();
    let y = match nd.op {
        Op::LeakyRelu { alpha } if (0.0..=1.0).contains(&alpha) => {
            let a = scalar(g, &nd.name, "slope", rank, alpha);
            let m = node(g, &nd.name, "scaled", Op::Binary(BinaryOp::Mul), vec![x, a])?;
            node(g, &nd.name, "max", Op::Binary(BinaryOp::Max), vec![x, m])?
        }
        Op::Unary(UnaryOp::HardSwish) => {
            let three = scalar(g, &nd.name, "offset", rank, 3.0);
            let sixth = scalar(g, &nd.name, "scale", rank, 1.0 / 6.0);
            let a = node(
                g,
                &nd.name,
                "add",
                Op::Binary(BinaryOp::Add),
                vec![x, three],
            )?;
            let c = node(
                g,
                &nd.name,
                "relu6",
                Op::Clip { min: 0.0, max: 6.0 },
                vec![a],
            )?;
            let s = node(
                g,
                &nd.name,
                "gate",
                Op::Binary(BinaryOp::Mul),
                vec![c, sixth],
            )?;
            node(g, &nd.name, "mul", Op::Binary(BinaryOp::Mul), vec![x, s])?
        }
        _ => return Ok(false),
    };
    g.replace_uses(nd.outputs[0], y);
    g.remove_node(n)?;
    Ok(true)
}

impl Pass for LegalizeEdgetpu {
    fn name(&self) -> &'static str {
        "legalize-edgetpu"
    }

    fn run(&self, g: &mut Graph) -> Result<bool, PassError> {
        let mut changed = false;
        for n in crate::order(g)? {
            let name = g.node(n).name.clone();
            changed |= rewrite(g, n).map_err(|e| PassError::Node {
                pass: "legalize-edgetpu",
                node: name,
                message: e.to_string(),
            })?;
        }
        Ok(changed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use trellis_ir::{TensorType, verify};

    fn ramp() -> Vec<f32> {
        (0..12).map(|i| i as f32 - 6.5).collect()
    }

    fn run_one(op: Op, want: impl Fn(f32) -> f32) {
        let mut g = Graph::new("e");
        let x = g.add_input("x", TensorType::f32(vec![1, 3, 2, 2]));
        let (_, y) = g.add_node("act", op, vec![x], vec!["y".into()]).unwrap();
        g.add_output(y[0]);
        assert!(LegalizeEdgetpu.run(&mut g).unwrap());
        verify(&g).unwrap();
        let text = trellis_ir::print(&g);
        assert!(
            !text.contains("LeakyRelu") && !text.contains("HardSwish"),
            "{text}"
        );
        let out = trellis_interp::run(&g, &[Tensor::from_f32(vec![1, 3, 2, 2], ramp())]).unwrap();
        for (a, x) in out[0].as_f32().unwrap().iter().zip(ramp()) {
            assert!((a - want(x)).abs() < 1e-6, "{x}: {a} vs {}", want(x));
        }
        assert_eq!(g.value(g.outputs()[0]).name, "y");
    }

    /// The rewrites equal the published formulas on a ramp through every branch.
    #[test]
    fn leaky_relu_and_hard_swish_by_their_formulas() {
        run_one(Op::LeakyRelu { alpha: 0.1 }, |x| {
            if x >= 0.0 { x } else { 0.1 * x }
        });
        run_one(Op::Unary(UnaryOp::HardSwish), |x| {
            x * (x + 3.0).clamp(0.0, 6.0) / 6.0
        });
    }
}
