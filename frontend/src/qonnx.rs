//! QONNX and FINN-ONNX import: the quantisers Brevitas exports (`Quant`/`IntQuant`,
//! `BipolarQuant`, `Trunc`) and FINN's `MultiThreshold`, in the domains qonnx and FINN
//! write them, plus FINN-ONNX's `quantization_annotation` data types.
//!
//! Attributes are read as qonnx reads them: `signed` and `narrow` of `Quant`,
//! `rounding_mode` of `Trunc` and `out_dtype` of `MultiThreshold` are required (and
//! `kernel_size`/`stride` of `Im2Col`, the window of `MaxPoolNHWC`); the
//! `Trunc` version follows the domain's opset in the model (1, or 2 from opset 2 on);
//! a `MultiThreshold` without `data_layout` takes qonnx 1.0.0's guess by rank (2: `NC`,
//! 3: `NWC`, 4: `NCHW`). Quantisers of constants are kept as nodes, not folded, so that
//! streamlining sees which weights are integers on a grid.

use crate::Val;
use crate::ops::{NodeCx, OpError};
use trellis_ir::qonnx::parse_finn_dtype;
use trellis_ir::{IntQuant, MultiThreshold, Op, RoundingMode, Trunc, TruncVersion};
use trellis_onnx::pb;

/// Domains whose nodes this module imports: qonnx's, Brevitas' older name for it, FINN's
/// (older FINN-ONNX files put `MultiThreshold` there), and FINN's hardware layers' (a
/// streamlined graph's `GlobalAccPool`).
pub const DOMAINS: [&str; 5] = [
    "qonnx.custom_op.general",
    "onnx.brevitas",
    "finn.custom_op.general",
    "finn",
    "finn.custom_op.fpgadataflow",
];

/// Op types of those domains that Trellis imports.
pub const SUPPORTED: [&str; 9] = [
    "BipolarQuant",
    "GlobalAccPool",
    "Im2Col",
    "IntQuant",
    "MaxPoolNHWC",
    "MultiThreshold",
    "Quant",
    "Trunc",
    "XnorPopcountMatMul",
];

/// True for a domain of [`DOMAINS`].
pub fn is_qonnx_domain(domain: &str) -> bool {
    DOMAINS.contains(&domain)
}

type R<T> = Result<T, OpError>;

fn bad<T>(msg: impl Into<String>) -> R<T> {
    Err(OpError::Bad(msg.into()))
}

fn required_int(cx: &NodeCx<'_>, name: &str) -> R<bool> {
    match cx.attrs().int(name) {
        Some(0) => Ok(false),
        Some(1) => Ok(true),
        Some(v) => bad(format!("attribute {name} is {v}; it must be 0 or 1")),
        None => bad(format!(
            "attribute {name} is required (qonnx has no default for it)"
        )),
    }
}

fn rounding(cx: &NodeCx<'_>, default: Option<&str>) -> R<RoundingMode> {
    let Some(s) = cx
        .attrs()
        .string("rounding_mode")
        .or(default.map(String::from))
    else {
        return bad("attribute rounding_mode is required (qonnx has no default for Trunc's)");
    };
    RoundingMode::parse(&s).ok_or_else(|| {
        OpError::Feature(format!(
            "rounding_mode {s:?} (qonnx defines ROUND, HALF_EVEN, CEIL, FLOOR, UP, DOWN, HALF_UP and HALF_DOWN)"
        ))
    })
}

