//! Element types and tensor types of IR values.
//!
//! Every value in a Trellis graph has a static [`TensorType`]: an element [`DType`] and a
//! fully known shape. Dynamic dimensions are resolved by the frontend before a graph exists.

use serde::{Deserialize, Serialize};
use std::fmt;

/// Element type of a tensor.
///
/// `Int` covers the n-bit integers (1–32 bits, signed or not) that FINN-style
/// quantisation produces; the common widths have their own variants and
/// [`DType::int`] normalises to them so each type has one spelling.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum DType {
    /// IEEE 754 binary32.
    F32,
    /// IEEE 754 binary16.
    F16,
    /// 64-bit signed integer (ONNX shape arithmetic, indices).
    I64,
    /// 32-bit signed integer (biases, accumulators).
    I32,
    /// 8-bit signed integer.
    I8,
    /// 8-bit unsigned integer.
    U8,
    /// An integer of `bits` bits (1..=32) other than the widths above.
    Int {
        /// Width in bits, 1..=32.
        bits: u8,
        /// Whether the integer is two's-complement signed.
        signed: bool,
    },
    /// Values in {-1, +1} (FINN's bipolar type), stored one per element.
    Bipolar,
    /// Boolean.
    Bool,
}

impl DType {
    /// The integer type of `bits` bits, normalised to `I8`/`U8`/`I32`/`I64` where one exists.
    /// Returns `None` when `bits` is outside 1..=32 (or 64 for signed).
    pub fn int(bits: u8, signed: bool) -> Option<DType> {
        match (bits, signed) {
            (8, true) => Some(DType::I8),
            (8, false) => Some(DType::U8),
            (32, true) => Some(DType::I32),
            (64, true) => Some(DType::I64),
            (1..=32, _) => Some(DType::Int { bits, signed }),
            _ => None,
        }
    }

    /// True for F32 and F16.
    pub fn is_float(self) -> bool {
        matches!(self, DType::F32 | DType::F16)
    }

    /// True for every integer type (including bipolar and bool, which hold integers).
    pub fn is_integer(self) -> bool {
        !self.is_float()
    }

    /// Bytes per element as a [`crate::Tensor`] stores it (n-bit and bipolar values in
    /// 32-bit integers, booleans one per byte).
    pub fn storage_bytes(self) -> usize {
        match self {
            DType::F32 | DType::I32 | DType::Int { .. } | DType::Bipolar => 4,
            DType::F16 => 2,
            DType::I64 => 8,
            DType::I8 | DType::U8 | DType::Bool => 1,
        }
    }

    /// Bits per element in a packed representation.
    pub fn bits(self) -> u32 {
        match self {
            DType::F32 | DType::I32 => 32,
            DType::F16 => 16,
            DType::I64 => 64,
            DType::I8 | DType::U8 => 8,
            DType::Int { bits, .. } => bits as u32,
            DType::Bipolar | DType::Bool => 1,
        }
    }

    /// Smallest and largest representable integer, for integer types.
    pub fn int_range(self) -> Option<(i64, i64)> {
        match self {
            DType::I64 => Some((i64::MIN, i64::MAX)),
            DType::I32 => Some((i32::MIN as i64, i32::MAX as i64)),
            DType::I8 => Some((-128, 127)),
            DType::U8 => Some((0, 255)),
            DType::Int { bits, signed: true } => {
                Some((-(1i64 << (bits - 1)), (1i64 << (bits - 1)) - 1))
            }
            DType::Int {
                bits,
                signed: false,
            } => Some((0, (1i64 << bits) - 1)),
            DType::Bipolar => Some((-1, 1)),
            DType::Bool => Some((0, 1)),
            DType::F32 | DType::F16 => None,
        }
    }
}

impl fmt::Display for DType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DType::F32 => f.write_str("f32"),
            DType::F16 => f.write_str("f16"),
            DType::I64 => f.write_str("i64"),
            DType::I32 => f.write_str("i32"),
            DType::I8 => f.write_str("i8"),
            DType::U8 => f.write_str("u8"),
            DType::Int { bits, signed: true } => write!(f, "i{bits}"),
            DType::Int {
                bits,
                signed: false,
            } => write!(f, "u{bits}"),
            DType::Bipolar => f.write_str("bipolar"),
            DType::Bool => f.write_str("bool"),
        }
    }
}

