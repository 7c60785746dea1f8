//! ONNX op importers: one arm per ONNX op type, grouped by family, each translating
//! ONNX attributes (and constant inputs that act as attributes) into a typed IR op.
//!
//! Nodes whose inputs are all constants are evaluated on the spot with the reference
//! interpreter, which is how shape arithmetic folds away.

use crate::attrs::Attrs;
use crate::{FrontendError, Importer, Val};
use std::sync::Arc;
use trellis_ir::{
    BinaryOp, Conv, ConvTranspose, CoordTransform, DType, Gemm, NearestMode, Op, PadMode, Pool,
    ReduceOp, Resize, ResizeMode, Shape, SliceAxis, Tensor, TensorType, UnaryOp, numel,
};
use trellis_onnx::pb;
use trellis_onnx::tensor::{dtype_name, dtype_of, tensor_from_proto};

pub(crate) enum OpError {
    Unsupported,
    Feature(String),
    Bad(String),
    Frontend(FrontendError),
}

impl From<String> for OpError {
    fn from(s: String) -> Self {
        OpError::Bad(s)
    }
}

impl From<FrontendError> for OpError {
    fn from(e: FrontendError) -> Self {
        OpError::Frontend(e)
    }
}

impl From<trellis_onnx::OnnxError> for OpError {
    fn from(e: trellis_onnx::OnnxError) -> Self {
        OpError::Frontend(e.into())
    }
}

type R<T> = Result<T, OpError>;

fn bad<T>(msg: impl Into<String>) -> R<T> {
    Err(OpError::Bad(msg.into()))
}

fn unsupported<T>(feature: impl Into<String>) -> R<T> {
    Err(OpError::Feature(feature.into()))
}

/// One ONNX node being translated.
pub(crate) struct NodeCx<'a> {
    pub(crate) imp: &'a mut Importer,
    pub(crate) node: &'a pb::NodeProto,
    pub(crate) name: String,
    pub(crate) inputs: Vec<Option<(String, Val)>>,
}

/// An operand: a name (used if a constant must be added to the graph) and its value.
type Arg = (String, Val);

impl NodeCx<'_> {
    pub(crate) fn attrs(&self) -> Attrs<'_> {
        Attrs::new(self.node)
    }

    pub(crate) fn arg(&self, i: usize) -> R<Arg> {
        match self.inputs.get(i) {
            Some(Some(a)) => Ok(a.clone()),
            _ => bad(format!("input {i} is required")),
        }
    }

    fn has(&self, i: usize) -> bool {
        matches!(self.inputs.get(i), Some(Some(_)))
    }

    fn ty(&self, a: &Arg) -> TensorType {
        self.imp.ty(&a.1)
    }

    pub(crate) fn in_ty(&self, i: usize) -> R<TensorType> {
        Ok(self.ty(&self.arg(i)?))
    }

    /// Input `i`, which must be a constant (ONNX lets it be computed, Trellis needs it known).
    fn const_in(&self, i: usize) -> R<Arc<Tensor>> {
        let (name, v) = self.arg(i)?;
        match v {
            Val::Const(t) => Ok(t),
            Val::Dyn(_) => unsupported(format!(
                "input {i} ({name:?}) computed at run time (Trellis needs it constant once shapes are static)"
            )),
        }
    }

    fn opt_const(&self, i: usize) -> R<Option<Arc<Tensor>>> {
        if self.has(i) {
            self.const_in(i).map(Some)
        } else {
            Ok(None)
        }
    }

    fn const_arg(&self, tag: &str, t: Tensor) -> Arg {
        (format!("{}/{tag}", self.name), Val::Const(Arc::new(t)))
    }

    fn add(
        &mut self,
        node_name: String,
        op: Op,
        ins: Vec<Arg>,
        out_names: Vec<String>,
    ) -> R<Vec<Val>> {
        let tys: Vec<TensorType> = ins.iter().map(|a| self.ty(a)).collect();
        let refs: Vec<&TensorType> = tys.iter().collect();
        let out_tys = op
            .infer(&refs)
            .map_err(|e| OpError::Bad(format!("{}: {e}", op.kind())))?;
        for t in &out_tys {
            trellis_ir::graph::check_size(t)
                .map_err(|e| OpError::Bad(format!("{}: {e}", op.kind())))?;
        }
        // a quantiser of constants stays a node: streamlining reads its weights as integers
        let quantiser = matches!(op, Op::Quant(_) | Op::BipolarQuant);
        if !quantiser && ins.iter().all(|a| matches!(a.1, Val::Const(_))) {
            let ts: Vec<&Tensor> = ins
                .iter()
                .map(|a| match &a.1 {
                    Val::Const(t) => t.as_ref(),
                    Val::Dyn(_) => unreachable!("all constant"),
                })
                .collect();
            for t in &out_tys {
                guard_constant(t)?;
            }
            let orefs: Vec<&TensorType> = out_tys.iter().collect();
            let outs = trellis_interp::eval(&op, &ts, &orefs)
                .map_err(|e| OpError::Bad(format!("folding constant {}: {e}", op.kind())))?;
            return Ok(outs.into_iter().map(|t| Val::Const(Arc::new(t))).collect());
        }
        if op == Op::Identity {
            return Ok(vec![ins[0].1.clone()]);
        }
        let ids = ins
            .iter()
            .map(|(n, v)| self.imp.materialise(n, v))
            .collect();
        let names = out_names.iter().map(|n| self.imp.g.fresh_name(n)).collect();
        let (_, outs) = self
            .imp
            .g
            .add_node(node_name, op, ids, names)
            .map_err(|e| OpError::Bad(e.to_string()))?;
        Ok(outs.into_iter().map(Val::Dyn).collect())
    }

    /// Emits the node's final op, whose outputs carry the ONNX output names.
    pub(crate) fn emit(&mut self, op: Op, ins: Vec<Arg>) -> R<Vec<Val>> {
        let n = op.num_outputs();
        let names = (0..n)
            .map(|k| match self.node.output.get(k) {
                Some(s) if !s.is_empty() => s.clone(),
                _ => format!("{}/out{k}", self.name),
            })
            .collect();
        let name = self.name.clone();
        self.add(name, op, ins, names)
    }

    /// Emits a helper op inside this node's translation; returns its single output.
    fn aux(&mut self, op: Op, ins: Vec<Arg>, tag: &str) -> R<Arg> {
        let name = format!("{}/{tag}", self.name);
        let v = self.add(name.clone(), op, ins, vec![name.clone()])?;
        Ok((name, v.into_iter().next().expect("one output")))
    }

    fn reshape(&mut self, a: Arg, shape: Shape, tag: &str) -> R<Arg> {
        if self.ty(&a).shape == shape {
            return Ok(a);
        }
        self.aux(Op::Reshape { shape }, vec![a], tag)
    }
}

