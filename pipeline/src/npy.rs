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

/// Longest header read: numpy's own `max_header_size` (a plain array's header is under
/// 200 bytes).
const MAX_HEADER: usize = 10_000;

/// Checks the header's framing before its Python literal is parsed: the magic, a length
/// inside the file and under [`MAX_HEADER`], and brackets nested at most four deep (a
/// plain array's header nests two; the literal parser's time grows steeply with depth).
fn check_header(bytes: &[u8]) -> Result<(), String> {
    if !bytes.starts_with(b"\x93NUMPY") || bytes.len() < 10 {
        return Err("not a valid .npy file: no \\x93NUMPY magic".into());
    }
    let (len, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
        v => return Err(format!("not a valid .npy file: format version {v}")),
    };
    if len > MAX_HEADER || start + len > bytes.len() {
        return Err(format!(
            "not a valid .npy file: a header of {len} bytes (at most {MAX_HEADER}, inside the file)"
        ));
    }
    let mut depth = 0usize;
    for &b in &bytes[start..start + len] {
        match b {
            b'{' | b'[' | b'(' => depth += 1,
            b'}' | b']' | b')' => depth = depth.saturating_sub(1),
            _ => {}
        }
        if depth > 4 {
            return Err("not a valid .npy file: the header nests brackets too deep".into());
        }
    }
    Ok(())
}

fn read_npy(bytes: &[u8]) -> Result<Tensor, String> {
    check_header(bytes)?;
    let mut r = bytes;
    let header =
        npyz::NpyHeader::from_reader(&mut r).map_err(|e| format!("not a valid .npy file: {e}"))?;
    let present = r.len() as u64;
    let f = npyz::NpyFile::with_header(header, r);
    if f.order() == npyz::Order::Fortran {
        return Err(
            "Fortran-ordered arrays are not supported; save with np.ascontiguousarray".into(),
        );
    }
    let shape: Vec<usize> = f.shape().iter().map(|&d| d as usize).collect();
    let ty = f.dtype().descr();
    // the header's promise is checked against the bytes that follow it before any element
    // is read, so a header cannot make the reader allocate what the file does not hold
    let width: u64 = match ty.as_str() {
        "'<f8'" | "'<i8'" => 8,
        "'<f4'" | "'<i4'" => 4,
        "'<f2'" => 2,
        _ => 1,
    };
    let n = shape
        .iter()
        .try_fold(1u64, |acc, &d| acc.checked_mul(d as u64))
        .filter(|&n| n.checked_mul(width).is_some_and(|b| b <= present))
        .ok_or_else(|| {
            format!("the header promises shape {shape:?} but the file holds only {present} bytes of data")
        })? as usize;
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
