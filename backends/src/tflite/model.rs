//! A TFLite model in memory — one subgraph, its tensors, operators, operator codes and
//! buffers — with the flatbuffer writer, a reader for any `.tflite` file and the canonical
//! text dump that snapshots review.
//!
//! The flatbuffer schema is the generated one `tract-tflite` exposes
//! (`tract_tflite::tflite`); nothing here is vendored. The writer follows what the runtime
//! checks: `Model.version = 3`, the `TFL3` identifier, an empty buffer 0 (tensors without
//! data point at it), and operator codes with `deprecated_builtin_code = min(code, 127)`
//! beside the 32-bit `builtin_code`. The reader takes the larger of the two, as LiteRT does.

use super::TfliteError;
use flatbuffers::{FlatBufferBuilder, WIPOffset};
use std::fmt::Write;
use tract_tflite::tflite as fb;

/// TFLite tensor element types Trellis writes or reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum TType {
    /// FLOAT32 (0).
    F32,
    /// FLOAT16 (1).
    F16,
    /// INT32 (2).
    I32,
    /// UINT8 (3).
    U8,
    /// INT64 (4).
    I64,
    /// BOOL (6).
    Bool,
    /// INT16 (7).
    I16,
    /// INT8 (9).
    I8,
    /// Any other schema type, by code.
    Other(i8),
}

impl TType {
    /// The schema's code.
    pub fn code(self) -> i8 {
        match self {
            TType::F32 => 0,
            TType::F16 => 1,
            TType::I32 => 2,
            TType::U8 => 3,
            TType::I64 => 4,
            TType::Bool => 6,
            TType::I16 => 7,
            TType::I8 => 9,
            TType::Other(c) => c,
        }
    }

    /// The type of a schema code.
    pub fn from_code(c: i8) -> TType {
        match c {
            0 => TType::F32,
            1 => TType::F16,
            2 => TType::I32,
            3 => TType::U8,
            4 => TType::I64,
            6 => TType::Bool,
            7 => TType::I16,
            9 => TType::I8,
            c => TType::Other(c),
        }
    }

    /// The schema's name (`INT8`, `FLOAT32` …).
    pub fn name(self) -> String {
        fb::TensorType(self.code())
            .variant_name()
            .map_or_else(|| format!("TYPE_{}", self.code()), str::to_string)
    }

    /// Bytes per element (0 when unknown).
    pub fn size(self) -> usize {
        match self {
            TType::F32 | TType::I32 => 4,
            TType::F16 | TType::I16 => 2,
            TType::U8 | TType::I8 | TType::Bool => 1,
            TType::I64 => 8,
            TType::Other(_) => 0,
        }
    }
}

/// Per-tensor or per-axis affine quantisation: `real = scale · (q − zero_point)`.
#[derive(Clone, Debug, PartialEq)]
pub struct QParams {
    /// One scale, or one per slice of `dim`.
    pub scale: Vec<f32>,
    /// One zero point per scale.
    pub zero_point: Vec<i64>,
    /// The quantised dimension for per-axis parameters.
    pub dim: i32,
}

/// One tensor of the subgraph.
#[derive(Clone, Debug, PartialEq)]
pub struct TensorDef {
    /// Name (the IR value's name where there is one).
    pub name: String,
    /// Shape (NHWC for images).
    pub shape: Vec<i32>,
    /// Element type.
    pub ty: TType,
    /// Index of its data buffer; 0 when it has none.
    pub buffer: u32,
    /// Quantisation, if any.
    pub quant: Option<QParams>,
}

/// Fused activation of an operator (`ActivationFunctionType`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    /// NONE.
    None,
    /// RELU.
    Relu,
    /// RELU_N1_TO_1.
    ReluN1To1,
    /// RELU6.
    Relu6,
    /// Any other code.
    Other(i8),
}

impl Activation {
    fn code(self) -> i8 {
        match self {
            Activation::None => 0,
            Activation::Relu => 1,
            Activation::ReluN1To1 => 2,
            Activation::Relu6 => 3,
            Activation::Other(c) => c,
        }
    }

    fn from_code(c: i8) -> Activation {
        match c {
            0 => Activation::None,
            1 => Activation::Relu,
            2 => Activation::ReluN1To1,
            3 => Activation::Relu6,
            c => Activation::Other(c),
        }
    }

    fn name(self) -> String {
        fb::ActivationFunctionType(self.code())
            .variant_name()
            .map_or_else(|| format!("ACT_{}", self.code()), str::to_string)
    }
}

/// TFLite's two padding rules.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Padding {
    /// SAME: output `ceil(in / stride)`, the odd pixel of padding after.
    Same,
    /// VALID: no padding.
    Valid,
}

