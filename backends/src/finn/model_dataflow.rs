//! `model_dataflow.onnx`: the folded hardware layers as FINN writes its dataflow model —
//! one node per layer with FINN's op type (`MVAU_hls`, …) in FINN's domain
//! (`finn.custom_op.fpgadataflow.hls` / `.rtl`), its name, FINN's node attributes (MW, MH,
//! PE, SIMD, the data types, ActVal, numInputVectors, mem_mode, ram_style, resType, …)
//! and its weights and thresholds as initialisers in FINN's layouts (MVAU `[MW, MH]`, VVAU
//! `[C, 1, kh, kw]`, thresholds `[channels, steps]`). Its input is the NHWC stream the host
//! feeds the accelerator; FINN's custom-op classes read it.

use super::dataflow::{Dataflow, Kind, Thresholds};
use prost::Message;
use trellis_onnx::export::{attr_i, attr_s};
use trellis_onnx::pb;

fn attr_ints(name: &str, v: &[usize]) -> pb::AttributeProto {
    let v: Vec<i64> = v.iter().map(|&x| x as i64).collect();
    trellis_onnx::export::attr_ints(name, &v)
}

fn tensor(name: &str, dims: &[usize], data: Vec<f32>) -> pb::TensorProto {
    pb::TensorProto {
        name: name.into(),
        dims: dims.iter().map(|&d| d as i64).collect(),
        data_type: pb::tensor_proto::DataType::Float as i32,
        float_data: data,
        ..Default::default()
    }
}