fn norm_axis(axis: i64, rank: usize) -> R<usize> {
    let a = if axis < 0 { axis + rank as i64 } else { axis };
    if a < 0 || a >= rank as i64 {
        return bad(format!("axis {axis} is out of range for rank {rank}"));
    }
    Ok(a as usize)
}

fn to_usizes(v: &[i64], what: &str) -> R<Vec<usize>> {
    v.iter()
        .map(|&x| {
            if x < 0 {
                bad(format!("{what} {x} is negative"))
            } else {
                Ok(x as usize)
            }
        })
        .collect()
}

/// The importer table: one arm per ONNX op type (families share an arm). The list of
/// supported ops, [`SUPPORTED_OPS`], is made from these arms' patterns, so the two cannot
/// disagree.
macro_rules! import_table {
    (fn $name:ident($cx:ident, $op_type:ident, $opset:ident, $a:ident) { $($($op:literal)|+ => $body:expr,)* }) => {
        /// Default-domain op types the frontend imports, in the importer table's order
        /// ([`supported_ops`] sorts them).
        pub const SUPPORTED_OPS: &[&str] = &[$($($op,)+)*];

        /// Translates the current node by its op type.
        fn $name($cx: &mut NodeCx<'_>) -> R<Vec<Val>> {
            let $op_type = $cx.node.op_type.clone();
            let $opset = $cx.imp.opset;
            let $a = $cx.attrs();
            match $op_type.as_str() {
                $($($op)|+ => $body,)*
                _ => Err(OpError::Unsupported),
            }
        }
    };
}

/// [`SUPPORTED_OPS`] in alphabetical order (ignoring case), as `trellis ops` and error
/// messages list them.
pub fn supported_ops() -> Vec<&'static str> {
    let mut v = SUPPORTED_OPS.to_vec();
    v.sort_by_key(|s| s.to_ascii_lowercase());
    v
}

/// An op whose attributes are all it needs: its inputs in order.
fn simple(cx: &mut NodeCx<'_>, op: Op) -> R<Vec<Val>> {
    let n = op.arity().0;
    let ins = (0..n).map(|i| cx.arg(i)).collect::<R<Vec<_>>>()?;
    if op == Op::PRelu {
        return prelu(cx, ins);
    }
    cx.emit(op, ins)
}

