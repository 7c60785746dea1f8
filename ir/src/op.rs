//! The closed set of operations a Trellis graph may contain, with typed attributes and
//! shape inference.
//!
//! Layout conventions are ONNX's: activations are NCHW, convolution weights OIHW
//! (`[M, C/group, kh, kw]`), transposed-convolution weights `[C, M/group, kh, kw]`.
//! Attributes that ONNX passes as constant inputs (Clip bounds, Reshape targets, Resize
//! sizes, Slice bounds, Pad amounts) are resolved by the frontend into attributes here,
//! so every op's output type follows from its input types and attributes alone.

use crate::qonnx::{Im2Col, IntQuant, MultiThreshold, Trunc, TruncVersion};
use crate::types::{DType, Shape, TensorType, broadcast_shapes, numel};
use serde::{Deserialize, Serialize};
use std::fmt;

/// 2-D convolution (`Conv`): inputs `x`, `w`, optional `b`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Conv {
    /// Kernel height and width.
    pub kernel: [usize; 2],
    /// Strides along H and W.
    pub strides: [usize; 2],
    /// Explicit padding: top, left, bottom, right.
    pub pads: [usize; 4],
    /// Dilations along H and W.
    pub dilations: [usize; 2],
    /// Number of groups (`C` for depthwise).
    pub group: usize,
}

/// 2-D transposed convolution: inputs `x`, `w` (`[C, M/group, kh, kw]`), optional `b`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ConvTranspose {
    /// Kernel height and width.
    pub kernel: [usize; 2],
    /// Strides along H and W.
    pub strides: [usize; 2],
    /// Padding removed from the full output: top, left, bottom, right.
    pub pads: [usize; 4],
    /// Dilations along H and W.
    pub dilations: [usize; 2],
    /// Extra rows/columns added at the bottom/right of the output.
    pub output_padding: [usize; 2],
    /// Number of groups.
    pub group: usize,
}

/// Window parameters of 2-D max and average pooling.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pool {
    /// Window height and width.
    pub kernel: [usize; 2],
    /// Strides along H and W.
    pub strides: [usize; 2],
    /// Explicit padding: top, left, bottom, right.
    pub pads: [usize; 4],
    /// Dilations along H and W.
    pub dilations: [usize; 2],
    /// Output size rounds up (a last partial window is kept if it starts inside the input
    /// or its left padding).
    pub ceil_mode: bool,
}

/// `Gemm`: `alpha * op(A) @ op(B) + beta * C`; inputs `a`, `b`, optional `c`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Gemm {
    /// Multiplier of the product.
    pub alpha: f32,
    /// Multiplier of `C`.
    pub beta: f32,
    /// `A` is transposed.
    pub trans_a: bool,
    /// `B` is transposed.
    pub trans_b: bool,
}

/// One sliced axis, normalised: `start` and `end` are clamped to the axis, `end` may be -1
/// for negative steps, meaning "through index 0".
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SliceAxis {
    /// Axis index.
    pub axis: usize,
    /// First index taken.
    pub start: i64,
    /// Exclusive bound.
    pub end: i64,
    /// Step, never zero.
    pub step: i64,
}

impl SliceAxis {
    /// Number of indices the slice takes.
    pub fn len(&self) -> usize {
        let n = if self.step > 0 {
            (self.end - self.start + self.step - 1) / self.step
        } else {
            (self.start - self.end + (-self.step) - 1) / (-self.step)
        };
        n.max(0) as usize
    }

    /// True when the slice takes nothing.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// How `Pad` fills the border.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum PadMode {
    /// A constant value.
    Constant,
    /// Mirror without repeating the edge.
    Reflect,
    /// Repeat the edge element.
    Edge,
}

/// Interpolation of `Resize`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum ResizeMode {
    /// Nearest neighbour.
    Nearest,
    /// (Bi)linear.
    Linear,
}

/// ONNX `coordinate_transformation_mode`: output coordinate → input coordinate.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum CoordTransform {
    /// `(x + 0.5) / scale - 0.5`.
    HalfPixel,
    /// Like half-pixel, but 0 when the output length is 1.
    PytorchHalfPixel,
    /// `x * (in - 1) / (out - 1)`.
    AlignCorners,
    /// `x / scale`.
    Asymmetric,
    /// `(x + 0.5) / scale` (TF half_pixel_centers for nearest neighbour).
    TfHalfPixelForNn,
    /// `(x + 0.5) / scale - 0.5` computed with lengths; ONNX opset 18 `half_pixel_symmetric`.
    HalfPixelSymmetric,
}

/// ONNX `nearest_mode`: how a fractional input coordinate becomes an index.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum NearestMode {
    /// Round half down (`ceil(x - 0.5)`).
    RoundPreferFloor,
    /// Round half up (`floor(x + 0.5)`).
    RoundPreferCeil,
    /// `floor(x)`.
    Floor,
    /// `ceil(x)`.
    Ceil,
}

/// `Resize` / `Upsample` with a static output shape.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Resize {
    /// Interpolation.
    pub mode: ResizeMode,
    /// Coordinate transformation.
    pub coord: CoordTransform,
    /// Rounding of nearest-neighbour coordinates.
    pub nearest: NearestMode,
    /// Per-axis scale used by the coordinate transform (`out / in` unless the model gave scales).
    pub scales: Vec<f32>,
    /// Output shape.
    pub out_shape: Shape,
}

/// Element-wise functions of one input.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum UnaryOp {
    /// `max(x, 0)`.
    Relu,
    /// `1 / (1 + e^-x)`.
    Sigmoid,
    /// Hyperbolic tangent.
    Tanh,
    /// `x * relu6(x + 3) / 6`.
    HardSwish,
    /// `e^x`.
    Exp,
    /// Natural logarithm.
    Log,
    /// Square root.
    Sqrt,
    /// `-x`.
    Neg,
    /// `|x|`.
    Abs,
    /// `1 / x`.
    Reciprocal,
    /// Round toward −∞.
    Floor,
    /// Round toward +∞.
    Ceil,
    /// Round half to even.
    Round,
    /// −1, 0 or 1.
    Sign,
    /// `ln(1 + e^x)`.
    Softplus,
    /// `x / (1 + |x|)`.
    Softsign,
    /// Sine.
    Sin,
    /// Cosine.
    Cos,
    /// Gauss error function.
    Erf,
    /// Logical not (bool tensors).
    Not,
}

