//! `TensorProto` and the IR's tensors: the data-type codes, decoding (inline and external
//! data, every type Trellis reads) and the safe resolution of external-data paths.

use crate::OnnxError;
use crate::pb;
use std::path::{Component, Path};
use trellis_ir::{DType, Tensor, TensorData};

/// ONNX `TensorProto.DataType` codes Trellis reads.
pub mod dt {
    /// float32
    pub const FLOAT: i32 = 1;
    /// uint8
    pub const UINT8: i32 = 2;
    /// int8
    pub const INT8: i32 = 3;
    /// uint16
    pub const UINT16: i32 = 4;
    /// int16
    pub const INT16: i32 = 5;
    /// int32
    pub const INT32: i32 = 6;
    /// int64
    pub const INT64: i32 = 7;
    /// bool
    pub const BOOL: i32 = 9;
    /// float16
    pub const FLOAT16: i32 = 10;
    /// float64
    pub const DOUBLE: i32 = 11;
    /// uint32
    pub const UINT32: i32 = 12;
    /// uint64
    pub const UINT64: i32 = 13;
}

/// The IR element type for an ONNX data-type code. Doubles become f32 (Trellis computes in
/// f32); wider unsigned types become i64.
pub fn dtype_of(code: i32) -> Option<DType> {
    Some(match code {
        dt::FLOAT | dt::DOUBLE => DType::F32,
        dt::FLOAT16 => DType::F16,
        dt::UINT8 => DType::U8,
        dt::INT8 => DType::I8,
        dt::INT16 | dt::UINT16 | dt::INT32 => DType::I32,
        dt::INT64 | dt::UINT32 | dt::UINT64 => DType::I64,
        dt::BOOL => DType::Bool,
        _ => return None,
    })
}

/// Human name of an ONNX data-type code, for messages.
pub fn dtype_name(code: i32) -> String {
    match code {
        0 => "UNDEFINED".into(),
        8 => "STRING".into(),
        14 => "COMPLEX64".into(),
        15 => "COMPLEX128".into(),
        16 => "BFLOAT16".into(),
        c => format!("data type {c}"),
    }
}

/// Resolves an external-data location safely inside `base`: relative, no `..`, no root,
/// and after following symlinks still inside `base`.
pub fn safe_external_path(
    base: &Path,
    location: &str,
    tensor: &str,
) -> Result<std::path::PathBuf, OnnxError> {
    let bad = |reason: &str| OnnxError::ExternalData {
        tensor: tensor.to_string(),
        location: location.to_string(),
        reason: reason.to_string(),
    };
    let rel = Path::new(location);
    if location.is_empty() {
        return Err(bad("the location is empty"));
    }
    if rel.is_absolute() || rel.has_root() {
        return Err(bad(
            "absolute paths are not allowed; external data must lie in the model's directory",
        ));
    }
    for c in rel.components() {
        match c {
            Component::Normal(_) | Component::CurDir => {}
            _ => return Err(bad("'..' and drive or root components are not allowed")),
        }
    }
    let base_c = base
        .canonicalize()
        .map_err(|e| bad(&format!("the model directory cannot be resolved: {e}")))?;
    let full = base_c.join(rel);
    let full_c = full
        .canonicalize()
        .map_err(|e| bad(&format!("cannot open {}: {e}", full.display())))?;
    if !full_c.starts_with(&base_c) {
        return Err(bad(
            "it resolves (through a symlink) outside the model's directory",
        ));
    }
    if !full_c.is_file() {
        return Err(bad("it is not a regular file"));
    }
    Ok(full_c)
}

