//! Lowering of a Trellis graph to a TFLite [`Model`]: NCHW → NHWC, weights to OHWI /
//! 1HWO / `[out, in]`, ONNX padding to SAME / VALID or an explicit PAD, and one TFLite
//! operator per IR node wherever the two agree exactly.
//!
//! **Layout.** Every value carries a permutation `perm` from its IR (ONNX) shape to the
//! tensor TFLite stores: `stored.shape[i] = ir.shape[perm[i]]`. Images are NHWC
//! (`[0, 2, 3, 1]`); a Transpose only relabels (no operator), a Reshape keeps a
//! permuted layout when the dimensions it splits or merges are contiguous in storage,
//! and a TRANSPOSE is written only where neither holds. Consecutive RESHAPEs are merged
//! at the end, so a detection head's `[1, A·K, H, W] → [1, A, K, H, W] → transpose →
//! [1, H·W·A, K]` becomes one RESHAPE of the NHWC tensor.
//!
//! **Numerics.** An int8 model computes what `trellis_interp::quant::run_integer` with
//! TFLite numerics computes, operator for operator: the integer weights and int32 biases
//! are the interpreter's own, a node the interpreter runs in float becomes DEQUANTIZE →
//! float op → QUANTIZE, and a requantisation the interpreter performs (a shared-scale op
//! whose output parameters differ, a concatenation input on another scale) is an int8 →
//! int8 QUANTIZE. Where TFLite has no kernel with the interpreter's arithmetic the
//! lowering refuses, naming the node.

use super::model::{
    Activation, Model, OpCode, Operator, Options, Padding, QParams, TType, TensorDef,
};
use super::schema::BuiltinOperator as B;
use super::schema::BuiltinOptions as BO;
use super::{Io, LowerOptions, Precision, TfliteError};
use std::collections::{BTreeSet, HashMap, HashSet};
use trellis_interp::quant::{self as iq, Numerics};
use trellis_ir::{
    BinaryOp, CoordTransform, DType, Graph, NameSet, NodeId, Op, Quant, QuantParams, ResizeMode,
    Rounding, Tensor, TensorType, UnaryOp, ValueDef, ValueId,
};

/// How a graph input or output appears in the TFLite model.
#[derive(Clone, Debug, PartialEq)]
pub struct IoInfo {
    /// The IR value's name (also the TFLite tensor's).
    pub name: String,
    /// The IR (ONNX) shape.
    pub ir_shape: Vec<usize>,
    /// The TFLite shape.
    pub shape: Vec<usize>,
    /// `shape[i] = ir_shape[perm[i]]`.
    pub perm: Vec<usize>,
    /// Element type of the TFLite tensor.
    pub ty: TType,
    /// Quantisation of the TFLite tensor (int8 I/O).
    pub quant: Option<(f32, i64)>,
}

/// A lowered model and how its inputs and outputs relate to the IR's.
#[derive(Clone, Debug)]
pub struct Lowered {
    /// The model.
    pub model: Model,
    /// Graph inputs, in order.
    pub inputs: Vec<IoInfo>,
    /// Graph outputs, in order.
    pub outputs: Vec<IoInfo>,
}

/// Data representation a node computes in.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Repr {
    Int8,
    Float,
}

/// The NHWC permutation of a rank-4 NCHW value.
const NHWC: [usize; 4] = [0, 2, 3, 1];

fn identity(r: usize) -> Vec<usize> {
    (0..r).collect()
}

fn inverse(p: &[usize]) -> Vec<usize> {
    let mut inv = vec![0; p.len()];
    for (i, &x) in p.iter().enumerate() {
        inv[x] = i;
    }
    inv
}

fn dims(v: &[usize]) -> Vec<i32> {
    v.iter().map(|&d| d as i32).collect()
}