import_table! {
    fn dispatch(cx, op_type, opset, a) {
        "Relu" => simple(cx, Op::Unary(UnaryOp::Relu)),
        "Sigmoid" => simple(cx, Op::Unary(UnaryOp::Sigmoid)),
        "Tanh" => simple(cx, Op::Unary(UnaryOp::Tanh)),
        "HardSwish" => simple(cx, Op::Unary(UnaryOp::HardSwish)),
        "Exp" => simple(cx, Op::Unary(UnaryOp::Exp)),
        "Log" => simple(cx, Op::Unary(UnaryOp::Log)),
        "Sqrt" => simple(cx, Op::Unary(UnaryOp::Sqrt)),
        "Neg" => simple(cx, Op::Unary(UnaryOp::Neg)),
        "Abs" => simple(cx, Op::Unary(UnaryOp::Abs)),
        "Reciprocal" => simple(cx, Op::Unary(UnaryOp::Reciprocal)),
        "Floor" => simple(cx, Op::Unary(UnaryOp::Floor)),
        "Ceil" => simple(cx, Op::Unary(UnaryOp::Ceil)),
        "Round" => simple(cx, Op::Unary(UnaryOp::Round)),
        "Sign" => simple(cx, Op::Unary(UnaryOp::Sign)),
        "Softplus" => simple(cx, Op::Unary(UnaryOp::Softplus)),
        "Softsign" => simple(cx, Op::Unary(UnaryOp::Softsign)),
        "Sin" => simple(cx, Op::Unary(UnaryOp::Sin)),
        "Cos" => simple(cx, Op::Unary(UnaryOp::Cos)),
        "Erf" => simple(cx, Op::Unary(UnaryOp::Erf)),
        "Not" => simple(cx, Op::Unary(UnaryOp::Not)),
        "LeakyRelu" => simple(cx, Op::LeakyRelu {
            alpha: a.float_or("alpha", 0.01),
        }),
        "HardSigmoid" => simple(cx, Op::HardSigmoid {
            alpha: a.float_or("alpha", 0.2),
            beta: a.float_or("beta", 0.5),
        }),
        "Elu" => simple(cx, Op::Elu {
            alpha: a.float_or("alpha", 1.0),
        }),
        "Selu" => simple(cx, Op::Selu {
            alpha: a.float_or("alpha", 1.673_263_2),
            gamma: a.float_or("gamma", 1.050_701),
        }),
        "Identity" => simple(cx, Op::Identity),
        "GlobalAveragePool" => simple(cx, Op::GlobalAveragePool),
        "GlobalMaxPool" => simple(cx, Op::GlobalMaxPool),
        "MatMul" => simple(cx, Op::MatMul),
        "PRelu" => simple(cx, Op::PRelu),
        "Where" => simple(cx, Op::Where),
        "Add" | "Sub" | "Mul" | "Div" | "Pow" | "Equal" | "Less" | "Greater" => {
            let b = match op_type.as_str() {
                "Add" => BinaryOp::Add,
                "Sub" => BinaryOp::Sub,
                "Mul" => BinaryOp::Mul,
                "Div" => BinaryOp::Div,
                "Pow" => BinaryOp::Pow,
                "Equal" => BinaryOp::Equal,
                "Less" => BinaryOp::Less,
                _ => BinaryOp::Greater,
            };
            let x = cx.arg(0)?;
            let mut y = cx.arg(1)?;
            if opset < 7 && a.int_or("broadcast", 0) == 1 {
                y = legacy_broadcast(cx, &x, y)?;
            }
            if b == BinaryOp::Pow {
                let (tx, ty) = (cx.ty(&x), cx.ty(&y));
                if tx.dtype != ty.dtype {
                    y = cx.aux(Op::Cast { to: tx.dtype }, vec![y], "cast_exponent")?;
                }
            }
            cx.emit(Op::Binary(b), vec![x, y])
        },
        "Sum" | "Max" | "Min" | "Mean" => {
            let b = match op_type.as_str() {
                "Max" => BinaryOp::Max,
                "Min" => BinaryOp::Min,
                _ => BinaryOp::Add,
            };
            let n = cx.inputs.len();
            if n == 0 {
                return bad("needs at least one input");
            }
            let mut acc = cx.arg(0)?;
            if n == 1 && op_type != "Mean" {
                return cx.emit(Op::Identity, vec![acc]);
            }
            for i in 1..n {
                let next = cx.arg(i)?;
                let last = i == n - 1 && op_type != "Mean";
                if last {
                    return cx.emit(Op::Binary(b), vec![acc, next]);
                }
                acc = cx.aux(Op::Binary(b), vec![acc, next], &format!("acc{i}"))?;
            }
            let div = cx.const_arg("count", Tensor::scalar_f32(n as f32));
            cx.emit(Op::Binary(BinaryOp::Div), vec![acc, div])
        },
        "Clip" => {
            let (mut lo, mut hi) = (f32::NEG_INFINITY, f32::INFINITY);
            if opset < 11 {
                lo = a.float_or("min", lo);
                hi = a.float_or("max", hi);
            } else {
                if let Some(t) = cx.opt_const(1)? {
                    lo = scalar_f32(&t, "min")?;
                }
                if let Some(t) = cx.opt_const(2)? {
                    hi = scalar_f32(&t, "max")?;
                }
            }
            let x = cx.arg(0)?;
            cx.emit(Op::Clip { min: lo, max: hi }, vec![x])
        },
        "Conv" => conv(cx),
        "ConvTranspose" => conv_transpose(cx),
        "BatchNormalization" => {
            if a.int_or("training_mode", 0) != 0 {
                return unsupported("training_mode=1; export the model in eval mode");
            }
            if opset < 7 && a.int_or("spatial", 1) != 1 {
                return unsupported("spatial=0");
            }
            let ins = (0..5).map(|i| cx.arg(i)).collect::<R<Vec<_>>>()?;
            cx.emit(
                Op::BatchNorm {
                    epsilon: a.float_or("epsilon", 1e-5),
                },
                ins,
            )
        },
        "MaxPool" | "AveragePool" => pool(cx),
        "Gemm" => {
            let g = Gemm {
                alpha: a.float_or("alpha", 1.0),
                beta: a.float_or("beta", 1.0),
                trans_a: a.int_or("transA", 0) != 0,
                trans_b: a.int_or("transB", 0) != 0,
            };
            let mut ins = vec![cx.arg(0)?, cx.arg(1)?];
            if cx.has(2) {
                ins.push(cx.arg(2)?);
            }
            cx.emit(Op::Gemm(g), ins)
        },
        "Flatten" => {
            let x = cx.arg(0)?;
            let t = cx.ty(&x);
            let axis = a.int_or("axis", 1);
            let axis = if axis == t.rank() as i64 {
                t.rank()
            } else {
                norm_axis(axis, t.rank().max(1))?
            };
            let outer: usize = t.shape[..axis].iter().product();
            cx.emit(
                Op::Reshape {
                    shape: vec![outer, numel(&t.shape[axis..])],
                },
                vec![x],
            )
        },
        "Reshape" => {
            let x = cx.arg(0)?;
            let t = cx.ty(&x);
            let spec = if opset < 5 {
                a.ints("shape")
                    .ok_or(OpError::Bad("missing shape".into()))?
            } else {
                cx.const_in(1)?.to_i64_vec()
            };
            let shape = reshape_target(&t.shape, &spec, a.int_or("allowzero", 0) != 0)?;
            cx.emit(Op::Reshape { shape }, vec![x])
        },
        "Squeeze" | "Unsqueeze" => {
            let x = cx.arg(0)?;
            let t = cx.ty(&x);
            let axes = if opset < 13 {
                a.ints("axes")
            } else {
                cx.opt_const(1)?.map(|t| t.to_i64_vec())
            };
            let shape = if op_type == "Squeeze" {
                let axes = match axes {
                    Some(ax) => ax
                        .iter()
                        .map(|&v| norm_axis(v, t.rank()))
                        .collect::<R<Vec<_>>>()?,
                    None => (0..t.rank()).filter(|&i| t.shape[i] == 1).collect(),
                };
                if let Some(&ax) = axes.iter().find(|&&ax| t.shape[ax] != 1) {
                    return bad(format!(
                        "cannot squeeze axis {ax} of length {}",
                        t.shape[ax]
                    ));
                }
                (0..t.rank())
                    .filter(|i| !axes.contains(i))
                    .map(|i| t.shape[i])
                    .collect()
            } else {
                let axes = axes.ok_or(OpError::Bad("axes are required".into()))?;
                let r = t.rank() + axes.len();
                let mut ax = axes
                    .iter()
                    .map(|&v| norm_axis(v, r))
                    .collect::<R<Vec<_>>>()?;
                ax.sort_unstable();
                ax.dedup();
                if ax.len() != axes.len() {
                    return bad("repeated axes");
                }
                let mut it = t.shape.iter();
                (0..r)
                    .map(|i| {
                        if ax.contains(&i) {
                            1
                        } else {
                            *it.next().unwrap_or(&1)
                        }
                    })
                    .collect()
            };
            cx.emit(Op::Reshape { shape }, vec![x])
        },
        "Transpose" => {
            let x = cx.arg(0)?;
            let r = cx.ty(&x).rank();
            let perm = match a.ints("perm") {
                Some(p) => to_usizes(&p, "perm entry")?,
                None => (0..r).rev().collect(),
            };
            cx.emit(Op::Transpose { perm }, vec![x])
        },
        "Concat" => {
            let ins = (0..cx.inputs.len())
                .filter(|&i| cx.has(i))
                .map(|i| cx.arg(i))
                .collect::<R<Vec<_>>>()?;
            // Empty (zero-element) operands are dropped, as ONNX Runtime does.
            let ins: Vec<Arg> = ins
                .into_iter()
                .filter(|a| cx.ty(a).numel() > 0 || cx.ty(a).rank() > 1)
                .collect();
            if ins.is_empty() {
                return bad("no non-empty inputs");
            }
            let r = cx.ty(&ins[0]).rank();
            let axis = norm_axis(
                a.int("axis")
                    .ok_or(OpError::Bad("axis is required".into()))?,
                r,
            )?;
            cx.emit(Op::Concat { axis }, ins)
        },
        "Split" => {
            let x = cx.arg(0)?;
            let t = cx.ty(&x);
            let axis = norm_axis(a.int_or("axis", 0), t.rank())?;
            let n_out = cx.node.output.len();
            let sizes = if opset < 13 {
                a.ints("split")
            } else {
                cx.opt_const(1)?.map(|s| s.to_i64_vec())
            };
            let len = t.shape[axis];
            let sizes = match sizes {
                Some(s) => to_usizes(&s, "split size")?,
                None => {
                    let n = if opset >= 18 {
                        a.int("num_outputs").map_or(n_out, |v| v as usize)
                    } else {
                        n_out
                    };
                    if n == 0 {
                        return bad("no outputs");
                    }
                    let chunk = len.div_ceil(n);
                    (0..n)
                        .map(|i| chunk.min(len.saturating_sub(i * chunk)))
                        .collect()
                }
            };
            cx.emit(Op::Split { axis, sizes }, vec![x])
        },
        "Slice" => slice(cx),
        "Pad" => pad(cx),
        "Resize" | "Upsample" => resize(cx),
        "Softmax" | "LogSoftmax" => {
            let x = cx.arg(0)?;
            let t = cx.ty(&x);
            let log = op_type == "LogSoftmax";
            let mk = |axis| {
                if log {
                    Op::LogSoftmax { axis }
                } else {
                    Op::Softmax { axis }
                }
            };
            if opset >= 13 {
                let axis = norm_axis(a.int_or("axis", -1), t.rank())?;
                return cx.emit(mk(axis), vec![x]);
            }
            // Before opset 13 the input is coerced to 2-D at `axis`.
            let axis = norm_axis(a.int_or("axis", 1), t.rank())?;
            if axis == t.rank() - 1 {
                return cx.emit(mk(axis), vec![x]);
            }
            let outer: usize = t.shape[..axis].iter().product();
            let flat = cx.reshape(x, vec![outer, numel(&t.shape[axis..])], "flatten")?;
            let s = cx.aux(mk(1), vec![flat], "softmax")?;
            cx.emit(
                Op::Reshape {
                    shape: t.shape.clone(),
                },
                vec![s],
            )
        },
        "ReduceMean" | "ReduceSum" | "ReduceMax" | "ReduceMin" | "ReduceProd" | "ReduceL2"
        | "ReduceL1" | "ReduceSumSquare" => {
            let op = match op_type.as_str() {
                "ReduceMean" => ReduceOp::Mean,
                "ReduceSum" => ReduceOp::Sum,
                "ReduceMax" => ReduceOp::Max,
                "ReduceMin" => ReduceOp::Min,
                "ReduceL2" => ReduceOp::L2,
                "ReduceL1" => ReduceOp::L1,
                "ReduceSumSquare" => ReduceOp::SumSquare,
                _ => ReduceOp::Prod,
            };
            let x = cx.arg(0)?;
            let t = cx.ty(&x);
            let axes_input = opset >= 18 || (op == ReduceOp::Sum && opset >= 13);
            let axes = if axes_input {
                cx.opt_const(1)?.map(|t| t.to_i64_vec())
            } else {
                a.ints("axes")
            };
            let mut axes = match axes {
                Some(ax) if !ax.is_empty() => ax
                    .iter()
                    .map(|&v| norm_axis(v, t.rank()))
                    .collect::<R<Vec<_>>>()?,
                _ => {
                    if a.int_or("noop_with_empty_axes", 0) != 0 {
                        return cx.emit(Op::Identity, vec![x]);
                    }
                    (0..t.rank()).collect()
                }
            };
            axes.sort_unstable();
            axes.dedup();
            cx.emit(
                Op::Reduce {
                    op,
                    axes,
                    keep_dims: a.int_or("keepdims", 1) != 0,
                },
                vec![x],
            )
        },
        "ArgMax" => {
            if a.int_or("select_last_index", 0) != 0 {
                return unsupported("select_last_index=1");
            }
            let x = cx.arg(0)?;
            let r = cx.ty(&x).rank();
            let axis = norm_axis(a.int_or("axis", 0), r)?;
            cx.emit(
                Op::ArgMax {
                    axis,
                    keep_dims: a.int_or("keepdims", 1) != 0,
                },
                vec![x],
            )
        },
        "TopK" => {
            let x = cx.arg(0)?;
            let r = cx.ty(&x).rank();
            let axis = norm_axis(a.int_or("axis", -1), r)?;
            let k = if opset < 10 {
                a.int("k").ok_or_else(|| OpError::Bad("attribute k is required".into()))?
            } else {
                match cx.const_in(1)?.to_i64_vec()[..] {
                    [k] => k,
                    _ => return bad("k must be one number"),
                }
            };
            if k < 1 {
                return bad(format!("k {k} must be positive"));
            }
            cx.emit(
                Op::TopK {
                    k: k as usize,
                    axis,
                    largest: a.int_or("largest", 1) != 0,
                    sorted: a.int_or("sorted", 1) != 0,
                },
                vec![x],
            )
        },
        "Dropout" => {
            if cx.node.output.len() > 1 && !cx.node.output[1].is_empty() {
                // The mask is all true in inference.
                let x = cx.arg(0)?;
                let t = cx.ty(&x);
                let mask = Tensor::new(
                    DType::Bool,
                    t.shape.clone(),
                    trellis_ir::TensorData::Bool(vec![true; t.numel()]),
                )
                .map_err(|e| OpError::Bad(e.to_string()))?;
                let y = cx.emit(Op::Identity, vec![x])?;
                return Ok(vec![y[0].clone(), Val::Const(Arc::new(mask))]);
            }
            let x = cx.arg(0)?;
            cx.emit(Op::Identity, vec![x])
        },
        "Constant" => Ok(vec![Val::Const(Arc::new(constant(cx)?))]),
        "Shape" => {
            let t = cx.in_ty(0)?;
            let r = t.rank() as i64;
            let clamp = |v: i64| (if v < 0 { v + r } else { v }).clamp(0, r) as usize;
            let start = clamp(a.int_or("start", 0));
            let end = clamp(a.int_or("end", r));
            let dims: Vec<i64> = t.shape[start..end.max(start)]
                .iter()
                .map(|&d| d as i64)
                .collect();
            Ok(vec![Val::Const(Arc::new(Tensor::from_i64(
                vec![dims.len()],
                dims,
            )))])
        },
        "Size" => {
            let t = cx.in_ty(0)?;
            Ok(vec![Val::Const(Arc::new(Tensor::from_i64(
                vec![],
                vec![t.numel() as i64],
            )))])
        },
        "ConstantOfShape" => {
            let shape = to_usizes(&cx.const_in(0)?.to_i64_vec(), "dimension")?;
            let value = match a.tensor("value") {
                Some(t) => tensor_from_proto(t, None)?,
                None => Tensor::scalar_f32(0.0),
            };
            if value.numel() != 1 {
                return bad("value must hold one element");
            }
            guard_size(&shape)?;
            guard_constant(&TensorType::new(value.dtype, shape.clone()))?;
            let data = value.data.repeated(numel(&shape));
            Ok(vec![Val::Const(Arc::new(Tensor {
                dtype: value.dtype,
                shape,
                data,
            }))])
        },
        "Range" => {
            let (s, l, d) = (cx.const_in(0)?, cx.const_in(1)?, cx.const_in(2)?);
            let (s0, l0, d0) = (s.to_f64_vec()[0], l.to_f64_vec()[0], d.to_f64_vec()[0]);
            if d0 == 0.0 {
                return bad("delta is zero");
            }
            let n = ((l0 - s0) / d0).ceil().max(0.0) as usize;
            guard_size(&[n])?;
            guard_constant(&TensorType::new(s.dtype, vec![n]))?;
            let v: Vec<f64> = (0..n).map(|i| s0 + i as f64 * d0).collect();
            let data = trellis_ir::TensorData::from_f64(s.dtype, &v);
            Ok(vec![Val::Const(Arc::new(
                Tensor::new(s.dtype, vec![n], data).map_err(|e| OpError::Bad(e.to_string()))?,
            ))])
        },
        "Gather" => {
            let x = cx.arg(0)?;
            let t = cx.ty(&x);
            let axis = norm_axis(a.int_or("axis", 0), t.rank())?;
            let idx = cx.const_in(1)?;
            let len = t.shape[axis] as i64;
            let indices = idx
                .to_i64_vec()
                .iter()
                .map(|&i| {
                    let j = if i < 0 { i + len } else { i };
                    if j < 0 || j >= len {
                        bad(format!(
                            "index {i} is out of range for axis {axis} of length {len}"
                        ))
                    } else {
                        Ok(j as usize)
                    }
                })
                .collect::<R<Vec<_>>>()?;
            cx.emit(
                Op::Gather {
                    axis,
                    indices,
                    indices_shape: idx.shape.clone(),
                },
                vec![x],
            )
        },
        "Cast" => {
            let to = a
                .int("to")
                .ok_or(OpError::Bad("attribute 'to' is required".into()))?
                as i32;
            let dt = dtype_of(to)
                .ok_or_else(|| OpError::Feature(format!("cast to {}", dtype_name(to))))?;
            let x = cx.arg(0)?;
            if cx.ty(&x).dtype == dt {
                return cx.emit(Op::Identity, vec![x]);
            }
            cx.emit(Op::Cast { to: dt }, vec![x])
        },
        "Expand" => {
            let x = cx.arg(0)?;
            let shape = to_usizes(&cx.const_in(1)?.to_i64_vec(), "dimension")?;
            guard_size(&shape)?;
            cx.emit(Op::Expand { shape }, vec![x])
        },
        "Tile" => {
            let x = cx.arg(0)?;
            let repeats = to_usizes(&cx.const_in(1)?.to_i64_vec(), "repeat")?;
            cx.emit(Op::Tile { repeats }, vec![x])
        },
    }
}

