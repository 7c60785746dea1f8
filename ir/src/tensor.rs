//! Dense tensors: constant data in the IR and runtime values in the interpreter.

use crate::types::{DType, Shape, TensorType, numel};
use half::f16;
use std::fmt;

/// Storage of a dense row-major tensor, one variant per storage type.
///
/// n-bit integers, bipolar values and bools that are not `Bool` are stored widened
/// (`I32` storage for n-bit types); the [`Tensor::dtype`] says what they mean.
#[derive(Clone, Debug, PartialEq)]
pub enum TensorData {
    /// 32-bit floats.
    F32(Vec<f32>),
    /// 16-bit floats.
    F16(Vec<f16>),
    /// 64-bit integers.
    I64(Vec<i64>),
    /// 32-bit integers (also storage for n-bit and bipolar types).
    I32(Vec<i32>),
    /// 8-bit signed integers.
    I8(Vec<i8>),
    /// 8-bit unsigned integers.
    U8(Vec<u8>),
    /// Booleans.
    Bool(Vec<bool>),
}

impl TensorData {
    /// Number of stored elements.
    pub fn len(&self) -> usize {
        match self {
            TensorData::F32(v) => v.len(),
            TensorData::F16(v) => v.len(),
            TensorData::I64(v) => v.len(),
            TensorData::I32(v) => v.len(),
            TensorData::I8(v) => v.len(),
            TensorData::U8(v) => v.len(),
            TensorData::Bool(v) => v.len(),
        }
    }

    /// True when no element is stored.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// A new storage of the same variant holding `self[idx[k]]` at position `k`.
    pub fn gather(&self, idx: &[usize]) -> TensorData {
        fn g<T: Copy>(v: &[T], idx: &[usize]) -> Vec<T> {
            idx.iter().map(|&i| v[i]).collect()
        }
        match self {
            TensorData::F32(v) => TensorData::F32(g(v, idx)),
            TensorData::F16(v) => TensorData::F16(g(v, idx)),
            TensorData::I64(v) => TensorData::I64(g(v, idx)),
            TensorData::I32(v) => TensorData::I32(g(v, idx)),
            TensorData::I8(v) => TensorData::I8(g(v, idx)),
            TensorData::U8(v) => TensorData::U8(g(v, idx)),
            TensorData::Bool(v) => TensorData::Bool(g(v, idx)),
        }
    }

    /// A new storage of the same variant holding the whole of `self` `n` times over.
    pub fn repeated(&self, n: usize) -> TensorData {
        fn r<T: Copy>(v: &[T], n: usize) -> Vec<T> {
            v.iter().copied().cycle().take(v.len() * n).collect()
        }
        match self {
            TensorData::F32(v) => TensorData::F32(r(v, n)),
            TensorData::F16(v) => TensorData::F16(r(v, n)),
            TensorData::I64(v) => TensorData::I64(r(v, n)),
            TensorData::I32(v) => TensorData::I32(r(v, n)),
            TensorData::I8(v) => TensorData::I8(r(v, n)),
            TensorData::U8(v) => TensorData::U8(r(v, n)),
            TensorData::Bool(v) => TensorData::Bool(r(v, n)),
        }
    }

    /// Concatenation of several storages of the same variant; `None` when variants differ.
    pub fn concat(parts: &[&TensorData]) -> Option<TensorData> {
        let first = parts.first()?;
        macro_rules! cat {
            ($var:ident) => {{
                let mut out = Vec::new();
                for p in parts {
                    match p {
                        TensorData::$var(v) => out.extend_from_slice(v),
                        _ => return None,
                    }
                }
                TensorData::$var(out)
            }};
        }
        Some(match first {
            TensorData::F32(_) => cat!(F32),
            TensorData::F16(_) => cat!(F16),
            TensorData::I64(_) => cat!(I64),
            TensorData::I32(_) => cat!(I32),
            TensorData::I8(_) => cat!(I8),
            TensorData::U8(_) => cat!(U8),
            TensorData::Bool(_) => cat!(Bool),
        })
    }