fn i32_bytes(v: &[i32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// The version Google's converter writes for an operator (see the reference notes on
/// `op_version.cc`), for int8 or float data.
fn version(code: B, int8: bool, opts: &Options) -> i32 {
    let half_pixel = matches!(
        opts,
        Options::Resize {
            half_pixel_centers: true,
            ..
        } | Options::Resize {
            align_corners: true,
            ..
        }
    );
    match code {
        B::CONV_2D | B::DEPTHWISE_CONV_2D if int8 => 3,
        B::DEPTHWISE_CONV_2D => match opts {
            Options::Depthwise { dilation, .. } if *dilation != [1, 1] => 2,
            _ => 1,
        },
        B::FULLY_CONNECTED if int8 => 4,
        B::RESIZE_NEAREST_NEIGHBOR if half_pixel => 3,
        B::RESIZE_BILINEAR
            if matches!(
                opts,
                Options::Resize {
                    half_pixel_centers: true,
                    ..
                }
            ) =>
        {
            3
        }
        B::DEQUANTIZE if int8 => 2,
        B::QUANTIZE | B::RESHAPE | B::HARD_SWISH | B::RELU_N1_TO_1 => 1,
        _ if int8 => 2,
        _ => 1,
    }
}

struct Lowering<'a> {
    g: &'a Graph,
    o: &'a LowerOptions,
    m: Model,
    codes: HashMap<(i32, i32), u32>,
    /// The int8 tensor of a value.
    q: HashMap<ValueId, i32>,
    /// The float tensor of a value.
    f: HashMap<ValueId, i32>,
    /// The storage permutation of a value.
    perm: HashMap<ValueId, Vec<usize>>,
    /// Re-laid-out copies: (value, float?, perm) → tensor.
    relaid: HashMap<(ValueId, bool, Vec<usize>), i32>,
    /// Activations fused into their producer.
    absorbed: HashSet<NodeId>,
    /// Every tensor name in use.
    names: NameSet,
    keep_float: &'a BTreeSet<String>,
    quantised: bool,
}

impl<'a> Lowering<'a> {
    fn err(&self, n: NodeId, message: impl Into<String>) -> TfliteError {
        let node = self.g.node(n);
        TfliteError::Unsupported {
            node: node.name.clone(),
            op: node.op.kind().to_string(),
            message: message.into(),
        }
    }

    fn tensor(
        &mut self,
        name: &str,
        shape: &[usize],
        ty: TType,
        quant: Option<QParams>,
        data: Option<Vec<u8>>,
    ) -> i32 {
        let buffer = match data {
            Some(d) => {
                self.m.buffers.push(d);
                (self.m.buffers.len() - 1) as u32
            }
            None => 0,
        };
        let name = self.names.claim(name);
        self.m.tensors.push(TensorDef {
            name,
            shape: dims(shape),
            ty,
            buffer,
            quant,
        });
        (self.m.tensors.len() - 1) as i32
    }

    fn op(&mut self, code: B, int8: bool, inputs: Vec<i32>, outputs: Vec<i32>, options: Options) {
        let v = version(code, int8, &options);
        self.op_version(code, v, inputs, outputs, options);
    }

    /// An operator at an explicit version (registering its operator code once).
    fn op_version(
        &mut self,
        code: B,
        v: i32,
        inputs: Vec<i32>,
        outputs: Vec<i32>,
        options: Options,
    ) {
        let n = self.codes.len() as u32;
        let idx = *self.codes.entry((code.0, v)).or_insert(n);
        if idx == n {
            self.m.opcodes.push(OpCode {
                code: code.0,
                version: v,
                custom: None,
            });
        }
        self.m.operators.push(Operator {
            opcode: idx,
            inputs,
            outputs,
            options,
        });
    }

    fn shape_of(&self, t: i32) -> Vec<usize> {
        self.m.tensors[t as usize]
            .shape
            .iter()
            .map(|&d| d as usize)
            .collect()
    }

    fn quant_of(&self, t: i32) -> Option<QParams> {
        self.m.tensors[t as usize].quant.clone()
    }

    fn stored_shape(&self, v: ValueId, perm: &[usize]) -> Vec<usize> {
        let s = &self.g.value(v).ty.shape;
        perm.iter().map(|&p| s[p]).collect()
    }

    fn annotation(&self, v: ValueId) -> Option<&'a Quant> {
        iq::activation_quant(self.g.value(v).quant.as_ref())
    }

    fn act_qparams(&self, q: &Quant) -> QParams {
        let (s, zp) = q.scale_zp(0);
        QParams {
            scale: vec![s as f32],
            zero_point: vec![zp],
            dim: 0,
        }
    }

    /// An int32 constant.
    fn const_i32(&mut self, name: &str, shape: &[usize], v: &[i32]) -> i32 {
        self.tensor(name, shape, TType::I32, None, Some(i32_bytes(v)))
    }

    /// A float constant; a weight or bias (`weight`) is stored as FLOAT16 behind a
    /// DEQUANTIZE in an fp16 model, as the converter's float16 quantisation does.
    fn const_float(&mut self, name: &str, t: &Tensor, weight: bool) -> Result<i32, String> {
        let x = t
            .as_f32()
            .ok_or_else(|| format!("constant {name:?} is {} (f32 expected)", t.dtype))?;
        if weight && self.o.precision == Precision::Fp16 {
            let h: Vec<u8> = x
                .iter()
                .flat_map(|&v| half::f16::from_f32(v).to_le_bytes())
                .collect();
            let t16 = self.tensor(&format!("{name}_fp16"), &t.shape, TType::F16, None, Some(h));
            let out = self.tensor(name, &t.shape, TType::F32, None, None);
            // DEQUANTIZE of float16 is version 3.
            self.op_version(
                B::DEQUANTIZE,
                3,
                vec![t16],
                vec![out],
                Options::Empty(BO::DequantizeOptions.0),
            );
            Ok(out)
        } else {
            Ok(self.tensor(name, &t.shape, TType::F32, None, Some(f32_bytes(x))))
        }
    }

    /// The tensor holding value `v` in `r`, laid out by `perm` (a DEQUANTIZE or a
    /// TRANSPOSE is added when needed).
    fn input(
        &mut self,
        n: NodeId,
        v: ValueId,
        r: Repr,
        perm: &[usize],
    ) -> Result<i32, TfliteError> {
        let float = r == Repr::Float;
        if let Some(&t) = self.relaid.get(&(v, float, perm.to_vec())) {
            return Ok(t);
        }
        let base = match r {
            Repr::Int8 => *self.q.get(&v).ok_or_else(|| {
                self.err(
                    n,
                    format!("value {:?} has no int8 form", self.g.value(v).name),
                )
            })?,
            Repr::Float => match self.f.get(&v) {
                Some(&t) => t,
                None => {
                    let qt = *self.q.get(&v).ok_or_else(|| {
                        self.err(
                            n,
                            format!("value {:?} is not computed", self.g.value(v).name),
                        )
                    })?;
                    let shape = self.shape_of(qt);
                    let name = format!("{}_float", self.g.value(v).name);
                    let ft = self.tensor(&name, &shape, TType::F32, None, None);
                    self.op(
                        B::DEQUANTIZE,
                        true,
                        vec![qt],
                        vec![ft],
                        Options::Empty(BO::DequantizeOptions.0),
                    );
                    self.f.insert(v, ft);
                    ft
                }
            },
        };
        let cur = self.perm[&v].clone();
        if cur == perm {
            return Ok(base);
        }
        // TRANSPOSE: out[i] = in[tp[i]] with tp = cur⁻¹ ∘ perm.
        let inv = inverse(&cur);
        let tp: Vec<i32> = perm.iter().map(|&p| inv[p] as i32).collect();
        let shape = self.stored_shape(v, perm);
        let q = self.quant_of(base);
        let ty = self.m.tensors[base as usize].ty;
        let name = format!("{}_transposed", self.g.value(v).name);
        let out = self.tensor(&name, &shape, ty, q, None);
        let pt = self.const_i32(&format!("{name}/perm"), &[tp.len()], &tp);
        self.op(
            B::TRANSPOSE,
            !float,
            vec![base, pt],
            vec![out],
            Options::Empty(BO::TransposeOptions.0),
        );
        self.relaid.insert((v, float, perm.to_vec()), out);
        Ok(out)
    }

    /// A new tensor for output `v` of a node computing in `r`, stored by `perm`, with
    /// `quant` for int8 (the value's own annotation when `None`).
    fn output(&mut self, v: ValueId, r: Repr, perm: &[usize], quant: Option<QParams>) -> i32 {
        let shape = self.stored_shape(v, perm);
        let name = self.g.value(v).name.clone();
        match r {
            Repr::Int8 => {
                let q = quant.or_else(|| self.annotation(v).map(|q| self.act_qparams(q)));
                self.tensor(&name, &shape, TType::I8, q, None)
            }
            Repr::Float => self.tensor(&name, &shape, TType::F32, None, None),
        }
    }

    /// A QUANTIZE of tensor `t` (float or int8) onto int8 parameters `q`, as a new tensor
    /// named `name`.
    fn quantize_to(&mut self, t: i32, q: QParams, name: &str) -> i32 {
        let shape = self.shape_of(t);
        let from_int8 = self.m.tensors[t as usize].ty == TType::I8;
        let out = self.tensor(name, &shape, TType::I8, Some(q), None);
        self.op(
            B::QUANTIZE,
            from_int8,
            vec![t],
            vec![out],
            Options::Empty(BO::QuantizeOptions.0),
        );
        out
    }

    /// Records tensor `t` (computed in `r`, stored by `perm`) as value `v`. An int8 tensor
    /// whose parameters differ from `v`'s annotation is requantised (QUANTIZE int8 →
    /// int8); a float result of an annotated value is quantised, as the interpreter does.
    fn define(&mut self, v: ValueId, t: i32, r: Repr, perm: &[usize]) {
        self.perm.insert(v, perm.to_vec());
        let want = self.annotation(v).map(|q| self.act_qparams(q));
        match (r, want) {
            (Repr::Int8, Some(w)) => {
                let t = if self.quant_of(t).as_ref() == Some(&w) {
                    t
                } else {
                    let name = format!("{}_requantized", self.g.value(v).name);
                    self.quantize_to(t, w, &name)
                };
                self.q.insert(v, t);
            }
            (Repr::Int8, None) => {
                self.q.insert(v, t);
            }
            (Repr::Float, Some(w)) if self.quantised => {
                let name = format!("{}_int8", self.g.value(v).name);
                let out = self.quantize_to(t, w, &name);
                self.q.insert(v, out);
            }
            (Repr::Float, _) => {
                self.f.insert(v, t);
            }
        }
    }

    /// The activation a node's single reader applies, when TFLite can fuse it.
    fn fused_reader(&self, n: NodeId, r: Repr) -> Option<(NodeId, Activation)> {
        let out = self.g.node(n).outputs[0];
        if self.g.outputs().contains(&out) {
            return None;
        }
        let [(reader, 0)] = self.g.uses(out)[..] else {
            return None;
        };
        let rn = self.g.node(reader);
        let act = match rn.op {
            Op::Unary(UnaryOp::Relu) => Activation::Relu,
            Op::Clip { min, max } if min == 0.0 && max == 6.0 => Activation::Relu6,
            Op::Clip { min, max } if min == 0.0 && max.is_infinite() => Activation::Relu,
            Op::Clip { min, max } if min == -1.0 && max == 1.0 => Activation::ReluN1To1,
            _ => return None,
        };
        if self.repr(reader) != r {
            return None;
        }
        if r == Repr::Int8 {
            // Fusing is exact only when the activation keeps its input's parameters.
            let a = self.annotation(out)?;
            let b = self.annotation(rn.outputs[0])?;
            if a != b {
                return None;
            }
        }
        Some((reader, act))
    }

    fn repr(&self, n: NodeId) -> Repr {
        if self.quantised && iq::has_integer_kernel(self.g, n, Numerics::Tflite, self.keep_float) {
            Repr::Int8
        } else {
            Repr::Float
        }
    }

    /// Output value and storage of a node, after its fused activation (if any).
    fn fuse(&mut self, n: NodeId, r: Repr, fusable: bool) -> (ValueId, Activation) {
        let out = self.g.node(n).outputs[0];
        if fusable && let Some((reader, act)) = self.fused_reader(n, r) {
            self.absorbed.insert(reader);
            return (self.g.node(reader).outputs[0], act);
        }
        (out, Activation::None)
    }

    fn lower_node(&mut self, n: NodeId) -> Result<(), TfliteError> {
        if self.absorbed.contains(&n) {
            return Ok(());
        }
        let r = self.repr(n);
        let node = self.g.node(n).clone();
        let x0 = node.inputs.first().copied();
        match &node.op {
            Op::Conv(c) => self.conv(n, r, c),
            Op::Gemm(_) | Op::MatMul => self.fully_connected(n, r),
            Op::Binary(b) => self.binary(n, r, *b),
            Op::MaxPool(p) | Op::AveragePool { pool: p, .. } => {
                let count_include_pad =
                    matches!(node.op, Op::AveragePool { count_include_pad: true, .. });
                if count_include_pad && p.pads.iter().any(|&x| x > 0) {
                    return Err(self.err(
                        n,
                        "TFLite averages only the taps inside the image; count_include_pad with padding has no TFLite form",
                    ));
                }
                if p.dilations != [1, 1] {
                    return Err(self.err(n, "TFLite pools have no dilation"));
                }
                let code = if matches!(node.op, Op::MaxPool(_)) {
                    B::MAX_POOL_2D
                } else {
                    B::AVERAGE_POOL_2D
                };
                self.pool(n, r, code, p.kernel, p.strides, Some(p.pads))
            }
            Op::GlobalAveragePool => {
                let s = &self.g.value(x0.unwrap()).ty.shape;
                let k = [s[2], s[3]];
                self.pool(n, r, B::AVERAGE_POOL_2D, k, [1, 1], None)
            }
            Op::Reduce {
                op: trellis_ir::ReduceOp::Mean,
                axes,
                keep_dims,
            } => self.mean(n, r, axes, *keep_dims),
            Op::Reshape { .. } => self.reshape(n, r),
            Op::Transpose { perm } => {
                // A relabelling: the stored tensor stays, its permutation composes.
                let x = x0.unwrap();
                let cur = self.perm[&x].clone();
                let inv = inverse(perm);
                let p: Vec<usize> = cur.iter().map(|&c| inv[c]).collect();
                let t = self.input(n, x, r, &cur)?;
                self.define(node.outputs[0], t, r, &p);
                Ok(())
            }
            Op::Identity => {
                let x = x0.unwrap();
                let cur = self.perm[&x].clone();
                let t = self.input(n, x, r, &cur)?;
                self.define(node.outputs[0], t, r, &cur);
                Ok(())
            }
            Op::Concat { axis } => self.concat(n, r, *axis),
            Op::Split { axis, sizes } => self.split(n, r, *axis, sizes),
            Op::Slice { axes } => {
                if axes.iter().any(|a| a.step != 1) {
                    return Err(self.err(n, "only unit-step slices are lowered (SLICE)"));
                }
                let x = x0.unwrap();
                let p = self.perm[&x].clone();
                let shape = self.g.value(x).ty.shape.clone();
                let mut begin: Vec<i32> = vec![0; shape.len()];
                let mut size: Vec<i32> = dims(&shape);
                for a in axes {
                    begin[a.axis] = a.start as i32;
                    size[a.axis] = a.len() as i32;
                }
                let pb: Vec<i32> = p.iter().map(|&i| begin[i]).collect();
                let ps: Vec<i32> = p.iter().map(|&i| size[i]).collect();
                self.slice(n, r, x, node.outputs[0], &p, &pb, &ps)
            }
            Op::Pad { pads, mode, value } => self.pad(n, r, pads, *mode, *value),
            Op::Resize(rz) => self.resize(n, r, rz),
            Op::Unary(UnaryOp::Relu) | Op::Clip { .. } => {
                let (code, ok) = match node.op {
                    Op::Unary(UnaryOp::Relu) => (B::RELU, true),
                    Op::Clip { min, max } if min == 0.0 && max == 6.0 => (B::RELU6, true),
                    Op::Clip { min, max } if min == 0.0 && max.is_infinite() => (B::RELU, true),
                    Op::Clip { min, max } if min == -1.0 && max == 1.0 => (B::RELU_N1_TO_1, true),
                    _ => (B::RELU, false),
                };
                if !ok {
                    return Err(self.err(
                        n,
                        "only Clip(0, 6), Clip(0, ∞) and Clip(−1, 1) have TFLite forms (RELU6, RELU, RELU_N1_TO_1)",
                    ));
                }
                self.unary(n, r, code, Options::None)
            }
            Op::Unary(UnaryOp::Sigmoid) => self.unary(n, r, B::LOGISTIC, Options::None),
            Op::LeakyRelu { alpha } => {
                self.unary(n, r, B::LEAKY_RELU, Options::LeakyRelu { alpha: *alpha })
            }
            Op::Unary(UnaryOp::HardSwish) => self.unary(n, r, B::HARD_SWISH, Options::None),
            Op::Unary(u @ (UnaryOp::Tanh | UnaryOp::Exp)) => {
                if r == Repr::Int8 {
                    return Err(self.err(
                        n,
                        "the interpreter evaluates this activation through a float table, which no int8 TFLite kernel reproduces; keep it in float (--keep-float)",
                    ));
                }
                let code = if *u == UnaryOp::Tanh { B::TANH } else { B::EXP };
                self.unary(n, r, code, Options::None)
            }
            Op::Softmax { axis } => self.softmax(n, r, *axis),
            op => Err(self.err(
                n,
                format!(
                    "{} has no TFLite lowering (lowered ops: see the book's TFLite backend chapter)",
                    op.kind()
                ),
            )),
        }
    }

    fn layout_in(&self, v: ValueId) -> Vec<usize> {
        if self.g.value(v).ty.rank() == 4 {
            NHWC.to_vec()
        } else {
            identity(self.g.value(v).ty.rank())
        }
    }

    /// SAME, VALID, or `None` (explicit padding needed) for a window over `[h, w]`.
    fn padding_rule(
        input: [usize; 2],
        output: [usize; 2],
        kernel: [usize; 2],
        strides: [usize; 2],
        dilations: [usize; 2],
        pads: [usize; 4],
    ) -> Option<Padding> {
        let valid = (0..2).all(|i| {
            let eff = (kernel[i] - 1) * dilations[i] + 1;
            input[i] >= eff && output[i] == (input[i] - eff) / strides[i] + 1
        });
        if pads == [0; 4] && valid {
            return Some(Padding::Valid);
        }
        let same = (0..2).all(|i| {
            let out = input[i].div_ceil(strides[i]);
            let eff = (kernel[i] - 1) * dilations[i] + 1;
            let total = ((out - 1) * strides[i] + eff).saturating_sub(input[i]);
            out == output[i] && pads[i] == total / 2
        });
        same.then_some(Padding::Same)
    }

    fn conv(&mut self, n: NodeId, r: Repr, c: &trellis_ir::Conv) -> Result<(), TfliteError> {
        let node = self.g.node(n).clone();
        let (x, wv) = (node.inputs[0], node.inputs[1]);
        let w = self
            .g
            .value(wv)
            .constant()
            .ok_or_else(|| self.err(n, "convolution weights must be constant"))?
            .clone();
        let bias = node
            .inputs
            .get(2)
            .map(|&b| {
                self.g
                    .value(b)
                    .constant()
                    .cloned()
                    .ok_or_else(|| self.err(n, "the bias must be constant"))
            })
            .transpose()?;
        let xs = self.g.value(x).ty.shape.clone();
        let ys = self.g.value(node.outputs[0]).ty.shape.clone();
        let (m, cg, kh, kw) = (w.shape[0], w.shape[1], w.shape[2], w.shape[3]);
        let cin = xs[1];
        let depthwise = c.group > 1 && c.group == cin && cg == 1;
        let mut xt = self.input(n, x, r, &NHWC)?;
        let mut rule = Self::padding_rule(
            [xs[2], xs[3]],
            [ys[2], ys[3]],
            c.kernel,
            c.strides,
            c.dilations,
            c.pads,
        );
        if rule.is_none() {
            // An explicit PAD (zero, i.e. the input's zero point), then VALID; the end
            // padding is what the IR's output size reads.
            let mut p = c.pads;
            for i in 0..2 {
                let eff = (c.kernel[i] - 1) * c.dilations[i] + 1;
                let span = (ys[2 + i] - 1) * c.strides[i] + eff;
                p[2 + i] = span.saturating_sub(xs[2 + i] + p[i]);
            }
            xt = self.pad_spatial(r, xt, x, &node.name, p, false);
            rule = Some(Padding::Valid);
        }
        let padding = rule.unwrap();
        let (outv, act) = self.fuse(n, r, true);
        // Weights as integers (int8) or floats, in IR order [M, C/g, kh, kw].
        let wq = self.g.value(wv).quant.clone();
        let (wints, wscales): (Option<Vec<i32>>, Vec<f64>) = match r {
            Repr::Int8 => {
                let q = wq.ok_or_else(|| self.err(n, "int8 weights need an annotation"))?;
                let ints =
                    iq::weight_ints(&w, &q, Numerics::Tflite).map_err(|e| self.err(n, e.0))?;
                (Some(ints), iq::channel_scales(&q, m))
            }
            Repr::Float => (None, vec![]),
        };
        let wf = w
            .as_f32()
            .ok_or_else(|| self.err(n, "weights must be f32"))?;
        let bf: Vec<f32> = match &bias {
            Some(b) => b
                .as_f32()
                .ok_or_else(|| self.err(n, "the bias must be f32"))?
                .to_vec(),
            None => vec![0.0; m],
        };
        let in_scale = self.quant_of(xt).map(|q| q.scale[0]).unwrap_or(1.0);
        let per_channel = wscales.len() == m && {
            let wq = self.g.value(wv).quant.as_ref();
            matches!(wq.map(|q| &q.params), Some(QuantParams::PerAxis { .. }))
        };
        let groups = if depthwise { 1 } else { c.group };
        let mg = m / groups;
        let mut parts = Vec::new();
        // A grouped convolution is one CONV_2D per group between a SPLIT and a
        // CONCATENATION (the Edge TPU maps neither grouped CONV_2D nor its v6).
        let split_inputs: Vec<i32> = if groups > 1 {
            let axis = self.const_i32(&format!("{}/split_axis", node.name), &[], &[3]);
            let q = self.quant_of(xt);
            let ty = self.m.tensors[xt as usize].ty;
            let shape = [xs[0], xs[2], xs[3], cin / groups];
            let outs: Vec<i32> = (0..groups)
                .map(|gi| {
                    let name = format!("{}/group{gi}", node.name);
                    self.tensor(&name, &shape, ty, q.clone(), None)
                })
                .collect();
            self.op(
                B::SPLIT,
                r == Repr::Int8,
                vec![axis, xt],
                outs.clone(),
                Options::Split {
                    num_splits: groups as i32,
                },
            );
            outs
        } else {
            vec![xt]
        };
        for (gi, &xin) in split_inputs.iter().enumerate() {
            let chans: Vec<usize> = (gi * mg..(gi + 1) * mg).collect();
            let inner = cg * kh * kw;
            // Reorder to OHWI ([M, kh, kw, C/g]) or 1HWO ([1, kh, kw, M]).
            let (shape, order): (Vec<usize>, Vec<(usize, usize)>) = if depthwise {
                let mut o = Vec::with_capacity(m * kh * kw);
                for y in 0..kh {
                    for xx in 0..kw {
                        for &oc in &chans {
                            o.push((oc, y * kw + xx));
                        }
                    }
                }
                (vec![1, kh, kw, m], o)
            } else {
                let mut o = Vec::with_capacity(chans.len() * inner);
                for &oc in &chans {
                    for y in 0..kh {
                        for xx in 0..kw {
                            for ci in 0..cg {
                                o.push((oc, (ci * kh + y) * kw + xx));
                            }
                        }
                    }
                }
                (vec![chans.len(), kh, kw, cg], o)
            };
            let suffix = if groups > 1 {
                format!("/group{gi}")
            } else {
                String::new()
            };
            let (wt, bt) = match r {
                Repr::Int8 => {
                    let ints = wints.as_ref().unwrap();
                    let bytes: Vec<u8> = order
                        .iter()
                        .map(|&(oc, k)| ints[oc * inner + k] as i8 as u8)
                        .collect();
                    let sc: Vec<f32> = chans.iter().map(|&oc| wscales[oc] as f32).collect();
                    let wqp = if per_channel {
                        QParams {
                            zero_point: vec![0; sc.len()],
                            scale: sc.clone(),
                            dim: if depthwise { 3 } else { 0 },
                        }
                    } else {
                        QParams {
                            scale: vec![sc[0]],
                            zero_point: vec![0],
                            dim: 0,
                        }
                    };
                    let wname = format!("{}{suffix}/weights", node.name);
                    let wt = self.tensor(&wname, &shape, TType::I8, Some(wqp), Some(bytes));
                    let ws: Vec<f64> = chans.iter().map(|&oc| wscales[oc]).collect();
                    let bsel: Vec<f32> = chans.iter().map(|&oc| bf[oc]).collect();
                    let bi = iq::tflite_bias(&bsel, in_scale, &ws);
                    let bq = QParams {
                        scale: ws.iter().map(|&s| (in_scale as f64 * s) as f32).collect(),
                        zero_point: vec![0; ws.len()],
                        dim: 0,
                    };
                    let bname = format!("{}{suffix}/bias", node.name);
                    let bt = self.tensor(
                        &bname,
                        &[chans.len()],
                        TType::I32,
                        Some(bq),
                        Some(i32_bytes(&bi)),
                    );
                    (wt, bt)
                }
                Repr::Float => {
                    let vals: Vec<f32> = order.iter().map(|&(oc, k)| wf[oc * inner + k]).collect();
                    let wname = format!("{}{suffix}/weights", node.name);
                    let wt = self
                        .const_float(&wname, &Tensor::from_f32(shape.clone(), vals), true)
                        .map_err(|e| self.err(n, e))?;
                    let bsel: Vec<f32> = chans.iter().map(|&oc| bf[oc]).collect();
                    let bname = format!("{}{suffix}/bias", node.name);
                    let bt = self
                        .const_float(&bname, &Tensor::from_f32(vec![chans.len()], bsel), true)
                        .map_err(|e| self.err(n, e))?;
                    (wt, bt)
                }
            };
            let out = if groups > 1 {
                let shape = [ys[0], ys[2], ys[3], mg];
                let q = match r {
                    Repr::Int8 => self.annotation(outv).map(|q| self.act_qparams(q)),
                    Repr::Float => None,
                };
                let ty = if r == Repr::Int8 {
                    TType::I8
                } else {
                    TType::F32
                };
                let name = format!("{}{suffix}", self.g.value(outv).name);
                self.tensor(&name, &shape, ty, q, None)
            } else {
                self.output(outv, r, &NHWC, None)
            };
            let (stride, dilation) = (
                [c.strides[0] as i32, c.strides[1] as i32],
                [c.dilations[0] as i32, c.dilations[1] as i32],
            );
            if depthwise {
                self.op(
                    B::DEPTHWISE_CONV_2D,
                    r == Repr::Int8,
                    vec![xin, wt, bt],
                    vec![out],
                    Options::Depthwise {
                        padding,
                        stride,
                        dilation,
                        depth_multiplier: (m / cin) as i32,
                        act,
                    },
                );
            } else {
                self.op(
                    B::CONV_2D,
                    r == Repr::Int8,
                    vec![xin, wt, bt],
                    vec![out],
                    Options::Conv2D {
                        padding,
                        stride,
                        dilation,
                        act,
                    },
                );
            }
            parts.push(out);
        }
        let out = if groups > 1 {
            let t = self.output(outv, r, &NHWC, None);
            self.op(
                B::CONCATENATION,
                r == Repr::Int8,
                parts,
                vec![t],
                Options::Concat {
                    axis: 3,
                    act: Activation::None,
                },
            );
            t
        } else {
            parts[0]
        };
        self.define(outv, out, r, &NHWC);
        Ok(())
    }

    fn fully_connected(&mut self, n: NodeId, r: Repr) -> Result<(), TfliteError> {
        let node = self.g.node(n).clone();
        let (x, wv) = (node.inputs[0], node.inputs[1]);
        if self.g.value(x).ty.rank() != 2 {
            return Err(self.err(n, "FULLY_CONNECTED is lowered for a rank-2 input"));
        }
        let w = self
            .g
            .value(wv)
            .constant()
            .ok_or_else(|| self.err(n, "the weights must be constant"))?
            .clone();
        let trans_b = match &node.op {
            Op::Gemm(gm) => {
                if gm.alpha != 1.0 || gm.beta != 1.0 || gm.trans_a {
                    return Err(self.err(
                        n,
                        "only Gemm with alpha = beta = 1 and no transA lowers to FULLY_CONNECTED",
                    ));
                }
                gm.trans_b
            }
            _ => false,
        };
        if w.shape.len() != 2 {
            return Err(self.err(n, "the weights must be a matrix"));
        }
        let (nout, k) = if trans_b {
            (w.shape[0], w.shape[1])
        } else {
            (w.shape[1], w.shape[0])
        };
        let at = |o: usize, i: usize| if trans_b { o * k + i } else { i * nout + o };
        let bf: Vec<f32> = match node.inputs.get(2) {
            Some(&b) => {
                let t = self
                    .g
                    .value(b)
                    .constant()
                    .ok_or_else(|| self.err(n, "the bias must be constant"))?;
                let v = t
                    .as_f32()
                    .ok_or_else(|| self.err(n, "the bias must be f32"))?;
                if v.len() != nout {
                    return Err(self.err(
                        n,
                        format!("the bias has {} values for {nout} outputs", v.len()),
                    ));
                }
                v.to_vec()
            }
            None => vec![0.0; nout],
        };
        let xt = self.input(n, x, r, &[0, 1])?;
        let (outv, act) = self.fuse(n, r, true);
        let (wt, bt) = match r {
            Repr::Int8 => {
                let q = self
                    .g
                    .value(wv)
                    .quant
                    .clone()
                    .ok_or_else(|| self.err(n, "int8 weights need an annotation"))?;
                let ints =
                    iq::weight_ints(&w, &q, Numerics::Tflite).map_err(|e| self.err(n, e.0))?;
                let scales = iq::channel_scales(&q, nout);
                let per_channel = matches!(q.params, QuantParams::PerAxis { .. });
                let mut bytes = Vec::with_capacity(nout * k);
                for o in 0..nout {
                    for i in 0..k {
                        bytes.push(ints[at(o, i)] as i8 as u8);
                    }
                }
                let wqp = if per_channel {
                    QParams {
                        scale: scales.iter().map(|&s| s as f32).collect(),
                        zero_point: vec![0; nout],
                        dim: 0,
                    }
                } else {
                    QParams {
                        scale: vec![scales[0] as f32],
                        zero_point: vec![0],
                        dim: 0,
                    }
                };
                let wt = self.tensor(
                    &format!("{}/weights", node.name),
                    &[nout, k],
                    TType::I8,
                    Some(wqp),
                    Some(bytes),
                );
                let in_scale = self.quant_of(xt).map(|q| q.scale[0]).unwrap_or(1.0);
                let bi = iq::tflite_bias(&bf, in_scale, &scales);
                let bq = QParams {
                    scale: scales
                        .iter()
                        .map(|&s| (in_scale as f64 * s) as f32)
                        .collect(),
                    zero_point: vec![0; nout],
                    dim: 0,
                };
                let bt = self.tensor(
                    &format!("{}/bias", node.name),
                    &[nout],
                    TType::I32,
                    Some(bq),
                    Some(i32_bytes(&bi)),
                );
                (wt, bt)
            }
            Repr::Float => {
                let wf = w
                    .as_f32()
                    .ok_or_else(|| self.err(n, "weights must be f32"))?;
                let mut vals = Vec::with_capacity(nout * k);
                for o in 0..nout {
                    for i in 0..k {
                        vals.push(wf[at(o, i)]);
                    }
                }
                let wt = self
                    .const_float(
                        &format!("{}/weights", node.name),
                        &Tensor::from_f32(vec![nout, k], vals),
                        true,
                    )
                    .map_err(|e| self.err(n, e))?;
                let bt = self
                    .const_float(
                        &format!("{}/bias", node.name),
                        &Tensor::from_f32(vec![nout], bf),
                        true,
                    )
                    .map_err(|e| self.err(n, e))?;
                (wt, bt)
            }
        };
        let out = self.output(outv, r, &[0, 1], None);
        self.op(
            B::FULLY_CONNECTED,
            r == Repr::Int8,
            vec![xt, wt, bt],
            vec![out],
            Options::FullyConnected {
                act,
                keep_num_dims: false,
                shuffled: false,
            },
        );
        self.define(outv, out, r, &[0, 1]);
        Ok(())
    }

    /// A constant operand of an element-wise op, broadcast-aligned to rank `rank` and laid
    /// out by `perm`.
    fn const_operand(
        &mut self,
        n: NodeId,
        v: ValueId,
        r: Repr,
        rank: usize,
        perm: &[usize],
    ) -> Result<i32, TfliteError> {
        let t = self.g.value(v).constant().unwrap().clone();
        let mut shape = vec![1; rank - t.shape.len()];
        shape.extend(&t.shape);
        let aligned = t
            .reshaped(shape)
            .ok_or_else(|| self.err(n, "constant operand has the wrong size"))?;
        let laid = trellis_interp::movement::transpose(&aligned, perm);
        let name = self.g.value(v).name.clone();
        match r {
            Repr::Int8 => {
                let q = self.g.value(v).quant.clone().ok_or_else(|| {
                    self.err(n, "a constant operand needs a quantisation annotation")
                })?;
                let qt = iq::quantize_activation(&laid, &q, Rounding::HalfAwayFromZero)
                    .map_err(|e| self.err(n, e.0))?;
                let bytes: Vec<u8> = qt.data.iter().map(|&x| x as i8 as u8).collect();
                let qp = self.act_qparams(&q);
                Ok(self.tensor(&name, &laid.shape, TType::I8, Some(qp), Some(bytes)))
            }
            Repr::Float => self
                .const_float(&name, &laid, false)
                .map_err(|e| self.err(n, e)),
        }
    }

    fn binary(&mut self, n: NodeId, r: Repr, b: BinaryOp) -> Result<(), TfliteError> {
        let node = self.g.node(n).clone();
        let code = match b {
            BinaryOp::Add => B::ADD,
            BinaryOp::Sub => B::SUB,
            BinaryOp::Mul => B::MUL,
            BinaryOp::Div if r == Repr::Float => B::DIV,
            BinaryOp::Max => B::MAXIMUM,
            BinaryOp::Min => B::MINIMUM,
            _ => return Err(self.err(n, format!("{b:?} has no TFLite lowering here"))),
        };
        let select = matches!(b, BinaryOp::Max | BinaryOp::Min);
        let out_rank = self.g.value(node.outputs[0]).ty.rank();
        // The layout: the first computed operand's, when it has the output's rank.
        let act_inputs: Vec<ValueId> = node
            .inputs
            .iter()
            .copied()
            .filter(|&i| self.g.value(i).constant().is_none())
            .collect();
        let perm = act_inputs
            .iter()
            .find(|&&i| self.g.value(i).ty.rank() == out_rank)
            .map(|i| self.perm[i].clone())
            .unwrap_or_else(|| identity(out_rank));
        let mut ins = Vec::new();
        for &i in &node.inputs {
            let t = if self.g.value(i).constant().is_some() {
                self.const_operand(n, i, r, out_rank, &perm)?
            } else if self.g.value(i).ty.rank() == out_rank {
                let t = self.input(n, i, r, &perm)?;
                // MAXIMUM / MINIMUM compare raw integers on the output's parameters.
                match self
                    .annotation(node.outputs[0])
                    .map(|q| self.act_qparams(q))
                {
                    Some(w) if select && r == Repr::Int8 && self.quant_of(t) != Some(w.clone()) => {
                        let name = format!("{}_requantized", self.g.value(i).name);
                        self.quantize_to(t, w, &name)
                    }
                    _ => t,
                }
            } else if perm == identity(out_rank) {
                let p = identity(self.g.value(i).ty.rank());
                self.input(n, i, r, &p)?
            } else {
                return Err(self.err(
                    n,
                    "an operand of lower rank meets a permuted layout (broadcast across NHWC)",
                ));
            };
            ins.push(t);
        }
        let fusable = b != BinaryOp::Div && b != BinaryOp::Max && b != BinaryOp::Min;
        let (outv, act) = self.fuse(n, r, fusable);
        let out = self.output(outv, r, &perm, None);
        let options = if fusable {
            Options::Arith { act }
        } else {
            Options::None
        };
        let options = match (code, options) {
            (B::MAXIMUM | B::MINIMUM, _) => Options::Empty(BO::MaximumMinimumOptions.0),
            (B::DIV, _) => Options::Empty(BO::DivOptions.0),
            (_, o) => o,
        };
        self.op(code, r == Repr::Int8, ins, vec![out], options);
        self.define(outv, out, r, &perm);
        Ok(())
    }

    fn pool(
        &mut self,
        n: NodeId,
        r: Repr,
        code: B,
        kernel: [usize; 2],
        strides: [usize; 2],
        pads: Option<[usize; 4]>,
    ) -> Result<(), TfliteError> {
        let node = self.g.node(n).clone();
        let x = node.inputs[0];
        let xs = self.g.value(x).ty.shape.clone();
        let ys = self.g.value(node.outputs[0]).ty.shape.clone();
        let padding = Self::padding_rule(
            [xs[2], xs[3]],
            [ys[2], ys[3]],
            kernel,
            strides,
            [1, 1],
            pads.unwrap_or([0; 4]),
        )
        .or_else(|| {
            // A pool ignores taps outside the image under either rule, so only the
            // window positions (begin padding, output size) must agree with SAME.
            let p = pads.unwrap_or([0; 4]);
            (0..2)
                .all(|i| {
                    let out = xs[2 + i].div_ceil(strides[i]);
                    let total = ((out - 1) * strides[i] + kernel[i]).saturating_sub(xs[2 + i]);
                    out == ys[2 + i] && p[i] == total / 2
                })
                .then_some(Padding::Same)
        });
        let mut xt = self.input(n, x, r, &NHWC)?;
        let padding = match (padding, code) {
            (Some(p), _) => p,
            (None, B::MAX_POOL_2D) => {
                // Pad with the lowest value (then VALID): it never wins a maximum, so the
                // window sees only its in-image taps, as ONNX's MaxPool does. When the
                // input's zero point is already the lowest int8 (a ReLU output) this is
                // a plain PAD, which the Edge TPU maps.
                // The end padding VALID needs for the IR's output size (ceil mode can
                // add a window that starts inside the padding).
                let mut p = pads.unwrap_or([0; 4]);
                for i in 0..2 {
                    let span = (ys[2 + i] - 1) * strides[i] + kernel[i];
                    p[2 + i] = span.saturating_sub(xs[2 + i] + p[i]);
                }
                xt = self.pad_spatial(r, xt, x, &node.name, p, true);
                Padding::Valid
            }
            (None, _) => {
                return Err(self.err(
                    n,
                    "the pooling window's padding matches neither TFLite's SAME nor VALID rule",
                ));
            }
        };
        let outv = node.outputs[0];
        // A pool keeps its input's parameters; a different annotation is a QUANTIZE.
        let q = self.quant_of(xt);
        let out = self.output(outv, r, &NHWC, q);
        self.op(
            code,
            r == Repr::Int8,
            vec![xt],
            vec![out],
            Options::Pool {
                padding,
                stride: [strides[0] as i32, strides[1] as i32],
                filter: [kernel[0] as i32, kernel[1] as i32],
                act: Activation::None,
            },
        );
        self.define(outv, out, r, &NHWC);
        Ok(())
    }

    /// An NHWC tensor padded spatially by `p` ([top, left, bottom, right]) with zeros
    /// (the zero point), or with the lowest representable value when `lowest`.
    fn pad_spatial(
        &mut self,
        r: Repr,
        xt: i32,
        x: ValueId,
        name: &str,
        p: [usize; 4],
        lowest: bool,
    ) -> i32 {
        let xs = self.g.value(x).ty.shape.clone();
        let padded = [xs[0], xs[2] + p[0] + p[2], xs[3] + p[1] + p[3], xs[1]];
        let q = self.quant_of(xt);
        let ty = self.m.tensors[xt as usize].ty;
        let pname = format!("{name}/pad");
        let out = self.tensor(&pname, &padded, ty, q.clone(), None);
        let pads = [0, 0, p[0], p[2], p[1], p[3], 0, 0].map(|v| v as i32);
        let pt = self.const_i32(&format!("{pname}/paddings"), &[4, 2], &pads);
        let zp_lowest = q.as_ref().is_some_and(|q| q.zero_point[0] == -128);
        if !lowest || (r == Repr::Int8 && zp_lowest) {
            self.op(
                B::PAD,
                r == Repr::Int8,
                vec![xt, pt],
                vec![out],
                Options::Empty(BO::PadOptions.0),
            );
        } else {
            let vt = match &q {
                Some(q) if r == Repr::Int8 => self.tensor(
                    &format!("{pname}/value"),
                    &[],
                    TType::I8,
                    Some(q.clone()),
                    Some(vec![(-128i8) as u8]),
                ),
                _ => self.tensor(
                    &format!("{pname}/value"),
                    &[],
                    TType::F32,
                    None,
                    Some(f32_bytes(&[f32::MIN])),
                ),
            };
            self.op(
                B::PADV2,
                r == Repr::Int8,
                vec![xt, pt, vt],
                vec![out],
                Options::Empty(BO::PadV2Options.0),
            );
        }
        out
    }

    fn mean(
        &mut self,
        n: NodeId,
        r: Repr,
        axes: &[usize],
        keep_dims: bool,
    ) -> Result<(), TfliteError> {
        let node = self.g.node(n).clone();
        let x = node.inputs[0];
        let p = self.perm[&x].clone();
        let xt = self.input(n, x, r, &p)?;
        let inv = inverse(&p);
        let paxes: Vec<i32> = axes.iter().map(|&a| inv[a] as i32).collect();
        let at = self.const_i32(&format!("{}/axes", node.name), &[paxes.len()], &paxes);
        let outv = node.outputs[0];
        let operm = if keep_dims {
            p.clone()
        } else {
            // Dropping axes keeps the order of the remaining stored axes.
            let kept: Vec<usize> = p.iter().copied().filter(|a| !axes.contains(a)).collect();
            let rank_map: Vec<usize> = {
                let mut sorted = kept.clone();
                sorted.sort();
                kept.iter()
                    .map(|a| sorted.binary_search(a).unwrap())
                    .collect()
            };
            rank_map
        };
        let out = self.output(outv, r, &operm, None);
        self.op(
            B::MEAN,
            r == Repr::Int8,
            vec![xt, at],
            vec![out],
            Options::Reducer { keep_dims },
        );
        self.define(outv, out, r, &operm);
        Ok(())
    }

    /// Reshape in storage order when the permutation allows it; otherwise a TRANSPOSE
    /// to IR order first.
    fn reshape(&mut self, n: NodeId, r: Repr) -> Result<(), TfliteError> {
        let node = self.g.node(n).clone();
        let x = node.inputs[0];
        let outv = node.outputs[0];
        let s_in = self.g.value(x).ty.shape.clone();
        let s_out = self.g.value(outv).ty.shape.clone();
        let p = self.perm[&x].clone();
        let (xt, operm) = match reshape_layout(&s_in, &s_out, &p) {
            Some(op) => (self.input(n, x, r, &p)?, op),
            None => (
                self.input(n, x, r, &identity(s_in.len()))?,
                identity(s_out.len()),
            ),
        };
        let stored: Vec<usize> = operm.iter().map(|&i| s_out[i]).collect();
        let q = self.quant_of(xt);
        let out = self.output(outv, r, &operm, q);
        let shape = dims(&stored);
        let st = self.const_i32(&format!("{}/shape", node.name), &[shape.len()], &shape);
        self.op(
            B::RESHAPE,
            r == Repr::Int8,
            vec![xt, st],
            vec![out],
            Options::Reshape { new_shape: shape },
        );
        self.define(outv, out, r, &operm);
        Ok(())
    }

    fn concat(&mut self, n: NodeId, r: Repr, axis: usize) -> Result<(), TfliteError> {
        let node = self.g.node(n).clone();
        let outv = node.outputs[0];
        if node
            .inputs
            .iter()
            .any(|&i| self.g.value(i).constant().is_some())
        {
            return Err(self.err(n, "a concatenation of a constant is not lowered"));
        }
        let p = self.perm[&node.inputs[0]].clone();
        let want = match r {
            Repr::Int8 => self.annotation(outv).map(|q| self.act_qparams(q)),
            Repr::Float => None,
        };
        let mut ins = Vec::new();
        for &i in &node.inputs {
            let mut t = self.input(n, i, r, &p)?;
            // CONCATENATION needs every input on the output's parameters.
            if let Some(w) = &want
                && self.quant_of(t).as_ref() != Some(w)
            {
                let name = format!("{}_requantized", self.g.value(i).name);
                t = self.quantize_to(t, w.clone(), &name);
            }
            ins.push(t);
        }
        let paxis = inverse(&p)[axis] as i32;
        let out = self.output(outv, r, &p, None);
        self.op(
            B::CONCATENATION,
            r == Repr::Int8,
            ins,
            vec![out],
            Options::Concat {
                axis: paxis,
                act: Activation::None,
            },
        );
        self.define(outv, out, r, &p);
        Ok(())
    }

    fn split(
        &mut self,
        n: NodeId,
        r: Repr,
        axis: usize,
        sizes: &[usize],
    ) -> Result<(), TfliteError> {
        let node = self.g.node(n).clone();
        let x = node.inputs[0];
        let p = self.perm[&x].clone();
        let paxis = inverse(&p)[axis];
        if sizes.iter().all(|&s| s == sizes[0]) {
            let xt = self.input(n, x, r, &p)?;
            let at = self.const_i32(&format!("{}/axis", node.name), &[], &[paxis as i32]);
            let q = self.quant_of(xt);
            let outs: Vec<i32> = node
                .outputs
                .iter()
                .map(|&o| self.output(o, r, &p, q.clone()))
                .collect();
            self.op(
                B::SPLIT,
                r == Repr::Int8,
                vec![at, xt],
                outs.clone(),
                Options::Split {
                    num_splits: sizes.len() as i32,
                },
            );
            for (&o, t) in node.outputs.iter().zip(outs) {
                self.define(o, t, r, &p);
            }
            return Ok(());
        }
        let shape = self.g.value(x).ty.shape.clone();
        let mut start = 0;
        for (&o, &len) in node.outputs.iter().zip(sizes) {
            let mut begin = vec![0i32; shape.len()];
            let mut size = dims(&shape);
            begin[axis] = start as i32;
            size[axis] = len as i32;
            let pb: Vec<i32> = p.iter().map(|&i| begin[i]).collect();
            let ps: Vec<i32> = p.iter().map(|&i| size[i]).collect();
            self.slice(n, r, x, o, &p, &pb, &ps)?;
            start += len;
        }
        Ok(())
    }

    fn slice(
        &mut self,
        n: NodeId,
        r: Repr,
        x: ValueId,
        outv: ValueId,
        p: &[usize],
        begin: &[i32],
        size: &[i32],
    ) -> Result<(), TfliteError> {
        let xt = self.input(n, x, r, p)?;
        let name = self.g.value(outv).name.clone();
        let bt = self.const_i32(&format!("{name}/begin"), &[begin.len()], begin);
        let st = self.const_i32(&format!("{name}/size"), &[size.len()], size);
        let q = self.quant_of(xt);
        let out = self.output(outv, r, p, q);
        self.op(
            B::SLICE,
            r == Repr::Int8,
            vec![xt, bt, st],
            vec![out],
            Options::Empty(BO::SliceOptions.0),
        );
        self.define(outv, out, r, p);
        Ok(())
    }

    fn pad(
        &mut self,
        n: NodeId,
        r: Repr,
        pads: &[i64],
        mode: trellis_ir::PadMode,
        value: f32,
    ) -> Result<(), TfliteError> {
        if mode != trellis_ir::PadMode::Constant {
            return Err(self.err(n, "only constant padding lowers to PAD"));
        }
        if pads.iter().any(|&p| p < 0) {
            return Err(self.err(n, "negative padding (cropping) is not lowered"));
        }
        let node = self.g.node(n).clone();
        let x = node.inputs[0];
        let p = self.perm[&x].clone();
        let rank = p.len();
        let xt = self.input(n, x, r, &p)?;
        let mut pp = Vec::with_capacity(rank * 2);
        for &a in &p {
            pp.push(pads[a] as i32);
            pp.push(pads[rank + a] as i32);
        }
        let name = node.name.clone();
        let pt = self.const_i32(&format!("{name}/paddings"), &[rank, 2], &pp);
        let q = self.quant_of(xt);
        let outv = node.outputs[0];
        let out = self.output(outv, r, &p, q.clone());
        if value == 0.0 {
            self.op(
                B::PAD,
                r == Repr::Int8,
                vec![xt, pt],
                vec![out],
                Options::Empty(BO::PadOptions.0),
            );
        } else {
            let vt = match (r, &q) {
                (Repr::Int8, Some(q)) => {
                    // The fill on the input's grid, rounded as the interpreter rounds.
                    let qv = Numerics::Tflite
                        .activation_rounding()
                        .round(value as f64 / q.scale[0] as f64)
                        + q.zero_point[0] as f64;
                    let qv = qv.clamp(-128.0, 127.0) as i8;
                    self.tensor(
                        &format!("{name}/value"),
                        &[],
                        TType::I8,
                        Some(q.clone()),
                        Some(vec![qv as u8]),
                    )
                }
                _ => self.tensor(
                    &format!("{name}/value"),
                    &[],
                    TType::F32,
                    None,
                    Some(f32_bytes(&[value])),
                ),
            };
            self.op(
                B::PADV2,
                r == Repr::Int8,
                vec![xt, pt, vt],
                vec![out],
                Options::Empty(BO::PadV2Options.0),
            );
        }
        self.define(outv, out, r, &p);
        Ok(())
    }

    fn resize(&mut self, n: NodeId, r: Repr, rz: &trellis_ir::Resize) -> Result<(), TfliteError> {
        let node = self.g.node(n).clone();
        let x = node.inputs[0];
        let outv = node.outputs[0];
        let xs = self.g.value(x).ty.shape.clone();
        let ys = self.g.value(outv).ty.shape.clone();
        if xs.len() != 4 || xs[..2] != ys[..2] {
            return Err(self.err(n, "only spatial (H, W) resizing lowers to TFLite"));
        }
        let (code, align_corners, half_pixel_centers) = match rz.mode {
            ResizeMode::Nearest => {
                // Find the TFLite flags whose index mapping equals the IR's on both axes
                // (the plain mapping first: it is the one the Edge TPU maps).
                let ir = [0, 1].map(|a| nearest_ir_mapping(rz, &xs, &ys, a));
                let flags = [(false, false), (false, true), (true, false)];
                let found = flags.into_iter().find(|&(ac, hp)| {
                    (0..2).all(|a| {
                        ir[a].as_ref().is_some_and(|m| {
                            *m == nearest_tflite_mapping(xs[2 + a], ys[2 + a], ac, hp)
                        })
                    })
                });
                let (ac, hp) = found.ok_or_else(|| {
                    self.err(
                        n,
                        "this nearest resize picks source pixels no TFLite RESIZE_NEAREST_NEIGHBOR mode picks",
                    )
                })?;
                (B::RESIZE_NEAREST_NEIGHBOR, ac, hp)
            }
            ResizeMode::Linear => match rz.coord {
                CoordTransform::HalfPixel | CoordTransform::PytorchHalfPixel => {
                    (B::RESIZE_BILINEAR, false, true)
                }
                CoordTransform::AlignCorners => (B::RESIZE_BILINEAR, true, false),
                CoordTransform::Asymmetric => (B::RESIZE_BILINEAR, false, false),
                _ => {
                    return Err(self.err(
                        n,
                        "this bilinear coordinate transform has no RESIZE_BILINEAR mode",
                    ));
                }
            },
        };
        let xt = self.input(n, x, r, &NHWC)?;
        let st = self.const_i32(
            &format!("{}/size", node.name),
            &[2],
            &[ys[2] as i32, ys[3] as i32],
        );
        // Nearest copies values (input parameters); bilinear requantises after (the
        // interpreter's form), which is a QUANTIZE when they differ.
        let q = self.quant_of(xt);
        let out = self.output(outv, r, &NHWC, q);
        self.op(
            code,
            r == Repr::Int8,
            vec![xt, st],
            vec![out],
            Options::Resize {
                align_corners,
                half_pixel_centers,
            },
        );
        self.define(outv, out, r, &NHWC);
        Ok(())
    }

    fn unary(&mut self, n: NodeId, r: Repr, code: B, options: Options) -> Result<(), TfliteError> {
        let node = self.g.node(n).clone();
        let x = node.inputs[0];
        let p = self.perm[&x].clone();
        let xt = self.input(n, x, r, &p)?;
        let outv = node.outputs[0];
        let out = self.output(outv, r, &p, None);
        self.op(code, r == Repr::Int8, vec![xt], vec![out], options);
        self.define(outv, out, r, &p);
        Ok(())
    }

    fn softmax(&mut self, n: NodeId, r: Repr, axis: usize) -> Result<(), TfliteError> {
        let node = self.g.node(n).clone();
        let x = node.inputs[0];
        let rank = self.g.value(x).ty.rank();
        // SOFTMAX works on the last stored axis: lay the tensor out with `axis` last.
        let cur = self.perm[&x].clone();
        let p = if cur.last() == Some(&axis) {
            cur
        } else {
            let mut p: Vec<usize> = (0..rank).filter(|&a| a != axis).collect();
            p.push(axis);
            p
        };
        let xt = self.input(n, x, r, &p)?;
        let outv = node.outputs[0];
        let out = self.output(outv, r, &p, None);
        self.op(
            B::SOFTMAX,
            r == Repr::Int8,
            vec![xt],
            vec![out],
            Options::Softmax { beta: 1.0 },
        );
        self.define(outv, out, r, &p);
        Ok(())
    }
}

