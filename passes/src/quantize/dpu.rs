//! `quantize-dpu`: the Vitis AI DPU's power-of-two scheme.
//!
//! Every tensor is int8 `q · 2^-p` per tensor. Activation positions come from the "diffs"
//! search (the modal position over calibration batches) or, for the other observers, from
//! the largest position whose range holds the calibrated one; they are capped at 12.
//! Weights and biases (8-bit, like the activations) get their own "diffs" position,
//! searched with round-half-away. Then the DPU's shift rules are enforced:
//!
//! * a convolution's `shift_cut = p_w + p_in − p_out` lies in [0, 16] (a negative shift
//!   lowers the output position, one above 16 lowers the weights');
//! * its bias shift `p_w + p_in − p_b` lies in [shift_cut − 16, 16];
//! * every input of a concatenation, pool, reshape or resize shares its output's position,
//!   and a ReLU shares its producer's (the DPU fuses it);
//! * a hard-sigmoid's output position is at least 7 and its input's at least 0.
//!
//! The head's tail (what follows the last weighted layer: a detector's reshapes,
//! transposes and concatenations) is left in float, as Vitis AI runs it on the CPU.
//!
//! Changes no op: the DPU's LeakyReLU slope (26/256) is `legalize-dpu`'s, before
//! calibration.

use super::{Groups, QuantizeOptions, activations, observed, weight_axis};
use crate::calibrate::observers::{MAX_FIX_POS, diffs_fix_pos};
use crate::calibrate::{Calibration, Method, Range};
use crate::{Pass, PassError};
use std::collections::{BTreeSet, HashMap};
use trellis_ir::{Graph, Op, Quant, QuantParams, Rounding, ValueId};

pub use crate::legalize_dpu::DPU_LEAKY_ALPHA;

/// The DPU quantisation pass.
pub struct QuantizeDpu<'a> {
    /// Calibration statistics.
    pub calibration: &'a Calibration,
    /// Shared options.
    pub options: QuantizeOptions,
}

/// The largest position whose int8 range holds `r` (Vitis AI's "maxmin" rule).
pub fn fix_pos_for_range(r: Range) -> i32 {
    let step = (r.lo as f64 / -128.5).max(r.hi as f64 / 127.5);
    let fp = if step > f32::MIN_POSITIVE as f64 {
        trellis_ir::floor_log2(1.0 / step).unwrap_or(18)
    } else {
        18
    };
    fp.min(MAX_FIX_POS)
}

fn p2(fix_pos: i32) -> Quant {
    Quant::i8(QuantParams::PowerOfTwo { fix_pos })
}

