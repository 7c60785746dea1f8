//! `transpose-to-input`: a layout `Transpose` right after a graph input's shared-threshold
//! `MultiThreshold` moves in front of it, onto the input itself. A multi-threshold with one
//! threshold set for every channel is elementwise, so it commutes with any transposition;
//! moved, the NCHW → NHWC transpose becomes the first node of the graph, which a FINN
//! accelerator leaves to its host (FINN's `InferShuffle` skips the first `Transpose`), and
//! the accelerator's first layer thresholds the image in the NHWC order it streams.
//! Numerics: unchanged.

use super::edit_error;
use crate::{Pass, PassError};
use trellis_ir::{Graph, Op};

const PASS: &str = "transpose-to-input";

/// Moves an input's layout transpose in front of its elementwise threshold.
pub struct TransposeToInput;

impl Pass for TransposeToInput {
    fn name(&self) -> &'static str {
        PASS
    }

    fn run(&self, g: &mut Graph) -> Result<bool, PassError> {
        let mut changed = false;
        for input in g.inputs().to_vec() {
            let [(mt, 0)] = g.uses(input)[..] else {
                continue;
            };
            let node = g.node(mt).clone();
            let Op::MultiThreshold(params) = node.op else {
                continue;
            };
            let shared = g
                .const_of(node.inputs[1])
                .is_some_and(|t| t.shape.first() == Some(&1));
            let out = node.outputs[0];
            let [(tr, 0)] = g.uses(out)[..] else {
                continue;
            };
            let Op::Transpose { perm } = g.node(tr).op.clone() else {
                continue;
            };
            if !shared || g.outputs().contains(&out) {
                continue;
            }
            let tr_node = g.node(tr).clone();
            let tr_out = tr_node.outputs[0];
            let name = g.value(input).name.clone();
            // input -> Transpose -> MultiThreshold, the threshold's output keeping the type
            // the transpose's output had
            let moved_name = g.fresh_name(&format!("{name}.nhwc"));
            let (_, t_outs) = g
                .add_node(
                    format!("{}/moved", tr_node.name),
                    Op::Transpose { perm: perm.clone() },
                    vec![input],
                    vec![moved_name],
                )
                .map_err(|e| edit_error(PASS, &tr_node.name, e))?;
            let channel_axis = perm
                .iter()
                .position(|&p| p == params.channel_axis)
                .unwrap_or(params.channel_axis);
            let mut moved = params;
            moved.channel_axis = channel_axis;
            let mt_name = g.fresh_name(&format!("{}.thresholded", g.value(tr_out).name));
            let (_, m_outs) = g
                .add_node(
                    format!("{}.nhwc", node.name),
                    Op::MultiThreshold(moved),
                    vec![t_outs[0], node.inputs[1]],
                    vec![mt_name],
                )
                .map_err(|e| edit_error(PASS, &node.name, e))?;
            let quant = g.value(tr_out).quant.clone();
            g.value_mut(m_outs[0]).quant = quant;
            g.replace_uses(tr_out, m_outs[0]);
            g.remove_node(tr)
                .map_err(|e| edit_error(PASS, &tr_node.name, e))?;
            g.remove_node(mt)
                .map_err(|e| edit_error(PASS, &node.name, e))?;
            changed = true;
        }
        Ok(changed)
    }
}