    /// Every element as f64 (exact for all integer storages up to 2^53).
    pub fn to_f64_vec(&self) -> Vec<f64> {
        match self {
            TensorData::F32(v) => v.iter().map(|&x| x as f64).collect(),
            TensorData::F16(v) => v.iter().map(|x| x.to_f64()).collect(),
            TensorData::I64(v) => v.iter().map(|&x| x as f64).collect(),
            TensorData::I32(v) => v.iter().map(|&x| x as f64).collect(),
            TensorData::I8(v) => v.iter().map(|&x| x as f64).collect(),
            TensorData::U8(v) => v.iter().map(|&x| x as f64).collect(),
            TensorData::Bool(v) => v.iter().map(|&x| x as u8 as f64).collect(),
        }
    }

    /// Storage of type `dtype` built from f64 values, with the cast rules of ONNX `Cast`
    /// (floats truncate toward zero into integers; non-zero is `true`).
    pub fn from_f64(dtype: DType, v: &[f64]) -> TensorData {
        match dtype {
            DType::F32 => TensorData::F32(v.iter().map(|&x| x as f32).collect()),
            DType::F16 => TensorData::F16(v.iter().map(|&x| f16::from_f64(x)).collect()),
            DType::I64 => TensorData::I64(v.iter().map(|&x| x as i64).collect()),
            DType::I8 => TensorData::I8(v.iter().map(|&x| x as i64 as i8).collect()),
            DType::U8 => TensorData::U8(v.iter().map(|&x| x as i64 as u8).collect()),
            DType::Bool => TensorData::Bool(v.iter().map(|&x| x != 0.0).collect()),
            DType::I32 | DType::Int { .. } | DType::Bipolar => {
                TensorData::I32(v.iter().map(|&x| x as i64 as i32).collect())
            }
        }
    }

    /// The storage variant used for `dtype`.
    pub fn storage_matches(&self, dtype: DType) -> bool {
        matches!(
            (self, dtype),
            (TensorData::F32(_), DType::F32)
                | (TensorData::F16(_), DType::F16)
                | (TensorData::I64(_), DType::I64)
                | (
                    TensorData::I32(_),
                    DType::I32 | DType::Int { .. } | DType::Bipolar
                )
                | (TensorData::I8(_), DType::I8)
                | (TensorData::U8(_), DType::U8)
                | (TensorData::Bool(_), DType::Bool)
        )
    }
}

/// A dense tensor with a static shape.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    /// Element type (may be narrower than the storage, e.g. `i4` in `I32` storage).
    pub dtype: DType,
    /// Shape.
    pub shape: Shape,
    /// Row-major elements.
    pub data: TensorData,
}

/// Why a tensor could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TensorError {
    /// Element count and shape disagree.
    #[error("tensor of shape {shape:?} needs {expected} elements but {got} were given")]
    Length {
        /// The shape.
        shape: Shape,
        /// Elements the shape needs.
        expected: usize,
        /// Elements given.
        got: usize,
    },
    /// The storage cannot hold the element type.
    #[error("storage does not match element type {0}")]
    Storage(DType),
}

impl Tensor {
    /// A tensor from its parts, checked.
    pub fn new(dtype: DType, shape: Shape, data: TensorData) -> Result<Tensor, TensorError> {
        let expected = numel(&shape);
        if data.len() != expected {
            return Err(TensorError::Length {
                shape,
                expected,
                got: data.len(),
            });
        }
        if !data.storage_matches(dtype) {
            return Err(TensorError::Storage(dtype));
        }
        Ok(Tensor { dtype, shape, data })
    }

    /// An f32 tensor; panics if `data.len()` disagrees with the shape (for internal use
    /// where the length is computed from the shape).
    pub fn from_f32(shape: Shape, data: Vec<f32>) -> Tensor {
        assert_eq!(numel(&shape), data.len(), "f32 tensor length");
        Tensor {
            dtype: DType::F32,
            shape,
            data: TensorData::F32(data),
        }
    }