/// The options table of an operator (only the tables Trellis writes are typed; others are
/// kept by name so third-party models dump too).
#[derive(Clone, Debug, PartialEq)]
pub enum Options {
    /// No options table.
    None,
    /// CONV_2D.
    Conv2D {
        /// Padding rule.
        padding: Padding,
        /// Strides (h, w).
        stride: [i32; 2],
        /// Dilations (h, w).
        dilation: [i32; 2],
        /// Fused activation.
        act: Activation,
    },
    /// DEPTHWISE_CONV_2D.
    Depthwise {
        /// Padding rule.
        padding: Padding,
        /// Strides (h, w).
        stride: [i32; 2],
        /// Dilations (h, w).
        dilation: [i32; 2],
        /// Output channels per input channel.
        depth_multiplier: i32,
        /// Fused activation.
        act: Activation,
    },
    /// MAX_POOL_2D / AVERAGE_POOL_2D.
    Pool {
        /// Padding rule.
        padding: Padding,
        /// Strides (h, w).
        stride: [i32; 2],
        /// Window (h, w).
        filter: [i32; 2],
        /// Fused activation.
        act: Activation,
    },
    /// FULLY_CONNECTED.
    FullyConnected {
        /// Fused activation.
        act: Activation,
        /// Keep the input's leading dimensions.
        keep_num_dims: bool,
        /// Weights format is not DEFAULT.
        shuffled: bool,
    },
    /// ADD / SUB / MUL.
    Arith {
        /// Fused activation.
        act: Activation,
    },
    /// CONCATENATION.
    Concat {
        /// Axis (of the NHWC tensor).
        axis: i32,
        /// Fused activation.
        act: Activation,
    },
    /// RESHAPE.
    Reshape {
        /// The output shape.
        new_shape: Vec<i32>,
    },
    /// SOFTMAX.
    Softmax {
        /// Inverse temperature.
        beta: f32,
    },
    /// RESIZE_BILINEAR / RESIZE_NEAREST_NEIGHBOR.
    Resize {
        /// align_corners.
        align_corners: bool,
        /// half_pixel_centers.
        half_pixel_centers: bool,
    },
    /// MEAN and the other reductions.
    Reducer {
        /// Keep reduced axes as 1.
        keep_dims: bool,
    },
    /// LEAKY_RELU.
    LeakyRelu {
        /// Negative slope.
        alpha: f32,
    },
    /// SPLIT.
    Split {
        /// Number of equal parts.
        num_splits: i32,
    },
    /// An empty options table of the given union type (PAD, QUANTIZE, SLICE …).
    Empty(u8),
    /// A table Trellis does not interpret, by union name.
    Other(String),
}

/// One operator: which code, which tensors (−1 for an omitted optional input), options.
#[derive(Clone, Debug, PartialEq)]
pub struct Operator {
    /// Index into the model's operator codes.
    pub opcode: u32,
    /// Input tensors.
    pub inputs: Vec<i32>,
    /// Output tensors.
    pub outputs: Vec<i32>,
    /// Options table.
    pub options: Options,
}

/// An operator code: builtin code (or a custom name) and version.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub struct OpCode {
    /// `BuiltinOperator` value (32 for CUSTOM).
    pub code: i32,
    /// Operator version.
    pub version: i32,
    /// Custom operator name.
    pub custom: Option<String>,
}

impl OpCode {
    /// The builtin's schema name (`CONV_2D` …), or the custom op's name.
    pub fn name(&self) -> String {
        if let Some(c) = &self.custom {
            return c.clone();
        }
        fb::BuiltinOperator(self.code)
            .variant_name()
            .map_or_else(|| format!("BUILTIN_{}", self.code), str::to_string)
    }
}

/// A one-subgraph TFLite model.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Model {
    /// `Model.description`.
    pub description: String,
    /// The subgraph's name.
    pub name: String,
    /// Operator codes.
    pub opcodes: Vec<OpCode>,
    /// Tensors.
    pub tensors: Vec<TensorDef>,
    /// Operators in execution order.
    pub operators: Vec<Operator>,
    /// Buffers; buffer 0 is the empty sentinel.
    pub buffers: Vec<Vec<u8>>,
    /// Subgraph inputs.
    pub inputs: Vec<i32>,
    /// Subgraph outputs.
    pub outputs: Vec<i32>,
}

impl Model {
    /// An empty model with the sentinel buffer.
    pub fn new(name: &str, description: &str) -> Model {
        Model {
            description: description.into(),
            name: name.into(),
            buffers: vec![Vec::new()],
            ..Model::default()
        }
    }

    /// The operator code of operator `i`.
    pub fn opcode_of(&self, op: &Operator) -> &OpCode {
        &self.opcodes[op.opcode as usize]
    }

    /// Whether tensor `t` holds constant data.
    pub fn is_constant(&self, t: i32) -> bool {
        t >= 0
            && self
                .tensors
                .get(t as usize)
                .is_some_and(|d| d.buffer != 0 && !self.buffers[d.buffer as usize].is_empty())
    }

    /// The bytes of a constant tensor.
    pub fn data(&self, t: i32) -> &[u8] {
        &self.buffers[self.tensors[t as usize].buffer as usize]
    }
}

