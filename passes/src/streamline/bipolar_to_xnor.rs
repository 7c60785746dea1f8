//! `bipolar-to-xnor`: a product of bipolar activations and bipolar weights becomes FINN's
//! XNOR-popcount (qonnx's `ConvertBipolarMatMulToXnorPopcount`). The activations' threshold
//! writes `{0, 1}` instead of `{−1, +1}` (`out_scale` 1, `out_bias` 0: FINN's `BINARY`),
//! the weights become `(w + 1)/2`, and the `MatMul` an `XnorPopcountMatMul`, whose count
//! `P` of agreeing positions gives the bipolar dot product back as `2P − K`; that `Mul` and
//! `Add` are absorbed by the next threshold (the pass runs before a second
//! `absorb-into-multithreshold`). Between the threshold and the product may sit transposes,
//! reshapes, unpadded `Im2Col`s and max pools, which treat `{0, 1}` as they treat
//! `{−1, +1}` (the map is increasing). Numerics: exact.

use super::{append, constant, edit_error, integer, only_reader};
use crate::{Pass, PassError};
use trellis_ir::{BinaryOp, DType, Graph, NodeId, Op, Tensor, ValueId};

const PASS: &str = "bipolar-to-xnor";

/// Turns bipolar × bipolar products into XNOR-popcount.
pub struct BipolarToXnor;

impl Pass for BipolarToXnor {
    fn name(&self) -> &'static str {
        PASS
    }

    fn run(&self, g: &mut Graph) -> Result<bool, PassError> {
        let mut changed = false;
        for n in crate::order(g)? {
            if g.contains_node(n) && g.node(n).op == Op::MatMul {
                changed |= convert(g, n)?;
            }
        }
        Ok(changed)
    }
}

/// The bipolar threshold feeding `v` through layout operations, and those values.
fn bipolar_source(g: &Graph, mut v: ValueId) -> Option<(NodeId, Vec<ValueId>)> {
    let mut path = Vec::new();
    loop {
        only_reader(g, v)?;
        let p = g.producer(v)?;
        let node = g.node(p);
        match &node.op {
            Op::MultiThreshold(mt)
                if mt.out_dtype == DType::Bipolar && mt.out_scale == 2.0 && mt.out_bias == -1.0 =>
            {
                return Some((p, path));
            }
            Op::Transpose { .. } | Op::Reshape { .. } | Op::MaxPoolNhwc(_) => {}
            Op::Im2Col(c) if c.pads.iter().all(|&x| x == 0) => {}
            _ => return None,
        }
        path.push(v);
        v = node.inputs[0];
    }
}

fn convert(g: &mut Graph, n: NodeId) -> Result<bool, PassError> {
    let node = g.node(n).clone();
    let w = node.inputs[1];
    let bipolar_weights = g
        .value(w)
        .quant
        .as_ref()
        .is_some_and(|q| q.dtype == DType::Bipolar && q.is_unit());
    let Some(wt) = g.const_of(w).cloned().filter(|_| bipolar_weights) else {
        return Ok(false);
    };
    let Some((mt, path)) = bipolar_source(g, node.inputs[0]) else {
        return Ok(false);
    };
    let binary = DType::int(1, false).expect("1 bit");
    if let Op::MultiThreshold(m) = g.op_mut(mt) {
        m.out_dtype = binary;
        m.out_scale = 1.0;
        m.out_bias = 0.0;
    }
    let mt_out = g.node(mt).outputs[0];
    for v in path.into_iter().chain([mt_out]) {
        g.value_mut(v).quant = Some(integer(binary));
    }
    let k = wt.shape[0];
    let bin: Vec<f32> = wt
        .as_f32()
        .unwrap_or_default()
        .iter()
        .map(|&x| (x + 1.0) * 0.5)
        .collect();
    let name = format!("{}.binary", g.value(w).name);
    let wc = constant(g, &name, Tensor::from_f32(wt.shape.clone(), bin));
    g.value_mut(wc).quant = Some(integer(binary));
    let base = g.value(node.outputs[0]).name.clone();
    let p = append(
        g,
        PASS,
        &format!("{base}.popcount"),
        Op::XnorPopcountMatMul,
        vec![node.inputs[0], wc],
    )?;
    let two = constant(g, &format!("{}.two", node.name), Tensor::scalar_f32(2.0));
    let minus_k = constant(
        g,
        &format!("{}.minus_k", node.name),
        Tensor::scalar_f32(-(k as f32)),
    );
    let doubled = append(
        g,
        PASS,
        &format!("{base}.doubled"),
        Op::Binary(BinaryOp::Mul),
        vec![p, two],
    )?;
    let y = append(
        g,
        PASS,
        &format!("{base}.bipolar"),
        Op::Binary(BinaryOp::Add),
        vec![doubled, minus_k],
    )?;
    g.replace_uses(node.outputs[0], y);
    g.remove_node(n)
        .map_err(|e| edit_error(PASS, &node.name, e))?;
    Ok(true)
}
