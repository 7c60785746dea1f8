//! `avgpool-to-sum`: an average pool of integers becomes their sum over the window — a
//! depthwise convolution by ones, an integer product — and a `Mul` by one over the window
//! size, which the next threshold absorbs (FINN's `QuantAvgPool2d` and `GlobalAccPool`
//! split the same way into an accumulating pool and a scale). A `GlobalAveragePool`
//! becomes a `ReduceSum` over the plane, which `lower-conv-to-matmul` makes FINN's
//! `GlobalAccPool`.
//!
//! Only pools whose divisor is the same for every window are rewritten: no padding, or
//! padding that counts toward the divisor, and no partial windows (`ceil_mode` off).
//! Numerics: exact when the window's size is a power of two (the division and the
//! multiplication by its reciprocal are both exact); otherwise the mean's one rounding
//! moves from a division to a multiplication, which the book measures against qonnx's
//! execution of the original model.

use super::{constant, edit_error, int_type, integer, integer_range, scale_then_bias};
use crate::{Pass, PassError};
use trellis_ir::{Conv, Graph, NodeId, Op, ReduceOp, Tensor};

const PASS: &str = "avgpool-to-sum";

/// Rewrites average pools of integers as sums and a scale.
pub struct AvgpoolToSum;

impl Pass for AvgpoolToSum {
    fn name(&self) -> &'static str {
        PASS
    }

    fn run(&self, g: &mut Graph) -> Result<bool, PassError> {
        let mut changed = false;
        for n in crate::order(g)? {
            changed |= rewrite(g, n)?;
        }
        Ok(changed)
    }
}

fn rewrite(g: &mut Graph, n: NodeId) -> Result<bool, PassError> {
    let node = g.node(n).clone();
    let x = node.inputs[0];
    let shape = g.value(x).ty.shape.clone();
    if shape.len() != 4 || integer_range(g, x).is_none() {
        return Ok(false);
    }
    let y = node.outputs[0];
    let base = g.value(y).name.clone();
    let (sum, window) = match &node.op {
        Op::AveragePool {
            pool,
            count_include_pad,
        } if !pool.ceil_mode && (*count_include_pad || pool.pads.iter().all(|&p| p == 0)) => {
            let c = shape[1];
            let conv = Conv {
                kernel: pool.kernel,
                strides: pool.strides,
                pads: pool.pads,
                dilations: pool.dilations,
                group: c,
            };
            let [kh, kw] = conv.kernel;
            let ones = constant(
                g,
                &format!("{}.ones", node.name),
                Tensor::from_f32(vec![c, 1, kh, kw], vec![1.0; c * kh * kw]),
            );
            let one = int_type(1.0, 1.0).expect("one bit holds 1");
            g.value_mut(ones).quant = Some(integer(one));
            let sum = super::append(
                g,
                PASS,
                &format!("{base}.sum"),
                Op::Conv(conv),
                vec![x, ones],
            )?;
            (sum, kh * kw)
        }
        Op::GlobalAveragePool => {
            let reduce = Op::Reduce {
                op: ReduceOp::Sum,
                axes: vec![2, 3],
                keep_dims: true,
            };
            let sum = super::append(g, PASS, &format!("{base}.sum"), reduce, vec![x])?;
            (sum, shape[2] * shape[3])
        }
        _ => return Ok(false),
    };
    g.replace_uses(y, sum);
    g.remove_node(n)
        .map_err(|e| edit_error(PASS, &node.name, e))?;
    let scale = Tensor::from_f32(vec![], vec![1.0 / window as f32]);
    scale_then_bias(
        g,
        PASS,
        sum,
        (&format!("{}.window", node.name), scale),
        None,
    )?;
    Ok(true)
}
