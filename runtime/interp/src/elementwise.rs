//! Element-wise kernels: unary functions, parametric activations, broadcast binary ops,
//! `PRelu` and `Where`. Transcendental functions are `libm`'s (pure Rust, the same result
//! on every CPU); square roots, rounding and the arithmetic operators are exact IEEE
//! operations.

use crate::movement::broadcast_index;
use crate::{KernelResult, f32s};
use rayon::prelude::*;
use trellis_ir::{BinaryOp, DType, Op, Tensor, TensorData, TensorType, UnaryOp};

/// Elements per rayon task for element-wise loops: these are bound by memory, and a
/// smaller task costs more in waking a thread than it saves.
const GRAIN: usize = 1 << 16;

fn map_f32(x: &Tensor, f: impl Fn(f32) -> f32 + Sync + Send) -> KernelResult {
    let xd = f32s(x)?;
    let mut y = vec![0f32; xd.len()];
    y.par_chunks_mut(GRAIN)
        .zip(xd.par_chunks(GRAIN))
        .for_each(|(o, i)| o.iter_mut().zip(i).for_each(|(o, &v)| *o = f(v)));
    Ok(vec![Tensor::from_f32(x.shape.clone(), y)])
}

/// Calls `k` with the f32 function an element-wise op applies (monomorphised per op, so
/// loops over it vectorise); `None` when the op is not element-wise on f32.
fn with_scalar_fn<R>(op: &Op, k: impl ScalarKernel<R>) -> Option<R> {
    Some(match *op {
        Op::Unary(u) if u != UnaryOp::Not => with_unary(u, k),
        Op::Clip { min, max } => k.call(move |v: f32| v.max(min).min(max)),
        Op::LeakyRelu { alpha } => k.call(move |v: f32| if v >= 0.0 { v } else { alpha * v }),
        Op::HardSigmoid { alpha, beta } => k.call(move |v: f32| (alpha * v + beta).clamp(0.0, 1.0)),
        Op::Elu { alpha } => k.call(move |v: f32| {
            if v >= 0.0 {
                v
            } else {
                alpha * (libm::expf(v) - 1.0)
            }
        }),
        Op::Selu { alpha, gamma } => k.call(move |v: f32| {
            gamma
                * if v > 0.0 {
                    v
                } else {
                    alpha * (libm::expf(v) - 1.0)
                }
        }),
        _ => return None,
    })
}

/// A computation generic over an element function (a hand-rolled generic closure).
trait ScalarKernel<R> {
    fn call(self, f: impl Fn(f32) -> f32 + Sync + Send) -> R;
}

struct MapInto<'a>(&'a Tensor);
impl ScalarKernel<KernelResult> for MapInto<'_> {
    fn call(self, f: impl Fn(f32) -> f32 + Sync + Send) -> KernelResult {
        map_f32(self.0, f)
    }
}

struct InPlace<'a>(&'a mut [f32]);
impl ScalarKernel<()> for InPlace<'_> {
    fn call(self, f: impl Fn(f32) -> f32 + Sync + Send) {
        self.0
            .par_chunks_mut(GRAIN)
            .for_each(|c| c.iter_mut().for_each(|e| *e = f(*e)));
    }
}

/// A kernel's epilogue: `dst[i] = act(src[i] + bias)`, or in place on `dst` without
/// `src`. Each step rounds as the separate ops would (the bias added first, if any, then
/// the activation, if any), so fusing changes no bit. `act` must be an op
/// [`apply_inplace`] accepts; `None` otherwise (nothing written).
pub(crate) fn bias_act(
    act: Option<&Op>,
    bias: Option<f32>,
    src: Option<&[f32]>,
    dst: &mut [f32],
) -> Option<()> {
    let k = BiasAct { bias, src, dst };
    match act {
        Some(op) => with_scalar_fn(op, k),
        None => {
            k.call(|v: f32| v);
            Some(())
        }
    }
}

struct BiasAct<'a> {
    bias: Option<f32>,
    src: Option<&'a [f32]>,
    dst: &'a mut [f32],
}
impl ScalarKernel<()> for BiasAct<'_> {
    fn call(self, f: impl Fn(f32) -> f32 + Sync + Send) {
        match (self.src, self.bias) {
            (Some(src), Some(b)) => self
                .dst
                .iter_mut()
                .zip(src)
                .for_each(|(d, &s)| *d = f(s + b)),
            (Some(src), None) => self.dst.iter_mut().zip(src).for_each(|(d, &s)| *d = f(s)),
            (None, Some(b)) => self.dst.iter_mut().for_each(|d| *d = f(*d + b)),
            (None, None) => self.dst.iter_mut().for_each(|d| *d = f(*d)),
        }
    }
}

