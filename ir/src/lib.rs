//! # trellis-ir — the graph every Trellis stage shares
//!
//! A model enters Trellis once, as a [`Graph`]: ops ([`Op`], a closed enum with typed
//! attributes) are petgraph nodes; values ([`Value`]) live in an arena, each with a static
//! [`TensorType`] and an optional quantisation annotation ([`QuantParams`]). Constants
//! (weights, biases) are values with data, not nodes.
//!
//! The same graph is calibrated, quantised, legalised and partitioned by the passes, run by
//! the reference interpreter and lowered by every backend, so this crate knows nothing of
//! targets. Its contract:
//!
//! * **Static shapes.** Every value's shape is known; the frontend resolves dynamic dims.
//! * **Verified.** [`verify()`] checks types, shapes, acyclicity and that every input is
//!   produced; the pass manager runs it after every pass.
//! * **Deterministic.** [`print()`] gives one canonical text per graph; [`Graph::topo_order`]
//!   breaks ties by node name.
//! * **Costed.** [`cost`] counts parameters, MACs and FLOPs per node.

pub mod budget;
pub mod cost;
pub mod graph;
pub mod index;
pub mod names;
pub mod op;
pub mod print;
pub mod qonnx;
pub mod quant;
pub mod tensor;
pub mod types;
pub mod verify;

pub use cost::{NodeCost, graph_cost, node_cost};
pub use graph::{Graph, Node, NodeId, Value, ValueDef, ValueId};
pub use names::NameSet;
pub use op::{
    BinaryOp, Conv, ConvTranspose, CoordTransform, Gemm, NearestMode, Op, PadMode, Pool, ReduceOp,
    Resize, ResizeMode, SliceAxis, UnaryOp,
};
pub use print::print;
pub use qonnx::{Im2Col, IntQuant, MultiThreshold, RoundingMode, Trunc, TruncVersion};
pub use quant::{Quant, QuantParams, Rounding, floor_log2, pow2};
pub use tensor::{Tensor, TensorData, TensorError};
pub use types::{DType, Shape, TensorType, broadcast_shapes, broadcast_strides, numel, strides};
pub use verify::{Problem, VerifyError, verify};