/// The bytes of an external tensor: `need` bytes (what its shape and type take) at its
/// offset in its file. The declared length and the file's size are checked against `need`
/// before anything is read, and only those bytes are read, so a hostile length or a huge
/// shared file costs nothing.
fn external_bytes(
    t: &pb::TensorProto,
    base: Option<&Path>,
    need: u64,
) -> Result<Vec<u8>, OnnxError> {
    use std::io::{Read, Seek, SeekFrom};
    let mut location = None;
    let mut offset = 0u64;
    let mut length = None;
    let bad = |loc: &str, reason: String| OnnxError::ExternalData {
        tensor: t.name.clone(),
        location: loc.to_string(),
        reason,
    };
    for kv in &t.external_data {
        match kv.key.as_str() {
            "location" => location = Some(kv.value.clone()),
            "offset" => {
                offset = kv
                    .value
                    .parse()
                    .map_err(|_| bad("", format!("offset {:?} is not a number", kv.value)))?
            }
            "length" => {
                length = Some(
                    kv.value
                        .parse::<u64>()
                        .map_err(|_| bad("", format!("length {:?} is not a number", kv.value)))?,
                )
            }
            _ => {}
        }
    }
    let location = location.ok_or_else(|| bad("", "no location is given".into()))?;
    let Some(base) = base else {
        return Err(bad(
            &location,
            "the model was not read from a file, so there is no directory to look in".into(),
        ));
    };
    let path = safe_external_path(base, &location, &t.name)?;
    let mut file = std::fs::File::open(&path).map_err(|e| bad(&location, e.to_string()))?;
    let size = file
        .metadata()
        .map_err(|e| bad(&location, e.to_string()))?
        .len();
    let past = || {
        bad(
            &location,
            format!("offset {offset} and length {length:?} run past the file's {size} bytes"),
        )
    };
    let length_or_rest = match length {
        Some(l) => l,
        None => size.checked_sub(offset).ok_or_else(past)?,
    };
    if offset
        .checked_add(length_or_rest)
        .is_none_or(|end| end > size)
    {
        return Err(past());
    }
    if length_or_rest != need {
        return Err(bad(
            &location,
            format!(
                "holds {length_or_rest} bytes at offset {offset}, but the tensor's shape and type need {need}"
            ),
        ));
    }
    let mut data = vec![0u8; need as usize];
    file.seek(SeekFrom::Start(offset))
        .and_then(|_| file.read_exact(&mut data))
        .map_err(|e| bad(&location, e.to_string()))?;
    Ok(data)
}

/// Decodes a `TensorProto` into an IR tensor.
pub fn tensor_from_proto(t: &pb::TensorProto, base: Option<&Path>) -> Result<Tensor, OnnxError> {
    let bad = |reason: String| OnnxError::BadTensor {
        tensor: t.name.clone(),
        reason,
    };
    let mut shape = Vec::with_capacity(t.dims.len());
    let mut count: usize = 1;
    for &d in &t.dims {
        if d < 0 {
            return Err(bad(format!("dimension {d} is negative")));
        }
        count = count
            .checked_mul(d as usize)
            .filter(|&c| c <= 1 << 31)
            .ok_or_else(|| bad(format!("shape {:?} is absurdly large", t.dims)))?;
        shape.push(d as usize);
    }
    let code = t.data_type;
    let dtype =
        dtype_of(code).ok_or_else(|| bad(format!("{} is not supported", dtype_name(code))))?;
    let width = match code {
        dt::FLOAT | dt::INT32 | dt::UINT32 => 4,
        dt::DOUBLE | dt::INT64 | dt::UINT64 => 8,
        dt::FLOAT16 | dt::INT16 | dt::UINT16 => 2,
        _ => 1,
    };
    let external = t.data_location == pb::tensor_proto::DataLocation::External as i32;
    let raw: Option<Vec<u8>> = if external {
        Some(external_bytes(t, base, (count * width) as u64)?)
    } else if !t.raw_data.is_empty() || count == 0 {
        Some(t.raw_data.clone())
    } else {
        None
    };
    let data = if let Some(raw) = raw {
        if raw.len() != count * width {
            return Err(bad(format!(
                "raw data has {} bytes but shape {:?} of {} needs {}",
                raw.len(),
                t.dims,
                dtype_name_or(code),
                count * width
            )));
        }
        let ch = |n: usize| raw.chunks_exact(n);
        match code {
            dt::FLOAT => TensorData::F32(
                ch(4)
                    .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
                    .collect(),
            ),
            dt::DOUBLE => TensorData::F32(
                ch(8)
                    .map(|b| f64::from_le_bytes(b.try_into().unwrap()) as f32)
                    .collect(),
            ),
            dt::FLOAT16 => TensorData::F16(
                ch(2)
                    .map(|b| half::f16::from_le_bytes(b.try_into().unwrap()))
                    .collect(),
            ),
            dt::UINT8 => TensorData::U8(raw.clone()),
            dt::INT8 => TensorData::I8(raw.iter().map(|&b| b as i8).collect()),
            dt::INT16 => TensorData::I32(
                ch(2)
                    .map(|b| i16::from_le_bytes(b.try_into().unwrap()) as i32)
                    .collect(),
            ),
            dt::UINT16 => TensorData::I32(
                ch(2)
                    .map(|b| u16::from_le_bytes(b.try_into().unwrap()) as i32)
                    .collect(),
            ),
            dt::INT32 => TensorData::I32(
                ch(4)
                    .map(|b| i32::from_le_bytes(b.try_into().unwrap()))
                    .collect(),
            ),
            dt::UINT32 => TensorData::I64(
                ch(4)
                    .map(|b| u32::from_le_bytes(b.try_into().unwrap()) as i64)
                    .collect(),
            ),
            dt::INT64 => TensorData::I64(
                ch(8)
                    .map(|b| i64::from_le_bytes(b.try_into().unwrap()))
                    .collect(),
            ),
            dt::UINT64 => TensorData::I64(
                ch(8)
                    .map(|b| u64::from_le_bytes(b.try_into().unwrap()) as i64)
                    .collect(),
            ),
            dt::BOOL => TensorData::Bool(raw.iter().map(|&b| b != 0).collect()),
            _ => unreachable!("dtype_of accepted it"),
        }
    } else {
        let n_typed = match code {
            dt::FLOAT => t.float_data.len(),
            dt::DOUBLE => t.double_data.len(),
            dt::INT64 => t.int64_data.len(),
            dt::UINT32 | dt::UINT64 => t.uint64_data.len(),
            _ => t.int32_data.len(),
        };
        if n_typed != count {
            return Err(bad(format!(
                "holds {n_typed} values but shape {:?} needs {count}",
                t.dims
            )));
        }
        match code {
            dt::FLOAT => TensorData::F32(t.float_data.clone()),
            dt::DOUBLE => TensorData::F32(t.double_data.iter().map(|&x| x as f32).collect()),
            dt::INT64 => TensorData::I64(t.int64_data.clone()),
            dt::UINT32 | dt::UINT64 => {
                TensorData::I64(t.uint64_data.iter().map(|&x| x as i64).collect())
            }
            dt::FLOAT16 => TensorData::F16(
                t.int32_data
                    .iter()
                    .map(|&x| half::f16::from_bits(x as u16))
                    .collect(),
            ),
            dt::UINT8 => TensorData::U8(t.int32_data.iter().map(|&x| x as u8).collect()),
            dt::INT8 => TensorData::I8(t.int32_data.iter().map(|&x| x as i8).collect()),
            dt::BOOL => TensorData::Bool(t.int32_data.iter().map(|&x| x != 0).collect()),
            _ => TensorData::I32(t.int32_data.clone()),
        }
    };
    Tensor::new(dtype, shape, data).map_err(|e| bad(e.to_string()))
}