/// Translates the current node; returns its outputs in ONNX order.
pub(crate) fn translate(cx: &mut NodeCx<'_>) -> R<Vec<Val>> {
    dispatch(cx)
}

fn guard_size(shape: &[usize]) -> R<()> {
    let n = shape.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d));
    match n {
        Some(n) if n <= 1 << 28 => Ok(()),
        _ => bad(format!("shape {shape:?} is absurdly large")),
    }
}

/// Refuses a constant the importer would materialise beyond the memory budget.
fn guard_constant(ty: &TensorType) -> R<()> {
    let Some(budget) = trellis_ir::budget::memory_budget() else {
        return Ok(());
    };
    let bytes = ty.storage_bytes();
    if bytes > budget {
        return Err(OpError::Frontend(FrontendError::Memory {
            what: format!("a constant of shape {:?} needs", ty.shape),
            need: trellis_ir::budget::human_bytes(bytes),
            budget: trellis_ir::budget::human_bytes(budget),
        }));
    }
    Ok(())
}

fn scalar_f32(t: &Tensor, what: &str) -> R<f32> {
    if t.numel() != 1 {
        return bad(format!("{what} must be a scalar, got shape {:?}", t.shape));
    }
    Ok(t.to_f64_vec()[0] as f32)
}

/// Opset < 7 `broadcast=1`: `B` aligns with `A` starting at `axis`.
fn legacy_broadcast(cx: &mut NodeCx<'_>, x: &Arg, y: Arg) -> R<Arg> {
    let (tx, ty) = (cx.ty(x), cx.ty(&y));
    let axis = match cx.attrs().int("axis") {
        Some(ax) => norm_axis(ax, tx.rank())?,
        None => tx.rank() - ty.rank(),
    };
    if axis + ty.rank() > tx.rank() {
        return bad("legacy broadcast does not fit");
    }
    let mut shape = ty.shape.clone();
    shape.extend(std::iter::repeat_n(1, tx.rank() - axis - ty.rank()));
    cx.reshape(y, shape, "broadcast")
}