/// The storage permutation of a reshape's output when the reshape can act on the stored
/// tensor directly: the input and output dimensions are grouped into runs of equal
/// product, and every input run must be contiguous, in order, in storage (size-1
/// dimensions aside). `None` when a TRANSPOSE to IR order is needed first.
pub(crate) fn reshape_layout(s_in: &[usize], s_out: &[usize], p: &[usize]) -> Option<Vec<usize>> {
    if p.iter().enumerate().all(|(i, &x)| i == x) {
        return Some(identity(s_out.len()));
    }
    // Non-unit dimensions only; unit dimensions go wherever is convenient.
    let nz_in: Vec<usize> = (0..s_in.len()).filter(|&i| s_in[i] != 1).collect();
    let nz_out: Vec<usize> = (0..s_out.len()).filter(|&i| s_out[i] != 1).collect();
    // Group runs of equal product.
    let mut groups: Vec<(Vec<usize>, Vec<usize>)> = Vec::new();
    let (mut i, mut j) = (0, 0);
    while i < nz_in.len() || j < nz_out.len() {
        let (mut gi, mut go) = (Vec::new(), Vec::new());
        let (mut pi, mut po) = (1usize, 1usize);
        loop {
            if pi <= po && i < nz_in.len() && (gi.is_empty() || pi < po) {
                pi *= s_in[nz_in[i]];
                gi.push(nz_in[i]);
                i += 1;
            } else if j < nz_out.len() && (go.is_empty() || po < pi) {
                po *= s_out[nz_out[j]];
                go.push(nz_out[j]);
                j += 1;
            } else {
                break;
            }
            if pi == po && !gi.is_empty() && !go.is_empty() {
                break;
            }
        }
        if pi != po {
            return None;
        }
        groups.push((gi, go));
    }
    // Stored position of each non-unit input dimension.
    let inv = inverse(p);
    let stored: Vec<usize> = {
        let mut pos: Vec<usize> = nz_in.iter().map(|&d| inv[d]).collect();
        pos.sort();
        nz_in
            .iter()
            .map(|&d| pos.binary_search(&inv[d]).unwrap())
            .collect()
    };
    let rank_of = |d: usize| stored[nz_in.iter().position(|&x| x == d).unwrap()];
    // Each group's input dims must be consecutive and ascending in storage.
    for (gi, _) in &groups {
        let r: Vec<usize> = gi.iter().map(|&d| rank_of(d)).collect();
        if r.windows(2).any(|w| w[1] != w[0] + 1) {
            return None;
        }
    }
    // Output storage order: groups in their stored order, unit dimensions first.
    let mut order: Vec<&(Vec<usize>, Vec<usize>)> = groups.iter().collect();
    order.sort_by_key(|(gi, _)| rank_of(gi[0]));
    let mut perm: Vec<usize> = (0..s_out.len()).filter(|&d| s_out[d] == 1).collect();
    for (_, go) in order {
        perm.extend(go);
    }
    Some(perm)
}