fn options_type(o: &Options, code: i32) -> fb::BuiltinOptions {
    use fb::BuiltinOperator as B;
    let op = B(code);
    match o {
        Options::None | Options::Other(_) => fb::BuiltinOptions::NONE,
        Options::Conv2D { .. } => fb::BuiltinOptions::Conv2DOptions,
        Options::Depthwise { .. } => fb::BuiltinOptions::DepthwiseConv2DOptions,
        Options::Pool { .. } => fb::BuiltinOptions::Pool2DOptions,
        Options::FullyConnected { .. } => fb::BuiltinOptions::FullyConnectedOptions,
        Options::Arith { .. } if op == B::SUB => fb::BuiltinOptions::SubOptions,
        Options::Arith { .. } if op == B::MUL => fb::BuiltinOptions::MulOptions,
        Options::Arith { .. } => fb::BuiltinOptions::AddOptions,
        Options::Concat { .. } => fb::BuiltinOptions::ConcatenationOptions,
        Options::Reshape { .. } => fb::BuiltinOptions::ReshapeOptions,
        Options::Softmax { .. } => fb::BuiltinOptions::SoftmaxOptions,
        Options::Resize { .. } if op == B::RESIZE_BILINEAR => {
            fb::BuiltinOptions::ResizeBilinearOptions
        }
        Options::Resize { .. } => fb::BuiltinOptions::ResizeNearestNeighborOptions,
        Options::Reducer { .. } => fb::BuiltinOptions::ReducerOptions,
        Options::LeakyRelu { .. } => fb::BuiltinOptions::LeakyReluOptions,
        Options::Split { .. } => fb::BuiltinOptions::SplitOptions,
        Options::Empty(t) => fb::BuiltinOptions(*t),
    }
}

fn padding(p: Padding) -> fb::Padding {
    match p {
        Padding::Same => fb::Padding::SAME,
        Padding::Valid => fb::Padding::VALID,
    }
}

fn write_options(
    b: &mut FlatBufferBuilder<'_>,
    o: &Options,
    code: i32,
) -> Option<WIPOffset<flatbuffers::UnionWIPOffset>> {
    let op = fb::BuiltinOperator(code);
    let act = |a: &Activation| fb::ActivationFunctionType(a.code());
    Some(match o {
        Options::None | Options::Other(_) => return None,
        Options::Conv2D {
            padding: p,
            stride,
            dilation,
            act: a,
        } => fb::Conv2DOptions::create(
            b,
            &fb::Conv2DOptionsArgs {
                padding: padding(*p),
                stride_h: stride[0],
                stride_w: stride[1],
                fused_activation_function: act(a),
                dilation_h_factor: dilation[0],
                dilation_w_factor: dilation[1],
            },
        )
        .as_union_value(),
        Options::Depthwise {
            padding: p,
            stride,
            dilation,
            depth_multiplier,
            act: a,
        } => fb::DepthwiseConv2DOptions::create(
            b,
            &fb::DepthwiseConv2DOptionsArgs {
                padding: padding(*p),
                stride_h: stride[0],
                stride_w: stride[1],
                depth_multiplier: *depth_multiplier,
                fused_activation_function: act(a),
                dilation_h_factor: dilation[0],
                dilation_w_factor: dilation[1],
            },
        )
        .as_union_value(),
        Options::Pool {
            padding: p,
            stride,
            filter,
            act: a,
        } => fb::Pool2DOptions::create(
            b,
            &fb::Pool2DOptionsArgs {
                padding: padding(*p),
                stride_h: stride[0],
                stride_w: stride[1],
                filter_height: filter[0],
                filter_width: filter[1],
                fused_activation_function: act(a),
            },
        )
        .as_union_value(),
        Options::FullyConnected {
            act: a,
            keep_num_dims,
            shuffled,
        } => fb::FullyConnectedOptions::create(
            b,
            &fb::FullyConnectedOptionsArgs {
                fused_activation_function: act(a),
                weights_format: if *shuffled {
                    fb::FullyConnectedOptionsWeightsFormat::SHUFFLED4x16INT8
                } else {
                    fb::FullyConnectedOptionsWeightsFormat::DEFAULT
                },
                keep_num_dims: *keep_num_dims,
                asymmetric_quantize_inputs: false,
            },
        )
        .as_union_value(),
        // Each operator gets its own table: the tables differ in field layout.
        Options::Arith { act: a } if op == fb::BuiltinOperator::MUL => fb::MulOptions::create(
            b,
            &fb::MulOptionsArgs {
                fused_activation_function: act(a),
            },
        )
        .as_union_value(),
        Options::Arith { act: a } if op == fb::BuiltinOperator::SUB => fb::SubOptions::create(
            b,
            &fb::SubOptionsArgs {
                fused_activation_function: act(a),
                pot_scale_int16: true,
            },
        )
        .as_union_value(),
        Options::Arith { act: a } => fb::AddOptions::create(
            b,
            &fb::AddOptionsArgs {
                fused_activation_function: act(a),
                pot_scale_int16: true,
            },
        )
        .as_union_value(),
        Options::Concat { axis, act: a } => fb::ConcatenationOptions::create(
            b,
            &fb::ConcatenationOptionsArgs {
                axis: *axis,
                fused_activation_function: act(a),
            },
        )
        .as_union_value(),
        Options::Reshape { new_shape } => {
            let s = b.create_vector(new_shape);
            fb::ReshapeOptions::create(b, &fb::ReshapeOptionsArgs { new_shape: Some(s) })
                .as_union_value()
        }
        Options::Softmax { beta } => {
            fb::SoftmaxOptions::create(b, &fb::SoftmaxOptionsArgs { beta: *beta }).as_union_value()
        }
        Options::Resize {
            align_corners,
            half_pixel_centers,
        } if op == fb::BuiltinOperator::RESIZE_BILINEAR => fb::ResizeBilinearOptions::create(
            b,
            &fb::ResizeBilinearOptionsArgs {
                align_corners: *align_corners,
                half_pixel_centers: *half_pixel_centers,
            },
        )
        .as_union_value(),
        Options::Resize {
            align_corners,
            half_pixel_centers,
        } => fb::ResizeNearestNeighborOptions::create(
            b,
            &fb::ResizeNearestNeighborOptionsArgs {
                align_corners: *align_corners,
                half_pixel_centers: *half_pixel_centers,
            },
        )
        .as_union_value(),
        Options::Reducer { keep_dims } => fb::ReducerOptions::create(
            b,
            &fb::ReducerOptionsArgs {
                keep_dims: *keep_dims,
            },
        )
        .as_union_value(),
        Options::LeakyRelu { alpha } => {
            fb::LeakyReluOptions::create(b, &fb::LeakyReluOptionsArgs { alpha: *alpha })
                .as_union_value()
        }
        Options::Split { num_splits } => fb::SplitOptions::create(
            b,
            &fb::SplitOptionsArgs {
                num_splits: *num_splits,
            },
        )
        .as_union_value(),
        Options::Empty(_) => {
            // Every empty options table has the same (field-less) layout.
            fb::PadOptions::create(b, &fb::PadOptionsArgs {}).as_union_value()
        }
    })
}