fn prelu(cx: &mut NodeCx<'_>, ins: Vec<Arg>) -> R<Vec<Val>> {
    let mut ins = ins;
    let (tx, ts) = (cx.ty(&ins[0]), cx.ty(&ins[1]));
    // A per-channel slope given as [C] on an NCHW input means [C,1,1].
    if ts.rank() == 1
        && tx.rank() >= 3
        && ts.shape[0] == tx.shape[1]
        && ts.shape[0] != *tx.shape.last().unwrap()
    {
        let mut s = vec![ts.shape[0]];
        s.extend(std::iter::repeat_n(1, tx.rank() - 2));
        let slope = ins.pop().expect("two inputs");
        let slope = cx.reshape(slope, s, "slope")?;
        ins.push(slope);
    }
    cx.emit(Op::PRelu, ins)
}

fn constant(cx: &NodeCx<'_>) -> R<Tensor> {
    let a = cx.attrs();
    if let Some(t) = a.tensor("value") {
        return Ok(tensor_from_proto(t, None)?);
    }
    if let Some(f) = a.float("value_float") {
        return Ok(Tensor::scalar_f32(f));
    }
    if let Some(v) = a.floats("value_floats") {
        return Ok(Tensor::from_f32(vec![v.len()], v));
    }
    if let Some(i) = a.int("value_int") {
        return Ok(Tensor::from_i64(vec![], vec![i]));
    }
    if let Some(v) = a.ints("value_ints") {
        return Ok(Tensor::from_i64(vec![v.len()], v));
    }
    unsupported("a constant other than value, value_float(s) and value_int(s)")
}