/// The source index of every output position along spatial axis `a` (0 = H, 1 = W) of
/// the IR's nearest resize, found by running the interpreter on an index ramp.
fn nearest_ir_mapping(
    rz: &trellis_ir::Resize,
    xs: &[usize],
    ys: &[usize],
    a: usize,
) -> Option<Vec<usize>> {
    let (n_in, n_out) = (xs[2 + a], ys[2 + a]);
    let mut ishape = vec![1, 1, 1, 1];
    ishape[2 + a] = n_in;
    let mut oshape = vec![1, 1, 1, 1];
    oshape[2 + a] = n_out;
    let mut r = rz.clone();
    r.out_shape = oshape.clone();
    let mut scales = vec![1.0f32; 4];
    scales[2 + a] = rz
        .scales
        .get(2 + a)
        .copied()
        .unwrap_or(n_out as f32 / n_in as f32);
    r.scales = scales;
    let ramp = Tensor::from_f32(ishape, (0..n_in).map(|i| i as f32).collect());
    let out = trellis_interp::eval(&Op::Resize(r), &[&ramp], &[&TensorType::f32(oshape)]).ok()?;
    Some(out[0].as_f32()?.iter().map(|&v| v as usize).collect())
}

/// TFLite's RESIZE_NEAREST_NEIGHBOR source index for each output position.
fn nearest_tflite_mapping(n_in: usize, n_out: usize, align: bool, half: bool) -> Vec<usize> {
    let scale = if align && n_out > 1 {
        (n_in as f32 - 1.0) / (n_out as f32 - 1.0)
    } else {
        n_in as f32 / n_out as f32
    };
    let off = if half { 0.5f32 } else { 0.0 };
    (0..n_out)
        .map(|o| {
            let v = (o as f32 + off) * scale;
            let idx = if align { v.round() } else { v.floor() } as i64;
            let idx = idx.min(n_in as i64 - 1);
            if half {
                idx.max(0) as usize
            } else {
                idx as usize
            }
        })
        .collect()
}