fn value_info(name: &str, dims: &[usize]) -> pb::ValueInfoProto {
    use pb::tensor_shape_proto::{Dimension, dimension::Value};
    pb::ValueInfoProto {
        name: name.into(),
        r#type: Some(pb::TypeProto {
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: pb::tensor_proto::DataType::Float as i32,
                shape: Some(pb::TensorShapeProto {
                    dim: dims
                        .iter()
                        .map(|&d| Dimension {
                            value: Some(Value::DimValue(d as i64)),
                            ..Default::default()
                        })
                        .collect(),
                }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

fn thresholds_tensor(name: &str, t: &Thresholds) -> pb::TensorProto {
    let data: Vec<f32> = if t.float.is_empty() {
        t.int.iter().map(|&x| x as f32).collect()
    } else {
        t.float.clone()
    };
    tensor(name, &[t.channels, t.steps], data)
}

/// The dataflow model's bytes.
pub fn write(df: &Dataflow, producer_version: &str) -> Vec<u8> {
    let (_, in_shape, perm) = &df.input;
    let stream_shape: Vec<usize> = match perm {
        Some(p) => p.iter().map(|&a| in_shape[a]).collect(),
        None => in_shape.clone(),
    };
    let mut nodes = Vec::new();
    let mut inits = Vec::new();
    let mut infos = Vec::new();
    let input = value_info("global_in", &stream_shape);
    let mut output = input.clone();
    // each layer's output tensors, one per port
    let outs: Vec<Vec<String>> = df
        .layers
        .iter()
        .enumerate()
        .map(|(i, l)| match l.output_ports() {
            _ if i + 1 == df.layers.len() => vec!["global_out".to_string()],
            1 => vec![format!("{}_out", l.name)],
            n => (0..n).map(|k| format!("{}_out{k}", l.name)).collect(),
        })
        .collect();
    for (i, l) in df.layers.iter().enumerate() {
        let mut inputs: Vec<String> = if l.inputs.is_empty() {
            vec!["global_in".to_string()]
        } else {
            l.inputs
                .iter()
                .map(|&(p, port)| outs[p][port].clone())
                .collect()
        };
        let (idt, odt) = (l.input_dt.name(), l.output_dt.name());
        let mut a = vec![attr_s("backend", "fpgadataflow")];
        match &l.kind {
            Kind::Mvau {
                mw,
                mh,
                num_input_vectors,
                weights,
                weight_dt,
                acc_dt,
                thresholds,
                binary_xnor,
                mem_mode,
                ram_style,
                res_type,
                ..
            } => {
                let w = format!("{}_weights", l.name);
                inits.push(tensor(
                    &w,
                    &[*mw, *mh],
                    weights.iter().map(|&x| x as f32).collect(),
                ));
                inputs.push(w);
                if let Some(t) = thresholds {
                    let n = format!("{}_thresholds", l.name);
                    inits.push(thresholds_tensor(&n, t));
                    inputs.push(n);
                }
                a.extend([
                    attr_i("MW", *mw as i64),
                    attr_i("MH", *mh as i64),
                    attr_i("PE", l.pe as i64),
                    attr_i("SIMD", l.simd as i64),
                    attr_s("inputDataType", &idt),
                    attr_s("weightDataType", &weight_dt.name()),
                    attr_s("outputDataType", &odt),
                    attr_s("accDataType", &acc_dt.name()),
                    attr_i("ActVal", thresholds.as_ref().map_or(0, |t| t.act_val)),
                    attr_i("binaryXnorMode", i64::from(*binary_xnor)),
                    attr_i("noActivation", i64::from(thresholds.is_none())),
                    attr_ints("numInputVectors", num_input_vectors),
                    attr_s("mem_mode", mem_mode),
                    attr_s("ram_style", ram_style),
                    attr_s("resType", res_type),
                ]);
            }
            Kind::Vvau {
                channels,
                kernel,
                dim,
                weights,
                weight_dt,
                acc_dt,
                thresholds,
                mem_mode,
                ram_style,
                res_type,
                ..
            } => {
                let w = format!("{}_weights", l.name);
                inits.push(tensor(
                    &w,
                    &[*channels, 1, kernel[0], kernel[1]],
                    weights.iter().map(|&x| x as f32).collect(),
                ));
                inputs.push(w);
                if let Some(t) = thresholds {
                    let n = format!("{}_thresholds", l.name);
                    inits.push(thresholds_tensor(&n, t));
                    inputs.push(n);
                }
                a.extend([
                    attr_i("PE", l.pe as i64),
                    attr_i("SIMD", l.simd as i64),
                    attr_ints("Dim", dim),
                    attr_i("Channels", *channels as i64),
                    attr_ints("Kernel", kernel),
                    attr_s("inputDataType", &idt),
                    attr_s("weightDataType", &weight_dt.name()),
                    attr_s("outputDataType", &odt),
                    attr_s("accDataType", &acc_dt.name()),
                    attr_i("ActVal", thresholds.as_ref().map_or(0, |t| t.act_val)),
                    attr_i("noActivation", i64::from(thresholds.is_none())),
                    attr_s("mem_mode", mem_mode),
                    attr_s("ram_style", ram_style),
                    attr_s("resType", res_type),
                ]);
            }
            Kind::Thresholding {
                num_input_vectors,
                thresholds,
            } => {
                let n = format!("{}_thresholds", l.name);
                inits.push(thresholds_tensor(&n, thresholds));
                inputs.push(n);
                a.extend([
                    attr_i("NumChannels", thresholds.channels as i64),
                    attr_i("PE", l.pe as i64),
                    attr_i("numSteps", thresholds.steps as i64),
                    attr_s("inputDataType", &idt),
                    attr_s("weightDataType", &thresholds.dt.name()),
                    attr_s("outputDataType", &odt),
                    attr_ints("numInputVectors", num_input_vectors),
                    attr_i("ActVal", thresholds.act_val),
                ]);
            }
            Kind::Swg {
                ifm_ch,
                ifm_dim,
                ofm_dim,
                kernel,
                stride,
                dilation,
                depthwise,
                ram_style,
            } => a.extend([
                attr_ints("ConvKernelDim", kernel),
                attr_i("IFMChannels", *ifm_ch as i64),
                attr_ints("IFMDim", ifm_dim),
                attr_ints("OFMDim", ofm_dim),
                attr_i("SIMD", l.simd as i64),
                attr_ints("Stride", stride),
                attr_ints("Dilation", dilation),
                attr_s("inputDataType", &idt),
                attr_s("outputDataType", &odt),
                attr_i("depthwise", i64::from(*depthwise)),
                attr_s("ram_style", ram_style),
            ]),
            Kind::FmPadding {
                img_dim,
                padding,
                channels,
            } => a.extend([
                attr_ints("ImgDim", img_dim),
                attr_ints("Padding", padding),
                attr_i("NumChannels", *channels as i64),
                attr_i("SIMD", l.simd as i64),
                attr_s("inputDataType", &idt),
            ]),
            Kind::Pool {
                channels,
                kernel,
                out_dims,
            } => a.extend([
                attr_i("Channels", *channels as i64),
                attr_i("PE", l.pe as i64),
                attr_ints("KernelSize", kernel),
                attr_s("Function", "MaxPool"),
                attr_ints("OutImgDims", out_dims),
                attr_i("BatchSize", 1),
                attr_s("InputDataType", &idt),
                attr_s("OutputDataType", &odt),
                attr_i("AccumBits", 0),
                attr_i("Size", 0),
            ]),
            Kind::LabelSelect { labels, k } => a.extend([
                attr_i("Labels", *labels as i64),
                attr_i("PE", l.pe as i64),
                attr_i("K", *k as i64),
                attr_s("inputDataType", &idt),
                attr_s("outputDataType", &odt),
                attr_ints("numInputVectors", &[1]),
            ]),
            Kind::GlobalAccPool { channels, dims } => a.extend([
                attr_i("NumChannels", *channels as i64),
                attr_i("PE", l.pe as i64),
                attr_s("inputDataType", &idt),
                attr_ints("numInputVectors", &[1, dims[0], dims[1]]),
            ]),
            Kind::DuplicateStreams {
                channels,
                num_input_vectors,
                outputs,
            } => a.extend([
                attr_i("NumChannels", *channels as i64),
                attr_i("PE", l.pe as i64),
                attr_i("NumOutputStreams", *outputs as i64),
                attr_s("inputDataType", &idt),
                attr_ints("numInputVectors", num_input_vectors),
            ]),
            Kind::ElementwiseAdd { shape, rhs_dt, .. } => a.extend([
                attr_s("lhs_dtype", &idt),
                attr_s("rhs_dtype", &rhs_dt.name()),
                attr_s("out_dtype", &odt),
                attr_ints("lhs_shape", shape),
                attr_ints("rhs_shape", shape),
                attr_ints("out_shape", shape),
                attr_s("lhs_style", "input"),
                attr_s("rhs_style", "input"),
                attr_i("PE", l.pe as i64),
            ]),
        }
        let style = if l.op_type().ends_with("_rtl") {
            "rtl"
        } else {
            "hls"
        };
        nodes.push(pb::NodeProto {
            input: inputs,
            output: outs[i].clone(),
            name: l.name.clone(),
            op_type: l.op_type().into(),
            domain: format!("finn.custom_op.fpgadataflow.{style}"),
            attribute: a,
            ..Default::default()
        });
        for out in &outs[i] {
            let info = value_info(out, &l.out_shape());
            if i + 1 == df.layers.len() {
                output = info;
            } else {
                infos.push(info);
            }
        }
    }
    let model = pb::ModelProto {
        ir_version: 8,
        opset_import: [
            "",
            "finn.custom_op.fpgadataflow.hls",
            "finn.custom_op.fpgadataflow.rtl",
        ]
        .iter()
        .map(|d| pb::OperatorSetIdProto {
            domain: d.to_string(),
            version: if d.is_empty() { 13 } else { 1 },
        })
        .collect(),
        producer_name: "trellis".into(),
        producer_version: producer_version.into(),
        graph: Some(pb::GraphProto {
            node: nodes,
            name: "dataflow".into(),
            initializer: inits,
            input: vec![input],
            output: vec![output],
            value_info: infos,
            ..Default::default()
        }),
        ..Default::default()
    };
    model.encode_to_vec()
}