fn reshape_target(input: &[usize], spec: &[i64], allow_zero: bool) -> R<Shape> {
    let mut out = Vec::with_capacity(spec.len());
    let mut infer = None;
    for (i, &d) in spec.iter().enumerate() {
        match d {
            -1 => {
                if infer.replace(i).is_some() {
                    return bad("more than one -1 in the target shape");
                }
                out.push(1);
            }
            0 if !allow_zero => out.push(*input.get(i).ok_or(OpError::Bad(format!(
                "0 at position {i} has no input dim to copy"
            )))?),
            d if d < 0 => return bad(format!("dimension {d} is invalid")),
            d => out.push(d as usize),
        }
    }
    let total = numel(input);
    if let Some(i) = infer {
        let known: usize = out.iter().product();
        if known == 0 || !total.is_multiple_of(known) {
            return bad(format!("cannot reshape {input:?} to {spec:?}"));
        }
        out[i] = total / known;
    }
    if numel(&out) != total {
        return bad(format!("cannot reshape {input:?} to {spec:?}"));
    }
    Ok(out)
}

/// Explicit 2-D padding `[top, left, bottom, right]` from ONNX `pads`/`auto_pad`.
fn spatial_pads(
    a: &Attrs<'_>,
    input: [usize; 2],
    kernel: [usize; 2],
    strides: [usize; 2],
    dil: [usize; 2],
) -> R<[usize; 4]> {
    let auto = a.string("auto_pad").unwrap_or_else(|| "NOTSET".into());
    match auto.as_str() {
        "NOTSET" | "" => {
            let p = a.ints("pads").unwrap_or(vec![0; 4]);
            if p.len() != 4 {
                return bad(format!("pads {p:?} must have 4 entries"));
            }
            let p = to_usizes(&p, "pad")?;
            Ok([p[0], p[1], p[2], p[3]])
        }
        "VALID" => Ok([0; 4]),
        "SAME_UPPER" | "SAME_LOWER" => {
            let mut out = [0usize; 4];
            for i in 0..2 {
                let o = input[i].div_ceil(strides[i]);
                let eff = (kernel[i] - 1) * dil[i] + 1;
                let total = ((o - 1) * strides[i] + eff).saturating_sub(input[i]);
                (out[i], out[i + 2]) = split_padding(total, auto == "SAME_UPPER");
            }
            Ok(out)
        }
        other => bad(format!("auto_pad {other:?} is not valid")),
    }
}

/// Splits a total padding into (begin, end): ONNX's SAME_UPPER puts the odd pixel at the
/// end, SAME_LOWER (and ConvTranspose's `output_shape` rule) at the beginning.
fn split_padding(total: usize, upper: bool) -> (usize, usize) {
    if upper {
        (total / 2, total - total / 2)
    } else {
        (total - total / 2, total / 2)
    }
}

fn pair(a: &Attrs<'_>, name: &str, default: usize) -> R<[usize; 2]> {
    match a.ints(name) {
        None => Ok([default; 2]),
        Some(v) if v.len() == 2 => {
            let v = to_usizes(&v, name)?;
            if v.contains(&0) && name != "output_padding" {
                return bad(format!("{name} {v:?} contains 0"));
            }
            Ok([v[0], v[1]])
        }
        Some(v) => bad(format!("{name} {v:?} must have 2 entries for a 2-D op")),
    }
}

/// Input and weight of a (transposed) convolution, lifted to 2-D when the model's op is
/// 1-D, with the node's attributes widened to match; the flag says whether it was lifted.
fn conv_operands(cx: &mut NodeCx<'_>, what: &str) -> R<(Arg, Arg, bool, pb::NodeProto)> {
    let x = cx.arg(0)?;
    let w = cx.arg(1)?;
    let (tx, tw) = (cx.ty(&x), cx.ty(&w));
    let one_d = tx.rank() == 3;
    if !(tx.rank() == 4 || one_d) || tw.rank() != tx.rank() {
        return unsupported(format!(
            "{what} of input {tx} and weight {tw} (only 1-D and 2-D are)"
        ));
    }
    let node = lifted_node(cx.node, one_d);
    if !one_d {
        return Ok((x, w, false, node));
    }
    let xs = vec![tx.shape[0], tx.shape[1], 1, tx.shape[2]];
    let ws = vec![tw.shape[0], tw.shape[1], 1, tw.shape[2]];
    Ok((
        cx.reshape(x, xs, "lift_x")?,
        cx.reshape(w, ws, "lift_w")?,
        true,
        node,
    ))
}

fn conv(cx: &mut NodeCx<'_>) -> R<Vec<Val>> {
    let (x, w, one_d, node) = conv_operands(cx, "a convolution")?;
    let a = Attrs::new(&node);
    let (tx, tw) = (cx.ty(&x), cx.ty(&w));
    let kernel = if a.has("kernel_shape") {
        pair(&a, "kernel_shape", 1)?
    } else {
        [tw.shape[2], tw.shape[3]]
    };
    let strides = pair(&a, "strides", 1)?;
    let dilations = pair(&a, "dilations", 1)?;
    let pads = spatial_pads(&a, [tx.shape[2], tx.shape[3]], kernel, strides, dilations)?;
    let group = a.int_or("group", 1);
    if group < 1 {
        return bad(format!("group {group} is invalid"));
    }
    let op = Op::Conv(Conv {
        kernel,
        strides,
        pads,
        dilations,
        group: group as usize,
    });
    let mut ins = vec![x, w];
    if cx.has(2) {
        ins.push(cx.arg(2)?);
    }
    finish_lifted(cx, op, ins, one_d)
}