/// Serialises a model to flatbuffer bytes (`TFL3`, version 3). Deterministic: the same
/// model gives the same bytes.
pub fn write(m: &Model) -> Vec<u8> {
    let mut b = FlatBufferBuilder::with_capacity(
        1024 + m.buffers.iter().map(Vec::len).sum::<usize>() * 11 / 10,
    );
    let buffers: Vec<_> = m
        .buffers
        .iter()
        .map(|d| {
            // Rust's generated code does not honour the schema's force_align(16); LiteRT
            // reads unaligned buffers (it copies weights it repacks).
            let data = (!d.is_empty()).then(|| b.create_vector(d));
            fb::Buffer::create(&mut b, &fb::BufferArgs { data })
        })
        .collect();
    let tensors: Vec<_> = m
        .tensors
        .iter()
        .map(|t| {
            let shape = b.create_vector(&t.shape);
            let name = b.create_string(&t.name);
            let quantization = t.quant.as_ref().map(|q| {
                let scale = b.create_vector(&q.scale);
                let zero_point = b.create_vector(&q.zero_point);
                fb::QuantizationParameters::create(
                    &mut b,
                    &fb::QuantizationParametersArgs {
                        min: None,
                        max: None,
                        scale: Some(scale),
                        zero_point: Some(zero_point),
                        details_type: fb::QuantizationDetails::NONE,
                        details: None,
                        quantized_dimension: q.dim,
                    },
                )
            });
            fb::Tensor::create(
                &mut b,
                &fb::TensorArgs {
                    shape: Some(shape),
                    type_: fb::TensorType(t.ty.code()),
                    buffer: t.buffer,
                    name: Some(name),
                    quantization,
                    is_variable: false,
                    sparsity: None,
                    shape_signature: None,
                    has_rank: false,
                    variant_tensors: None,
                },
            )
        })
        .collect();
    let operators: Vec<_> = m
        .operators
        .iter()
        .map(|o| {
            let inputs = b.create_vector(&o.inputs);
            let outputs = b.create_vector(&o.outputs);
            let code = m.opcodes[o.opcode as usize].code;
            let builtin_options = write_options(&mut b, &o.options, code);
            fb::Operator::create(
                &mut b,
                &fb::OperatorArgs {
                    opcode_index: o.opcode,
                    inputs: Some(inputs),
                    outputs: Some(outputs),
                    builtin_options_type: options_type(&o.options, code),
                    builtin_options,
                    custom_options: None,
                    custom_options_format: fb::CustomOptionsFormat::FLEXBUFFERS,
                    mutating_variable_inputs: None,
                    intermediates: None,
                },
            )
        })
        .collect();
    let tensors = b.create_vector(&tensors);
    let operators = b.create_vector(&operators);
    let inputs = b.create_vector(&m.inputs);
    let outputs = b.create_vector(&m.outputs);
    let sg_name = b.create_string(&m.name);
    let subgraph = fb::SubGraph::create(
        &mut b,
        &fb::SubGraphArgs {
            tensors: Some(tensors),
            inputs: Some(inputs),
            outputs: Some(outputs),
            operators: Some(operators),
            name: Some(sg_name),
        },
    );
    let opcodes: Vec<_> = m
        .opcodes
        .iter()
        .map(|c| {
            let custom_code = c.custom.as_ref().map(|s| b.create_string(s));
            fb::OperatorCode::create(
                &mut b,
                &fb::OperatorCodeArgs {
                    deprecated_builtin_code: c.code.min(127) as i8,
                    custom_code,
                    version: c.version,
                    builtin_code: fb::BuiltinOperator(c.code),
                },
            )
        })
        .collect();
    let opcodes = b.create_vector(&opcodes);
    let subgraphs = b.create_vector(&[subgraph]);
    let buffers = b.create_vector(&buffers);
    let description = b.create_string(&m.description);
    let model = fb::Model::create(
        &mut b,
        &fb::ModelArgs {
            version: 3,
            operator_codes: Some(opcodes),
            subgraphs: Some(subgraphs),
            description: Some(description),
            buffers: Some(buffers),
            metadata_buffer: None,
            metadata: None,
            signature_defs: None,
        },
    );
    fb::finish_model_buffer(&mut b, model);
    b.finished_data().to_vec()
}