/// A static tensor shape (row-major, outermost first).
pub type Shape = Vec<usize>;

/// Number of elements of a shape (1 for a scalar).
pub fn numel(shape: &[usize]) -> usize {
    shape.iter().product()
}

/// Row-major strides of a shape, in elements.
pub fn strides(shape: &[usize]) -> Vec<usize> {
    let mut s = vec![1; shape.len()];
    for i in (0..shape.len().saturating_sub(1)).rev() {
        s[i] = s[i + 1] * shape[i + 1];
    }
    s
}

/// Writes a shape as `[1,3,224,224]`.
pub fn fmt_shape(shape: &[usize]) -> String {
    let parts: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    format!("[{}]", parts.join(","))
}

/// The static type of a value: element type and shape.
#[derive(Clone, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct TensorType {
    /// Element type.
    pub dtype: DType,
    /// Static shape.
    pub shape: Shape,
}

impl TensorType {
    /// A type from its parts.
    pub fn new(dtype: DType, shape: impl Into<Shape>) -> Self {
        TensorType {
            dtype,
            shape: shape.into(),
        }
    }

    /// An f32 tensor of the given shape.
    pub fn f32(shape: impl Into<Shape>) -> Self {
        Self::new(DType::F32, shape)
    }

    /// Rank (number of dimensions).
    pub fn rank(&self) -> usize {
        self.shape.len()
    }

    /// Number of elements.
    pub fn numel(&self) -> usize {
        numel(&self.shape)
    }

    /// Bytes a tensor of this type occupies as Trellis stores it (saturating, so an
    /// absurd declared shape reads as too large rather than wrapping).
    pub fn storage_bytes(&self) -> u64 {
        self.shape
            .iter()
            .fold(self.dtype.storage_bytes() as u64, |acc, &d| {
                acc.saturating_mul(d as u64)
            })
    }
}

impl fmt::Display for TensorType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}{}", self.dtype, fmt_shape(&self.shape))
    }
}

/// NumPy-style multidirectional broadcast of two shapes; `None` when they are incompatible.
pub fn broadcast_shapes(a: &[usize], b: &[usize]) -> Option<Shape> {
    let rank = a.len().max(b.len());
    let mut out = vec![0; rank];
    for i in 0..rank {
        let da = if i + a.len() >= rank {
            a[i + a.len() - rank]
        } else {
            1
        };
        let db = if i + b.len() >= rank {
            b[i + b.len() - rank]
        } else {
            1
        };
        out[i] = match (da, db) {
            (x, y) if x == y => x,
            (1, y) => y,
            (x, 1) => x,
            _ => return None,
        };
    }
    Some(out)
}

/// Strides to read a tensor of shape `from` as if it were broadcast to `to`
/// (zero stride on broadcast axes). `from` must broadcast to `to`.
pub fn broadcast_strides(from: &[usize], to: &[usize]) -> Vec<usize> {
    let s = strides(from);
    let off = to.len() - from.len();
    (0..to.len())
        .map(|i| {
            if i < off || from[i - off] == 1 {
                0
            } else {
                s[i - off]
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn broadcast_follows_numpy() {
        assert_eq!(
            broadcast_shapes(&[1, 3, 1, 5], &[4, 1]),
            Some(vec![1, 3, 4, 5])
        );
        assert_eq!(broadcast_shapes(&[2, 3], &[3, 2]), None);
        assert_eq!(broadcast_shapes(&[], &[7]), Some(vec![7]));
        assert_eq!(broadcast_strides(&[3, 1], &[2, 3, 4]), vec![0, 1, 0]);
    }

    #[test]
    fn int_types_normalise() {
        assert_eq!(DType::int(8, true), Some(DType::I8));
        assert_eq!(
            DType::int(4, false),
            Some(DType::Int {
                bits: 4,
                signed: false
            })
        );
        assert_eq!(DType::int(0, true), None);
        assert_eq!(DType::int(3, true).unwrap().int_range(), Some((-4, 3)));
        assert_eq!(DType::int(4, false).unwrap().to_string(), "u4");
    }
}