/// Element-wise functions of two inputs, with NumPy broadcasting.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum BinaryOp {
    /// `a + b`.
    Add,
    /// `a - b`.
    Sub,
    /// `a * b`.
    Mul,
    /// `a / b`.
    Div,
    /// `max(a, b)`.
    Max,
    /// `min(a, b)`.
    Min,
    /// `a ^ b`.
    Pow,
    /// `a == b` (bool output).
    Equal,
    /// `a < b` (bool output).
    Less,
    /// `a > b` (bool output).
    Greater,
}

impl BinaryOp {
    /// True for comparisons, whose output is bool.
    pub fn is_comparison(self) -> bool {
        matches!(self, BinaryOp::Equal | BinaryOp::Less | BinaryOp::Greater)
    }
}

/// Reductions over a set of axes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum ReduceOp {
    /// Arithmetic mean.
    Mean,
    /// Sum.
    Sum,
    /// Maximum.
    Max,
    /// Minimum.
    Min,
    /// Product.
    Prod,
    /// `sqrt(Σ x²)`.
    L2,
    /// `Σ |x|`.
    L1,
    /// `Σ x²`.
    SumSquare,
}

/// An IR operation. The set is closed: backends match on it exhaustively.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Op {
    /// 2-D convolution.
    Conv(Conv),
    /// 2-D transposed convolution.
    ConvTranspose(ConvTranspose),
    /// Inference batch normalisation: inputs `x`, `scale`, `bias`, `mean`, `var`.
    BatchNorm {
        /// Added to the variance.
        epsilon: f32,
    },
    /// Element-wise function of one input.
    Unary(UnaryOp),
    /// `min(max(x, min), max)`.
    Clip {
        /// Lower bound.
        min: f32,
        /// Upper bound.
        max: f32,
    },
    /// `x if x >= 0 else alpha * x`.
    LeakyRelu {
        /// Slope for negative inputs.
        alpha: f32,
    },
    /// `clip(alpha * x + beta, 0, 1)`.
    HardSigmoid {
        /// Slope.
        alpha: f32,
        /// Offset.
        beta: f32,
    },
    /// `x if x >= 0 else alpha * (e^x - 1)`.
    Elu {
        /// Scale of the negative part.
        alpha: f32,
    },
    /// `gamma * (x if x > 0 else alpha * (e^x - 1))`.
    Selu {
        /// Scale of the negative part.
        alpha: f32,
        /// Overall scale.
        gamma: f32,
    },
    /// `x if x >= 0 else slope * x`; inputs `x`, `slope` (unidirectionally broadcast).
    PRelu,
    /// Element-wise function of two broadcast inputs.
    Binary(BinaryOp),
    /// `where(cond, a, b)`; inputs `cond`, `a`, `b`, broadcast.
    Where,
    /// 2-D max pooling.
    MaxPool(Pool),
    /// 2-D average pooling.
    AveragePool {
        /// Window.
        pool: Pool,
        /// Padding counts toward the divisor.
        count_include_pad: bool,
    },
    /// Mean over H and W, keeping them as 1.
    GlobalAveragePool,
    /// Maximum over H and W, keeping them as 1.
    GlobalMaxPool,
    /// General matrix multiplication.
    Gemm(Gemm),
    /// NumPy matmul with batch broadcasting.
    MatMul,
    /// New shape, same elements.
    Reshape {
        /// Output shape.
        shape: Shape,
    },
    /// Axis permutation.
    Transpose {
        /// `out.shape[i] = in.shape[perm[i]]`.
        perm: Vec<usize>,
    },
    /// Joins inputs along an axis.
    Concat {
        /// Axis.
        axis: usize,
    },
    /// Splits along an axis into several outputs.
    Split {
        /// Axis.
        axis: usize,
        /// Length of each output along `axis`.
        sizes: Vec<usize>,
    },
    /// Strided slice.
    Slice {
        /// Sliced axes, normalised; axes not listed are taken whole.
        axes: Vec<SliceAxis>,
    },
    /// Border padding; `pads` has the begin amounts for every axis, then the end amounts.
    /// Negative amounts crop.
    Pad {
        /// Begin amounts, then end amounts.
        pads: Vec<i64>,
        /// Fill mode.
        mode: PadMode,
        /// Fill value for [`PadMode::Constant`].
        value: f32,
    },
    /// Resampling to a static shape.
    Resize(Resize),
    /// Softmax along one axis.
    Softmax {
        /// Axis.
        axis: usize,
    },
    /// Log-softmax along one axis.
    LogSoftmax {
        /// Axis.
        axis: usize,
    },
    /// Reduction over axes.
    Reduce {
        /// Which reduction.
        op: ReduceOp,
        /// Reduced axes, sorted.
        axes: Vec<usize>,
        /// Reduced axes stay as length 1.
        keep_dims: bool,
    },
    /// Index of the maximum along an axis (i64 output; first maximum wins).
    ArgMax {
        /// Axis.
        axis: usize,
        /// The axis stays as length 1.
        keep_dims: bool,
    },
    /// Takes entries along an axis by constant indices.
    Gather {
        /// Axis.
        axis: usize,
        /// Indices, already made non-negative.
        indices: Vec<usize>,
        /// Shape of the index tensor (replaces `axis` in the output shape).
        indices_shape: Shape,
    },
    /// Broadcast to a larger shape.
    Expand {
        /// Output shape.
        shape: Shape,
    },
    /// Repeats the input `repeats[i]` times along axis `i`.
    Tile {
        /// Repetitions per axis.
        repeats: Vec<usize>,
    },
    /// Element type conversion.
    Cast {
        /// Target type.
        to: DType,
    },
    /// Output equals input.
    Identity,
    /// QONNX integer quantiser: inputs `x`, `scale`, `zeropt`, `bitwidth`.
    Quant(IntQuant),
    /// QONNX bipolar quantiser: inputs `x`, `scale`; `+scale` where `x ≥ 0`, else `−scale`.
    BipolarQuant,
    /// QONNX truncation: inputs `x`, `scale`, `zeropt`, `in_bitwidth`, then
    /// `out_bitwidth` (v1) or `out_scale`, `out_bitwidth` (v2).
    Trunc(Trunc),
    /// FINN multi-threshold activation: inputs `x`, `thresholds`.
    MultiThreshold(MultiThreshold),
    /// qonnx's sliding-window unfolding of an NHWC input (convolution lowering).
    Im2Col(Im2Col),
    /// 2-D max pooling of an NHWC input (qonnx's `MaxPoolNHWC`).
    MaxPoolNhwc(Pool),
    /// Binary × binary product counting agreements: inputs in {0, 1} stand for ±1, the
    /// output is the number of +1s of the XNOR (qonnx's `XnorPopcountMatMul`), `(a'·b' + K)/2`
    /// for `a' = 2a − 1`, `b' = 2b − 1`.
    XnorPopcountMatMul,
    /// FINN's `GlobalAccPool`: each channel's sum over the spatial axes of an NHWC input,
    /// `[N, H, W, C] → [N, 1, 1, C]` (a global average pool of integers before its
    /// `1/(H·W)`, which streamlining moves downstream).
    GlobalAccPool,
    /// The `k` largest (or smallest) entries along an axis: values, then i64 indices.
    TopK {
        /// How many.
        k: usize,
        /// Axis.
        axis: usize,
        /// Largest (true) or smallest.
        largest: bool,
        /// Outputs sorted (always true in Trellis' kernel; kept for export).
        sorted: bool,
    },
}

