//! `quantize-tflite`: TFLite's int8 scheme.
//!
//! Activations are int8 per tensor and asymmetric: a range `[lo, hi]` widened to hold 0
//! gives `scale = (hi − lo) / 255`, `zp = clamp(round(−128 − lo / scale))`. LOGISTIC and
//! SOFTMAX outputs are fixed at (1/256, −128), TANH at (1/128, 0). Convolution weights are
//! symmetric per output channel in [−127, 127] (axis 0 of the IR's `[M, C/g, kh, kw]`,
//! which is the depthwise channel axis for a depthwise convolution); fully connected
//! weights per tensor. Biases are int32 with scale `s_in · s_w[c]`. Constant operands of
//! element-wise ops get their own asymmetric parameters. A node kept in float
//! (`--keep-float`) whose outputs are read only by float nodes, or returned by the graph,
//! leaves them in float. Changes no op.

use super::{
    Groups, QuantizeOptions, activations, observed, symmetric_scales, weight_axis, weight_quant,
};
use crate::calibrate::{Calibration, Range};
use crate::{Pass, PassError};
use std::collections::{BTreeSet, HashMap};
use trellis_ir::{DType, Graph, Op, Quant, QuantParams, UnaryOp, ValueId};

/// The TFLite int8 quantisation pass.
pub struct QuantizeTflite<'a> {
    /// Calibration statistics.
    pub calibration: &'a Calibration,
    /// Shared options.
    pub options: QuantizeOptions,
}

/// TFLite's asymmetric int8 parameters for a range (0 always representable). A range
/// that never left zero (a dead channel group) gets [0, 1]: a tiny scale would only make
/// the next layer's requantisation multiplier huge, which XNNPACK refuses to prepare.
pub fn asymmetric_int8(r: Range) -> QuantParams {
    let lo = r.lo.min(0.0) as f64;
    let mut hi = r.hi.max(0.0) as f64;
    if hi - lo < 1e-12 {
        hi = lo + 1.0;
    }
    let scale = ((hi - lo) / 255.0) as f32;
    let zp = (-128.0 - lo / scale as f64).round().clamp(-128.0, 127.0) as i32;
    QuantParams::PerTensor {
        scale,
        zero_point: zp,
    }
}

/// The fixed output parameters TFLite requires for `op`, if any.
pub fn fixed_output(op: &Op) -> Option<QuantParams> {
    let (scale, zero_point) = match op {
        Op::Unary(UnaryOp::Sigmoid) | Op::Softmax { .. } => (1.0 / 256.0, -128),
        Op::Unary(UnaryOp::Tanh) => (1.0 / 128.0, 0),
        _ => return None,
    };
    Some(QuantParams::PerTensor { scale, zero_point })
}

/// The values whose parameters TFLite fixes (LOGISTIC, SOFTMAX, TANH outputs).
fn fixed_outputs(g: &Graph) -> Result<HashMap<ValueId, QuantParams>, PassError> {
    let mut fixed = HashMap::new();
    for n in crate::order(g)? {
        if let Some(p) = fixed_output(&g.node(n).op) {
            fixed.insert(g.node(n).outputs[0], p);
        }
    }
    Ok(fixed)
}

/// The range each activation gets when the values TFLite makes share parameters (with the
/// nodes in `keep` joining no group) take the union of their members' calibrated ranges:
/// per activation, its group's range; values with fixed parameters or never observed are
/// absent.
pub(crate) fn group_ranges(
    g: &Graph,
    calibration: &Calibration,
    options: &QuantizeOptions,
    keep: &BTreeSet<String>,
) -> Result<HashMap<ValueId, Range>, PassError> {
    let fixed = fixed_outputs(g)?;
    let fixed_ids: BTreeSet<ValueId> = fixed.keys().copied().collect();
    let mut groups = Groups::new(g, &fixed_ids, keep)?;
    let acts = activations(g)?;
    let classes = groups.classes(&acts);
    let mut ranges: HashMap<ValueId, Range> = HashMap::new();
    for &v in &acts {
        if groups.is_rangeless(v) || fixed.contains_key(&v) {
            continue;
        }
        if let Some(r) = observed(calibration, g, v, options) {
            let root = classes[&v];
            let merged = ranges.get(&root).map_or(r, |m: &Range| m.union(r));
            ranges.insert(root, merged);
        }
    }
    Ok(acts
        .iter()
        .filter(|v| !fixed.contains_key(v))
        .filter_map(|&v| ranges.get(&classes[&v]).map(|&r| (v, r)))
        .collect())
}

