//! Attributes of the QONNX and FINN ops: the quantisers a Brevitas export writes (`Quant`,
//! `BipolarQuant`, `Trunc`) and the multi-threshold activation streamlining produces.
//!
//! Their semantics are qonnx's executor's (`qonnx.custom_op.general`, qonnx 1.0.0), which
//! the interpreter reproduces operation for operation in f32; the book's Streamlining
//! chapter states them. Values stay f32 containers, as in QONNX: a quantiser's output is a
//! float on an integer grid, and the integer type it holds is the op's attribute (and, for
//! FINN-ONNX files, the value's `quant` annotation).

use crate::types::DType;
use serde::{Deserialize, Serialize};
use std::fmt;

/// QONNX's `rounding_mode`: how a quantiser turns a real number into an integer.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum RoundingMode {
    /// `ROUND` or `HALF_EVEN`: ties to even (NumPy's `round`).
    HalfEven,
    /// `CEIL`: toward +∞.
    Ceil,
    /// `FLOOR`: toward −∞.
    Floor,
    /// `UP`: away from zero, `sign(x)·ceil(|x|)`.
    Up,
    /// `DOWN`: toward zero (NumPy's `fix`).
    Down,
    /// `HALF_UP`: ties away from zero, `sign(x)·floor(|x| + 0.5)`.
    HalfUp,
    /// `HALF_DOWN`: ties toward zero, `sign(x)·ceil(|x| − 0.5)`.
    HalfDown,
}

impl RoundingMode {
    /// Every mode, in the order qonnx lists them.
    pub const ALL: [RoundingMode; 7] = [
        RoundingMode::HalfEven,
        RoundingMode::Ceil,
        RoundingMode::Floor,
        RoundingMode::Up,
        RoundingMode::Down,
        RoundingMode::HalfUp,
        RoundingMode::HalfDown,
    ];

    /// Parses a `rounding_mode` attribute (case-insensitive, as qonnx reads it).
    pub fn parse(s: &str) -> Option<RoundingMode> {
        Some(match s.to_ascii_uppercase().as_str() {
            "ROUND" | "HALF_EVEN" => RoundingMode::HalfEven,
            "CEIL" => RoundingMode::Ceil,
            "FLOOR" => RoundingMode::Floor,
            "UP" => RoundingMode::Up,
            "DOWN" => RoundingMode::Down,
            "HALF_UP" => RoundingMode::HalfUp,
            "HALF_DOWN" => RoundingMode::HalfDown,
            _ => return None,
        })
    }

    /// The attribute spelling Trellis writes (`ROUND` for ties to even, as Brevitas does).
    pub fn name(self) -> &'static str {
        match self {
            RoundingMode::HalfEven => "ROUND",
            RoundingMode::Ceil => "CEIL",
            RoundingMode::Floor => "FLOOR",
            RoundingMode::Up => "UP",
            RoundingMode::Down => "DOWN",
            RoundingMode::HalfUp => "HALF_UP",
            RoundingMode::HalfDown => "HALF_DOWN",
        }
    }
}

impl fmt::Display for RoundingMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// QONNX `Quant` (qonnx ≥ 1.0 also calls it `IntQuant`): inputs `x`, `scale`, `zeropt`,
/// `bitwidth`; `y = (clamp(x / scale + zeropt) rounded − zeropt) · scale`, clamped to the
/// integer range first and rounded after, as qonnx does; a 1-bit signed quantiser is
/// bipolar (`x / scale + zeropt ≥ 0` gives +1, else −1).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct IntQuant {
    /// Two's-complement range (`signed`).
    pub signed: bool,
    /// The range loses its most negative value (signed) or its largest (unsigned).
    pub narrow: bool,
    /// How the scaled value becomes an integer.
    pub rounding: RoundingMode,
}

impl IntQuant {
    /// The integer range `[min, max]` of `bits` bits under these attributes (qonnx's
    /// `min_int` / `max_int`).
    pub fn range(&self, bits: u32) -> (f64, f64) {
        int_range(self.signed, self.narrow, bits)
    }
}

/// `[min, max]` of a `bits`-bit integer, signed or not, narrow or not (qonnx's `min_int`
/// and `max_int`; an unsigned narrow range loses its top value).
pub fn int_range(signed: bool, narrow: bool, bits: u32) -> (f64, f64) {
    let p = 2f64.powi(bits as i32 - 1);
    match (signed, narrow) {
        (true, true) => (-p + 1.0, p - 1.0),
        (true, false) => (-p, p - 1.0),
        (false, false) => (0.0, 2.0 * p - 1.0),
        (false, true) => (0.0, 2.0 * p - 2.0),
    }
}