/// The kind of an op: its name without attributes. Used in op tables and counts.
pub type OpKind = &'static str;

impl Op {
    /// Short stable name of the op kind (`Conv`, `Add`, `Relu`, …).
    pub fn kind(&self) -> OpKind {
        match self {
            Op::Conv(_) => "Conv",
            Op::ConvTranspose(_) => "ConvTranspose",
            Op::BatchNorm { .. } => "BatchNorm",
            Op::Unary(u) => match u {
                UnaryOp::Relu => "Relu",
                UnaryOp::Sigmoid => "Sigmoid",
                UnaryOp::Tanh => "Tanh",
                UnaryOp::HardSwish => "HardSwish",
                UnaryOp::Exp => "Exp",
                UnaryOp::Log => "Log",
                UnaryOp::Sqrt => "Sqrt",
                UnaryOp::Neg => "Neg",
                UnaryOp::Abs => "Abs",
                UnaryOp::Reciprocal => "Reciprocal",
                UnaryOp::Floor => "Floor",
                UnaryOp::Ceil => "Ceil",
                UnaryOp::Round => "Round",
                UnaryOp::Sign => "Sign",
                UnaryOp::Softplus => "Softplus",
                UnaryOp::Softsign => "Softsign",
                UnaryOp::Sin => "Sin",
                UnaryOp::Cos => "Cos",
                UnaryOp::Erf => "Erf",
                UnaryOp::Not => "Not",
            },
            Op::Clip { .. } => "Clip",
            Op::LeakyRelu { .. } => "LeakyRelu",
            Op::HardSigmoid { .. } => "HardSigmoid",
            Op::Elu { .. } => "Elu",
            Op::Selu { .. } => "Selu",
            Op::PRelu => "PRelu",
            Op::Binary(b) => match b {
                BinaryOp::Add => "Add",
                BinaryOp::Sub => "Sub",
                BinaryOp::Mul => "Mul",
                BinaryOp::Div => "Div",
                BinaryOp::Max => "Max",
                BinaryOp::Min => "Min",
                BinaryOp::Pow => "Pow",
                BinaryOp::Equal => "Equal",
                BinaryOp::Less => "Less",
                BinaryOp::Greater => "Greater",
            },
            Op::Where => "Where",
            Op::MaxPool(_) => "MaxPool",
            Op::AveragePool { .. } => "AveragePool",
            Op::GlobalAveragePool => "GlobalAveragePool",
            Op::GlobalMaxPool => "GlobalMaxPool",
            Op::Gemm(_) => "Gemm",
            Op::MatMul => "MatMul",
            Op::Reshape { .. } => "Reshape",
            Op::Transpose { .. } => "Transpose",
            Op::Concat { .. } => "Concat",
            Op::Split { .. } => "Split",
            Op::Slice { .. } => "Slice",
            Op::Pad { .. } => "Pad",
            Op::Resize(_) => "Resize",
            Op::Softmax { .. } => "Softmax",
            Op::LogSoftmax { .. } => "LogSoftmax",
            Op::Reduce { op, .. } => match op {
                ReduceOp::Mean => "ReduceMean",
                ReduceOp::Sum => "ReduceSum",
                ReduceOp::Max => "ReduceMax",
                ReduceOp::Min => "ReduceMin",
                ReduceOp::Prod => "ReduceProd",
                ReduceOp::L2 => "ReduceL2",
                ReduceOp::L1 => "ReduceL1",
                ReduceOp::SumSquare => "ReduceSumSquare",
            },
            Op::ArgMax { .. } => "ArgMax",
            Op::Gather { .. } => "Gather",
            Op::Expand { .. } => "Expand",
            Op::Tile { .. } => "Tile",
            Op::Cast { .. } => "Cast",
            Op::Identity => "Identity",
            Op::Quant(_) => "Quant",
            Op::BipolarQuant => "BipolarQuant",
            Op::Trunc(_) => "Trunc",
            Op::MultiThreshold(_) => "MultiThreshold",
            Op::Im2Col(_) => "Im2Col",
            Op::MaxPoolNhwc(_) => "MaxPoolNHWC",
            Op::XnorPopcountMatMul => "XnorPopcountMatMul",
            Op::GlobalAccPool => "GlobalAccPool",
            Op::TopK { .. } => "TopK",
        }
    }

