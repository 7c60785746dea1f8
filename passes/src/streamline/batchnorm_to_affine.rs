//! `batchnorm-to-affine`: an inference BatchNorm becomes `Mul(a)` then `Add(b)` per channel,
//! `a = gamma / sqrt(var + eps)`, `b = beta − mean · a` (qonnx's `BatchNormToAffine`), so
//! that its scale and shift can join the other per-channel operations streamlining moves
//! and absorbs. Numerics: `x·a + b` rounds once more than the interpreter's BatchNorm
//! (`(x − mean)·a + beta`), in the last bits of f32.

use super::{along, append, constant, edit_error, node_error};
use crate::{Pass, PassError};
use trellis_ir::{BinaryOp, Graph, Op};

const PASS: &str = "batchnorm-to-affine";

/// Rewrites BatchNorm as a per-channel multiply and add.
pub struct BatchnormToAffine;

impl Pass for BatchnormToAffine {
    fn name(&self) -> &'static str {
        PASS
    }

    fn run(&self, g: &mut Graph) -> Result<bool, PassError> {
        let mut changed = false;
        for n in crate::order(g)? {
            let node = g.node(n).clone();
            let Op::BatchNorm { epsilon } = node.op else {
                continue;
            };
            let params: Option<Vec<Vec<f32>>> = node.inputs[1..]
                .iter()
                .map(|&i| g.const_of(i).and_then(|t| t.as_f32().map(|v| v.to_vec())))
                .collect();
            let Some(p) = params else {
                return Err(node_error(
                    PASS,
                    &node.name,
                    "its parameters are not constants",
                ));
            };
            let (gamma, beta, mean, var) = (&p[0], &p[1], &p[2], &p[3]);
            let a: Vec<f32> = (0..gamma.len())
                .map(|c| gamma[c] / (var[c] + epsilon).sqrt())
                .collect();
            let b: Vec<f32> = (0..gamma.len()).map(|c| beta[c] - mean[c] * a[c]).collect();
            let x = node.inputs[0];
            let rank = g.value(x).ty.rank();
            let ac = constant(g, &format!("{}.mul", node.name), along(a, rank, 1));
            let bc = constant(g, &format!("{}.add", node.name), along(b, rank, 1));
            let base = g.value(node.outputs[0]).name.clone();
            let m = append(
                g,
                PASS,
                &format!("{base}.scaled"),
                Op::Binary(BinaryOp::Mul),
                vec![x, ac],
            )?;
            let y = append(
                g,
                PASS,
                &format!("{base}.affine"),
                Op::Binary(BinaryOp::Add),
                vec![m, bc],
            )?;
            g.replace_uses(node.outputs[0], y);
            g.remove_node(n)
                .map_err(|e| edit_error(PASS, &node.name, e))?;
            changed = true;
        }
        Ok(changed)
    }
}