fn read_options(o: &fb::Operator<'_>) -> Options {
    let t = o.builtin_options_type();
    let act = |c: fb::ActivationFunctionType| Activation::from_code(c.0);
    let pad = |p: fb::Padding| {
        if p == fb::Padding::SAME {
            Padding::Same
        } else {
            Padding::Valid
        }
    };
    if t == fb::BuiltinOptions::NONE {
        return Options::None;
    }
    let read = || -> Option<Options> {
        Some(match t {
            fb::BuiltinOptions::Conv2DOptions => {
                let c = o.builtin_options_as_conv_2_doptions()?;
                Options::Conv2D {
                    padding: pad(c.padding()),
                    stride: [c.stride_h(), c.stride_w()],
                    dilation: [c.dilation_h_factor(), c.dilation_w_factor()],
                    act: act(c.fused_activation_function()),
                }
            }
            fb::BuiltinOptions::DepthwiseConv2DOptions => {
                let c = o.builtin_options_as_depthwise_conv_2_doptions()?;
                Options::Depthwise {
                    padding: pad(c.padding()),
                    stride: [c.stride_h(), c.stride_w()],
                    dilation: [c.dilation_h_factor(), c.dilation_w_factor()],
                    depth_multiplier: c.depth_multiplier(),
                    act: act(c.fused_activation_function()),
                }
            }
            fb::BuiltinOptions::Pool2DOptions => {
                let c = o.builtin_options_as_pool_2_doptions()?;
                Options::Pool {
                    padding: pad(c.padding()),
                    stride: [c.stride_h(), c.stride_w()],
                    filter: [c.filter_height(), c.filter_width()],
                    act: act(c.fused_activation_function()),
                }
            }
            fb::BuiltinOptions::FullyConnectedOptions => {
                let c = o.builtin_options_as_fully_connected_options()?;
                Options::FullyConnected {
                    act: act(c.fused_activation_function()),
                    keep_num_dims: c.keep_num_dims(),
                    shuffled: c.weights_format() != fb::FullyConnectedOptionsWeightsFormat::DEFAULT,
                }
            }
            fb::BuiltinOptions::AddOptions => Options::Arith {
                act: act(o
                    .builtin_options_as_add_options()?
                    .fused_activation_function()),
            },
            fb::BuiltinOptions::SubOptions => Options::Arith {
                act: act(o
                    .builtin_options_as_sub_options()?
                    .fused_activation_function()),
            },
            fb::BuiltinOptions::MulOptions => Options::Arith {
                act: act(o
                    .builtin_options_as_mul_options()?
                    .fused_activation_function()),
            },
            fb::BuiltinOptions::ConcatenationOptions => {
                let c = o.builtin_options_as_concatenation_options()?;
                Options::Concat {
                    axis: c.axis(),
                    act: act(c.fused_activation_function()),
                }
            }
            fb::BuiltinOptions::ReshapeOptions => Options::Reshape {
                new_shape: o
                    .builtin_options_as_reshape_options()?
                    .new_shape()
                    .map(|v| v.iter().collect())
                    .unwrap_or_default(),
            },
            fb::BuiltinOptions::SoftmaxOptions => Options::Softmax {
                beta: o.builtin_options_as_softmax_options()?.beta(),
            },
            fb::BuiltinOptions::ResizeBilinearOptions => {
                let c = o.builtin_options_as_resize_bilinear_options()?;
                Options::Resize {
                    align_corners: c.align_corners(),
                    half_pixel_centers: c.half_pixel_centers(),
                }
            }
            fb::BuiltinOptions::ResizeNearestNeighborOptions => {
                let c = o.builtin_options_as_resize_nearest_neighbor_options()?;
                Options::Resize {
                    align_corners: c.align_corners(),
                    half_pixel_centers: c.half_pixel_centers(),
                }
            }
            fb::BuiltinOptions::ReducerOptions => Options::Reducer {
                keep_dims: o.builtin_options_as_reducer_options()?.keep_dims(),
            },
            fb::BuiltinOptions::LeakyReluOptions => Options::LeakyRelu {
                alpha: o.builtin_options_as_leaky_relu_options()?.alpha(),
            },
            fb::BuiltinOptions::SplitOptions => Options::Split {
                num_splits: o.builtin_options_as_split_options()?.num_splits(),
            },
            t if EMPTY_OPTIONS.contains(&t) => Options::Empty(t.0),
            t => Options::Other(t.variant_name().unwrap_or("UNKNOWN").to_string()),
        })
    };
    read().unwrap_or_else(|| Options::Other("unreadable".into()))
}

/// Option tables without fields that Trellis writes.
pub(crate) const EMPTY_OPTIONS: &[fb::BuiltinOptions] = &[
    fb::BuiltinOptions::PadOptions,
    fb::BuiltinOptions::PadV2Options,
    fb::BuiltinOptions::QuantizeOptions,
    fb::BuiltinOptions::DequantizeOptions,
    fb::BuiltinOptions::SliceOptions,
    fb::BuiltinOptions::TransposeOptions,
    fb::BuiltinOptions::HardSwishOptions,
    fb::BuiltinOptions::MaximumMinimumOptions,
];