    /// Allowed number of inputs (inclusive range).
    pub fn arity(&self) -> (usize, usize) {
        match self {
            Op::Conv(_) | Op::ConvTranspose(_) | Op::Gemm(_) => (2, 3),
            Op::BatchNorm { .. } => (5, 5),
            Op::PRelu
            | Op::Binary(_)
            | Op::MatMul
            | Op::BipolarQuant
            | Op::MultiThreshold(_)
            | Op::XnorPopcountMatMul => (2, 2),
            Op::Quant(_) => (4, 4),
            Op::Trunc(t) => match t.version {
                TruncVersion::V1 => (5, 5),
                TruncVersion::V2 { .. } => (6, 6),
            },
            Op::Where => (3, 3),
            Op::Concat { .. } => (1, usize::MAX),
            _ => (1, 1),
        }
    }

    /// Number of outputs the op produces.
    pub fn num_outputs(&self) -> usize {
        match self {
            Op::Split { sizes, .. } => sizes.len(),
            Op::TopK { .. } => 2,
            _ => 1,
        }
    }

    /// True for ops that are a pure function of each element (same shape in and out).
    pub fn is_elementwise_unary(&self) -> bool {
        matches!(
            self,
            Op::Unary(_)
                | Op::Clip { .. }
                | Op::LeakyRelu { .. }
                | Op::HardSigmoid { .. }
                | Op::Elu { .. }
                | Op::Selu { .. }
        )
    }

    /// Output types from input types. The error says what is inconsistent.
    pub fn infer(&self, inputs: &[&TensorType]) -> Result<Vec<TensorType>, crate::IrError> {
        self.infer_types(inputs).map_err(crate::IrError::Infer)
    }

