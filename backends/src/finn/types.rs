//! FINN's integer data types (qonnx's `DataType`): names, ranges and the smallest type
//! holding a value, as FINN's bit-width minimisation picks them.

use trellis_ir::DType;

/// A FINN data type.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FinnType {
    /// 32-bit float (the network's input before its first threshold).
    Float32,
    /// {-1, +1}.
    Bipolar,
    /// {-1, 0, +1}.
    Ternary,
    /// An integer of `bits` bits; `bits: 1, signed: false` is FINN's `BINARY`.
    Int {
        /// Width.
        bits: u32,
        /// Two's complement.
        signed: bool,
    },
}

impl FinnType {
    /// The type of an IR integer annotation.
    pub fn from_ir(d: DType) -> FinnType {
        match d {
            DType::Bipolar => FinnType::Bipolar,
            DType::F32 | DType::F16 => FinnType::Float32,
            d => FinnType::Int {
                bits: d.bits(),
                signed: d.int_range().is_some_and(|(lo, _)| lo < 0),
            },
        }
    }

    /// FINN's name (`INT4`, `UINT8`, `BINARY`, `BIPOLAR`, `FLOAT32`).
    pub fn name(self) -> String {
        match self {
            FinnType::Float32 => "FLOAT32".into(),
            FinnType::Bipolar => "BIPOLAR".into(),
            FinnType::Ternary => "TERNARY".into(),
            FinnType::Int {
                bits: 1,
                signed: false,
            } => "BINARY".into(),
            FinnType::Int { bits, signed: true } => format!("INT{bits}"),
            FinnType::Int {
                bits,
                signed: false,
            } => format!("UINT{bits}"),
        }
    }

    /// Bits per value.
    pub fn bits(self) -> u32 {
        match self {
            FinnType::Float32 => 32,
            FinnType::Bipolar => 1,
            FinnType::Ternary => 2,
            FinnType::Int { bits, .. } => bits,
        }
    }

    /// Whether it holds negative values.
    pub fn signed(self) -> bool {
        match self {
            FinnType::Float32 | FinnType::Bipolar | FinnType::Ternary => true,
            FinnType::Int { signed, .. } => signed,
        }
    }

    /// Whether it is an integer type.
    pub fn is_integer(self) -> bool {
        !matches!(self, FinnType::Float32)
    }

    /// Smallest value (integer types).
    pub fn min(self) -> i64 {
        match self {
            FinnType::Float32 => i64::MIN,
            FinnType::Bipolar | FinnType::Ternary => -1,
            FinnType::Int { bits, signed: true } => -(1i64 << (bits - 1)),
            FinnType::Int { .. } => 0,
        }
    }

    /// Largest value (integer types).
    pub fn max(self) -> i64 {
        match self {
            FinnType::Float32 => i64::MAX,
            FinnType::Bipolar | FinnType::Ternary => 1,
            FinnType::Int { bits, signed: true } => (1i64 << (bits - 1)) - 1,
            FinnType::Int { bits, .. } => ((1u64 << bits) - 1) as i64,
        }
    }

    /// The type FINN's `DataType.get_smallest_possible` gives `value`: the first of
    /// BINARY, UINT1…UINT64, BIPOLAR, TERNARY, INT1…INT64 that holds it.
    pub fn smallest(value: i64) -> FinnType {
        if (0..=1).contains(&value) {
            return FinnType::Int {
                bits: 1,
                signed: false,
            };
        }
        if value >= 0 {
            let bits = 64 - (value as u64).leading_zeros();
            return FinnType::Int {
                bits,
                signed: false,
            };
        }
        if value == -1 {
            return FinnType::Bipolar;
        }
        // INTn holds -(2^(n-1)) ..: n = bits of (-value - 1) + 1
        let m = (-(value + 1)) as u64;
        FinnType::Int {
            bits: 64 - m.leading_zeros() + 1,
            signed: true,
        }
    }

    /// The same signedness at the next multiple of 8 bits (an accelerator's last output).
    pub fn round_up_to_bytes(self) -> FinnType {
        match self {
            FinnType::Int { bits, signed } => FinnType::Int {
                bits: bits.div_ceil(8) * 8,
                signed,
            },
            t => t,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::FinnType;

    #[test]
    fn smallest_follows_qonnx_candidate_order() {
        let n = |v| FinnType::smallest(v).name();
        assert_eq!(n(0), "BINARY");
        assert_eq!(n(1), "BINARY");
        assert_eq!(n(2), "UINT2");
        assert_eq!(n(255), "UINT8");
        assert_eq!(n(256), "UINT9");
        assert_eq!(n(-1), "BIPOLAR");
        assert_eq!(n(-2), "INT2");
        assert_eq!(n(-3), "INT3");
        assert_eq!(n(-128), "INT8");
        assert_eq!(n(-129), "INT9");
    }
}