/// A copy of `node` whose 1-D spatial attributes are widened to 2-D with a unit H axis
/// first: `[k]` → `[1, k]` (`[0, k]` for `output_padding`), pads `[b, e]` → `[0, b, 0, e]`.
fn lifted_node(node: &pb::NodeProto, one_d: bool) -> pb::NodeProto {
    let mut n = node.clone();
    if !one_d {
        return n;
    }
    for at in &mut n.attribute {
        let v = &at.ints;
        let widened = match (at.name.as_str(), v.len()) {
            ("pads", 2) => vec![0, v[0], 0, v[1]],
            ("kernel_shape" | "strides" | "dilations" | "output_shape", 1) => vec![1, v[0]],
            ("output_padding", 1) => vec![0, v[0]],
            _ => continue,
        };
        at.ints = widened;
    }
    n
}

fn finish_lifted(cx: &mut NodeCx<'_>, op: Op, ins: Vec<Arg>, one_d: bool) -> R<Vec<Val>> {
    if !one_d {
        return cx.emit(op, ins);
    }
    let y = cx.aux(op, ins, "2d")?;
    let t = cx.ty(&y);
    cx.emit(
        Op::Reshape {
            shape: vec![t.shape[0], t.shape[1], t.shape[3]],
        },
        vec![y],
    )
}

fn conv_transpose(cx: &mut NodeCx<'_>) -> R<Vec<Val>> {
    let (x, w, one_d, node) = conv_operands(cx, "a transposed convolution")?;
    let a = Attrs::new(&node);
    let (tx, tw) = (cx.ty(&x), cx.ty(&w));
    let kernel = [tw.shape[2], tw.shape[3]];
    let strides = pair(&a, "strides", 1)?;
    let dilations = pair(&a, "dilations", 1)?;
    let output_padding = pair(&a, "output_padding", 0)?;
    let group = a.int_or("group", 1).max(1) as usize;
    let auto = a.string("auto_pad").unwrap_or_else(|| "NOTSET".into());
    // The full (uncropped) output length per axis; the pads crop it to the target.
    let full: Vec<usize> = (0..2)
        .map(|i| {
            strides[i] * (tx.shape[2 + i] - 1)
                + output_padding[i]
                + (kernel[i] - 1) * dilations[i]
                + 1
        })
        .collect();
    let target: Option<Vec<i64>> = match a.ints("output_shape") {
        Some(os) => Some(os[os.len().saturating_sub(2)..].to_vec()),
        None if auto == "SAME_UPPER" || auto == "SAME_LOWER" => Some(
            (0..2)
                .map(|i| (tx.shape[2 + i] * strides[i]) as i64)
                .collect(),
        ),
        None => None,
    };
    let pads = match target {
        Some(t) => {
            let mut p = [0usize; 4];
            for i in 0..2 {
                let total = full[i] as i64 - t[i];
                if total < 0 {
                    return unsupported(format!(
                        "an output_shape {t:?} larger than the full output {full:?} (negative implicit padding)"
                    ));
                }
                (p[i], p[i + 2]) = split_padding(total as usize, auto == "SAME_UPPER");
            }
            p
        }
        None => spatial_pads(&a, [tx.shape[2], tx.shape[3]], kernel, strides, dilations)?,
    };
    let op = Op::ConvTranspose(ConvTranspose {
        kernel,
        strides,
        pads,
        dilations,
        output_padding,
        group,
    });
    let mut ins = vec![x, w];
    if cx.has(2) {
        ins.push(cx.arg(2)?);
    }
    finish_lifted(cx, op, ins, one_d)
}

fn pool(cx: &mut NodeCx<'_>) -> R<Vec<Val>> {
    if cx.node.output.len() > 1 && !cx.node.output[1].is_empty() {
        return unsupported("the Indices output of MaxPool");
    }
    let x = cx.arg(0)?;
    let tx = cx.ty(&x);
    let one_d = tx.rank() == 3;
    if !(tx.rank() == 4 || one_d) {
        return unsupported(format!("pooling over input {tx} (only 1-D and 2-D are)"));
    }
    let node = lifted_node(cx.node, one_d);
    let a = Attrs::new(&node);
    if a.int_or("storage_order", 0) != 0 {
        return unsupported("storage_order=1");
    }
    let x = if one_d {
        cx.reshape(x, vec![tx.shape[0], tx.shape[1], 1, tx.shape[2]], "lift_x")?
    } else {
        x
    };
    let tx = cx.ty(&x);
    let kernel = pair(&a, "kernel_shape", 0)?;
    if !a.has("kernel_shape") {
        return bad("kernel_shape is required");
    }
    let strides = pair(&a, "strides", 1)?;
    let dilations = pair(&a, "dilations", 1)?;
    let pads = spatial_pads(&a, [tx.shape[2], tx.shape[3]], kernel, strides, dilations)?;
    let p = Pool {
        kernel,
        strides,
        pads,
        dilations,
        ceil_mode: a.int_or("ceil_mode", 0) != 0,
    };
    let op = if cx.node.op_type == "MaxPool" {
        Op::MaxPool(p)
    } else {
        Op::AveragePool {
            pool: p,
            count_include_pad: a.int_or("count_include_pad", 0) != 0,
        }
    };
    finish_lifted(cx, op, vec![x], one_d)
}

fn slice(cx: &mut NodeCx<'_>) -> R<Vec<Val>> {
    let x = cx.arg(0)?;
    let t = cx.ty(&x);
    let a = cx.attrs();
    let (starts, ends, axes, steps) = if cx.imp.opset < 10 {
        (
            a.ints("starts")
                .ok_or(OpError::Bad("starts are required".into()))?,
            a.ints("ends")
                .ok_or(OpError::Bad("ends are required".into()))?,
            a.ints("axes"),
            None,
        )
    } else {
        (
            cx.const_in(1)?.to_i64_vec(),
            cx.const_in(2)?.to_i64_vec(),
            cx.opt_const(3)?.map(|t| t.to_i64_vec()),
            cx.opt_const(4)?.map(|t| t.to_i64_vec()),
        )
    };
    let n = starts.len();
    if ends.len() != n {
        return bad("starts and ends differ in length");
    }
    let axes = axes.unwrap_or_else(|| (0..n as i64).collect());
    let steps = steps.unwrap_or_else(|| vec![1; n]);
    if axes.len() != n || steps.len() != n {
        return bad("axes and steps must match starts in length");
    }
    let mut out = Vec::new();
    for k in 0..n {
        let axis = norm_axis(axes[k], t.rank())?;
        let dim = t.shape[axis] as i64;
        let step = steps[k];
        if step == 0 {
            return bad("step 0 is invalid");
        }
        let fix = |v: i64| if v < 0 { v.saturating_add(dim) } else { v };
        let (s, e) = (fix(starts[k]), fix(ends[k]));
        let (s, e) = if step > 0 {
            (s.clamp(0, dim), e.clamp(0, dim))
        } else {
            (s.clamp(0, dim - 1), e.clamp(-1, dim - 1))
        };
        out.push(SliceAxis {
            axis,
            start: s,
            end: e,
            step,
        });
    }
    cx.emit(Op::Slice { axes: out }, vec![x])
}