    fn infer_types(&self, inputs: &[&TensorType]) -> Result<Vec<TensorType>, String> {
        let (lo, hi) = self.arity();
        if inputs.len() < lo || inputs.len() > hi {
            return Err(if lo == hi {
                format!("expects {lo} inputs, got {}", inputs.len())
            } else {
                format!("expects {lo} to {hi} inputs, got {}", inputs.len())
            });
        }
        let x = inputs[0];
        let same = |t: &TensorType| Ok(vec![t.clone()]);
        let float_in = || -> Result<(), String> {
            if x.dtype.is_float() {
                Ok(())
            } else {
                Err(format!("expects a float input, got {}", x.dtype))
            }
        };
        match self {
            Op::Conv(c) => {
                float_in()?;
                let w = inputs[1];
                if x.rank() != 4 || w.rank() != 4 {
                    return Err(format!("expects 4-D input and weight, got {x} and {w}"));
                }
                let g = c.group;
                if g == 0 || !x.shape[1].is_multiple_of(g) || !w.shape[0].is_multiple_of(g) {
                    return Err(format!("group {g} does not divide channels of {x} / {w}"));
                }
                if w.shape[1] * g != x.shape[1] {
                    return Err(format!(
                        "weight {w} expects {} input channels, input {x} has {}",
                        w.shape[1] * g,
                        x.shape[1]
                    ));
                }
                if [w.shape[2], w.shape[3]] != c.kernel {
                    return Err(format!("kernel {:?} does not match weight {w}", c.kernel));
                }
                if let Some(b) = inputs.get(2)
                    && b.shape != [w.shape[0]]
                {
                    return Err(format!(
                        "bias {b} does not match {} output channels",
                        w.shape[0]
                    ));
                }
                let [oh, ow] =
                    window_out(&x.shape, c.kernel, c.strides, c.pads, c.dilations, false)?;
                Ok(vec![TensorType::new(
                    x.dtype,
                    vec![x.shape[0], w.shape[0], oh, ow],
                )])
            }
            Op::ConvTranspose(c) => {
                float_in()?;
                let w = inputs[1];
                if x.rank() != 4 || w.rank() != 4 {
                    return Err(format!("expects 4-D input and weight, got {x} and {w}"));
                }
                let g = c.group;
                if g == 0 || w.shape[0] != x.shape[1] || !x.shape[1].is_multiple_of(g) {
                    return Err(format!("weight {w} does not fit input {x} with group {g}"));
                }
                let m = w.shape[1] * g;
                if let Some(b) = inputs.get(2)
                    && b.shape != [m]
                {
                    return Err(format!("bias {b} does not match {m} output channels"));
                }
                let mut out = [0usize; 2];
                for i in 0..2 {
                    let full = c.strides[i]
                        .checked_mul(x.shape[2 + i].max(1) - 1)
                        .and_then(|v| v.checked_add(c.output_padding[i]))
                        .and_then(|v| {
                            v.checked_add(
                                c.kernel[i].saturating_sub(1).checked_mul(c.dilations[i])?,
                            )
                        })
                        .and_then(|v| v.checked_add(1))
                        .ok_or("strides, kernel or dilations are absurdly large")?;
                    let cut = c.pads[i].saturating_add(c.pads[i + 2]);
                    if full <= cut {
                        return Err("padding removes the whole output".into());
                    }
                    out[i] = full - cut;
                }
                Ok(vec![TensorType::new(
                    x.dtype,
                    vec![x.shape[0], m, out[0], out[1]],
                )])
            }
            Op::BatchNorm { .. } => {
                float_in()?;
                if x.rank() < 2 {
                    return Err(format!("expects rank ≥ 2, got {x}"));
                }
                for p in &inputs[1..] {
                    if p.shape != [x.shape[1]] {
                        return Err(format!(
                            "parameter {p} does not match {} channels",
                            x.shape[1]
                        ));
                    }
                }
                same(x)
            }
            Op::Unary(UnaryOp::Not) => {
                if x.dtype != DType::Bool {
                    return Err(format!("expects bool, got {}", x.dtype));
                }
                same(x)
            }
            Op::Unary(UnaryOp::Abs | UnaryOp::Neg | UnaryOp::Sign | UnaryOp::Relu) => same(x),
            Op::Unary(_)
            | Op::LeakyRelu { .. }
            | Op::HardSigmoid { .. }
            | Op::Elu { .. }
            | Op::Selu { .. } => {
                float_in()?;
                same(x)
            }
            Op::Clip { min, max } => {
                if min > max {
                    return Err(format!("min {min} is greater than max {max}"));
                }
                same(x)
            }
            Op::PRelu => {
                float_in()?;
                match broadcast_shapes(&x.shape, &inputs[1].shape) {
                    Some(s) if s == x.shape => same(x),
                    _ => Err(format!("slope {} does not broadcast to {x}", inputs[1])),
                }
            }
            Op::Binary(b) => {
                let y = inputs[1];
                if x.dtype != y.dtype {
                    return Err(format!("operand types differ: {} and {}", x.dtype, y.dtype));
                }
                let shape = broadcast_shapes(&x.shape, &y.shape)
                    .ok_or_else(|| format!("shapes {x} and {y} do not broadcast"))?;
                let dtype = if b.is_comparison() {
                    DType::Bool
                } else {
                    x.dtype
                };
                Ok(vec![TensorType::new(dtype, shape)])
            }
            Op::Where => {
                if x.dtype != DType::Bool {
                    return Err(format!("condition must be bool, got {}", x.dtype));
                }
                if inputs[1].dtype != inputs[2].dtype {
                    return Err("branch types differ".into());
                }
                let s = broadcast_shapes(&x.shape, &inputs[1].shape)
                    .and_then(|s| broadcast_shapes(&s, &inputs[2].shape))
                    .ok_or("operands do not broadcast")?;
                Ok(vec![TensorType::new(inputs[1].dtype, s)])
            }
            Op::MaxPool(p) | Op::AveragePool { pool: p, .. } => {
                float_in()?;
                if x.rank() != 4 {
                    return Err(format!("expects a 4-D input, got {x}"));
                }
                let [oh, ow] = window_out(
                    &x.shape,
                    p.kernel,
                    p.strides,
                    p.pads,
                    p.dilations,
                    p.ceil_mode,
                )?;
                Ok(vec![TensorType::new(
                    x.dtype,
                    vec![x.shape[0], x.shape[1], oh, ow],
                )])
            }
            Op::GlobalAveragePool | Op::GlobalMaxPool => {
                float_in()?;
                if x.rank() < 3 {
                    return Err(format!("expects rank ≥ 3, got {x}"));
                }
                let mut s = x.shape.clone();
                for d in &mut s[2..] {
                    *d = 1;
                }
                Ok(vec![TensorType::new(x.dtype, s)])
            }
            Op::Gemm(g) => {
                let (a, b) = (x, inputs[1]);
                if a.rank() != 2 || b.rank() != 2 {
                    return Err(format!("expects 2-D operands, got {a} and {b}"));
                }
                let (m, k) = if g.trans_a {
                    (a.shape[1], a.shape[0])
                } else {
                    (a.shape[0], a.shape[1])
                };
                let (k2, n) = if g.trans_b {
                    (b.shape[1], b.shape[0])
                } else {
                    (b.shape[0], b.shape[1])
                };
                if k != k2 {
                    return Err(format!("inner dimensions differ: {a} and {b}"));
                }
                if let Some(c) = inputs.get(2)
                    && broadcast_shapes(&c.shape, &[m, n]).as_deref() != Some(&[m, n][..])
                {
                    return Err(format!("C {c} does not broadcast to [{m},{n}]"));
                }
                Ok(vec![TensorType::new(a.dtype, vec![m, n])])
            }
            Op::MatMul => {
                let shape = matmul_shape(&x.shape, &inputs[1].shape)
                    .ok_or_else(|| format!("shapes {x} and {} do not multiply", inputs[1]))?;
                Ok(vec![TensorType::new(x.dtype, shape)])
            }
            Op::Reshape { shape } => {
                if numel(shape) != x.numel() {
                    return Err(format!("cannot reshape {x} to {shape:?}"));
                }
                Ok(vec![TensorType::new(x.dtype, shape.clone())])
            }
            Op::Transpose { perm } => {
                let mut seen = vec![false; x.rank()];
                if perm.len() != x.rank()
                    || perm
                        .iter()
                        .any(|&p| p >= x.rank() || std::mem::replace(&mut seen[p], true))
                {
                    return Err(format!("{perm:?} is not a permutation of the axes of {x}"));
                }
                Ok(vec![TensorType::new(
                    x.dtype,
                    perm.iter().map(|&p| x.shape[p]).collect::<Vec<_>>(),
                )])
            }
            Op::Concat { axis } => {
                if *axis >= x.rank() {
                    return Err(format!("axis {axis} out of range for {x}"));
                }
                let mut s = x.shape.clone();
                for t in &inputs[1..] {
                    let ok = t.dtype == x.dtype
                        && t.rank() == x.rank()
                        && (0..x.rank()).all(|i| i == *axis || t.shape[i] == x.shape[i]);
                    if !ok {
                        return Err(format!("cannot concatenate {x} and {t} along axis {axis}"));
                    }
                    s[*axis] += t.shape[*axis];
                }
                Ok(vec![TensorType::new(x.dtype, s)])
            }
            Op::Split { axis, sizes } => {
                if *axis >= x.rank() || sizes.iter().sum::<usize>() != x.shape[*axis] {
                    return Err(format!("sizes {sizes:?} do not split axis {axis} of {x}"));
                }
                Ok(sizes
                    .iter()
                    .map(|&n| {
                        let mut s = x.shape.clone();
                        s[*axis] = n;
                        TensorType::new(x.dtype, s)
                    })
                    .collect())
            }
            Op::Slice { axes } => {
                let mut s = x.shape.clone();
                for a in axes {
                    let Some(&len) = x.shape.get(a.axis) else {
                        return Err(format!("axis {} out of range for {x}", a.axis));
                    };
                    let ok = a.step != 0
                        && (0..=len as i64).contains(&a.start.max(0))
                        && a.end >= -1
                        && a.end <= len as i64;
                    if !ok {
                        return Err(format!("slice {a:?} is not normalised for {x}"));
                    }
                    s[a.axis] = a.len();
                }
                Ok(vec![TensorType::new(x.dtype, s)])
            }
            Op::Pad { pads, .. } => {
                let r = x.rank();
                if pads.len() != 2 * r {
                    return Err(format!(
                        "expects {} pad amounts for {x}, got {}",
                        2 * r,
                        pads.len()
                    ));
                }
                let mut s = Vec::with_capacity(r);
                for i in 0..r {
                    let n = (x.shape[i] as i64)
                        .checked_add(pads[i])
                        .and_then(|n| n.checked_add(pads[i + r]))
                        .ok_or_else(|| format!("pads {pads:?} overflow axis {i} of {x}"))?;
                    if n < 0 {
                        return Err(format!("pads {pads:?} crop axis {i} of {x} below zero"));
                    }
                    s.push(n as usize);
                }
                Ok(vec![TensorType::new(x.dtype, s)])
            }
            Op::Resize(r) => {
                if r.out_shape.len() != x.rank() || r.scales.len() != x.rank() {
                    return Err(format!(
                        "output shape {:?} does not match rank of {x}",
                        r.out_shape
                    ));
                }
                Ok(vec![TensorType::new(x.dtype, r.out_shape.clone())])
            }
            Op::Softmax { axis } | Op::LogSoftmax { axis } => {
                float_in()?;
                if *axis >= x.rank() {
                    return Err(format!("axis {axis} out of range for {x}"));
                }
                same(x)
            }
            Op::Reduce {
                axes, keep_dims, ..
            } => {
                if axes.iter().any(|&a| a >= x.rank()) {
                    return Err(format!("axes {axes:?} out of range for {x}"));
                }
                Ok(vec![TensorType::new(
                    x.dtype,
                    reduced_shape(&x.shape, axes, *keep_dims),
                )])
            }
            Op::ArgMax { axis, keep_dims } => {
                if *axis >= x.rank() {
                    return Err(format!("axis {axis} out of range for {x}"));
                }
                Ok(vec![TensorType::new(
                    DType::I64,
                    reduced_shape(&x.shape, &[*axis], *keep_dims),
                )])
            }
            Op::Gather {
                axis,
                indices,
                indices_shape,
            } => {
                let Some(&len) = x.shape.get(*axis) else {
                    return Err(format!("axis {axis} out of range for {x}"));
                };
                if numel(indices_shape) != indices.len() || indices.iter().any(|&i| i >= len) {
                    return Err(format!("indices out of range for axis {axis} of {x}"));
                }
                let mut s: Shape = x.shape[..*axis].to_vec();
                s.extend_from_slice(indices_shape);
                s.extend_from_slice(&x.shape[axis + 1..]);
                Ok(vec![TensorType::new(x.dtype, s)])
            }
            Op::Expand { shape } => {
                let s = broadcast_shapes(&x.shape, shape)
                    .ok_or_else(|| format!("{x} does not expand to {shape:?}"))?;
                Ok(vec![TensorType::new(x.dtype, s)])
            }
            Op::Tile { repeats } => {
                if repeats.len() != x.rank() {
                    return Err(format!("expects {} repeats for {x}", x.rank()));
                }
                Ok(vec![TensorType::new(
                    x.dtype,
                    x.shape
                        .iter()
                        .zip(repeats)
                        .map(|(a, b)| a * b)
                        .collect::<Vec<_>>(),
                )])
            }
            Op::Cast { to } => Ok(vec![TensorType::new(*to, x.shape.clone())]),
            Op::Identity => same(x),
            Op::Quant(_) | Op::BipolarQuant | Op::Trunc(_) => {
                float_in()?;
                // parameters broadcast onto x; bit widths are one number each
                let widths: &[usize] = match self {
                    Op::Quant(_) => &[3],
                    Op::Trunc(t) => match t.version {
                        TruncVersion::V1 => &[3, 4],
                        TruncVersion::V2 { .. } => &[3, 5],
                    },
                    _ => &[],
                };
                for (i, p) in inputs.iter().enumerate().skip(1) {
                    if !p.dtype.is_float() {
                        return Err(format!("input {i} must be float, got {}", p.dtype));
                    }
                    if widths.contains(&i) {
                        if numel(&p.shape) != 1 {
                            return Err(format!(
                                "bit width (input {i}) must be one number, got {p}"
                            ));
                        }
                    } else if broadcast_shapes(&x.shape, &p.shape).as_ref() != Some(&x.shape) {
                        return Err(format!("input {i} ({p}) does not broadcast onto {x}"));
                    }
                }
                same(x)
            }
            Op::Im2Col(c) => {
                if x.rank() != 4 {
                    return Err(format!("expects a 4-D NHWC input, got {x}"));
                }
                let nchw = [x.shape[0], x.shape[3], x.shape[1], x.shape[2]];
                let [oh, ow] = window_out(&nchw, c.kernel, c.strides, c.pads, c.dilations, false)?;
                let k = c.kernel[0]
                    .checked_mul(c.kernel[1])
                    .and_then(|k| k.checked_mul(x.shape[3]))
                    .ok_or("the kernel is absurdly large")?;
                Ok(vec![TensorType::new(x.dtype, vec![x.shape[0], oh, ow, k])])
            }
            Op::MaxPoolNhwc(p) => {
                float_in()?;
                if x.rank() != 4 {
                    return Err(format!("expects a 4-D NHWC input, got {x}"));
                }
                let nchw = [x.shape[0], x.shape[3], x.shape[1], x.shape[2]];
                let [oh, ow] =
                    window_out(&nchw, p.kernel, p.strides, p.pads, p.dilations, p.ceil_mode)?;
                Ok(vec![TensorType::new(
                    x.dtype,
                    vec![x.shape[0], oh, ow, x.shape[3]],
                )])
            }
            Op::GlobalAccPool => {
                float_in()?;
                if x.rank() != 4 {
                    return Err(format!("expects a 4-D NHWC input, got {x}"));
                }
                Ok(vec![TensorType::new(
                    x.dtype,
                    vec![x.shape[0], 1, 1, x.shape[3]],
                )])
            }
            Op::XnorPopcountMatMul => {
                float_in()?;
                let w = inputs[1];
                if w.rank() != 2 || x.rank() < 1 || x.shape[x.rank() - 1] != w.shape[0] {
                    return Err(format!("expects [.., K] x [K, N], got {x} and {w}"));
                }
                let mut s = x.shape.clone();
                *s.last_mut().expect("rank ≥ 1") = w.shape[1];
                Ok(vec![TensorType::new(x.dtype, s)])
            }
            Op::TopK { k, axis, .. } => {
                float_in()?;
                if *axis >= x.rank() || *k > x.shape[*axis] || *k == 0 {
                    return Err(format!("k {k} on axis {axis} does not fit {x}"));
                }
                let mut s = x.shape.clone();
                s[*axis] = *k;
                Ok(vec![
                    TensorType::new(x.dtype, s.clone()),
                    TensorType::new(DType::I64, s),
                ])
            }
            Op::MultiThreshold(m) => {
                float_in()?;
                let t = inputs[1];
                if m.channel_axis >= x.rank() {
                    return Err(format!("channel axis {} is outside {x}", m.channel_axis));
                }
                if t.rank() != 2 || !t.dtype.is_float() {
                    return Err(format!(
                        "thresholds must be a 2-D float [C, N] tensor, got {t}"
                    ));
                }
                let c = x.shape[m.channel_axis];
                if t.shape[0] != c && t.shape[0] != 1 {
                    return Err(format!(
                        "thresholds {t} give {} channels, the input {x} has {c} on axis {}",
                        t.shape[0], m.channel_axis
                    ));
                }
                if m.out_dtype.int_range().is_none() || m.out_dtype == DType::Bool {
                    return Err(format!("out_dtype {} is not an integer type", m.out_dtype));
                }
                same(x)
            }
        }
    }
}