    /// An i64 tensor; panics if the length disagrees with the shape.
    pub fn from_i64(shape: Shape, data: Vec<i64>) -> Tensor {
        assert_eq!(numel(&shape), data.len(), "i64 tensor length");
        Tensor {
            dtype: DType::I64,
            shape,
            data: TensorData::I64(data),
        }
    }

    /// A scalar f32.
    pub fn scalar_f32(x: f32) -> Tensor {
        Tensor::from_f32(vec![], vec![x])
    }

    /// The tensor's type.
    pub fn ty(&self) -> TensorType {
        TensorType::new(self.dtype, self.shape.clone())
    }

    /// Number of elements.
    pub fn numel(&self) -> usize {
        numel(&self.shape)
    }

    /// The f32 elements, if stored as f32.
    pub fn as_f32(&self) -> Option<&[f32]> {
        match &self.data {
            TensorData::F32(v) => Some(v),
            _ => None,
        }
    }

    /// The f32 elements, mutable.
    pub fn as_f32_mut(&mut self) -> Option<&mut Vec<f32>> {
        match &mut self.data {
            TensorData::F32(v) => Some(v),
            _ => None,
        }
    }

    /// Elements as f64.
    pub fn to_f64_vec(&self) -> Vec<f64> {
        self.data.to_f64_vec()
    }

    /// Elements as i64 (floats truncate).
    pub fn to_i64_vec(&self) -> Vec<i64> {
        match &self.data {
            TensorData::I64(v) => v.clone(),
            d => d.to_f64_vec().into_iter().map(|x| x as i64).collect(),
        }
    }

    /// Converts to `dtype` with ONNX `Cast` semantics.
    pub fn cast(&self, dtype: DType) -> Tensor {
        if self.dtype == dtype {
            return self.clone();
        }
        let data = match (&self.data, dtype) {
            (TensorData::F32(v), DType::F16) => {
                TensorData::F16(v.iter().map(|&x| f16::from_f32(x)).collect())
            }
            (TensorData::F16(v), DType::F32) => {
                TensorData::F32(v.iter().map(|x| x.to_f32()).collect())
            }
            (TensorData::I64(v), DType::I32) => {
                TensorData::I32(v.iter().map(|&x| x as i32).collect())
            }
            (d, _) => TensorData::from_f64(dtype, &d.to_f64_vec()),
        };
        Tensor {
            dtype,
            shape: self.shape.clone(),
            data,
        }
    }

    /// Same data under a new shape with the same element count.
    pub fn reshaped(&self, shape: Shape) -> Option<Tensor> {
        (numel(&shape) == self.numel()).then(|| Tensor {
            dtype: self.dtype,
            shape,
            data: self.data.clone(),
        })
    }

    /// Size in bytes when packed at the element type's width.
    pub fn packed_bytes(&self) -> usize {
        (self.numel() * self.dtype.bits() as usize).div_ceil(8)
    }
}

impl Tensor {
    /// Up to four leading elements in braces, `{0.1, -0.2, 0.3, 0.5, …}`, each printed at
    /// its element type's precision (shortest round-trip form).
    pub fn preview(&self) -> String {
        let n = self.numel().min(4);
        let head: Vec<String> = match &self.data {
            TensorData::F32(v) => v[..n].iter().map(|x| format!("{x:?}")).collect(),
            TensorData::F16(v) => v[..n].iter().map(|x| format!("{:?}", x.to_f32())).collect(),
            d => d
                .gather(&(0..n).collect::<Vec<_>>())
                .to_f64_vec()
                .iter()
                .map(|x| format!("{}", *x as i64))
                .collect(),
        };
        let more = if self.numel() > 4 { ", …" } else { "" };
        format!("{{{}{}}}", head.join(", "), more)
    }
}

impl fmt::Display for Tensor {
    /// Short summary: type and up to four leading elements.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} {}", self.ty(), self.preview())
    }
}
