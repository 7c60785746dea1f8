//! # Vitis AI DPU target
//!
//! The DPUCZDX8G boards (ZCU104, ZCU102, KV260). What exists: the power-of-two int8
//! scheme (`quantize-dpu`) with its legalisation (`snap-leaky-relu-dpu`: the DPU's
//! LeakyReLU slope 26/256), Vitis AI's "diffs" observer and the exact DPU integer
//! simulation, so `eval --board` predicts these boards' accuracy. What does not exist yet:
//! the writer (the quantised xmodel for `vai_c_xir`), which the DPU issue adds here;
//! until then `compile` refuses these boards by name.

use crate::target::{Bundle, EmitInput, Numerics, Request, Target, TargetError, not_built};
use crate::{Board, Precision};
use serde::{Deserialize, Serialize};
use trellis_passes::quantize::Scheme;

/// The DPU target.
pub struct DpuTarget;

/// The DPU target.
pub static DPU: DpuTarget = DpuTarget;

/// A DPU board's limits.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DpuProfile {
    /// DPU cores on the board.
    pub cores: u32,
    /// The DPU architecture the bitstream implements.
    pub arch: String,
}

impl Target for DpuTarget {
    fn name(&self) -> &'static str {
        "dpu"
    }

    fn emits(&self) -> bool {
        false
    }

    fn supports(&self, p: Precision) -> bool {
        p == Precision::Int8
    }

    fn precision_forms(&self) -> &'static str {
        "int8"
    }

    fn scheme(&self, _board: &Board, _precision: Precision) -> Scheme {
        Scheme::Dpu
    }

    fn numerics(&self, _board: &Board, _precision: Precision) -> Numerics {
        Numerics::Quantized(Scheme::Dpu)
    }

    fn check(&self, board: &Board, _request: &Request) -> Result<Precision, TargetError> {
        Err(not_built(board, self.name()))
    }

    fn emit(&self, input: &EmitInput<'_>) -> Result<Bundle, TargetError> {
        Err(not_built(input.board, self.name()))
    }
}