fn dtype_name_or(code: i32) -> String {
    dtype_of(code).map_or_else(|| dtype_name(code), |d| d.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn external(dims: &[i64], entries: &[(&str, &str)]) -> pb::TensorProto {
        pb::TensorProto {
            name: "w".into(),
            dims: dims.to_vec(),
            data_type: dt::FLOAT,
            data_location: pb::tensor_proto::DataLocation::External as i32,
            external_data: entries
                .iter()
                .map(|(k, v)| pb::StringStringEntryProto {
                    key: k.to_string(),
                    value: v.to_string(),
                })
                .collect(),
            ..Default::default()
        }
    }

    /// External data is read at its offset for exactly what the shape needs; a declared
    /// length or offset past the file, or a length other than the shape's, is refused by
    /// name before any byte is read (a length of 2^64 − 1 included).
    #[test]
    fn external_data_is_checked_against_the_file_and_the_shape() {
        let dir = std::env::temp_dir().join(format!("trellis-external-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let values: Vec<f32> = (0..4).map(|i| i as f32 + 0.5).collect();
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        std::fs::write(dir.join("w.bin"), &bytes).unwrap();
        let base = Some(dir.as_path());
        let decode = |t: &pb::TensorProto| tensor_from_proto(t, base);

        let all = decode(&external(&[4], &[("location", "w.bin"), ("length", "16")])).unwrap();
        assert_eq!(all.as_f32().unwrap(), &values[..]);
        let tail = decode(&external(&[2], &[("location", "w.bin"), ("offset", "8")])).unwrap();
        assert_eq!(tail.as_f32().unwrap(), &values[2..]);

        for (dims, entries, says) in [
            (
                &[8][..],
                &[("location", "w.bin"), ("length", "32")][..],
                "run past the file's 16 bytes",
            ),
            (
                &[4],
                &[("location", "w.bin"), ("offset", "20")],
                "run past the file's 16 bytes",
            ),
            (
                &[4],
                &[("location", "w.bin"), ("length", "18446744073709551615")],
                "run past",
            ),
            (
                &[4],
                &[
                    ("location", "w.bin"),
                    ("offset", "8"),
                    ("length", "18446744073709551615"),
                ],
                "run past",
            ),
            (&[4], &[("location", "w.bin"), ("length", "8")], "need 16"),
            (
                &[2],
                &[("location", "w.bin")],
                "holds 16 bytes at offset 0, but the tensor's shape and type need 8",
            ),
        ] {
            let e = decode(&external(dims, entries)).unwrap_err().to_string();
            assert!(e.contains(says), "{entries:?}: {e}");
            assert!(e.contains("w.bin"), "the file is named: {e}");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