/// Output length of a convolution or pooling window along one axis.
fn conv_out(
    len: usize,
    kernel: usize,
    stride: usize,
    pad_total: usize,
    dilation: usize,
    ceil: bool,
) -> Result<usize, String> {
    if kernel == 0 || stride == 0 || dilation == 0 {
        return Err("kernel, stride and dilation must be positive".into());
    }
    let too_large = || {
        format!("kernel {kernel} × dilation {dilation} with padding {pad_total} is absurdly large")
    };
    let eff = (kernel - 1)
        .checked_mul(dilation)
        .and_then(|e| e.checked_add(1))
        .ok_or_else(too_large)?;
    let padded = len.checked_add(pad_total).ok_or_else(too_large)?;
    if padded < eff {
        return Err(format!(
            "window of {eff} does not fit an axis of {len} with {pad_total} padding"
        ));
    }
    let span = padded - eff;
    Ok(if ceil {
        span.div_ceil(stride)
    } else {
        span / stride
    } + 1)
}

/// Output height and width of a 2-D window op over an NCHW input (with ceil-mode's rule
/// that a last window starting in the end padding is dropped).
fn window_out(
    x: &[usize],
    kernel: [usize; 2],
    strides: [usize; 2],
    pads: [usize; 4],
    dilations: [usize; 2],
    ceil: bool,
) -> Result<[usize; 2], String> {
    let mut out = [0; 2];
    for i in 0..2 {
        let o = conv_out(
            x[2 + i],
            kernel[i],
            strides[i],
            pads[i].saturating_add(pads[i + 2]),
            dilations[i],
            ceil,
        )?;
        out[i] = if ceil {
            ceil_fix(o, strides[i], x[2 + i], pads[i])
        } else {
            o
        };
    }
    Ok(out)
}

