//! Quantisation annotations carried by IR values.
//!
//! A value may say how its real numbers map to integers. Three schemes cover every board:
//! affine per-tensor (TFLite, TensorRT), affine per-axis (per-channel weights) and
//! power-of-two fix positions (the Vitis AI DPU). FINN thresholds are ops, not annotations.

use serde::{Deserialize, Serialize};
use std::fmt;

/// How a value's real numbers relate to the integers a target stores.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum QuantParams {
    /// `real = scale * (q - zero_point)` for the whole tensor.
    PerTensor {
        /// Step between adjacent integers, > 0.
        scale: f32,
        /// Integer that represents real zero.
        zero_point: i32,
    },
    /// One `(scale, zero_point)` per index along `axis`.
    PerAxis {
        /// Axis the parameters run along.
        axis: usize,
        /// Scales, one per index along `axis`.
        scales: Vec<f32>,
        /// Zero points, one per index along `axis`.
        zero_points: Vec<i32>,
    },
    /// `real = q * 2^-fix_pos` (DPU fixed point).
    PowerOfTwo {
        /// Number of fractional bits; may be negative.
        fix_pos: i32,
    },
}

impl QuantParams {
    /// Checks internal consistency against the annotated value's shape.
    pub fn check(&self, shape: &[usize]) -> Result<(), String> {
        match self {
            QuantParams::PerTensor { scale, .. } => {
                if !(scale.is_finite() && *scale > 0.0) {
                    return Err(format!("scale {scale} is not a positive finite number"));
                }
            }
            QuantParams::PerAxis {
                axis,
                scales,
                zero_points,
            } => {
                let Some(&len) = shape.get(*axis) else {
                    return Err(format!(
                        "axis {axis} is out of range for rank {}",
                        shape.len()
                    ));
                };
                if scales.len() != len || zero_points.len() != len {
                    return Err(format!(
                        "per-axis parameters have {} scales and {} zero points for axis {axis} of length {len}",
                        scales.len(),
                        zero_points.len()
                    ));
                }
                if let Some(s) = scales.iter().find(|s| !(s.is_finite() && **s > 0.0)) {
                    return Err(format!("scale {s} is not a positive finite number"));
                }
            }
            QuantParams::PowerOfTwo { fix_pos } => {
                if !(-32..=32).contains(fix_pos) {
                    return Err(format!("fix position {fix_pos} is outside -32..=32"));
                }
            }
        }
        Ok(())
    }
}

impl fmt::Display for QuantParams {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            QuantParams::PerTensor { scale, zero_point } => {
                write!(f, "q(scale={scale:?}, zp={zero_point})")
            }
            QuantParams::PerAxis {
                axis,
                scales,
                zero_points,
            } => write!(f, "q(axis={axis}, scales={scales:?}, zps={zero_points:?})"),
            QuantParams::PowerOfTwo { fix_pos } => write!(f, "q(fix_pos={fix_pos})"),
        }
    }
}