impl Pass for QuantizeTflite<'_> {
    fn name(&self) -> &'static str {
        "quantize-tflite"
    }

    fn run(&self, g: &mut Graph) -> Result<bool, PassError> {
        super::clear(g);
        let order = crate::order(g)?;
        let keep = &self.options.keep_float;
        let fixed = fixed_outputs(g)?;
        let ranges = group_ranges(g, self.calibration, &self.options, keep)?;
        for v in activations(g)? {
            let params = match fixed.get(&v) {
                Some(p) => Some(p.clone()),
                None => ranges.get(&v).map(|&r| asymmetric_int8(r)),
            };
            g.value_mut(v).quant = params.map(Quant::i8);
        }
        // A node kept in float whose outputs only float nodes read (or that the graph
        // returns) hands them on in float: no QUANTIZE after it.
        for &n in &order {
            let node = g.node(n).clone();
            if !keep.contains(&node.name) {
                continue;
            }
            for o in node.outputs {
                let readers_float = g
                    .uses(o)
                    .iter()
                    .all(|(r, _)| keep.contains(&g.node(*r).name));
                if readers_float || g.outputs().contains(&o) && g.uses(o).is_empty() {
                    g.value_mut(o).quant = None;
                }
            }
        }
        // Weights, biases and constant operands.
        for &n in &order {
            let node = g.node(n).clone();
            if keep.contains(&node.name) {
                continue;
            }
            if let Some((w, axis)) = weight_axis(g, n) {
                let per_channel = matches!(node.op, Op::Conv(_));
                let axis = per_channel.then_some(axis);
                let t = g.value(w).constant().unwrap().clone();
                let Some(x) = t.as_f32() else { continue };
                let scales = symmetric_scales(x, &t.shape, axis, 127.0);
                let wq = weight_quant(scales.clone(), axis, DType::I8);
                g.value_mut(w).quant = Some(wq);
                if let (Some(&b), Some(QuantParams::PerTensor { scale: s_in, .. })) = (
                    node.inputs.get(2),
                    g.value(node.inputs[0]).quant.as_ref().map(|q| &q.params),
                ) && g.value(b).constant().is_some()
                    && g.value(b).ty.rank() == 1
                {
                    let channels = g.value(b).ty.numel();
                    let bs: Vec<f32> = (0..channels)
                        .map(|c| s_in * scales[if scales.len() == 1 { 0 } else { c }])
                        .collect();
                    g.value_mut(b).quant = Some(Quant {
                        dtype: DType::I32,
                        params: QuantParams::PerAxis {
                            axis: 0,
                            zero_points: vec![0; channels],
                            scales: bs,
                        },
                    });
                }
                continue;
            }
            if matches!(node.op, Op::Binary(_)) {
                for &i in &node.inputs {
                    if let Some(t) = g.value(i).constant().cloned()
                        && let Some(x) = t.as_f32()
                    {
                        let (lo, hi) = x
                            .iter()
                            .fold((0f32, 0f32), |(a, b), &v| (a.min(v), b.max(v)));
                        g.value_mut(i).quant = Some(Quant::i8(asymmetric_int8(Range { lo, hi })));
                    }
                }
            }
        }
        Ok(true)
    }
}
