//! `quant-act-to-multithreshold`: a QONNX quantiser of an activation (`Quant`,
//! `BipolarQuant` or `Trunc` whose data input is computed) becomes a `MultiThreshold`
//! giving the integer it selects, then a `Mul` by its (output) scale.
//!
//! Each threshold is the least f32 at which the quantiser reaches the next integer,
//! found by searching the f32 numbers with the quantiser itself (qonnx's steps: divide by
//! the scale, add the zero point, clamp, round), so the thresholds reproduce it exactly on
//! every f32 input, whatever its rounding mode — FINN's `scale · (t + ½)` formula rounds
//! ties up, which a `ROUND` (ties to even) quantiser does not. The `MultiThreshold` counts
//! from the range's low end (`out_bias = min − zero point`); a 1-bit signed quantiser and
//! `BipolarQuant` give FINN's bipolar form (one threshold, `out_scale` 2, `out_bias` −1).
//!
//! A `Trunc` (Brevitas' truncating average pool: shift the integers right by
//! `log2(out_scale / scale)` bits, round, clamp) is searched the same way with qonnx's
//! steps for it; its output integers are those of its output bit width.
//!
//! Refused, by node: a scale that is not positive and finite, scales or zero points that
//! vary along other axes than the channels (axis 1), a zero point that is not one integer
//! (or, for `Trunc`, not zero), a version-1 `Trunc` (its output is not clamped to a range).

use super::{along, constant, edit_error, insert_after, int_type, least_f32, node_error, per_axis};
use crate::{Pass, PassError};
use trellis_interp::qonnx::round;
use trellis_ir::{
    BinaryOp, DType, Graph, IntQuant, MultiThreshold, Node, NodeId, Op, Tensor, TruncVersion,
};

const PASS: &str = "quant-act-to-multithreshold";

/// Replaces activation quantisers by thresholds and a scale.
pub struct QuantActToMultithreshold;

impl Pass for QuantActToMultithreshold {
    fn name(&self) -> &'static str {
        PASS
    }

    fn run(&self, g: &mut Graph) -> Result<bool, PassError> {
        let mut changed = false;
        for n in crate::order(g)? {
            let node = g.node(n).clone();
            let quant = match node.op {
                Op::Quant(q) => Some(q),
                Op::BipolarQuant => None,
                Op::Trunc(_) => {
                    changed |= trunc_to_multithreshold(g, n)?;
                    continue;
                }
                _ => continue,
            };
            let x = node.inputs[0];
            if g.const_of(x).is_some() {
                continue; // a weight: fold-quant-weights' work
            }
            let fail = |m: String| node_error(PASS, &node.name, m);
            let shape = g.value(x).ty.shape.clone();
            let axis = usize::from(shape.len() > 1);
            let param = |i: usize, what: &str| channel_param(g, &node, i, what, &shape, axis);
            let scale = param(1, "scale")?;
            positive(&node, &scale)?;
            let (zero, bits) = match quant {
                Some(_) => {
                    let z = param(2, "zero point")?;
                    let b = g
                        .const_of(node.inputs[3])
                        .ok_or_else(|| fail("its bit width is computed".into()))?
                        .to_f64_vec()[0] as u32;
                    if z.iter().any(|&v| v != z[0] || v.fract() != 0.0) {
                        return Err(fail(
                            "its zero point is not one integer for all channels".into(),
                        ));
                    }
                    (z[0], b)
                }
                None => (0.0, 1),
            };
            let bipolar = bits == 1 && quant.is_none_or(|q| q.signed);
            let (mt, rows) = if bipolar {
                let rows = scale
                    .iter()
                    .map(|&s| vec![least_f32(|v| v / s + zero >= 0.0).unwrap_or(f32::INFINITY)])
                    .collect();
                let mt = MultiThreshold {
                    out_dtype: DType::Bipolar,
                    out_scale: 2.0,
                    out_bias: -1.0,
                    channel_axis: axis,
                };
                (mt, rows)
            } else {
                let q = quant.expect("not bipolar: a Quant");
                let (lo, hi) = q.range(bits);
                let rows = scale
                    .iter()
                    .map(|&s| levels(&q, s, zero, lo as f32, hi as f32))
                    .collect();
                let (blo, bhi) = (lo - zero as f64, hi - zero as f64);
                let out_dtype = int_type(blo, bhi)
                    .ok_or_else(|| fail(format!("its range {blo}..={bhi} has no integer type")))?;
                let mt = MultiThreshold {
                    out_dtype,
                    out_scale: 1.0,
                    out_bias: blo as f32,
                    channel_axis: axis,
                };
                (mt, rows)
            };
            replace_by_thresholds(g, n, mt, rows, scale)?;
            changed = true;
        }
        Ok(changed)
    }
}

/// The thresholds of one channel: for each integer above the range's low end, the least
/// f32 the quantiser maps to it or higher.
fn levels(q: &IntQuant, s: f32, z: f32, lo: f32, hi: f32) -> Vec<f32> {
    let level = |v: f32| {
        let mut y = v / s + z;
        if y > hi {
            y = hi;
        }
        if y < lo {
            y = lo;
        }
        round(q.rounding, y)
    };
    let n = (hi - lo) as usize;
    (1..=n)
        .map(|k| {
            let target = lo + k as f32;
            least_f32(|v| level(v) >= target).unwrap_or(f32::INFINITY)
        })
        .collect()
}

