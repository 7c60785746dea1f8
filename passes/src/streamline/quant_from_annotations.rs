//! `quant-from-annotations`: the n-bit scheme's annotations become QONNX quantisers, so
//! that a model Trellis quantised after training streamlines like a Brevitas export and
//! can be written as standard QONNX. An annotated activation gets a `Quant` (or
//! `BipolarQuant`) after it, read by all its readers; an annotated weight is read through
//! one. The annotation is then removed (the quantiser carries it). An annotation that only
//! names integers the value already holds (FINN-ONNX data types, streamlining's own) stays.
//!
//! Numerics: none change. The Q/DQ simulation of an annotation — divide by the scale in
//! f32, round half to even, clamp to the stored type, multiply back — is what a `Quant`
//! with `ROUND`, the stored type's signedness and a full (not narrow) range computes
//! (clamping before or after rounding to integer bounds gives the same integer), and a
//! bipolar annotation is `BipolarQuant`'s `x ≥ 0 → +scale`.

use super::{append, constant, insert_after, node_error};
use crate::{Pass, PassError};
use trellis_ir::{DType, Graph, IntQuant, Op, QuantParams, RoundingMode, Tensor, ValueId};

const PASS: &str = "quant-from-annotations";

/// Whether `v`'s annotation only names the integers it already holds (a FINN data type,
/// or what streamlining wrote): a computed value that provably holds integers with a
/// scale-1 annotation, or a constant of integers inside its annotated range. Quantising
/// such a value changes nothing. A graph input is never taken to hold integers: an n-bit
/// annotation of scale 1 on it is a quantisation like any other.
fn holds_its_integers(g: &Graph, v: ValueId) -> bool {
    let val = g.value(v);
    let Some(q) = &val.quant else { return false };
    if !q.is_unit() {
        return false;
    }
    if let Some(t) = val.constant() {
        let Some((lo, hi)) = q.dtype.int_range() else {
            return false;
        };
        return t.as_f32().is_some_and(|x| {
            x.iter()
                .all(|&x| x.fract() == 0.0 && (lo as f32..=hi as f32).contains(&x))
        });
    }
    g.producer(v).is_some() && super::integer_range(g, v).is_some()
}

/// Turns n-bit annotations into QONNX quantisers.
pub struct QuantFromAnnotations;

impl Pass for QuantFromAnnotations {
    fn name(&self) -> &'static str {
        PASS
    }

    fn run(&self, g: &mut Graph) -> Result<bool, PassError> {
        let annotated: Vec<ValueId> = g
            .live_values()
            .into_iter()
            .filter(|&v| g.value(v).quant.is_some() && !holds_its_integers(g, v))
            .collect();
        for &v in &annotated {
            let q = g.value(v).quant.clone().expect("annotated");
            let val = g.value(v).clone();
            let rank = val.ty.rank();
            let fail = |m: String| node_error(PASS, &val.name, m);
            let scale = match &q.params {
                QuantParams::PerTensor {
                    scale,
                    zero_point: 0,
                } => Tensor::from_f32(vec![], vec![*scale]),
                QuantParams::PerAxis {
                    axis,
                    scales,
                    zero_points,
                } if zero_points.iter().all(|&z| z == 0) => {
                    let mut shape = vec![1; rank - axis];
                    shape[0] = scales.len();
                    Tensor::from_f32(shape, scales.clone())
                }
                other => {
                    return Err(fail(format!(
                        "its annotation {other:?} has no QONNX form (n-bit grids are symmetric with a scale)"
                    )));
                }
            };
            let base = val.name.clone();
            let s = constant(g, &format!("{base}.quant_scale"), scale);
            let (op, inputs) = if q.dtype == DType::Bipolar {
                (Op::BipolarQuant, vec![s])
            } else {
                let (lo, _) = q
                    .dtype
                    .int_range()
                    .ok_or_else(|| fail(format!("{} is not an integer type", q.dtype)))?;
                let z = constant(g, &format!("{base}.quant_zero"), Tensor::scalar_f32(0.0));
                let b = constant(
                    g,
                    &format!("{base}.quant_bits"),
                    Tensor::scalar_f32(q.dtype.bits() as f32),
                );
                let op = Op::Quant(IntQuant {
                    signed: lo < 0,
                    narrow: false,
                    rounding: RoundingMode::HalfEven,
                });
                (op, vec![s, z, b])
            };
            g.value_mut(v).quant = None;
            if val.constant().is_some() {
                let uses = g.uses(v);
                let mut ins = vec![v];
                ins.extend(inputs);
                let out = append(g, PASS, &format!("{base}.quantised"), op, ins)?;
                for (n, slot) in uses {
                    g.set_input(n, slot, out);
                }
            } else {
                insert_after(g, PASS, v, &format!("{base}.quantised"), op, inputs)?;
            }
        }
        Ok(!annotated.is_empty())
    }
}
