//! The canonical text of an ONNX file: what snapshot tests review and `trellis inspect
//! --proto` prints. Binary models are never snapshotted raw; their dump is.

use crate::OnnxError;
use crate::pb;
use crate::tensor::dt;
use prost::Message;
use std::collections::BTreeMap;
use trellis_ir::TensorData;

/// Name of an ONNX data-type code (`float32`, `int8`, …), as dumps print it.
pub fn type_name(code: i32) -> String {
    match code {
        dt::FLOAT => "float32".into(),
        dt::FLOAT16 => "float16".into(),
        dt::INT8 => "int8".into(),
        dt::UINT8 => "uint8".into(),
        dt::INT32 => "int32".into(),
        dt::INT64 => "int64".into(),
        dt::BOOL => "bool".into(),
        dt::DOUBLE => "float64".into(),
        c => crate::tensor::dtype_name(c),
    }
}

/// The values of a small initialiser, for dumps (decoded by the importer's tensor reader,
/// so raw and typed fields alike; external data is not followed).
fn small_values(t: &pb::TensorProto) -> Option<String> {
    let t = crate::tensor::tensor_from_proto(t, None).ok()?;
    let f = |v: &mut dyn Iterator<Item = String>| v.collect::<Vec<_>>();
    let vals = match &t.data {
        TensorData::F32(v) => f(&mut v.iter().map(|x| format!("{x:?}"))),
        TensorData::F16(v) => f(&mut v.iter().map(|x| format!("{:?}", x.to_f32()))),
        TensorData::I64(v) => f(&mut v.iter().map(|x| x.to_string())),
        TensorData::I32(v) => f(&mut v.iter().map(|x| x.to_string())),
        TensorData::I8(v) => f(&mut v.iter().map(|x| x.to_string())),
        TensorData::U8(v) => f(&mut v.iter().map(|x| x.to_string())),
        TensorData::Bool(v) => f(&mut v.iter().map(|&x| u8::from(x).to_string())),
    };
    Some(format!("[{}]", vals.join(", ")))
}

fn shape_text(t: &Option<pb::TypeProto>) -> String {
    match t.as_ref().and_then(|t| t.value.as_ref()) {
        Some(pb::type_proto::Value::TensorType(tt)) => {
            let dims: Vec<String> = tt
                .shape
                .iter()
                .flat_map(|s| &s.dim)
                .map(|d| match &d.value {
                    Some(pb::tensor_shape_proto::dimension::Value::DimValue(v)) => v.to_string(),
                    Some(pb::tensor_shape_proto::dimension::Value::DimParam(p)) => p.clone(),
                    None => "?".into(),
                })
                .collect();
            format!("{} [{}]", type_name(tt.elem_type), dims.join(", "))
        }
        _ => "?".into(),
    }
}

fn attr_text(a: &pb::AttributeProto) -> String {
    use pb::attribute_proto::AttributeType as T;
    let v = match T::try_from(a.r#type).unwrap_or(T::Undefined) {
        T::Float => format!("{:?}", a.f),
        T::Int => a.i.to_string(),
        T::String => format!("{:?}", String::from_utf8_lossy(&a.s)),
        T::Ints => format!("{:?}", a.ints),
        T::Floats => format!("{:?}", a.floats),
        T::Strings => format!(
            "{:?}",
            a.strings
                .iter()
                .map(|s| String::from_utf8_lossy(s).into_owned())
                .collect::<Vec<_>>()
        ),
        other => format!("<{other:?}>"),
    };
    format!("{}={v}", a.name)
}

/// The canonical text of an ONNX model: header, inputs, outputs, initialisers (small ones
/// with their values, large ones with a CRC-32 of their bytes), then the nodes in file
/// order with attributes sorted by name.
pub fn dump(bytes: &[u8]) -> Result<String, OnnxError> {
    let m = pb::ModelProto::decode(bytes).map_err(|e| OnnxError::Decode(e.to_string()))?;
    let g = m.graph.as_ref().ok_or(OnnxError::NoGraph)?;
    let mut s = String::new();
    let opsets: Vec<String> = m
        .opset_import
        .iter()
        .map(|o| {
            format!(
                "{} {}",
                if o.domain.is_empty() {
                    "ai.onnx"
                } else {
                    &o.domain
                },
                o.version
            )
        })
        .collect();
    s += &format!(
        "ONNX ir_version {}, opsets {}, producer {} {}\n",
        m.ir_version,
        opsets.join(", "),
        m.producer_name,
        m.producer_version
    );
    let bytes_total: usize = g.initializer.iter().map(|t| t.raw_data.len()).sum();
    s += &format!(
        "graph {:?}: {} nodes, {} initialisers ({} bytes)\n",
        g.name,
        g.node.len(),
        g.initializer.len(),
        bytes_total
    );
    let mut counts: BTreeMap<&str, usize> = BTreeMap::new();
    for n in &g.node {
        *counts.entry(n.op_type.as_str()).or_default() += 1;
    }
    let list: Vec<String> = counts.iter().map(|(k, v)| format!("{k} {v}")).collect();
    s += &format!("ops: {}\n", list.join(", "));
    for i in &g.input {
        s += &format!("input {}: {}\n", i.name, shape_text(&i.r#type));
    }
    for o in &g.output {
        s += &format!("output {}: {}\n", o.name, shape_text(&o.r#type));
    }
    s += "initialisers:\n";
    for t in &g.initializer {
        let numel: i64 = t.dims.iter().product();
        let body = match small_values(t) {
            Some(v) if numel <= 8 => format!("= {v}"),
            _ => format!("crc32 {:08x}", crc32fast::hash(&t.raw_data)),
        };
        s += &format!(
            "  {}: {} {:?} {body}\n",
            t.name,
            type_name(t.data_type),
            t.dims
        );
    }
    s += "nodes:\n";
    for n in &g.node {
        let attrs: Vec<String> = n.attribute.iter().map(attr_text).collect();
        s += &format!(
            "  {} {:?} ({}) -> ({}){}{}\n",
            n.op_type,
            n.name,
            n.input.join(", "),
            n.output.join(", "),
            if attrs.is_empty() { "" } else { " " },
            attrs.join(" ")
        );
    }
    Ok(s)
}