/// Input `i` of a quantiser `node` as one value per channel (`axis` of `shape`), or the
/// refusal naming it (`what`) when it is computed or varies along another axis.
fn channel_param(
    g: &Graph,
    node: &Node,
    i: usize,
    what: &str,
    shape: &[usize],
    axis: usize,
) -> Result<Vec<f32>, PassError> {
    let fail = |m: String| node_error(PASS, &node.name, m);
    let t = g
        .const_of(node.inputs[i])
        .ok_or_else(|| fail(format!("its {what} is computed, not a constant")))?;
    per_axis(t, shape, axis).ok_or_else(|| {
        fail(format!(
            "its {what} varies along an axis other than the channels (axis {axis})"
        ))
    })
}

/// Refuses a quantiser `node` whose scales are not all positive and finite.
fn positive(node: &Node, scales: &[f32]) -> Result<(), PassError> {
    match scales.iter().find(|s| !(s.is_finite() && **s > 0.0)) {
        Some(s) => Err(node_error(
            PASS,
            &node.name,
            format!("its scale {s} is not positive and finite"),
        )),
        None => Ok(()),
    }
}

/// Replaces quantiser `n` by `mt` counting its data input against the thresholds `rows`
/// (one per channel), then a `Mul` by `scale` (per channel) unless it is all ones.
fn replace_by_thresholds(
    g: &mut Graph,
    n: NodeId,
    mt: MultiThreshold,
    rows: Vec<Vec<f32>>,
    scale: Vec<f32>,
) -> Result<(), PassError> {
    let node = g.node(n).clone();
    let (x, y) = (node.inputs[0], node.outputs[0]);
    let rank = g.value(x).ty.shape.len();
    let t = constant(
        g,
        &format!("{}.thresholds", node.name),
        threshold_tensor(rows),
    );
    let base = g.value(y).name.clone();
    let out_name = g.fresh_name(&format!("{base}.int"));
    let (_, outs) = g
        .add_node(
            node.name.clone() + "/thresholds",
            Op::MultiThreshold(mt),
            vec![x, t],
            vec![out_name],
        )
        .map_err(|e| edit_error(PASS, &node.name, e))?;
    g.value_mut(outs[0]).quant = Some(super::integer(mt.out_dtype));
    g.replace_uses(y, outs[0]);
    if scale.iter().any(|&s| s != 1.0) {
        let sc = constant(
            g,
            &format!("{}.scale", node.name),
            along(scale, rank, mt.channel_axis),
        );
        insert_after(
            g,
            PASS,
            outs[0],
            &format!("{base}.scaled"),
            Op::Binary(BinaryOp::Mul),
            vec![sc],
        )?;
    }
    g.remove_node(n)
        .map_err(|e| edit_error(PASS, &node.name, e))?;
    Ok(())
}

/// `[C, N]` thresholds, or `[1, N]` when every channel has the same.
fn threshold_tensor(rows: Vec<Vec<f32>>) -> Tensor {
    let n = rows[0].len();
    if rows.iter().all(|r| r == &rows[0]) {
        return Tensor::from_f32(vec![1, n], rows[0].clone());
    }
    let c = rows.len();
    Tensor::from_f32(vec![c, n], rows.concat())
}

/// A `Trunc` of an activation becomes thresholds on its input and a `Mul` by its output
/// scale.
fn trunc_to_multithreshold(g: &mut Graph, n: NodeId) -> Result<bool, PassError> {
    let node = g.node(n).clone();
    let Op::Trunc(t) = &node.op else {
        return Ok(false);
    };
    let x = node.inputs[0];
    if g.const_of(x).is_some() {
        return Ok(false);
    }
    let fail = |m: String| node_error(PASS, &node.name, m);
    let TruncVersion::V2 { signed, narrow } = t.version else {
        return Err(fail(
            "a version-1 Trunc (qonnx.custom_op.general opset 1) does not clamp its output to a range; only version 2 is streamlined".into(),
        ));
    };
    let shape = g.value(x).ty.shape.clone();
    let axis = usize::from(shape.len() > 1);
    let param = |i: usize, what: &str| channel_param(g, &node, i, what, &shape, axis);
    let (scale, zero, out_scale) = (
        param(1, "scale")?,
        param(2, "zero point")?,
        param(4, "output scale")?,
    );
    positive(&node, &scale)?;
    positive(&node, &out_scale)?;
    if zero.iter().any(|&z| z != 0.0) {
        return Err(fail("its zero point is not zero".into()));
    }
    let bits = g
        .const_of(node.inputs[5])
        .ok_or_else(|| fail("its output bit width is computed".into()))?
        .to_f64_vec()[0] as u32;
    let q = IntQuant {
        signed,
        narrow,
        rounding: t.rounding,
    };
    let (lo, hi) = q.range(bits);
    let (lo_f, hi_f) = (lo as f32, hi as f32);
    let rows = scale
        .iter()
        .zip(&out_scale)
        .map(|(&s, &os)| {
            // qonnx: round(x / s), divided by 2^round(log2(os / s)), clamped, rounded
            let shift = libm::powf(2.0, libm::log2f(os / s).round_ties_even());
            let level = |v: f32| {
                let y = ((v / s).round_ties_even() / shift).clamp(lo_f, hi_f);
                round(t.rounding, y)
            };
            (1..=(hi - lo) as usize)
                .map(|k| least_f32(|v| level(v) >= lo_f + k as f32).unwrap_or(f32::INFINITY))
                .collect()
        })
        .collect();
    let out_dtype = int_type(lo, hi)
        .ok_or_else(|| fail(format!("its range {lo}..={hi} has no integer type")))?;
    let mt = MultiThreshold {
        out_dtype,
        out_scale: 1.0,
        out_bias: lo as f32,
        channel_axis: axis,
    };
    replace_by_thresholds(g, n, mt, rows, out_scale)?;
    Ok(true)
}