/// Applies an element-wise op to `x` in place (the caller owns the only reference).
/// Returns `false`, leaving `x` untouched, when the op has no in-place form for it.
pub fn apply_inplace(op: &Op, x: &mut Tensor) -> bool {
    let Some(v) = x.as_f32_mut() else {
        return false;
    };
    with_scalar_fn(op, InPlace(v)).is_some()
}

/// Adds, subtracts, multiplies … `y` into `x` in place when `x` already has the output
/// shape. Returns `false` when it does not apply.
pub fn binary_inplace(b: BinaryOp, x: &mut Tensor, y: &Tensor) -> bool {
    if b.is_comparison() || x.dtype != DType::F32 || y.dtype != DType::F32 {
        return false;
    }
    let Some(out_shape) = trellis_ir::broadcast_shapes(&x.shape, &y.shape) else {
        return false;
    };
    if out_shape != x.shape {
        return false;
    }
    let yd = y.as_f32().expect("f32 checked");
    let yshape = y.shape.clone();
    let shape = x.shape.clone();
    let xd = x.as_f32_mut().expect("f32 checked");
    with_binary(b, InPlaceBinary(xd, &shape, yd, &yshape));
    true
}

/// `x = f(x, y)` with `y` broadcast to `x`'s shape.
struct InPlaceBinary<'a>(&'a mut [f32], &'a [usize], &'a [f32], &'a [usize]);
impl BinaryKernel<()> for InPlaceBinary<'_> {
    fn call(self, f: impl Fn(f32, f32) -> f32 + Sync + Send + Copy) {
        let InPlaceBinary(xd, shape, yd, yshape) = self;
        if yshape == shape {
            xd.par_chunks_mut(GRAIN)
                .zip(yd.par_chunks(GRAIN))
                .for_each(|(a, b)| {
                    a.iter_mut().zip(b).for_each(|(p, &q)| *p = f(*p, q));
                });
        } else {
            let ib = broadcast_index(yshape, shape);
            xd.iter_mut().zip(ib).for_each(|(p, j)| *p = f(*p, yd[j]));
        }
    }
}

/// `f(a, b)` broadcast to a shape ([`broadcast_apply`]).
struct Broadcast<'a>(&'a [f32], &'a [usize], &'a [f32], &'a [usize], &'a [usize]);
impl BinaryKernel<Vec<f32>> for Broadcast<'_> {
    fn call(self, f: impl Fn(f32, f32) -> f32 + Sync + Send + Copy) -> Vec<f32> {
        let Broadcast(a, ashape, b, bshape, shape) = self;
        broadcast_apply(a, ashape, b, bshape, shape, f)
    }
}

/// A computation generic over a binary element function.
trait BinaryKernel<R> {
    fn call(self, f: impl Fn(f32, f32) -> f32 + Sync + Send + Copy) -> R;
}

/// Calls `k` with the function of a binary op, monomorphised per op.
fn with_binary<R>(b: BinaryOp, k: impl BinaryKernel<R>) -> R {
    match b {
        BinaryOp::Add => k.call(|a: f32, b: f32| a + b),
        BinaryOp::Sub => k.call(|a: f32, b: f32| a - b),
        BinaryOp::Mul => k.call(|a: f32, b: f32| a * b),
        BinaryOp::Div => k.call(|a: f32, b: f32| a / b),
        BinaryOp::Max => k.call(f32::max),
        BinaryOp::Min => k.call(f32::min),
        BinaryOp::Pow => k.call(libm::powf),
        BinaryOp::Equal => k.call(|a: f32, b: f32| (a == b) as u8 as f32),
        BinaryOp::Less => k.call(|a: f32, b: f32| (a < b) as u8 as f32),
        BinaryOp::Greater => k.call(|a: f32, b: f32| (a > b) as u8 as f32),
    }
}

