//! `quantize-tensorrt`: TensorRT's explicit int8 scheme.
//!
//! Activations are symmetric per tensor (`scale = amax / 127`, zero point 0) and carry a
//! Q/DQ pair only where TensorRT's placement guidance puts one: on the data input of every
//! Conv, ConvTranspose, Gemm and MatMul (never on their outputs); on the inputs and the
//! output of Concat, AveragePool and GlobalAveragePool; on the skip branch of a residual
//! Add (the input not produced by a convolution, when the other one is). Weights are int8
//! symmetric per output channel; biases stay float. What follows the last weighted layer
//! (the detection head's tail) stays in float. Changes no op.

use super::{QuantizeOptions, activations, observed};
use crate::calibrate::{Calibration, Range};
use crate::{Pass, PassError};
use std::collections::BTreeSet;
use trellis_ir::{BinaryOp, DType, Graph, Op, Quant, QuantParams, ValueId};

/// The TensorRT int8 quantisation pass.
pub struct QuantizeTensorrt<'a> {
    /// Calibration statistics.
    pub calibration: &'a Calibration,
    /// Shared options.
    pub options: QuantizeOptions,
}

/// The activation values that get a Q/DQ pair.
pub fn qdq_points(
    g: &Graph,
    keep_float: &BTreeSet<String>,
) -> Result<BTreeSet<ValueId>, PassError> {
    let mut points = BTreeSet::new();
    let is_act = |v: ValueId| g.value(v).constant().is_none() && g.value(v).ty.dtype == DType::F32;
    let weighted = |v: ValueId| {
        g.producer(v).is_some_and(|p| {
            matches!(
                g.node(p).op,
                Op::Conv(_) | Op::ConvTranspose(_) | Op::Gemm(_) | Op::MatMul
            )
        })
    };
    let tail = super::tail_nodes(g)?;
    for n in crate::order(g)? {
        let node = g.node(n);
        if keep_float.contains(&node.name) {
            continue;
        }
        match &node.op {
            Op::Conv(_) | Op::ConvTranspose(_) | Op::Gemm(_) | Op::MatMul
                if is_act(node.inputs[0]) =>
            {
                points.insert(node.inputs[0]);
            }
            Op::Concat { .. } | Op::AveragePool { .. } | Op::GlobalAveragePool
                if !tail.contains(&n) =>
            {
                points.extend(node.inputs.iter().copied().filter(|&v| is_act(v)));
                points.extend(node.outputs.iter().copied().filter(|&v| is_act(v)));
            }
            Op::Binary(BinaryOp::Add) if node.inputs.len() == 2 => {
                let (a, b) = (node.inputs[0], node.inputs[1]);
                if is_act(a) && is_act(b) {
                    match (weighted(a), weighted(b)) {
                        (true, false) => {
                            points.insert(b);
                        }
                        (false, true) => {
                            points.insert(a);
                        }
                        _ => {}
                    }
                }
            }
            _ => {}
        }
    }
    Ok(points)
}

/// The per-tensor scales of TensorRT's implicit calibration cache for an annotated graph:
/// every float32 activation (graph inputs, then node outputs in topological order) except
/// the outputs of the head's tail and of `keep_float` nodes, which TensorRT then keeps in
/// float (it gives a tensor without a range no int8 kernel). At a Q/DQ point the scale is
/// the annotation's, so both int8 artefacts quantise that tensor identically; elsewhere
/// it is `amax / 127` of the calibrated range (1 for a tensor that was never non-zero).
pub fn cache_scales(
    g: &Graph,
    calibration: &Calibration,
    options: &QuantizeOptions,
) -> Result<Vec<(String, f32)>, PassError> {
    let tail = super::tail_nodes(g)?;
    let skipped: BTreeSet<ValueId> = crate::order(g)?
        .into_iter()
        .filter(|n| tail.contains(n) || options.keep_float.contains(&g.node(*n).name))
        .flat_map(|n| g.node(n).outputs.clone())
        .collect();
    Ok(activations(g)?
        .into_iter()
        .filter(|v| !skipped.contains(v))
        .filter_map(|v| {
            let scale = match &g.value(v).quant {
                Some(Quant {
                    params: QuantParams::PerTensor { scale, .. },
                    ..
                }) => *scale,
                _ => symmetric_scale(observed(calibration, g, v, options)?),
            };
            Some((g.value(v).name.clone(), scale))
        })
        .collect())
}

/// TensorRT's symmetric int8 scale for a range: `amax / 127` (1 for a range that never
/// left zero).
fn symmetric_scale(r: Range) -> f32 {
    let amax = r.amax();
    if amax > 0.0 { amax / 127.0 } else { 1.0 }
}

/// The annotation TensorRT's scheme gives an activation of range `r`.
pub fn activation_quant(r: Range) -> Quant {
    Quant::i8(QuantParams::PerTensor {
        scale: symmetric_scale(r),
        zero_point: 0,
    })
}

impl Pass for QuantizeTensorrt<'_> {
    fn name(&self) -> &'static str {
        "quantize-tensorrt"
    }

    fn run(&self, g: &mut Graph) -> Result<bool, PassError> {
        super::clear(g);
        let points = qdq_points(g, &self.options.keep_float)?;
        for v in activations(g)? {
            if !points.contains(&v) {
                continue;
            }
            if let Some(r) = observed(self.calibration, g, v, &self.options) {
                g.value_mut(v).quant = Some(activation_quant(r));
            }
        }
        super::annotate_weights_per_channel(g, &self.options.keep_float, 127.0, DType::I8)?;
        Ok(true)
    }
}