/// Translates a node of a QONNX or FINN domain; `opset` is that domain's opset in the model.
pub(crate) fn translate(cx: &mut NodeCx<'_>, opset: i64) -> R<Vec<Val>> {
    let n_in = cx.node.input.len();
    let op = match cx.node.op_type.as_str() {
        "Quant" | "IntQuant" => Op::Quant(IntQuant {
            signed: required_int(cx, "signed")?,
            narrow: required_int(cx, "narrow")?,
            rounding: rounding(cx, Some("ROUND"))?,
        }),
        "BipolarQuant" => Op::BipolarQuant,
        "Trunc" => {
            let rounding = rounding(cx, None)?;
            let version = if opset >= 2 {
                let flag = |name: &str| match cx.attrs().int(name) {
                    None => Ok(name == "signed"),
                    Some(0) => Ok(false),
                    Some(1) => Ok(true),
                    Some(v) => bad(format!("attribute {name} is {v}; it must be 0 or 1")),
                };
                TruncVersion::V2 {
                    signed: flag("signed")?,
                    narrow: flag("narrow")?,
                }
            } else {
                TruncVersion::V1
            };
            Op::Trunc(Trunc { rounding, version })
        }
        "MultiThreshold" => {
            let Some(dt) = cx.attrs().string("out_dtype") else {
                return bad("attribute out_dtype is required");
            };
            let out_dtype = parse_finn_dtype(&dt).ok_or_else(|| {
                OpError::Feature(format!(
                    "out_dtype {dt:?} (Trellis thresholds into INT<n>, UINT<n>, BIPOLAR or BINARY)"
                ))
            })?;
            let rank = cx.in_ty(0)?.rank();
            let layout = cx.attrs().string("data_layout").unwrap_or_default();
            let channel_axis = if layout.is_empty() {
                // qonnx 1.0.0's guess by rank: only NWC puts channels last
                if rank == 3 { 2 } else { 1 }
            } else {
                if layout.len() != rank {
                    return bad(format!(
                        "data_layout {layout:?} has {} letters for a rank-{rank} input",
                        layout.len()
                    ));
                }
                layout.find('C').unwrap_or(1)
            };
            Op::MultiThreshold(MultiThreshold {
                out_dtype,
                out_scale: cx.attrs().float("out_scale").unwrap_or(1.0),
                out_bias: cx.attrs().float("out_bias").unwrap_or(0.0),
                channel_axis,
            })
        }
        "Im2Col" => {
            let a = cx.attrs();
            let pair = |name: &str, default: Option<[usize; 2]>| -> R<[usize; 2]> {
                match a.ints(name) {
                    Some(v) if v.len() == 2 && v.iter().all(|&x| (1..1 << 20).contains(&x)) => {
                        Ok([v[0] as usize, v[1] as usize])
                    }
                    Some(v) => bad(format!("{name} {v:?} must be two positive numbers")),
                    None => {
                        default.ok_or_else(|| OpError::Bad(format!("attribute {name} is required")))
                    }
                }
            };
            let pads = match a.ints("pad_amount") {
                None => [0; 4],
                Some(v) if v.len() == 4 && v.iter().all(|&x| (0..1 << 20).contains(&x)) => {
                    [v[0] as usize, v[1] as usize, v[2] as usize, v[3] as usize]
                }
                Some(v) => {
                    return bad(format!(
                        "pad_amount {v:?} must be four non-negative numbers"
                    ));
                }
            };
            Op::Im2Col(trellis_ir::Im2Col {
                kernel: pair("kernel_size", None)?,
                strides: pair("stride", None)?,
                pads,
                dilations: pair("dilations", Some([1, 1]))?,
                pad_value: a.int_or("pad_value", 0),
                depthwise: a.int_or("depthwise", 0) != 0,
            })
        }
        "MaxPoolNHWC" => {
            let a = cx.attrs();
            let get = |name: &str, n: usize| -> R<Vec<usize>> {
                match a.ints(name) {
                    Some(v) if v.len() == n && v.iter().all(|&x| (0..1 << 20).contains(&x)) => {
                        Ok(v.iter().map(|&x| x as usize).collect())
                    }
                    other => bad(format!("{name} {other:?} must be {n} non-negative numbers")),
                }
            };
            let (k, s, p) = (get("kernel_shape", 2)?, get("strides", 2)?, get("pads", 4)?);
            if k.contains(&0) || s.contains(&0) {
                return bad("kernel_shape and strides must be positive");
            }
            Op::MaxPoolNhwc(trellis_ir::Pool {
                kernel: [k[0], k[1]],
                strides: [s[0], s[1]],
                pads: [p[0], p[1], p[2], p[3]],
                dilations: [1, 1],
                ceil_mode: a.int_or("ceil_mode", 0) != 0,
            })
        }
        "XnorPopcountMatMul" => Op::XnorPopcountMatMul,
        // the input's shape says what NumChannels and numInputVectors repeat
        "GlobalAccPool" => Op::GlobalAccPool,
        _ => return Err(OpError::Unsupported),
    };
    let (lo, hi) = op.arity();
    if n_in < lo || n_in > hi {
        return bad(format!(
            "expects {} inputs{}, got {n_in}",
            lo,
            if let Op::Trunc(_) = op {
                format!(" at the domain's opset {opset}")
            } else {
                String::new()
            }
        ));
    }
    let widths: &[usize] = match &op {
        Op::Quant(_) => &[3],
        Op::Trunc(t) if t.version == TruncVersion::V1 => &[3, 4],
        Op::Trunc(_) => &[3, 5],
        _ => &[],
    };
    for &i in widths {
        if let (_, crate::Val::Const(t)) = cx.arg(i)?
            && let [w] = t.to_f64_vec()[..]
            && !(w.fract() == 0.0 && (1.0..=32.0).contains(&w))
        {
            return bad(format!(
                "bit width {w} (input {i}) is not a whole number of bits from 1 to 32"
            ));
        }
    }
    let ins = (0..n_in).map(|i| cx.arg(i)).collect::<R<Vec<_>>>()?;
    cx.emit(op, ins)
}

/// The FINN data types a FINN-ONNX file annotates (`quantization_annotation`, key
/// `finn_datatype`): tensor name → integer type. Float and scaled types carry nothing
/// Trellis uses and are skipped; a name that is not a FINN type is an error.
pub(crate) fn annotations(g: &pb::GraphProto) -> Result<Vec<(String, trellis_ir::DType)>, String> {
    let mut out = Vec::new();
    for a in &g.quantization_annotation {
        for kv in &a.quant_parameter_tensor_names {
            if kv.key != "finn_datatype" {
                continue;
            }
            let v = kv.value.as_str();
            if v.starts_with("FLOAT") || v.starts_with("SCALEDINT") || v.starts_with("FIXED") {
                continue;
            }
            let d = parse_finn_dtype(v).ok_or_else(|| {
                format!(
                    "tensor {:?} is annotated with FINN data type {v:?}, which Trellis does not know",
                    a.tensor_name
                )
            })?;
            out.push((a.tensor_name.clone(), d));
        }
    }
    Ok(out)
}