/// Parses a `.tflite` file (first subgraph).
pub fn read(bytes: &[u8]) -> Result<Model, TfliteError> {
    let bad = |m: String| TfliteError::Malformed(m);
    if bytes.len() < 8 || !fb::model_buffer_has_identifier(bytes) {
        return Err(bad(
            "no TFL3 file identifier: not a TFLite flatbuffer".into()
        ));
    }
    let opts = flatbuffers::VerifierOptions {
        max_tables: 10_000_000,
        max_apparent_size: 1 << 33,
        ..Default::default()
    };
    let model = fb::root_as_model_with_opts(&opts, bytes)
        .map_err(|e| bad(format!("invalid flatbuffer: {e}")))?;
    if model.version() != 3 {
        return Err(bad(format!(
            "schema version {} (TFLite reads version 3)",
            model.version()
        )));
    }
    let subgraphs = model
        .subgraphs()
        .ok_or_else(|| bad("the model has no subgraphs".into()))?;
    if subgraphs.is_empty() {
        return Err(bad("the model has no subgraphs".into()));
    }
    let sg = subgraphs.get(0);
    let buffers: Vec<Vec<u8>> = model
        .buffers()
        .map(|bs| {
            bs.iter()
                .map(|b| b.data().map(|d| d.bytes().to_vec()).unwrap_or_default())
                .collect()
        })
        .unwrap_or_default();
    let opcodes: Vec<OpCode> = model
        .operator_codes()
        .map(|cs| {
            cs.iter()
                .map(|c| OpCode {
                    code: (c.deprecated_builtin_code() as i32).max(c.builtin_code().0),
                    version: c.version(),
                    custom: c.custom_code().map(str::to_string),
                })
                .collect()
        })
        .unwrap_or_default();
    let ints = |v: Option<flatbuffers::Vector<'_, i32>>| -> Vec<i32> {
        v.map(|v| v.iter().collect()).unwrap_or_default()
    };
    let tensors: Vec<TensorDef> = sg
        .tensors()
        .map(|ts| {
            ts.iter()
                .map(|t| TensorDef {
                    name: t.name().unwrap_or("").to_string(),
                    shape: ints(t.shape()),
                    ty: TType::from_code(t.type_().0),
                    buffer: t.buffer(),
                    quant: t.quantization().and_then(|q| {
                        let scale: Vec<f32> = q.scale().map(|v| v.iter().collect())?;
                        Some(QParams {
                            scale,
                            zero_point: q.zero_point().map(|v| v.iter().collect())?,
                            dim: q.quantized_dimension(),
                        })
                    }),
                })
                .collect()
        })
        .unwrap_or_default();
    let operators: Vec<Operator> = sg
        .operators()
        .map(|os| {
            os.iter()
                .map(|o| Operator {
                    opcode: o.opcode_index(),
                    inputs: ints(o.inputs()),
                    outputs: ints(o.outputs()),
                    options: read_options(&o),
                })
                .collect()
        })
        .unwrap_or_default();
    let m = Model {
        description: model.description().unwrap_or("").to_string(),
        name: sg.name().unwrap_or("").to_string(),
        opcodes,
        tensors,
        operators,
        buffers,
        inputs: ints(sg.inputs()),
        outputs: ints(sg.outputs()),
    };
    check(&m)?;
    Ok(m)
}

/// Checks that every index in a model points somewhere.
pub fn check(m: &Model) -> Result<(), TfliteError> {
    let bad = |s: String| Err(TfliteError::Malformed(s));
    let nt = m.tensors.len() as i32;
    for (i, t) in m.tensors.iter().enumerate() {
        if t.buffer as usize >= m.buffers.len() {
            return bad(format!(
                "tensor {i} ({:?}) names buffer {} of {}",
                t.name,
                t.buffer,
                m.buffers.len()
            ));
        }
        if t.shape.iter().any(|&d| d < 0) {
            return bad(format!(
                "tensor {i} ({:?}) has a dynamic shape {:?}",
                t.name, t.shape
            ));
        }
    }
    for (i, o) in m.operators.iter().enumerate() {
        if o.opcode as usize >= m.opcodes.len() {
            return bad(format!("operator {i} names operator code {}", o.opcode));
        }
        for &t in o.inputs.iter().chain(&o.outputs) {
            if t < -1 || t >= nt {
                return bad(format!("operator {i} names tensor {t} of {nt}"));
            }
        }
    }
    for &t in m.inputs.iter().chain(&m.outputs) {
        if t < 0 || t >= nt {
            return bad(format!("the subgraph names tensor {t} of {nt}"));
        }
    }
    Ok(())
}

fn fmt_f32(x: f32) -> String {
    // Shortest representation that reads back to the same f32.
    format!("{x:?}")
}

fn fmt_list<T: ToString>(v: &[T]) -> String {
    v.iter().map(T::to_string).collect::<Vec<_>>().join(",")
}

