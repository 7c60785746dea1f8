//! Cost model: parameters, multiply-accumulates and floating-point operations per node.
//!
//! MACs count the multiply-accumulates of Conv, ConvTranspose, Gemm and MatMul (bias adds
//! excluded). FLOPs count 2 per MAC plus one per output element for every other op that
//! computes (element-wise ops, pooling windows, normalisation); pure data movement
//! (reshape, transpose, concat, slice …) costs 0. Parameters are the elements of a node's
//! constant inputs.

use crate::graph::{Graph, NodeId};
use crate::op::Op;
use crate::types::numel;
use serde::Serialize;

/// Cost of one node.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize)]
pub struct NodeCost {
    /// Elements of constant inputs.
    pub params: u64,
    /// Multiply-accumulates.
    pub macs: u64,
    /// Floating-point operations.
    pub flops: u64,
}

/// Cost of a node in its graph.
pub fn node_cost(g: &Graph, n: NodeId) -> NodeCost {
    let node = g.node(n);
    let params: u64 = node
        .inputs
        .iter()
        .filter_map(|&i| g.const_of(i))
        .map(|t| t.numel() as u64)
        .sum();
    let in_shape = |k: usize| g.value(node.inputs[k]).ty.shape.clone();
    let out: u64 = node
        .outputs
        .iter()
        .map(|&o| g.value(o).ty.numel() as u64)
        .sum();
    let macs: u64 = match &node.op {
        Op::Conv(c) => {
            let w = in_shape(1);
            out * (w[1] * c.kernel[0] * c.kernel[1]) as u64
        }
        Op::ConvTranspose(c) => {
            let x = in_shape(0);
            let w = in_shape(1);
            (numel(&x) * w[1] * c.kernel[0] * c.kernel[1]) as u64
        }
        Op::Gemm(g2) => {
            let a = in_shape(0);
            let k = if g2.trans_a { a[0] } else { a[1] };
            out * k as u64
        }
        Op::MatMul => {
            let a = in_shape(0);
            out * *a.last().unwrap_or(&1) as u64
        }
        _ => 0,
    };
    let flops = match &node.op {
        Op::Conv(_) | Op::ConvTranspose(_) | Op::Gemm(_) | Op::MatMul => 2 * macs,
        Op::MaxPool(p) | Op::AveragePool { pool: p, .. } => {
            out * (p.kernel[0] * p.kernel[1]) as u64
        }
        Op::GlobalAveragePool | Op::GlobalMaxPool | Op::Reduce { .. } | Op::ArgMax { .. } => {
            numel(&in_shape(0)) as u64
        }
        Op::Softmax { .. } | Op::LogSoftmax { .. } => 3 * out,
        Op::Resize(_) => out,
        Op::Reshape { .. }
        | Op::Transpose { .. }
        | Op::Concat { .. }
        | Op::Split { .. }
        | Op::Slice { .. }
        | Op::Pad { .. }
        | Op::Gather { .. }
        | Op::Expand { .. }
        | Op::Tile { .. }
        | Op::Cast { .. }
        | Op::Identity => 0,
        _ => out,
    };
    NodeCost {
        params,
        macs,
        flops,
    }
}

/// Total cost of a graph. Constants shared by several nodes count once in `params`.
pub fn graph_cost(g: &Graph) -> NodeCost {
    let mut total = NodeCost::default();
    let mut seen = std::collections::BTreeSet::new();
    for n in g.dag().node_indices() {
        let c = node_cost(g, n);
        total.macs += c.macs;
        total.flops += c.flops;
        for &i in &g.node(n).inputs {
            if let Some(t) = g.const_of(i)
                && seen.insert(i)
            {
                total.params += t.numel() as u64;
            }
        }
    }
    total
}
