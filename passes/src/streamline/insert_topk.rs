//! `insert-topk`: a classifier's logits become its class, as a FINN accelerator's last layer
//! (`LabelSelect`) gives it: a `TopK` with `k = 1` on the `[N, classes]` output, whose
//! indices are the graph's output (FINN's `InsertTopK`). A positive scalar `Mul` and a
//! scalar `Add` in front of it change no ranking and are dropped (FINN's
//! `AbsorbScalarMulAddIntoTopK`), so a classifier whose head has no per-class bias ends
//! fully integer. Only for one output of rank 2 with at least two classes. Numerics: the
//! output is the class index instead of the logits (the index of the first largest logit;
//! distinct integer accumulators stay distinct under a positive scale).

use super::edit_error;
use crate::{Pass, PassError};
use trellis_ir::{BinaryOp, Graph, Op};

const PASS: &str = "insert-topk";

/// Makes a classifier output its top-1 class.
pub struct InsertTopk;

impl Pass for InsertTopk {
    fn name(&self) -> &'static str {
        PASS
    }

    fn run(&self, g: &mut Graph) -> Result<bool, PassError> {
        let [out] = g.outputs()[..] else {
            return Ok(false);
        };
        let ty = g.value(out).ty.clone();
        if ty.rank() != 2 || ty.shape[1] < 2 || !ty.dtype.is_float() {
            return Ok(false);
        }
        // drop a tail of positive scalar Muls and scalar Adds (they keep the order)
        let mut v = out;
        let mut dropped = Vec::new();
        while let Some(p) = g.producer(v) {
            let node = g.node(p);
            let scalar = |i: usize| {
                g.const_of(node.inputs[i])
                    .filter(|t| t.numel() == 1)
                    .and_then(|t| t.as_f32().map(|x| x[0]))
            };
            let keeps_order = match node.op {
                Op::Binary(BinaryOp::Mul) => scalar(1).is_some_and(|a| a > 0.0),
                Op::Binary(BinaryOp::Add) => scalar(1).is_some_and(f32::is_finite),
                _ => false,
            };
            if !keeps_order || g.uses(v).len() > 1 || (v != out && g.outputs().contains(&v)) {
                break;
            }
            dropped.push(p);
            v = node.inputs[0];
        }
        let base = g.value(out).name.clone();
        let op = Op::TopK {
            k: 1,
            axis: 1,
            largest: true,
            sorted: true,
        };
        let name = g.fresh_name(&format!("{base}.top1"));
        let idx_name = g.fresh_name(&format!("{base}.class"));
        let (topk, outs) = g
            .add_node(format!("{name}/op"), op, vec![v], vec![name, idx_name])
            .map_err(|e| edit_error(PASS, &base, e))?;
        g.replace_uses(out, outs[1]);
        g.set_input(topk, 0, v); // when nothing was dropped, v is the old output itself
        for p in dropped {
            let n = g.node(p).name.clone();
            if g.use_count(g.node(p).outputs[0]) == 0 {
                g.remove_node(p).map_err(|e| edit_error(PASS, &n, e))?;
            }
        }
        Ok(true)
    }
}