/// `order` with the float tail last: a node that runs in float and whose every reader is in
/// the tail too (a concatenation `separate-scales` or `--keep-float` left in float, and
/// what follows it) moves after every other node, keeping the topological order inside
/// each part (nothing outside the tail reads it). The Edge TPU compiler maps operators in
/// file order and stops at the first it cannot run, so a float tail scheduled in the middle
/// (after one head, before the other) would cut its segment in two.
fn tail_last(l: &Lowering<'_>, order: Vec<NodeId>) -> Vec<NodeId> {
    let g = l.g;
    let mut tail: HashSet<NodeId> = HashSet::new();
    for &n in order.iter().rev() {
        let readers_in_tail = g
            .node(n)
            .outputs
            .iter()
            .all(|&o| g.uses(o).iter().all(|(r, _)| tail.contains(r)));
        if readers_in_tail && l.repr(n) == Repr::Float {
            tail.insert(n);
        }
    }
    let (mut head, rest): (Vec<NodeId>, Vec<NodeId>) =
        order.into_iter().partition(|n| !tail.contains(n));
    head.extend(rest);
    head
}

/// Lowers `g` (quantised for TFLite when `opts.precision` is int8) to a TFLite model.
pub fn lower(g: &Graph, opts: &LowerOptions) -> Result<Lowered, TfliteError> {
    let quantised = opts.precision == Precision::Int8;
    let mut l = Lowering {
        g,
        o: opts,
        m: Model::new(&g.name, &opts.description),
        codes: HashMap::new(),
        q: HashMap::new(),
        f: HashMap::new(),
        perm: HashMap::new(),
        relaid: HashMap::new(),
        absorbed: HashSet::new(),
        names: NameSet::new("_"),
        keep_float: &opts.keep_float,
        quantised,
    };
    let mut inputs = Vec::new();
    for &v in g.inputs() {
        let val = g.value(v);
        if val.ty.dtype != DType::F32 {
            return Err(TfliteError::Graph(format!(
                "input {:?} is {} (f32 expected)",
                val.name, val.ty.dtype
            )));
        }
        let perm = l.layout_in(v);
        let shape = l.stored_shape(v, &perm);
        let ann = l.annotation(v).filter(|_| quantised).cloned();
        let info_q;
        match (&ann, opts.io) {
            (Some(q), Io::Int8) => {
                let qp = l.act_qparams(q);
                info_q = Some((qp.scale[0], qp.zero_point[0]));
                let t = l.tensor(&val.name, &shape, TType::I8, Some(qp), None);
                l.m.inputs.push(t);
                l.q.insert(v, t);
                inputs.push((v, TType::I8, info_q));
            }
            (Some(q), Io::Float) => {
                let t = l.tensor(&val.name, &shape, TType::F32, None, None);
                l.m.inputs.push(t);
                let qp = l.act_qparams(q);
                let qt = l.quantize_to(t, qp, &format!("{}_int8", val.name));
                // Float readers see the quantised input dequantised, as the
                // interpreter computes them.
                l.q.insert(v, qt);
                inputs.push((v, TType::F32, None));
            }
            (None, _) => {
                let t = l.tensor(&val.name, &shape, TType::F32, None, None);
                l.m.inputs.push(t);
                l.f.insert(v, t);
                inputs.push((v, TType::F32, None));
            }
        }
        l.perm.insert(v, perm);
    }
    let order = g
        .topo_order()
        .map_err(|_| TfliteError::Graph("the graph has a cycle".into()))?;
    for &o in g.outputs() {
        if matches!(g.value(o).def, ValueDef::Const(_)) {
            return Err(TfliteError::Graph(format!(
                "output {:?} is a constant",
                g.value(o).name
            )));
        }
    }
    for n in tail_last(&l, order) {
        l.lower_node(n)?;
    }
    let mut outputs = Vec::new();
    for &v in g.outputs() {
        let val = g.value(v);
        let perm = l.perm[&v].clone();
        let shape = l.stored_shape(v, &perm);
        let (t, ty, q) = match (l.q.get(&v).copied(), opts.io) {
            (Some(t), Io::Int8) => {
                let q = l.quant_of(t).map(|q| (q.scale[0], q.zero_point[0]));
                (t, TType::I8, q)
            }
            (Some(qt), Io::Float) if !l.f.contains_key(&v) => {
                // The float output takes the value's name; whatever tensor held it (the
                // int8 source, or a float result before its QUANTIZE) gets a suffix.
                if let Some(i) = l.m.tensors.iter().position(|t| t.name == val.name) {
                    let suffix = if i as i32 == qt {
                        "int8"
                    } else {
                        "unquantized"
                    };
                    let renamed = l.names.claim(&format!("{}_{suffix}", val.name));
                    l.m.tensors[i].name = renamed;
                    l.names.release(&val.name);
                }
                let ft = l.tensor(&val.name, &shape, TType::F32, None, None);
                l.op(
                    B::DEQUANTIZE,
                    true,
                    vec![qt],
                    vec![ft],
                    Options::Empty(BO::DequantizeOptions.0),
                );
                l.f.insert(v, ft);
                (ft, TType::F32, None)
            }
            _ => {
                let t = *l.f.get(&v).ok_or_else(|| {
                    TfliteError::Graph(format!("output {:?} is not computed", val.name))
                })?;
                (t, TType::F32, None)
            }
        };
        // An output that is another value's tensor (a Transpose or Identity relabels
        // without an operator) gets its own, named tensor through an identity RESHAPE.
        let t = if l.m.tensors[t as usize].name != val.name
            || l.m.inputs.contains(&t)
            || l.m.outputs.contains(&t)
        {
            if let Some(i) = l.m.tensors.iter().position(|x| x.name == val.name) {
                let renamed = l.names.claim(&format!("{}_unquantized", val.name));
                l.m.tensors[i].name = renamed;
            }
            l.names.release(&val.name);
            let d = l.m.tensors[t as usize].clone();
            let int8 = d.ty == TType::I8;
            let shape: Vec<usize> = d.shape.iter().map(|&x| x as usize).collect();
            let copy = l.tensor(&val.name, &shape, d.ty, d.quant.clone(), None);
            let st = l.const_i32(&format!("{}/shape", val.name), &[d.shape.len()], &d.shape);
            l.op(
                B::RESHAPE,
                int8,
                vec![t, st],
                vec![copy],
                Options::Reshape {
                    new_shape: d.shape.clone(),
                },
            );
            copy
        } else {
            t
        };
        l.m.outputs.push(t);
        outputs.push(IoInfo {
            name: val.name.clone(),
            ir_shape: val.ty.shape.clone(),
            shape,
            perm,
            ty,
            quant: q,
        });
    }
    let inputs = inputs
        .into_iter()
        .map(|(v, ty, quant)| {
            let perm = l.perm[&v].clone();
            IoInfo {
                name: g.value(v).name.clone(),
                ir_shape: g.value(v).ty.shape.clone(),
                shape: l.stored_shape(v, &perm),
                perm,
                ty,
                quant,
            }
        })
        .collect();
    let mut model = l.m;
    merge_reshapes(&mut model);
    compact(&mut model);
    Ok(Lowered {
        model,
        inputs,
        outputs,
    })
}