/// With `ceil_mode`, drops a last window that would start entirely in the end padding.
fn ceil_fix(out: usize, stride: usize, len: usize, pad_begin: usize) -> usize {
    if out > 1 && (out - 1) * stride >= len + pad_begin {
        out - 1
    } else {
        out
    }
}

/// Shape after reducing `axes`.
pub fn reduced_shape(shape: &[usize], axes: &[usize], keep_dims: bool) -> Shape {
    shape
        .iter()
        .enumerate()
        .filter_map(|(i, &d)| {
            if axes.contains(&i) {
                keep_dims.then_some(1)
            } else {
                Some(d)
            }
        })
        .collect()
}

/// Output shape of NumPy `matmul`, with 1-D operands promoted and then squeezed.
pub fn matmul_shape(a: &[usize], b: &[usize]) -> Option<Shape> {
    if a.is_empty() || b.is_empty() {
        return None;
    }
    let a2: Shape = if a.len() == 1 {
        vec![1, a[0]]
    } else {
        a.to_vec()
    };
    let b2: Shape = if b.len() == 1 {
        vec![b[0], 1]
    } else {
        b.to_vec()
    };
    let (m, k) = (a2[a2.len() - 2], a2[a2.len() - 1]);
    let (k2, n) = (b2[b2.len() - 2], b2[b2.len() - 1]);
    if k != k2 {
        return None;
    }
    let mut s = broadcast_shapes(&a2[..a2.len() - 2], &b2[..b2.len() - 2])?;
    if a.len() > 1 {
        s.push(m);
    }
    if b.len() > 1 {
        s.push(n);
    }
    Some(s)
}