/// Calls `k` with the function of a unary op, monomorphised per op (a closure, not a
/// function pointer), so that loops over it vectorise.
fn with_unary<R>(u: UnaryOp, k: impl ScalarKernel<R>) -> R {
    match u {
        UnaryOp::Relu => k.call(|v: f32| v.max(0.0)),
        UnaryOp::Sigmoid => k.call(|v: f32| 1.0 / (1.0 + libm::expf(-v))),
        UnaryOp::Tanh => k.call(libm::tanhf),
        UnaryOp::HardSwish => k.call(|v: f32| v * (v + 3.0).clamp(0.0, 6.0) / 6.0),
        UnaryOp::Exp => k.call(libm::expf),
        UnaryOp::Log => k.call(libm::logf),
        UnaryOp::Sqrt => k.call(f32::sqrt),
        UnaryOp::Neg => k.call(|v: f32| -v),
        UnaryOp::Abs => k.call(f32::abs),
        UnaryOp::Reciprocal => k.call(|v: f32| 1.0 / v),
        UnaryOp::Floor => k.call(f32::floor),
        UnaryOp::Ceil => k.call(f32::ceil),
        UnaryOp::Round => k.call(f32::round_ties_even),
        UnaryOp::Sign => k.call(|v: f32| {
            if v > 0.0 {
                1.0
            } else if v < 0.0 {
                -1.0
            } else {
                0.0
            }
        }),
        UnaryOp::Softplus => k.call(|v: f32| {
            if v > 20.0 {
                v
            } else {
                libm::log1pf(libm::expf(v))
            }
        }),
        UnaryOp::Softsign => k.call(|v: f32| v / (1.0 + v.abs())),
        UnaryOp::Sin => k.call(libm::sinf),
        UnaryOp::Cos => k.call(libm::cosf),
        UnaryOp::Erf => k.call(libm::erff),
        UnaryOp::Not => k.call(|v: f32| v),
    }
}

/// Applies a unary function.
pub fn unary(u: UnaryOp, x: &Tensor) -> KernelResult {
    if u == UnaryOp::Not {
        return match &x.data {
            TensorData::Bool(v) => Ok(vec![Tensor {
                dtype: DType::Bool,
                shape: x.shape.clone(),
                data: TensorData::Bool(v.iter().map(|b| !b).collect()),
            }]),
            _ => Err("Not expects bool".into()),
        };
    }
    if let TensorData::I64(v) = &x.data {
        let g: fn(i64) -> i64 = match u {
            UnaryOp::Neg => |a| -a,
            UnaryOp::Abs => i64::abs,
            UnaryOp::Relu => |a| a.max(0),
            UnaryOp::Sign => i64::signum,
            _ => return Err(format!("{u:?} is not defined on i64").into()),
        };
        return Ok(vec![Tensor::from_i64(
            x.shape.clone(),
            v.iter().map(|&a| g(a)).collect(),
        )]);
    }
    with_unary(u, MapInto(x))
}

/// Parametric activations: Clip, LeakyRelu, HardSigmoid, Elu, Selu.
pub fn activation(op: &Op, x: &Tensor) -> KernelResult {
    with_scalar_fn(op, MapInto(x))
        .unwrap_or_else(|| Err(format!("{} is not an activation", op.kind()).into()))
}

/// Broadcast binary op over f32 operands; comparisons give bool.
pub fn binary(b: BinaryOp, x: &Tensor, y: &Tensor, out: &TensorType) -> KernelResult {
    if matches!(x.dtype, DType::I64 | DType::I32) {
        return binary_int(b, x, y, out);
    }
    let (xd, yd) = (f32s(x)?, f32s(y)?);
    let y_out = with_binary(b, Broadcast(xd, &x.shape, yd, &y.shape, &out.shape));
    if b.is_comparison() {
        Ok(vec![Tensor {
            dtype: DType::Bool,
            shape: out.shape.clone(),
            data: TensorData::Bool(y_out.iter().map(|&v| v != 0.0).collect()),
        }])
    } else {
        Ok(vec![Tensor::from_f32(out.shape.clone(), y_out)])
    }
}