/// The canonical text form of a model: operator codes, tensors (shape, type,
/// quantisation, buffer), operators with their options, and buffers by size and CRC-32.
/// Per-channel parameter lists longer than four are summarised by count, range and CRC.
pub fn dump(m: &Model) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "tflite version 3, subgraph {:?}", m.name);
    let _ = writeln!(s, "description: {}", m.description);
    let _ = writeln!(
        s,
        "inputs: {}  outputs: {}",
        fmt_list(&m.inputs),
        fmt_list(&m.outputs)
    );
    let _ = writeln!(s, "\noperator codes ({}):", m.opcodes.len());
    for (i, c) in m.opcodes.iter().enumerate() {
        let _ = writeln!(s, "  [{i}] {} v{}", c.name(), c.version);
    }
    let _ = writeln!(s, "\ntensors ({}):", m.tensors.len());
    for (i, t) in m.tensors.iter().enumerate() {
        let _ = write!(
            s,
            "  t{i} {:?} {}[{}]",
            t.name,
            t.ty.name(),
            fmt_list(&t.shape)
        );
        if t.buffer != 0 {
            let _ = write!(s, " buffer={}", t.buffer);
        }
        if let Some(q) = &t.quant {
            let _ = write!(s, " {}", fmt_quant(q));
        }
        s.push('\n');
    }
    let _ = writeln!(s, "\noperators ({}):", m.operators.len());
    for (i, o) in m.operators.iter().enumerate() {
        let c = m.opcode_of(o);
        let _ = writeln!(
            s,
            "  op{i} {} v{} ({}) -> ({}){}",
            c.name(),
            c.version,
            fmt_list(&o.inputs),
            fmt_list(&o.outputs),
            fmt_options(&o.options)
        );
    }
    let used: Vec<(usize, &Vec<u8>)> = m
        .buffers
        .iter()
        .enumerate()
        .filter(|(_, b)| !b.is_empty())
        .collect();
    let total: usize = used.iter().map(|(_, b)| b.len()).sum();
    let _ = writeln!(
        s,
        "\nbuffers ({} with data of {}, {total} bytes):",
        used.len(),
        m.buffers.len()
    );
    for (i, b) in used {
        let _ = writeln!(s, "  b{i} {} bytes crc32={:08x}", b.len(), crc(b));
    }
    s
}

fn crc(b: &[u8]) -> u32 {
    let mut h = crc32fast::Hasher::new();
    h.update(b);
    h.finalize()
}

fn fmt_quant(q: &QParams) -> String {
    if q.scale.len() <= 4 {
        let sc: Vec<String> = q.scale.iter().map(|&x| fmt_f32(x)).collect();
        let mut s = format!("q(scale={} zp={}", sc.join(","), fmt_list(&q.zero_point));
        if q.scale.len() > 1 {
            let _ = write!(s, " dim={}", q.dim);
        }
        s + ")"
    } else {
        let lo = q.scale.iter().cloned().fold(f32::INFINITY, f32::min);
        let hi = q.scale.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
        let bytes: Vec<u8> = q.scale.iter().flat_map(|x| x.to_le_bytes()).collect();
        let zps: Vec<i64> = {
            let mut z = q.zero_point.clone();
            z.dedup();
            z
        };
        format!(
            "q({} scales in [{}, {}] crc32={:08x} zp={} dim={})",
            q.scale.len(),
            fmt_f32(lo),
            fmt_f32(hi),
            crc(&bytes),
            if zps.len() == 1 {
                zps[0].to_string()
            } else {
                format!("{} values", q.zero_point.len())
            },
            q.dim
        )
    }
}