impl Pass for QuantizeDpu<'_> {
    fn name(&self) -> &'static str {
        "quantize-dpu"
    }

    fn run(&self, g: &mut Graph) -> Result<bool, PassError> {
        super::clear(g);
        let keep = &self.options.keep_float;
        let order = crate::order(g)?;
        // The head's tail runs on the CPU in float, as Vitis AI partitions it: the last
        // convolutions keep their own positions and their outputs are dequantised there.
        let tail: BTreeSet<ValueId> = super::tail_nodes(g)?
            .into_iter()
            .flat_map(|n| g.node(n).outputs.clone())
            .collect();
        let cpu: BTreeSet<String> = keep
            .iter()
            .cloned()
            .chain(
                super::tail_nodes(g)?
                    .into_iter()
                    .map(|n| g.node(n).name.clone()),
            )
            .collect();
        let keep = &cpu;
        let mut groups = Groups::new(g, &BTreeSet::new(), keep)?;
        let acts: Vec<ValueId> = activations(g)?
            .into_iter()
            .filter(|v| !tail.contains(v))
            .collect();
        let classes = groups.classes(&acts);
        let mut group_fp: HashMap<ValueId, i32> = HashMap::new();
        for &v in &acts {
            if groups.is_rangeless(v) {
                continue;
            }
            let name = &g.value(v).name;
            let fp = if self.options.method == Method::Diffs {
                self.calibration.fix_pos(name)
            } else {
                observed(self.calibration, g, v, &self.options).map(fix_pos_for_range)
            };
            if let Some(fp) = fp {
                let root = classes[&v];
                let e = group_fp.entry(root).or_insert(fp);
                *e = (*e).min(fp);
            }
        }
        // Hard-sigmoid constraints.
        for &n in &order {
            let node = g.node(n);
            if matches!(node.op, Op::HardSigmoid { .. }) {
                if let Some(fp) = classes
                    .get(&node.outputs[0])
                    .and_then(|r| group_fp.get_mut(r))
                {
                    *fp = (*fp).max(7);
                }
                if let Some(fp) = classes
                    .get(&node.inputs[0])
                    .and_then(|r| group_fp.get_mut(r))
                {
                    *fp = (*fp).max(0);
                }
            }
        }
        // Weights and biases: their own diffs positions.
        let tensor_fp = |g: &Graph, v: ValueId| -> Option<i32> {
            let t = g.value(v).constant()?;
            Some(diffs_fix_pos(t.as_f32()?, 5, Rounding::HalfAwayFromZero))
        };
        let mut weight_fp: HashMap<ValueId, i32> = HashMap::new();
        let mut bias_fp: HashMap<ValueId, i32> = HashMap::new();
        let mut weighted = Vec::new();
        for &n in &order {
            if keep.contains(&g.node(n).name) {
                continue;
            }
            if let Some((w, _)) = weight_axis(g, n) {
                if let Some(fp) = tensor_fp(g, w) {
                    weight_fp.insert(w, fp);
                }
                if let Some(&b) = g.node(n).inputs.get(2)
                    && let Some(fp) = tensor_fp(g, b)
                {
                    bias_fp.insert(b, fp);
                }
                weighted.push(n);
            }
        }
        // Shift constraints, to a fixed point (each step only lowers a position).
        for _ in 0..32 {
            let mut changed = false;
            for &n in &weighted {
                let node = g.node(n);
                let (x, y, w) = (node.inputs[0], node.outputs[0], node.inputs[1]);
                let (Some(&rx), Some(&ry)) = (classes.get(&x), classes.get(&y)) else {
                    continue;
                };
                let (Some(&pin), Some(&pout), Some(&pw)) =
                    (group_fp.get(&rx), group_fp.get(&ry), weight_fp.get(&w))
                else {
                    continue;
                };
                let cut = pw + pin - pout;
                if cut < 0 {
                    group_fp.insert(ry, pw + pin);
                    changed = true;
                } else if cut > 16 {
                    weight_fp.insert(w, pout - pin + 16);
                    changed = true;
                }
            }
            if !changed {
                break;
            }
        }
        for &n in &weighted {
            let node = g.node(n);
            let (x, y, w) = (node.inputs[0], node.outputs[0], node.inputs[1]);
            let Some(&b) = node.inputs.get(2) else {
                continue;
            };
            let (Some(pin), Some(pout), Some(&pw), Some(pb)) = (
                classes.get(&x).and_then(|r| group_fp.get(r)),
                classes.get(&y).and_then(|r| group_fp.get(r)),
                weight_fp.get(&w),
                bias_fp.get_mut(&b),
            ) else {
                continue;
            };
            let cut = pw + pin - pout;
            let shift = pw + pin - *pb;
            if shift > 16 {
                *pb = pw + pin - 16;
            } else if shift < cut - 16 {
                *pb = pw + pin - (cut - 16);
            }
        }
        for &v in &acts {
            if let Some(&fp) = classes.get(&v).and_then(|r| group_fp.get(r)) {
                g.value_mut(v).quant = Some(p2(fp));
            }
        }
        for (v, fp) in weight_fp.into_iter().chain(bias_fp) {
            g.value_mut(v).quant = Some(p2(fp));
        }
        // Constant operands of element-wise ops.
        for &n in &order {
            if keep.contains(&g.node(n).name) || !matches!(g.node(n).op, Op::Binary(_)) {
                continue;
            }
            for i in g.node(n).inputs.clone() {
                if let Some(fp) = tensor_fp(g, i) {
                    g.value_mut(i).quant = Some(p2(fp));
                }
            }
        }
        Ok(true)
    }
}