/// Why the IR refuses an operation on a graph or a value.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum IrError {
    /// A node's inputs do not fit its op, or its outputs would be absurdly large.
    #[error("node {node:?} ({op}): {message}")]
    Node {
        /// Node name.
        node: String,
        /// Op kind.
        op: String,
        /// What does not fit.
        message: String,
    },
    /// An op's inputs do not fit it (shape and type inference).
    #[error("{0}")]
    Infer(String),
    /// A type with more elements than any value may hold.
    #[error("{0}")]
    Size(String),
    /// A graph edit that would break the graph.
    #[error("{0}")]
    Edit(String),
    /// A quantisation annotation that does not fit its value.
    #[error("{0}")]
    Quant(String),
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> Graph {
        let mut g = Graph::new("tiny");
        let x = g.add_input("x", TensorType::f32(vec![1, 3, 8, 8]));
        let w = g.add_const("w", Tensor::from_f32(vec![4, 3, 3, 3], vec![0.5; 108]));
        let conv = Op::Conv(Conv {
            kernel: [3, 3],
            strides: [1, 1],
            pads: [1, 1, 1, 1],
            dilations: [1, 1],
            group: 1,
        });
        let (_, y) = g
            .add_node("conv0", conv, vec![x, w], vec!["y".into()])
            .unwrap();
        let (_, z) = g
            .add_node(
                "relu0",
                Op::Unary(UnaryOp::Relu),
                vec![y[0]],
                vec!["z".into()],
            )
            .unwrap();
        g.add_output(z[0]);
        g
    }

    #[test]
    fn tiny_graph_verifies_prints_and_costs() {
        let g = tiny();
        verify(&g).unwrap();
        let text = print(&g);
        assert!(text.contains("%y: f32[1,4,8,8] = Conv {kernel=3x3 stride=1x1 pads=1,1,1,1 dilation=1x1 group=1}(%x, %w)  # conv0"), "{text}");
        let c = graph_cost(&g);
        assert_eq!(c.params, 108);
        assert_eq!(c.macs, 4 * 64 * 27);
    }

    #[test]
    fn verifier_reports_wrong_types_and_cycles() {
        let mut g = tiny();
        let n = g.topo_order().unwrap()[0];
        *g.op_mut(n) = Op::Conv(Conv {
            kernel: [3, 3],
            strides: [2, 2],
            pads: [1, 1, 1, 1],
            dilations: [1, 1],
            group: 1,
        });
        let e = verify(&g).unwrap_err();
        assert!(e.to_string().contains("node \"conv0\" (Conv): output \"y\" is typed f32[1,4,8,8] but the op gives f32[1,4,4,4]"), "{e}");

        let mut g = tiny();
        let order = g.topo_order().unwrap();
        let z = g.node(order[1]).outputs[0];
        g.set_input(order[1], 0, z);
        assert!(verify(&g).unwrap_err().to_string().contains("cycle"));
    }

    #[test]
    fn quantisation_annotations_print_and_verify() {
        let mut g = tiny();
        let w = g
            .values()
            .find(|(_, v)| v.name == "w")
            .map(|(id, _)| id)
            .unwrap();
        g.value_mut(w).quant = Some(Quant::i8(QuantParams::PerAxis {
            axis: 0,
            scales: vec![0.5, 0.25, 0.125, 1.0],
            zero_points: vec![0; 4],
        }));
        let y = g.outputs()[0];
        g.value_mut(y).quant = Some(Quant::i8(QuantParams::PerTensor {
            scale: 0.02,
            zero_point: -128,
        }));
        verify(&g).unwrap();
        let text = print(&g);
        assert!(
            text.contains(
                "const %w: f32[4,3,3,3] i8:q(axis=0, scales=[0.5, 0.25, 0.125, 1.0], zps=[0, 0, 0, 0])"
            ),
            "{text}"
        );
        assert!(
            text.contains("%z: f32[1,4,8,8] i8:q(scale=0.02, zp=-128)"),
            "{text}"
        );
        // Three scales for four output channels, and a non-positive scale, are rejected.
        g.value_mut(w).quant = Some(Quant::i8(QuantParams::PerAxis {
            axis: 0,
            scales: vec![1.0; 3],
            zero_points: vec![0; 3],
        }));
        assert!(
            verify(&g)
                .unwrap_err()
                .to_string()
                .contains("3 scales and 3 zero points for axis 0 of length 4")
        );
        g.value_mut(w).quant = Some(Quant::i8(QuantParams::PowerOfTwo { fix_pos: 7 }));
        g.value_mut(y).quant = Some(Quant::i8(QuantParams::PerTensor {
            scale: 0.0,
            zero_point: 0,
        }));
        assert!(
            verify(&g)
                .unwrap_err()
                .to_string()
                .contains("scale 0 is not a positive finite number")
        );
        g.value_mut(y).quant = Some(Quant::i8(QuantParams::PerTensor {
            scale: 0.5,
            zero_point: 200,
        }));
        assert!(
            verify(&g)
                .unwrap_err()
                .to_string()
                .contains("zero point 200 is outside the i8 range -128..=127")
        );
        g.value_mut(y).quant = Some(Quant {
            dtype: DType::F32,
            params: QuantParams::PowerOfTwo { fix_pos: 3 },
        });
        assert!(
            verify(&g)
                .unwrap_err()
                .to_string()
                .contains("f32 is not an integer storage type")
        );
    }

    #[test]
    fn dead_node_removal_keeps_outputs() {
        let mut g = tiny();
        let x = g.inputs()[0];
        let (_, extra) = g
            .add_node(
                "unused",
                Op::Unary(UnaryOp::Tanh),
                vec![x],
                vec!["t".into()],
            )
            .unwrap();
        assert_eq!(g.use_count(extra[0]), 0);
        assert_eq!(g.remove_dead_nodes(), 1);
        verify(&g).unwrap();
        assert_eq!(g.node_count(), 2);
    }
}
