//! `quantize-nbit`: FINN-style n-bit quantisation (1–8 bits), the annotation the FINN
//! backend streamlines into thresholds.
//!
//! Weights are symmetric per output channel on a signed `w`-bit grid (`scale = max|w| /
//! (2^(w−1) − 1)`); activations symmetric per tensor on an `a`-bit grid, unsigned when
//! the calibrated range is non-negative (after a ReLU). One bit means bipolar (±1 times a
//! scale) for both. The graph's inputs take 8 bits whatever `a` (FINN's networks read
//! 8-bit pixels — the CNV's and MobileNet's input quantisers — where a 2-bit or bipolar
//! image would keep little of the picture). Biases stay float. The interpreter runs the
//! result as a Q/DQ simulation. Changes no op.

use super::{QuantizeOptions, activations, observed};
use crate::calibrate::{Calibration, Range};
use crate::{Pass, PassError};
use trellis_ir::{DType, Graph, Quant, QuantParams, ValueId};

/// The n-bit quantisation pass.
pub struct QuantizeNbit<'a> {
    /// Calibration statistics.
    pub calibration: &'a Calibration,
    /// Shared options.
    pub options: QuantizeOptions,
    /// Weight bits, 1..=8.
    pub weight_bits: u8,
    /// Activation bits, 1..=8.
    pub act_bits: u8,
}

/// The bits of a graph input's quantiser (FINN's image input).
pub const INPUT_BITS: u8 = 8;

/// The storage type and largest magnitude of an n-bit grid.
pub fn grid(bits: u8, signed: bool) -> (DType, f32) {
    if bits == 1 {
        return (DType::Bipolar, 1.0);
    }
    let dtype = DType::int(bits, signed).expect("1..=8 bits");
    let qmax = if signed {
        ((1u32 << (bits - 1)) - 1) as f32
    } else {
        ((1u32 << bits) - 1) as f32
    };
    (dtype, qmax)
}

/// The annotation the n-bit scheme gives activation `v` of `g` with range `r`: symmetric
/// on `act_bits` (the graph's inputs on [`INPUT_BITS`]), unsigned when the range never goes
/// below zero, bipolar at one bit.
pub fn activation_quant(g: &Graph, v: ValueId, r: Range, act_bits: u8) -> Quant {
    let bits = if g.inputs().contains(&v) {
        INPUT_BITS
    } else {
        act_bits
    };
    let unsigned = r.lo >= 0.0 && bits > 1;
    let (dtype, qmax) = grid(bits, !unsigned);
    let amax = r.amax();
    let scale = if amax > 0.0 { amax / qmax } else { 1.0 };
    Quant {
        dtype,
        params: QuantParams::PerTensor {
            scale,
            zero_point: 0,
        },
    }
}

impl Pass for QuantizeNbit<'_> {
    fn name(&self) -> &'static str {
        "quantize-nbit"
    }

    fn run(&self, g: &mut Graph) -> Result<bool, PassError> {
        for (what, b) in [("weight", self.weight_bits), ("activation", self.act_bits)] {
            if !(1..=8).contains(&b) {
                return Err(PassError::Node {
                    pass: "quantize-nbit",
                    node: String::new(),
                    message: format!("{what} bits must be 1..=8, got {b}"),
                });
            }
        }
        super::clear(g);
        for v in activations(g)? {
            let Some(r) = observed(self.calibration, g, v, &self.options) else {
                continue;
            };
            g.value_mut(v).quant = Some(activation_quant(g, v, r, self.act_bits));
        }
        let (dtype, qmax) = grid(self.weight_bits, true);
        super::annotate_weights_per_channel(g, &self.options.keep_float, qmax, dtype)?;
        Ok(true)
    }
}