impl fmt::Display for Op {
    /// The op kind followed by its attributes in a fixed order, e.g.
    /// `Conv {kernel=3x3 stride=2x2 pads=1,1,1,1 dilation=1x1 group=1}`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let k = self.kind();
        let hw = |a: [usize; 2]| format!("{}x{}", a[0], a[1]);
        let p4 = |p: [usize; 4]| format!("{},{},{},{}", p[0], p[1], p[2], p[3]);
        match self {
            Op::Conv(c) => write!(
                f,
                "{k} {{kernel={} stride={} pads={} dilation={} group={}}}",
                hw(c.kernel),
                hw(c.strides),
                p4(c.pads),
                hw(c.dilations),
                c.group
            ),
            Op::ConvTranspose(c) => write!(
                f,
                "{k} {{kernel={} stride={} pads={} dilation={} output_padding={} group={}}}",
                hw(c.kernel),
                hw(c.strides),
                p4(c.pads),
                hw(c.dilations),
                hw(c.output_padding),
                c.group
            ),
            Op::BatchNorm { epsilon } => write!(f, "{k} {{epsilon={epsilon:?}}}"),
            Op::Clip { min, max } => write!(f, "{k} {{min={min:?} max={max:?}}}"),
            Op::LeakyRelu { alpha } | Op::Elu { alpha } => write!(f, "{k} {{alpha={alpha:?}}}"),
            Op::HardSigmoid { alpha, beta } => write!(f, "{k} {{alpha={alpha:?} beta={beta:?}}}"),
            Op::Selu { alpha, gamma } => write!(f, "{k} {{alpha={alpha:?} gamma={gamma:?}}}"),
            Op::MaxPool(p) => write!(
                f,
                "{k} {{kernel={} stride={} pads={} dilation={} ceil={}}}",
                hw(p.kernel),
                hw(p.strides),
                p4(p.pads),
                hw(p.dilations),
                p.ceil_mode
            ),
            Op::AveragePool {
                pool: p,
                count_include_pad,
            } => write!(
                f,
                "{k} {{kernel={} stride={} pads={} ceil={} count_include_pad={}}}",
                hw(p.kernel),
                hw(p.strides),
                p4(p.pads),
                p.ceil_mode,
                count_include_pad
            ),
            Op::Gemm(g) => write!(
                f,
                "{k} {{alpha={:?} beta={:?} trans_a={} trans_b={}}}",
                g.alpha, g.beta, g.trans_a, g.trans_b
            ),
            Op::Reshape { shape } | Op::Expand { shape } => write!(f, "{k} {{shape={shape:?}}}"),
            Op::Transpose { perm } => write!(f, "{k} {{perm={perm:?}}}"),
            Op::Concat { axis } | Op::Softmax { axis } | Op::LogSoftmax { axis } => {
                write!(f, "{k} {{axis={axis}}}")
            }
            Op::Split { axis, sizes } => write!(f, "{k} {{axis={axis} sizes={sizes:?}}}"),
            Op::Slice { axes } => {
                let parts: Vec<String> = axes
                    .iter()
                    .map(|a| format!("{}:{}..{}:{}", a.axis, a.start, a.end, a.step))
                    .collect();
                write!(f, "{k} {{{}}}", parts.join(" "))
            }
            Op::Pad { pads, mode, value } => {
                write!(f, "{k} {{pads={pads:?} mode={mode:?} value={value:?}}}")
            }
            Op::Resize(r) => write!(
                f,
                "{k} {{mode={:?} coord={:?} nearest={:?} scales={:?} shape={:?}}}",
                r.mode, r.coord, r.nearest, r.scales, r.out_shape
            ),
            Op::Reduce {
                axes, keep_dims, ..
            } => {
                write!(f, "{k} {{axes={axes:?} keep_dims={keep_dims}}}")
            }
            Op::ArgMax { axis, keep_dims } => {
                write!(f, "{k} {{axis={axis} keep_dims={keep_dims}}}")
            }
            Op::Gather {
                axis,
                indices,
                indices_shape,
            } => {
                write!(
                    f,
                    "{k} {{axis={axis} indices={indices:?} shape={indices_shape:?}}}"
                )
            }
            Op::Tile { repeats } => write!(f, "{k} {{repeats={repeats:?}}}"),
            Op::Cast { to } => write!(f, "{k} {{to={to}}}"),
            Op::Quant(q) => write!(
                f,
                "{k} {{signed={} narrow={} rounding={}}}",
                q.signed, q.narrow, q.rounding
            ),
            Op::Trunc(t) => match t.version {
                TruncVersion::V1 => write!(f, "{k} {{v1 rounding={}}}", t.rounding),
                TruncVersion::V2 { signed, narrow } => write!(
                    f,
                    "{k} {{v2 signed={signed} narrow={narrow} rounding={}}}",
                    t.rounding
                ),
            },
            Op::MultiThreshold(m) => write!(
                f,
                "{k} {{out={} scale={:?} bias={:?} axis={}}}",
                m.out_dtype, m.out_scale, m.out_bias, m.channel_axis
            ),
            Op::Im2Col(c) => write!(
                f,
                "{k} {{kernel={} stride={} pads={} dilation={} pad_value={} depthwise={}}}",
                hw(c.kernel),
                hw(c.strides),
                p4(c.pads),
                hw(c.dilations),
                c.pad_value,
                c.depthwise
            ),
            Op::MaxPoolNhwc(p) => write!(
                f,
                "{k} {{kernel={} stride={} pads={} ceil={}}}",
                hw(p.kernel),
                hw(p.strides),
                p4(p.pads),
                p.ceil_mode
            ),
            Op::TopK {
                k: n,
                axis,
                largest,
                sorted,
            } => write!(
                f,
                "{k} {{k={n} axis={axis} largest={largest} sorted={sorted}}}"
            ),
            Op::Unary(_)
            | Op::PRelu
            | Op::Binary(_)
            | Op::Where
            | Op::GlobalAveragePool
            | Op::GlobalMaxPool
            | Op::MatMul
            | Op::Identity
            | Op::BipolarQuant
            | Op::XnorPopcountMatMul
            | Op::GlobalAccPool => f.write_str(k),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(s: &[usize]) -> TensorType {
        TensorType::f32(s.to_vec())
    }

    #[test]
    fn conv_shape_follows_onnx_formula() {
        let op = Op::Conv(Conv {
            kernel: [3, 3],
            strides: [2, 2],
            pads: [1, 1, 1, 1],
            dilations: [1, 1],
            group: 1,
        });
        let out = op
            .infer(&[&t(&[1, 3, 224, 224]), &t(&[32, 3, 3, 3])])
            .unwrap();
        assert_eq!(out[0].shape, vec![1, 32, 112, 112]);
    }

    #[test]
    fn ceil_mode_pool_drops_window_in_padding() {
        // PyTorch: MaxPool2d(3, stride=2, ceil_mode=True) on 112 -> 56, on 6 (pad 1) -> 4.
        let p = |pad| {
            Op::MaxPool(Pool {
                kernel: [3, 3],
                strides: [2, 2],
                pads: [pad; 4],
                dilations: [1, 1],
                ceil_mode: true,
            })
        };
        assert_eq!(
            p(0).infer(&[&t(&[1, 1, 112, 112])]).unwrap()[0].shape[2],
            56
        );
        assert_eq!(p(1).infer(&[&t(&[1, 1, 6, 6])]).unwrap()[0].shape[2], 4);
    }

    #[test]
    fn matmul_broadcasts_batches() {
        assert_eq!(
            matmul_shape(&[2, 1, 3, 4], &[5, 4, 6]),
            Some(vec![2, 5, 3, 6])
        );
        assert_eq!(matmul_shape(&[4], &[4, 6]), Some(vec![6]));
        assert_eq!(matmul_shape(&[3, 4], &[5, 6]), None);
    }
}