/// Which `Trunc` qonnx executes: the domain's opset in the model picks it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum TruncVersion {
    /// Opset 1: inputs `x`, `scale`, `zeropt`, `in_bitwidth`, `out_bitwidth`; drops the low
    /// `in − out` bits and keeps the input's scale.
    V1,
    /// Opset 2: inputs `x`, `scale`, `zeropt`, `in_bitwidth`, `out_scale`, `out_bitwidth`;
    /// divides by the power of two nearest `out_scale / scale`, clamps to the output range
    /// and rescales by `out_scale`.
    V2 {
        /// Output range is signed.
        signed: bool,
        /// Output range is narrow.
        narrow: bool,
    },
}

/// QONNX `Trunc`: the low bits of an integer on a grid dropped (after average pooling).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Trunc {
    /// How the shifted value becomes an integer (default `FLOOR`).
    pub rounding: RoundingMode,
    /// Version and its attributes.
    pub version: TruncVersion,
}

/// FINN's `MultiThreshold`: inputs `x` and `thresholds` (`[C, N]`, `C` the channels or 1
/// for one set shared by all); `y = out_scale · #{i : x ≥ T[c, i]} + out_bias`, in f32.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MultiThreshold {
    /// The integer type of `count · out_scale + out_bias` (FINN's `out_dtype`).
    pub out_dtype: DType,
    /// Multiplies the count.
    pub out_scale: f32,
    /// Added after the scale.
    pub out_bias: f32,
    /// Axis of the channels (1 for NCHW and NC, the last for NHWC and NWC).
    pub channel_axis: usize,
}

/// qonnx's `Im2Col` on an NHWC input: every output pixel's receptive field as one row,
/// `[N, OH, OW, kh·kw·C]`, ordered kernel row, kernel column, channel (channel fastest).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Im2Col {
    /// Kernel height and width.
    pub kernel: [usize; 2],
    /// Strides along H and W.
    pub strides: [usize; 2],
    /// Padding: top, left, bottom, right.
    pub pads: [usize; 4],
    /// Dilations along H and W.
    pub dilations: [usize; 2],
    /// Value of padded pixels.
    pub pad_value: i64,
    /// Marks a depthwise convolution's generator (FINN's `depthwise`).
    pub depthwise: bool,
}

/// The FINN `DataType` name of an integer type (`INT4`, `UINT8`, `BIPOLAR`, `BINARY`), as
/// FINN-ONNX writes it in `out_dtype` and in `quantization_annotation`.
pub fn finn_dtype_name(d: DType) -> Option<String> {
    Some(match d {
        DType::Bipolar => "BIPOLAR".into(),
        DType::Int {
            bits: 1,
            signed: false,
        } => "BINARY".into(),
        DType::F32 => "FLOAT32".into(),
        _ => {
            let (lo, _) = d.int_range().filter(|_| d != DType::Bool)?;
            if lo < 0 {
                format!("INT{}", d.bits())
            } else {
                format!("UINT{}", d.bits())
            }
        }
    })
}

/// Parses a FINN `DataType` name of an integer or bipolar type (`INT4`, `UINT8`,
/// `BIPOLAR`, `BINARY`); `None` for anything else (floats, `TERNARY`, scaled or fixed
/// point types, widths outside 1–32).
pub fn parse_finn_dtype(s: &str) -> Option<DType> {
    match s {
        "BIPOLAR" => return Some(DType::Bipolar),
        "BINARY" => return DType::int(1, false),
        _ => {}
    }
    let (signed, digits) = if let Some(d) = s.strip_prefix("UINT") {
        (false, d)
    } else {
        (true, s.strip_prefix("INT")?)
    };
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) || digits.len() > 2 {
        return None;
    }
    let bits: u8 = digits.parse().ok()?;
    if !(1..=32).contains(&bits) || (signed && bits == 1) {
        return None;
    }
    DType::int(bits, signed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_follow_qonnx_min_max_int() {
        // qonnx's docstring examples (8 bits) and the unsigned narrow case.
        assert_eq!(int_range(true, true, 8), (-127.0, 127.0));
        assert_eq!(int_range(true, false, 8), (-128.0, 127.0));
        assert_eq!(int_range(false, false, 8), (0.0, 255.0));
        assert_eq!(int_range(false, true, 8), (0.0, 254.0));
        assert_eq!(int_range(true, false, 2), (-2.0, 1.0));
    }

    #[test]
    fn finn_dtype_names_round_trip() {
        for d in [
            DType::Bipolar,
            DType::int(1, false).unwrap(),
            DType::int(2, true).unwrap(),
            DType::int(4, false).unwrap(),
            DType::I8,
            DType::U8,
            DType::I32,
        ] {
            let name = finn_dtype_name(d).unwrap();
            assert_eq!(parse_finn_dtype(&name), Some(d), "{name}");
        }
        for bad in [
            "INT", "INT0", "INT33", "INT1", "UINT-2", "TERNARY", "FLOAT32", "INT+4",
        ] {
            assert_eq!(parse_finn_dtype(bad), None, "{bad}");
        }
        assert_eq!(
            RoundingMode::parse("half_even"),
            Some(RoundingMode::HalfEven)
        );
        for m in RoundingMode::ALL {
            assert_eq!(RoundingMode::parse(m.name()), Some(m));
        }
    }
}