/// RESHAPE of a RESHAPE whose intermediate nothing else reads becomes one RESHAPE.
fn merge_reshapes(m: &mut Model) {
    let reshape = |m: &Model, i: usize| m.opcode_of(&m.operators[i]).code == B::RESHAPE.0;
    loop {
        let mut producer: HashMap<i32, usize> = HashMap::new();
        let mut readers: HashMap<i32, usize> = HashMap::new();
        for (i, o) in m.operators.iter().enumerate() {
            for &t in &o.outputs {
                producer.insert(t, i);
            }
            for &t in &o.inputs {
                *readers.entry(t).or_default() += 1;
            }
        }
        let found = (0..m.operators.len()).find_map(|b| {
            if !reshape(m, b) {
                return None;
            }
            let t = m.operators[b].inputs[0];
            let &a = producer.get(&t)?;
            (reshape(m, a) && readers[&t] == 1 && !m.outputs.contains(&t)).then_some((a, b))
        });
        let Some((a, b)) = found else { break };
        m.operators[b].inputs[0] = m.operators[a].inputs[0];
        m.operators.remove(a);
    }
}

/// Drops operators whose outputs nothing reads, then tensors, buffers and operator codes
/// nothing references, renumbering what stays (in first-use order).
fn compact(m: &mut Model) {
    loop {
        let read: HashSet<i32> = m
            .operators
            .iter()
            .flat_map(|o| o.inputs.iter().copied())
            .chain(m.outputs.iter().copied())
            .collect();
        let before = m.operators.len();
        m.operators
            .retain(|o| o.outputs.iter().any(|t| read.contains(t)));
        if m.operators.len() == before {
            break;
        }
    }
    let mut tmap: HashMap<i32, i32> = HashMap::new();
    let mut tensors = Vec::new();
    let mut bmap: HashMap<u32, u32> = HashMap::new();
    let mut buffers = vec![Vec::new()];
    let mut use_t = |t: i32, m: &Model, tensors: &mut Vec<TensorDef>| -> i32 {
        if t < 0 {
            return t;
        }
        *tmap.entry(t).or_insert_with(|| {
            let mut d = m.tensors[t as usize].clone();
            if d.buffer != 0 {
                d.buffer = *bmap.entry(d.buffer).or_insert_with(|| {
                    buffers.push(m.buffers[d.buffer as usize].clone());
                    (buffers.len() - 1) as u32
                });
            }
            tensors.push(d);
            (tensors.len() - 1) as i32
        })
    };
    let inputs: Vec<i32> = m
        .inputs
        .iter()
        .map(|&t| use_t(t, m, &mut tensors))
        .collect();
    let mut ops = Vec::new();
    for o in &m.operators {
        let mut o = o.clone();
        o.inputs = o
            .inputs
            .iter()
            .map(|&t| use_t(t, m, &mut tensors))
            .collect();
        o.outputs = o
            .outputs
            .iter()
            .map(|&t| use_t(t, m, &mut tensors))
            .collect();
        ops.push(o);
    }
    let outputs: Vec<i32> = m
        .outputs
        .iter()
        .map(|&t| use_t(t, m, &mut tensors))
        .collect();
    let mut cmap: HashMap<u32, u32> = HashMap::new();
    let mut codes = Vec::new();
    for o in &mut ops {
        o.opcode = *cmap.entry(o.opcode).or_insert_with(|| {
            codes.push(m.opcodes[o.opcode as usize].clone());
            (codes.len() - 1) as u32
        });
    }
    m.tensors = tensors;
    m.buffers = buffers;
    m.operators = ops;
    m.opcodes = codes;
    m.inputs = inputs;
    m.outputs = outputs;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reshape_layouts() {
        // Identity layout: any reshape.
        assert_eq!(
            reshape_layout(&[1, 6, 2], &[1, 12], &[0, 1, 2]),
            Some(vec![0, 1])
        );
        // NHWC [1,H,W,A·K] read as [1,A,K,H,W]: split of the channel dim.
        let p = reshape_layout(&[1, 12, 5, 7], &[1, 3, 4, 5, 7], &[0, 2, 3, 1]).unwrap();
        assert_eq!(p, vec![0, 3, 4, 1, 2]);
        // Flattening NCHW with spatial > 1 from NHWC storage needs a transpose.
        assert_eq!(reshape_layout(&[1, 8, 2, 2], &[1, 32], &[0, 2, 3, 1]), None);
        // ... but not when H = W = 1 (global pooling output).
        assert_eq!(
            reshape_layout(&[1, 8, 1, 1], &[1, 8], &[0, 2, 3, 1]),
            Some(vec![0, 1])
        );
    }

    #[test]
    fn nearest_mappings() {
        assert_eq!(nearest_tflite_mapping(2, 4, false, false), vec![0, 0, 1, 1]);
        assert_eq!(nearest_tflite_mapping(10, 19, false, false)[18], 9);
        assert_eq!(nearest_tflite_mapping(2, 4, false, true), vec![0, 0, 1, 1]);
        assert_eq!(
            nearest_tflite_mapping(3, 5, true, false),
            vec![0, 1, 1, 2, 2]
        );
    }

    #[test]
    fn same_and_valid() {
        let r = Lowering::padding_rule;
        assert_eq!(
            r([8, 8], [8, 8], [3, 3], [1, 1], [1, 1], [1, 1, 1, 1]),
            Some(Padding::Same)
        );
        assert_eq!(
            r([8, 8], [4, 4], [3, 3], [2, 2], [1, 1], [0, 0, 1, 1]),
            Some(Padding::Same)
        );
        // PyTorch's symmetric padding at stride 2 is not SAME (TFLite pads after).
        assert_eq!(
            r([8, 8], [4, 4], [3, 3], [2, 2], [1, 1], [1, 1, 1, 1]),
            None
        );
        assert_eq!(
            r([8, 8], [6, 6], [3, 3], [1, 1], [1, 1], [0; 4]),
            Some(Padding::Valid)
        );
    }
}
