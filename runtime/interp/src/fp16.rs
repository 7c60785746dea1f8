//! float16 forms of a float graph.
//!
//! Two targets store float16 differently, and each has its simulation here:
//!
//! * TFLite's float16 models keep float16 *weights* behind DEQUANTIZE and compute in
//!   float32: [`round_weights`] rounds the weights and biases of every convolution and
//!   matrix product, and the graph then runs in float32 as usual.
//! * A float16 ONNX model (what TensorRT builds in float16) keeps *every* tensor in
//!   float16: [`round_constants`] rounds every float constant, and [`run_f16_storage`]
//!   rounds each graph input and each node's output to float16 as soon as it is computed.
//!   Arithmetic inside a node stays float32, as TensorRT's float16 kernels accumulate
//!   (and as onnxruntime computes a float16 model on a CPU, casting around each node).

use crate::{InterpError, run_hooked};
use half::f16;
use std::collections::BTreeSet;
use std::sync::Arc;
use trellis_ir::{Graph, Op, Tensor, ValueDef, ValueId};

fn round(x: &[f32]) -> Vec<f32> {
    x.iter().map(|&v| f16::from_f32(v).to_f32()).collect()
}

fn round_values(g: &mut Graph, ids: BTreeSet<ValueId>) {
    for id in ids {
        let t = g.value(id).constant().unwrap();
        let r = Tensor::from_f32(t.shape.clone(), round(t.as_f32().unwrap()));
        g.value_mut(id).def = ValueDef::Const(Arc::new(r));
    }
}

/// Rounds the weights and biases of every convolution and matrix product through
/// float16 (TFLite's float16 models).
pub fn round_weights(g: &mut Graph) {
    let mut ids = BTreeSet::new();
    for n in g.dag().node_indices() {
        let node = g.node(n);
        if matches!(node.op, Op::Conv(_) | Op::Gemm(_) | Op::MatMul) {
            for &i in node.inputs.iter().skip(1) {
                if g.value(i).constant().is_some_and(|t| t.as_f32().is_some()) {
                    ids.insert(i);
                }
            }
        }
    }
    round_values(g, ids);
}

/// Rounds every float32 constant through float16 (a float16 ONNX model's initialisers).
pub fn round_constants(g: &mut Graph) {
    let ids: BTreeSet<ValueId> = g
        .values()
        .filter(|(_, v)| v.constant().is_some_and(|t| t.as_f32().is_some()))
        .map(|(id, _)| id)
        .collect();
    round_values(g, ids);
}

/// Runs `g` (constants already rounded by [`round_constants`]) with every float32 graph
/// input and node output rounded to float16: what a float16 model computes.
pub fn run_f16_storage(g: &Graph, inputs: &[Tensor]) -> Result<Vec<Tensor>, InterpError> {
    run_hooked(g, inputs, &mut |_, t| {
        if let Some(x) = t.as_f32_mut() {
            for v in x.iter_mut() {
                *v = f16::from_f32(*v).to_f32();
            }
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use trellis_ir::{BinaryOp, TensorType};

    #[test]
    fn every_stored_value_is_a_float16() {
        let mut g = Graph::new("h");
        let x = g.add_input("x", TensorType::f32(vec![2]));
        let c = g.add_const("c", Tensor::from_f32(vec![2], vec![1.0 / 3.0, 1e-3]));
        let (_, y) = g
            .add_node("a", Op::Binary(BinaryOp::Add), vec![x, c], vec!["y".into()])
            .unwrap();
        g.add_output(y[0]);
        round_constants(&mut g);
        let out = run_f16_storage(&g, &[Tensor::from_f32(vec![2], vec![2049.0, 0.1])]).unwrap();
        let want: Vec<f32> = [(2049.0f32, 1.0f32 / 3.0), (0.1, 1e-3)]
            .iter()
            .map(|&(a, b)| {
                let r = |v: f32| f16::from_f32(v).to_f32();
                r(r(a) + r(b))
            })
            .collect();
        assert_eq!(out[0].as_f32().unwrap(), want.as_slice());
        // 2049 is not a float16: it rounds to 2048 before the add.
        assert_eq!(want[0], 2048.0);
    }
}
