//! # trellis-backends — board profiles and targets
//!
//! [`boards`] holds the board profiles (data under `backends/boards/`). Every board names
//! a target, and every target implements [`Target`] ([`target`]): its legalisation passes,
//! quantisation scheme and default observer, lowering passes, the interpreter numerics
//! that predict it, and `emit`, which returns the bundle's artefacts, a typed report and
//! warnings. One module per target, each with options, a writer, an error enum, `emit`
//! and `dump`: [`tflite`] (with the Edge TPU), [`tensorrt`]; [`dpu`] and [`finn`] have
//! their schemes and numerics and await their writers.
//!
//! [`target_of`] is the one place that maps a board to its target.

pub mod boards;
pub mod dpu;
pub mod finn;
pub mod target;
pub mod tensorrt;
pub mod tflite;

pub use boards::{Board, Profile};
pub use target::{
    AccuracyEstimate, Bundle, CommonReport, EmitInput, Numerics, Request, Target, TargetError,
    TargetReport,
};

/// A named output file of a backend.
#[derive(Clone, Debug)]
pub struct Artefact {
    /// File name inside the bundle.
    pub name: String,
    /// Contents.
    pub bytes: Vec<u8>,
}

/// Numeric form of an emitted model.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Precision {
    /// Integer int8 as the target's quantisation scheme stores it (TFLite: fully integer
    /// with int32 biases; TensorRT: Q/DQ pairs, float biases; the DPU: power-of-two fix
    /// points).
    Int8,
    /// float16: TFLite stores float16 weights behind DEQUANTIZE and computes in float32
    /// (the converter's float16 quantisation, for GPU delegates); TensorRT computes in
    /// float16 with float32 graph inputs and outputs.
    Fp16,
    /// Float32 throughout.
    Fp32,
    /// FINN's `wNaM`: `N`-bit weights, `M`-bit activations (1 bit: bipolar).
    Bits {
        /// Weight bits, 1 to 8.
        weights: u8,
        /// Activation bits, 1 to 8.
        activations: u8,
    },
}

impl Precision {
    /// Command-line and profile name (`int8`, `fp16`, `fp32`, `w4a4`).
    pub fn name(self) -> String {
        match self {
            Precision::Int8 => "int8".into(),
            Precision::Fp16 => "fp16".into(),
            Precision::Fp32 => "fp32".into(),
            Precision::Bits {
                weights,
                activations,
            } => format!("w{weights}a{activations}"),
        }
    }

    /// Parses a precision name.
    pub fn parse(s: &str) -> Result<Precision, TargetError> {
        Ok(match s {
            "int8" => Precision::Int8,
            "fp16" => Precision::Fp16,
            "fp32" => Precision::Fp32,
            _ => {
                let bits = s
                    .strip_prefix('w')
                    .and_then(|r| r.split_once('a'))
                    .and_then(|(w, a)| Some((w.parse::<u8>().ok()?, a.parse::<u8>().ok()?)));
                match bits {
                    Some((w, a)) if (1..=8).contains(&w) && (1..=8).contains(&a) => {
                        Precision::Bits {
                            weights: w,
                            activations: a,
                        }
                    }
                    _ => {
                        return Err(TargetError::Request(format!(
                            "precision {s:?} is not int8, fp16, fp32 or wNaM with N, M in 1..=8"
                        )));
                    }
                }
            }
        })
    }

    /// Whether the model computes in integers (int8 or n-bit), so it needs calibration.
    pub fn is_integer(self) -> bool {
        matches!(self, Precision::Int8 | Precision::Bits { .. })
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.name())
    }
}

/// Every target, in the order `trellis boards` lists them.
pub fn targets() -> [&'static dyn Target; 5] {
    [
        &tflite::EDGETPU,
        &tflite::TFLITE,
        &tensorrt::TENSORRT,
        &dpu::DPU,
        &finn::FINN,
    ]
}

/// The target that computes for a profile.
pub fn target_of_profile(p: &Profile) -> &'static dyn Target {
    match p {
        Profile::Edgetpu(_) => &tflite::EDGETPU,
        Profile::Tflite(_) => &tflite::TFLITE,
        Profile::Tensorrt(_) => &tensorrt::TENSORRT,
        Profile::Dpu(_) => &dpu::DPU,
        Profile::Finn(_) => &finn::FINN,
    }
}

/// The target that computes for a board.
pub fn target_of(board: &Board) -> &'static dyn Target {
    target_of_profile(&board.profile)
}