fn pad(cx: &mut NodeCx<'_>) -> R<Vec<Val>> {
    let x = cx.arg(0)?;
    let t = cx.ty(&x);
    let a = cx.attrs();
    let r = t.rank();
    let mode = match a.string("mode").as_deref().unwrap_or("constant") {
        "constant" => PadMode::Constant,
        "reflect" => PadMode::Reflect,
        "edge" => PadMode::Edge,
        m => return unsupported(format!("pad mode {m:?}")),
    };
    let (pads, value) = if cx.imp.opset < 11 {
        (
            a.ints("pads")
                .or(a.ints("paddings"))
                .ok_or(OpError::Bad("pads are required".into()))?,
            a.float_or("value", 0.0),
        )
    } else {
        let p = cx.const_in(1)?.to_i64_vec();
        let v = match cx.opt_const(2)? {
            Some(t) if t.numel() > 0 => t.to_f64_vec()[0] as f32,
            _ => 0.0,
        };
        let p = match cx.opt_const(3)? {
            Some(axes) => {
                let axes = axes
                    .to_i64_vec()
                    .iter()
                    .map(|&ax| norm_axis(ax, r))
                    .collect::<R<Vec<_>>>()?;
                if p.len() != 2 * axes.len() {
                    return bad("pads must have two entries per axis");
                }
                let mut full = vec![0; 2 * r];
                for (k, &ax) in axes.iter().enumerate() {
                    full[ax] = p[k];
                    full[ax + r] = p[k + axes.len()];
                }
                full
            }
            None => p,
        };
        (p, v)
    };
    if pads.len() != 2 * r {
        return bad(format!("pads {pads:?} must have {} entries", 2 * r));
    }
    cx.emit(Op::Pad { pads, mode, value }, vec![x])
}

fn resize(cx: &mut NodeCx<'_>) -> R<Vec<Val>> {
    let x = cx.arg(0)?;
    let t = cx.ty(&x);
    let a = cx.attrs();
    let opset = cx.imp.opset;
    let upsample = cx.node.op_type == "Upsample";
    let mode = match a.string("mode").as_deref().unwrap_or("nearest") {
        "nearest" => ResizeMode::Nearest,
        "linear" | "bilinear" => ResizeMode::Linear,
        m => return unsupported(format!("mode {m:?} (nearest and linear are supported)")),
    };
    if a.int_or("antialias", 0) != 0 {
        return unsupported("antialias=1");
    }
    if a.has("axes")
        || a.string("keep_aspect_ratio_policy")
            .is_some_and(|p| p != "stretch")
    {
        return unsupported("the axes and keep_aspect_ratio_policy attributes");
    }
    let legacy = upsample || opset < 11;
    let coord = if legacy {
        CoordTransform::Asymmetric
    } else {
        match a
            .string("coordinate_transformation_mode")
            .as_deref()
            .unwrap_or("half_pixel")
        {
            "half_pixel" => CoordTransform::HalfPixel,
            "pytorch_half_pixel" => CoordTransform::PytorchHalfPixel,
            "align_corners" => CoordTransform::AlignCorners,
            "asymmetric" => CoordTransform::Asymmetric,
            "tf_half_pixel_for_nn" => CoordTransform::TfHalfPixelForNn,
            "half_pixel_symmetric" => CoordTransform::HalfPixelSymmetric,
            m => return unsupported(format!("coordinate_transformation_mode {m:?}")),
        }
    };
    let nearest = if legacy {
        NearestMode::Floor
    } else {
        match a
            .string("nearest_mode")
            .as_deref()
            .unwrap_or("round_prefer_floor")
        {
            "round_prefer_floor" => NearestMode::RoundPreferFloor,
            "round_prefer_ceil" => NearestMode::RoundPreferCeil,
            "floor" => NearestMode::Floor,
            "ceil" => NearestMode::Ceil,
            m => return bad(format!("nearest_mode {m:?} is not valid")),
        }
    };
    let (scales, sizes) = if upsample && opset < 9 {
        (a.floats("scales"), None)
    } else if upsample || opset == 10 {
        (
            Some(
                cx.const_in(1)?
                    .to_f64_vec()
                    .iter()
                    .map(|&v| v as f32)
                    .collect(),
            ),
            None,
        )
    } else {
        let s = cx
            .opt_const(2)?
            .filter(|t| t.numel() > 0)
            .map(|t| t.to_f64_vec().iter().map(|&v| v as f32).collect::<Vec<_>>());
        let z = cx
            .opt_const(3)?
            .filter(|t| t.numel() > 0)
            .map(|t| t.to_i64_vec());
        (s, z)
    };
    let r = t.rank();
    let (out_shape, scales) = match (sizes, scales) {
        (Some(z), _) => {
            if z.len() != r {
                return bad(format!("sizes {z:?} must have {r} entries"));
            }
            let out = to_usizes(&z, "size")?;
            let sc = (0..r).map(|i| out[i] as f32 / t.shape[i] as f32).collect();
            (out, sc)
        }
        (None, Some(s)) => {
            if s.len() != r || s.iter().any(|&v| !(v.is_finite() && v > 0.0)) {
                return bad(format!("scales {s:?} must be {r} positive numbers"));
            }
            let out: Vec<usize> = (0..r)
                .map(|i| (t.shape[i] as f64 * s[i] as f64).floor() as usize)
                .collect();
            (out, s)
        }
        (None, None) => return bad("either scales or sizes must be given"),
    };
    guard_size(&out_shape)?;
    if out_shape.contains(&0) {
        return bad(format!("the output shape {out_shape:?} is empty"));
    }
    cx.emit(
        Op::Resize(Resize {
            mode,
            coord,
            nearest,
            scales,
            out_shape,
        }),
        vec![x],
    )
}
