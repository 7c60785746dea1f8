//! `.npy` files ⇄ IR tensors (C order; f32, f64 (read as f32), f16, i64, i32, i8, u8, bool).

use trellis_ir::{DType, Tensor, TensorData};

/// Why `.npy` bytes cannot be read or a tensor written.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct NpyError(pub String);

/// Reads a `.npy` file's bytes into a tensor. The error names what is wrong.
pub fn read(bytes: &[u8]) -> Result<Tensor, NpyError> {
    read_npy(bytes).map_err(NpyError)
}

/// Encodes a tensor as `.npy` bytes (f32 for floats, native width for integers).
pub fn write(t: &Tensor) -> Result<Vec<u8>, NpyError> {
    write_npy(t).map_err(NpyError)
}

fn read_npy(bytes: &[u8]) -> Result<Tensor, String> {
    let mut r = bytes;
    let f = npyz::NpyFile::new(&mut r).map_err(|e| format!("not a valid .npy file: {e}"))?;
    if f.order() == npyz::Order::Fortran {
        return Err(
            "Fortran-ordered arrays are not supported; save with np.ascontiguousarray".into(),
        );
    }
    let shape: Vec<usize> = f.shape().iter().map(|&d| d as usize).collect();
    let n: usize = shape.iter().product();
    let ty = f.dtype().descr();
    let io = |e: std::io::Error| format!("cannot read the array data: {e}");
    let data = match ty.as_str() {
        "'<f4'" => TensorData::F32(f.into_vec::<f32>().map_err(io)?),
        "'<f8'" => TensorData::F32(
            f.into_vec::<f64>()
                .map_err(io)?
                .into_iter()
                .map(|x| x as f32)
                .collect(),
        ),
        "'<f2'" => TensorData::F16(
            f.into_vec::<u16>()
                .map_err(io)?
                .into_iter()
                .map(half::f16::from_bits)
                .collect(),
        ),
        "'<i8'" => TensorData::I64(f.into_vec::<i64>().map_err(io)?),
        "'<i4'" => TensorData::I32(f.into_vec::<i32>().map_err(io)?),
        "'|i1'" => TensorData::I8(f.into_vec::<i8>().map_err(io)?),
        "'|u1'" => TensorData::U8(f.into_vec::<u8>().map_err(io)?),
        "'|b1'" => TensorData::Bool(f.into_vec::<bool>().map_err(io)?),
        other => return Err(format!("element type {other} is not supported")),
    };
    if data.len() != n {
        return Err(format!(
            "the header promises {n} elements but {} are present",
            data.len()
        ));
    }
    let dtype = match &data {
        TensorData::F32(_) => DType::F32,
        TensorData::F16(_) => DType::F16,
        TensorData::I64(_) => DType::I64,
        TensorData::I32(_) => DType::I32,
        TensorData::I8(_) => DType::I8,
        TensorData::U8(_) => DType::U8,
        TensorData::Bool(_) => DType::Bool,
    };
    Tensor::new(dtype, shape, data).map_err(|e| e.to_string())
}

fn write_npy(t: &Tensor) -> Result<Vec<u8>, String> {
    use npyz::WriterBuilder;
    let shape: Vec<u64> = t.shape.iter().map(|&d| d as u64).collect();
    let mut out = Vec::new();
    let err = |e: std::io::Error| e.to_string();
    macro_rules! put {
        ($ty:ty, $iter:expr) => {{
            let mut w = npyz::WriteOptions::<$ty>::new()
                .default_dtype()
                .shape(&shape)
                .writer(&mut out)
                .begin_nd()
                .map_err(err)?;
            w.extend($iter).map_err(err)?;
            w.finish().map_err(err)?;
        }};
    }
    match &t.data {
        TensorData::F32(v) => put!(f32, v.iter().copied()),
        TensorData::F16(v) => put!(f32, v.iter().map(|x| x.to_f32())),
        TensorData::I64(v) => put!(i64, v.iter().copied()),
        TensorData::I32(v) => put!(i32, v.iter().copied()),
        TensorData::I8(v) => put!(i8, v.iter().copied()),
        TensorData::U8(v) => put!(u8, v.iter().copied()),
        TensorData::Bool(v) => put!(bool, v.iter().copied()),
    }
    Ok(out)
}