/// `f(a, b)` over the broadcast of `a` and `b` to `shape`. Fast paths for equal shapes and
/// scalars; otherwise rows of the innermost axis with each operand's stride 0 or 1.
pub fn broadcast_apply(
    a: &[f32],
    ashape: &[usize],
    b: &[f32],
    bshape: &[usize],
    shape: &[usize],
    f: impl Fn(f32, f32) -> f32 + Sync + Send + Copy,
) -> Vec<f32> {
    let n: usize = shape.iter().product();
    let mut out = vec![0f32; n];
    if ashape == shape && bshape == shape {
        out.par_chunks_mut(GRAIN)
            .zip(a.par_chunks(GRAIN).zip(b.par_chunks(GRAIN)))
            .for_each(|(o, (x, y))| {
                for i in 0..o.len() {
                    o[i] = f(x[i], y[i]);
                }
            });
        return out;
    }
    if b.len() == 1 && ashape == shape {
        let s = b[0];
        out.par_chunks_mut(GRAIN)
            .zip(a.par_chunks(GRAIN))
            .for_each(|(o, x)| {
                for i in 0..o.len() {
                    o[i] = f(x[i], s);
                }
            });
        return out;
    }
    let inner = *shape.last().unwrap_or(&1);
    if inner == 0 || n == 0 {
        return out;
    }
    let ia = broadcast_index(ashape, shape);
    let ib = broadcast_index(bshape, shape);
    out.par_chunks_mut(inner).enumerate().for_each(|(r, o)| {
        let base = r * inner;
        for i in 0..inner {
            o[i] = f(a[ia[base + i]], b[ib[base + i]]);
        }
    });
    out
}

/// `PRelu`: negative inputs scaled by the broadcast slope.
pub fn prelu(x: &Tensor, slope: &Tensor) -> KernelResult {
    let y = broadcast_apply(
        f32s(x)?,
        &x.shape,
        f32s(slope)?,
        &slope.shape,
        &x.shape,
        |v, s| {
            if v >= 0.0 { v } else { s * v }
        },
    );
    Ok(vec![Tensor::from_f32(x.shape.clone(), y)])
}

/// `Where(cond, a, b)` for any element type of the branches.
pub fn where_(c: &Tensor, a: &Tensor, b: &Tensor, out: &TensorType) -> KernelResult {
    let TensorData::Bool(cd) = &c.data else {
        return Err("condition must be bool".into());
    };
    let ic = broadcast_index(&c.shape, &out.shape);
    let ia = broadcast_index(&a.shape, &out.shape);
    let ib = broadcast_index(&b.shape, &out.shape);
    let pa = a.data.gather(&ia);
    let pb = b.data.gather(&ib);
    // Pick per element: gather from the concatenation [pa, pb].
    let n = ic.len();
    let pick: Vec<usize> = (0..n).map(|i| if cd[ic[i]] { i } else { n + i }).collect();
    let both = TensorData::concat(&[&pa, &pb]).ok_or("branch types differ")?;
    Ok(vec![Tensor {
        dtype: a.dtype,
        shape: out.shape.clone(),
        data: both.gather(&pick),
    }])
}

/// Integer binary ops (shape arithmetic): i64 math, division truncating toward zero.
fn binary_int(b: BinaryOp, x: &Tensor, y: &Tensor, out: &TensorType) -> KernelResult {
    let (xa, ya) = (x.to_i64_vec(), y.to_i64_vec());
    let ia = broadcast_index(&x.shape, &out.shape);
    let ib = broadcast_index(&y.shape, &out.shape);
    let mut v = Vec::with_capacity(ia.len());
    for (&i, &j) in ia.iter().zip(&ib) {
        let (p, q) = (xa[i], ya[j]);
        v.push(match b {
            BinaryOp::Add => p.wrapping_add(q),
            BinaryOp::Sub => p.wrapping_sub(q),
            BinaryOp::Mul => p.wrapping_mul(q),
            BinaryOp::Div => {
                if q == 0 {
                    return Err("integer division by zero".into());
                }
                p.wrapping_div(q)
            }
            BinaryOp::Max => p.max(q),
            BinaryOp::Min => p.min(q),
            BinaryOp::Pow => p.wrapping_pow(q.clamp(0, u32::MAX as i64) as u32),
            BinaryOp::Equal => (p == q) as i64,
            BinaryOp::Less => (p < q) as i64,
            BinaryOp::Greater => (p > q) as i64,
        });
    }
    let data = if b.is_comparison() {
        TensorData::Bool(v.iter().map(|&t| t != 0).collect())
    } else if x.dtype == DType::I32 {
        TensorData::I32(v.iter().map(|&t| t as i32).collect())
    } else {
        TensorData::I64(v)
    };
    Ok(vec![Tensor {
        dtype: out.dtype,
        shape: out.shape.clone(),
        data,
    }])
}