fn fmt_options(o: &Options) -> String {
    let act = |a: &Activation| {
        if *a == Activation::None {
            String::new()
        } else {
            format!(" act={}", a.name())
        }
    };
    let pad = |p: &Padding| match p {
        Padding::Same => "SAME",
        Padding::Valid => "VALID",
    };
    match o {
        Options::None => String::new(),
        Options::Conv2D {
            padding,
            stride,
            dilation,
            act: a,
        } => format!(
            " {} stride={}x{} dilation={}x{}{}",
            pad(padding),
            stride[0],
            stride[1],
            dilation[0],
            dilation[1],
            act(a)
        ),
        Options::Depthwise {
            padding,
            stride,
            dilation,
            depth_multiplier,
            act: a,
        } => format!(
            " {} stride={}x{} dilation={}x{} multiplier={}{}",
            pad(padding),
            stride[0],
            stride[1],
            dilation[0],
            dilation[1],
            depth_multiplier,
            act(a)
        ),
        Options::Pool {
            padding,
            stride,
            filter,
            act: a,
        } => format!(
            " {} filter={}x{} stride={}x{}{}",
            pad(padding),
            filter[0],
            filter[1],
            stride[0],
            stride[1],
            act(a)
        ),
        Options::FullyConnected {
            act: a,
            keep_num_dims,
            shuffled,
        } => format!(
            "{}{}{}",
            if *keep_num_dims { " keep_num_dims" } else { "" },
            if *shuffled { " shuffled" } else { "" },
            act(a)
        ),
        Options::Arith { act: a } => act(a),
        Options::Concat { axis, act: a } => format!(" axis={axis}{}", act(a)),
        Options::Reshape { new_shape } => format!(" new_shape=[{}]", fmt_list(new_shape)),
        Options::Softmax { beta } => format!(" beta={}", fmt_f32(*beta)),
        Options::Resize {
            align_corners,
            half_pixel_centers,
        } => format!(" align_corners={align_corners} half_pixel_centers={half_pixel_centers}"),
        Options::Reducer { keep_dims } => format!(" keep_dims={keep_dims}"),
        Options::LeakyRelu { alpha } => format!(" alpha={}", fmt_f32(*alpha)),
        Options::Split { num_splits } => format!(" num_splits={num_splits}"),
        Options::Empty(_) => String::new(),
        Options::Other(name) => format!(" options={name}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tract_tflite::tflite::BuiltinOperator as B;

    /// Every options table Trellis writes reads back as written (each operator's own
    /// table: RESIZE_NEAREST_NEIGHBOR's and RESIZE_BILINEAR's lay their flags out
    /// differently), with codes above 127 and the file identifier.
    #[test]
    fn models_round_trip_through_the_flatbuffer() {
        let mut m = Model::new("g", "round trip");
        let cases: Vec<(B, i32, Options)> = vec![
            (
                B::CONV_2D,
                3,
                Options::Conv2D {
                    padding: Padding::Same,
                    stride: [2, 1],
                    dilation: [1, 3],
                    act: Activation::Relu6,
                },
            ),
            (
                B::DEPTHWISE_CONV_2D,
                3,
                Options::Depthwise {
                    padding: Padding::Valid,
                    stride: [1, 2],
                    dilation: [2, 2],
                    depth_multiplier: 2,
                    act: Activation::Relu,
                },
            ),
            (
                B::MAX_POOL_2D,
                2,
                Options::Pool {
                    padding: Padding::Same,
                    stride: [2, 2],
                    filter: [3, 2],
                    act: Activation::None,
                },
            ),
            (
                B::FULLY_CONNECTED,
                4,
                Options::FullyConnected {
                    act: Activation::ReluN1To1,
                    keep_num_dims: true,
                    shuffled: false,
                },
            ),
            (
                B::ADD,
                2,
                Options::Arith {
                    act: Activation::Relu,
                },
            ),
            (
                B::SUB,
                2,
                Options::Arith {
                    act: Activation::Relu6,
                },
            ),
            (
                B::MUL,
                2,
                Options::Arith {
                    act: Activation::Relu,
                },
            ),
            (
                B::CONCATENATION,
                2,
                Options::Concat {
                    axis: -1,
                    act: Activation::None,
                },
            ),
            (
                B::RESHAPE,
                1,
                Options::Reshape {
                    new_shape: vec![1, 6, 4],
                },
            ),
            (B::SOFTMAX, 2, Options::Softmax { beta: 0.5 }),
            (
                B::RESIZE_NEAREST_NEIGHBOR,
                3,
                Options::Resize {
                    align_corners: false,
                    half_pixel_centers: true,
                },
            ),
            (
                B::RESIZE_BILINEAR,
                3,
                Options::Resize {
                    align_corners: true,
                    half_pixel_centers: false,
                },
            ),
            (B::MEAN, 2, Options::Reducer { keep_dims: true }),
            (B::LEAKY_RELU, 2, Options::LeakyRelu { alpha: 0.1 }),
            (B::SPLIT, 2, Options::Split { num_splits: 3 }),
            (B::PAD, 2, Options::Empty(fb::BuiltinOptions::PadOptions.0)),
            (B::LOGISTIC, 2, Options::None),
            // A code above 127 (deprecated_builtin_code 127, builtin_code 150).
            (B(150), 1, Options::None),
        ];
        m.tensors.push(TensorDef {
            name: "x".into(),
            shape: vec![1, 2, 3, 4],
            ty: TType::I8,
            buffer: 0,
            quant: Some(QParams {
                scale: vec![0.5, 0.25],
                zero_point: vec![0, 0],
                dim: 3,
            }),
        });
        m.buffers.push(vec![1, 2, 3]);
        m.tensors.push(TensorDef {
            name: "w".into(),
            shape: vec![3],
            ty: TType::I8,
            buffer: 1,
            quant: None,
        });
        for (i, (code, version, options)) in cases.into_iter().enumerate() {
            m.opcodes.push(OpCode {
                code: code.0,
                version,
                custom: None,
            });
            m.operators.push(Operator {
                opcode: i as u32,
                inputs: vec![0, 1, -1],
                outputs: vec![0],
                options,
            });
        }
        m.inputs = vec![0];
        m.outputs = vec![0];
        let bytes = write(&m);
        assert_eq!(&bytes[4..8], b"TFL3");
        let back = read(&bytes).unwrap();
        assert_eq!(back, m);
        assert_eq!(write(&back), bytes, "writing is deterministic");
        // The raw field of the high code: 127 in the byte, 150 in the int.
        let raw = fb::root_as_model(&bytes).unwrap();
        let c = raw.operator_codes().unwrap().get(m.opcodes.len() - 1);
        assert_eq!(
            (c.deprecated_builtin_code(), c.builtin_code().0),
            (127, 150)
        );
        assert_eq!(
            raw.buffers().unwrap().get(0).data().map_or(0, |d| d.len()),
            0
        );
    }

    #[test]
    fn malformed_files_are_refused() {
        assert!(matches!(read(b"nope"), Err(TfliteError::Malformed(_))));
        let mut bytes = write(&Model::new("g", ""));
        let n = bytes.len();
        bytes.truncate(n / 2);
        assert!(read(&bytes).is_err());
    }
}
