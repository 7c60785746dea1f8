//! # FINN dataflow target
//!
//! The ZCU104's programmable logic running a FINN accelerator. What exists: the n-bit
//! scheme (`quantize-nbit`, bipolar at one bit) at the board's `wNaM` precisions and its
//! Q/DQ simulation, so `eval --board zcu104-finn` predicts the board's accuracy. The
//! streamlining, the hardware layers and the HLS project arrive with the QONNX and FINN
//! issues; until then `compile` refuses the board by name.

use crate::target::{Bundle, EmitInput, Numerics, Request, Target, TargetError, not_built};
use crate::{Board, Precision};
use serde::{Deserialize, Serialize};
use trellis_passes::quantize::Scheme;

/// The FINN target.
pub struct FinnTarget;

/// The FINN target.
pub static FINN: FinnTarget = FinnTarget;

/// A FINN board's limits (none yet).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FinnProfile {}

impl Target for FinnTarget {
    fn name(&self) -> &'static str {
        "finn"
    }

    fn emits(&self) -> bool {
        false
    }

    fn supports(&self, p: Precision) -> bool {
        matches!(p, Precision::Bits { .. })
    }

    fn precision_forms(&self) -> &'static str {
        "wNaM, N and M from 1 to 8"
    }

    fn scheme(&self, _board: &Board, precision: Precision) -> Scheme {
        let (weight_bits, act_bits) = match precision {
            Precision::Bits {
                weights,
                activations,
            } => (weights, activations),
            _ => (4, 4),
        };
        Scheme::Nbit {
            weight_bits,
            act_bits,
        }
    }

    fn numerics(&self, board: &Board, precision: Precision) -> Numerics {
        Numerics::Quantized(self.scheme(board, precision))
    }

    fn check(&self, board: &Board, _request: &Request) -> Result<Precision, TargetError> {
        Err(not_built(board, self.name()))
    }

    fn emit(&self, input: &EmitInput<'_>) -> Result<Bundle, TargetError> {
        Err(not_built(input.board, self.name()))
    }
}
