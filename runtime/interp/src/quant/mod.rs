//! # Quantised execution — what each board computes
//!
//! A quantised graph is the FP32 graph with a [`Quant`] annotation on every value the
//! target stores as integers (weights per channel or per tensor, activations per tensor or
//! as a power-of-two fix position). This module executes such a graph in the exact
//! arithmetic of a target:
//!
//! * [`Numerics::Tflite`] — TFLite's reference int8 kernels: int32 accumulation,
//!   requantisation by a Q31 multiplier with double rounding ([`arith`]), LOGISTIC through
//!   its float table, average pooling and resizes as the reference kernels compute them.
//! * [`Numerics::Dpu`] — the Vitis AI DPU's power-of-two fixed point: exact integer
//!   accumulation, shifts that round half up, weights and biases rounded half away.
//! * [`run_qdq`] — TensorRT / onnxruntime Q/DQ simulation: float kernels with every
//!   annotated value quantised (ties to even), clamped and dequantised in place.
//!
//! A node runs in integers when every data input and output is annotated and the target
//! has a kernel for it; otherwise it runs in float between a dequantise and a quantise, as
//! a TFLite model does around a float op ([`float_nodes`] lists those nodes). Graph
//! inputs are quantised on entry and outputs dequantised on exit, so callers feed and read
//! f32 tensors as they do with [`crate::run`].

pub mod accum;
pub mod arith;
mod dpu;
pub mod qdq;
mod tflite;

pub use qdq::run_qdq;

use crate::KernelError;
use crate::{InterpError, eval};
pub use accum::IntWeights;
use std::collections::{BTreeSet, HashMap};
use std::sync::Arc;
use trellis_ir::{
    DType, Graph, NodeId, Op, Quant, QuantParams, Rounding, Tensor, TensorType, ValueDef, ValueId,
};

/// A callback receiving each computed value (as its real numbers).
pub type Observe<'a> = Option<&'a mut dyn FnMut(ValueId, &Tensor)>;

/// A constant bias: its values and annotation.
pub(crate) type Bias<'a> = Option<(&'a [f32], Option<&'a Quant>)>;

/// Integer arithmetic of a target.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Numerics {
    /// TFLite int8 reference kernels (what LiteRT's `BUILTIN_REF` resolver computes).
    Tflite,
    /// Vitis AI DPU power-of-two fixed point.
    Dpu,
}

impl Numerics {
    /// How activations are rounded when a float becomes an integer.
    pub fn activation_rounding(self) -> Rounding {
        match self {
            Numerics::Tflite => Rounding::HalfAwayFromZero,
            Numerics::Dpu => Rounding::HalfUp,
        }
    }

    /// How weights and biases are rounded.
    pub fn weight_rounding(self) -> Rounding {
        Rounding::HalfAwayFromZero
    }
}

/// An integer activation: values, shape and their per-tensor (or fix-position) mapping.
#[derive(Clone, Debug, PartialEq)]
pub struct QTensor {
    /// Shape.
    pub shape: Vec<usize>,
    /// Stored integers (int8 values held in i32).
    pub data: Vec<i32>,
    /// How they map to real numbers.
    pub q: Quant,
}

impl QTensor {
    /// Per-tensor `(scale, zero point)` (a fix position `p` gives `(2^-p, 0)`).
    pub fn scale_zp(&self) -> (f64, i64) {
        self.q.scale_zp(0)
    }

    /// The real values.
    pub fn dequantize(&self) -> Tensor {
        Tensor::from_f32(
            self.shape.clone(),
            self.q.dequantize(&self.data, &self.shape),
        )
    }

    /// The stored integers as an exact f32 tensor (for data-movement kernels).
    fn as_f32_ints(&self) -> Tensor {
        Tensor::from_f32(
            self.shape.clone(),
            self.data.iter().map(|&v| v as f32).collect(),
        )
    }

    /// A tensor with the same mapping and new integer data from an f32 tensor of integers.
    fn with_f32_ints(&self, t: &Tensor) -> QTensor {
        QTensor {
            shape: t.shape.clone(),
            data: t
                .as_f32()
                .map(|v| v.iter().map(|&x| x as i32).collect())
                .unwrap_or_default(),
            q: self.q.clone(),
        }
    }
}

/// A runtime value: float or integer.
#[derive(Clone, Debug)]
enum Slot {
    F(Arc<Tensor>),
    Q(Arc<QTensor>),
}

/// An argument handed to an integer kernel.
pub(crate) enum Arg<'a> {
    /// A computed integer activation.
    Q(&'a QTensor),
    /// A constant with its annotation (weights, biases, constant operands).
    Const(&'a Tensor, Option<&'a Quant>),
    /// A weighted node's weights with their annotation and their integers already in the
    /// layout its product reads ([`IntWeights`]).
    Packed(&'a Tensor, &'a Quant, &'a IntWeights),
}

/// The integer weights of a graph's weighted nodes (convolutions, `Gemm`, `MatMul`) in
/// the layout of their products ([`IntWeights`]), and for TFLite their per-channel bias
/// and multipliers, made once and shared by every run of that graph in one numerics (a
/// quantised model evaluated over many images) instead of made again on each run. The
/// integers are the same, so the results are too. One cache serves one graph: its
/// entries are keyed by the graph's values and assume its annotations do not change.
#[derive(Debug, Default)]
pub struct WeightCache {
    packed: std::sync::Mutex<PackedWeights>,
    /// TFLite's bias and multipliers of each weighted node, by its output value.
    requant: std::sync::Mutex<HashMap<ValueId, Arc<tflite::Requant>>>,
}

/// Packed weights by weight value and numerics.
type PackedWeights = HashMap<(ValueId, Numerics), Arc<IntWeights>>;

impl WeightCache {
    fn get(
        &self,
        key: (ValueId, Numerics),
        make: impl FnOnce() -> Result<IntWeights, KernelError>,
    ) -> Result<Arc<IntWeights>, KernelError> {
        entry(&self.packed, key, make)
    }

    fn requant(
        &self,
        key: ValueId,
        make: impl FnOnce() -> Result<tflite::Requant, KernelError>,
    ) -> Result<Arc<tflite::Requant>, KernelError> {
        entry(&self.requant, key, make)
    }
}

/// The entry `key` of `map`, made on first use.
fn entry<K: std::hash::Hash + Eq, T>(
    map: &std::sync::Mutex<HashMap<K, Arc<T>>>,
    key: K,
    make: impl FnOnce() -> Result<T, KernelError>,
) -> Result<Arc<T>, KernelError> {
    // a panic elsewhere cannot leave a half-written entry: entries are whole Arcs
    let lock = || map.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(p) = lock().get(&key) {
        return Ok(p.clone());
    }
    let p = Arc::new(make()?);
    lock().insert(key, p.clone());
    Ok(p)
}

impl<'a> Arg<'a> {
    pub(crate) fn q(&self) -> Option<&'a QTensor> {
        match self {
            Arg::Q(q) => Some(q),
            Arg::Const(..) | Arg::Packed(..) => None,
        }
    }
}

/// Per-tensor annotation of a value (activations), if it has one.
pub fn activation_quant(q: Option<&Quant>) -> Option<&Quant> {
    q.filter(|q| {
        matches!(
            q.params,
            QuantParams::PerTensor { .. } | QuantParams::PowerOfTwo { .. }
        )
    })
}

/// Quantises a float tensor onto an activation annotation.
pub fn quantize_activation(
    t: &Tensor,
    q: &Quant,
    rounding: Rounding,
) -> Result<QTensor, KernelError> {
    let x = t
        .as_f32()
        .ok_or_else(|| format!("cannot quantise a {} tensor", t.dtype))?;
    let data = match (&q.params, rounding) {
        // TFLite's QUANTIZE of a whole tensor: vectors at every level, the same integers
        (QuantParams::PerTensor { .. }, Rounding::HalfAwayFromZero)
            if q.dtype != trellis_ir::DType::Bipolar =>
        {
            let (s, zp) = q.scale_zp(0);
            let (lo, hi) = q.range();
            let mut out = vec![0i32; x.len()];
            let bounds = ((lo - zp) as f32, (hi - zp) as f32);
            quantize_half_away(&mut out, x, s as f32, bounds, zp as i32);
            out
        }
        _ => q.quantize(x, &t.shape, rounding),
    };
    Ok(QTensor {
        shape: t.shape.clone(),
        data,
        q: q.clone(),
    })
}

crate::isa::by_level!(
    /// `out[i] = clamp(round(x[i] / s), lo, hi) + zp`, rounding half away from zero in
    /// f32 (NaN to 0): [`trellis_ir::Quant::quantize`]'s integers, with a rounding that
    /// vectorises (the truncation, and the exact remainder against one half).
    fn quantize_half_away(out: &mut [i32], x: &[f32], s: f32, bounds: (f32, f32), zp: i32) => quantize_half_away_body
);

#[inline(always)]
fn quantize_half_away_body(out: &mut [i32], x: &[f32], s: f32, (lo, hi): (f32, f32), zp: i32) {
    for (o, &v) in out.iter_mut().zip(x) {
        let y = v / s;
        let t = y.trunc();
        // y − t is exact; past 2^23 it is 0 (and NaN for infinities, which stay as they are)
        let r = if (y - t).abs() >= 0.5 {
            t + 1f32.copysign(y)
        } else {
            t
        };
        *o = r.clamp(lo, hi) as i32 + zp;
    }
}

/// Requantises integers onto another mapping as the target does (TFLite: a QUANTIZE
/// int8→int8 with a Q31 multiplier; DPU: a rounding shift).
pub(crate) fn requantize(x: &QTensor, to: &Quant, numerics: Numerics) -> QTensor {
    if x.q == *to {
        return x.clone();
    }
    let (lo, hi) = to.range();
    let data = match numerics {
        Numerics::Tflite => {
            let (si, zi) = x.scale_zp();
            let (so, zo) = to.scale_zp(0);
            let mut data = x.data.clone();
            rescale(
                &mut data,
                arith::Multiplier::new(si / so),
                -(zi as i32),
                zo,
                (lo, hi),
            );
            data
        }
        Numerics::Dpu => {
            let shift = fix_pos(&x.q) - fix_pos(to);
            x.data
                .iter()
                .map(|&v| arith::shift_round_half_up(v as i64, shift).clamp(lo, hi) as i32)
                .collect()
        }
    };
    QTensor {
        shape: x.shape.clone(),
        data,
        q: to.clone(),
    }
}

/// The fix position of a power-of-two annotation (0 for anything else).
pub(crate) fn fix_pos(q: &Quant) -> i32 {
    match q.params {
        QuantParams::PowerOfTwo { fix_pos } => fix_pos,
        _ => 0,
    }
}

/// Whether `numerics` has an integer kernel for node `n` as annotated (otherwise it runs in
/// float between a dequantise and a quantise). Nodes named in `keep_float` always run in
/// float.
pub fn has_integer_kernel(
    g: &Graph,
    n: NodeId,
    _numerics: Numerics,
    keep_float: &BTreeSet<String>,
) -> bool {
    let node = g.node(n);
    if keep_float.contains(&node.name) {
        return false;
    }
    let data_inputs_quantised = node.inputs.iter().all(|&i| {
        let v = g.value(i);
        v.constant().is_some() || activation_quant(v.quant.as_ref()).is_some()
    });
    let outputs_quantised = node
        .outputs
        .iter()
        .all(|&o| activation_quant(g.value(o).quant.as_ref()).is_some());
    if !(data_inputs_quantised && outputs_quantised) {
        return false;
    }
    let consts_ok = |slots: &[usize]| {
        slots.iter().all(|&s| {
            node.inputs
                .get(s)
                .is_none_or(|&i| g.value(i).constant().is_some())
        })
    };
    let annotated = |s: usize| {
        node.inputs
            .get(s)
            .is_some_and(|&i| g.value(i).quant.is_some())
    };
    let no_const_activations = node.inputs.iter().all(|&i| g.value(i).constant().is_none());
    match &node.op {
        Op::Conv(_) => {
            consts_ok(&[1, 2]) && annotated(1) && g.value(node.inputs[0]).constant().is_none()
        }
        Op::Gemm(gm) => {
            gm.alpha == 1.0
                && gm.beta == 1.0
                && !gm.trans_a
                && gm.trans_b
                && consts_ok(&[1, 2])
                && annotated(1)
                && g.value(node.inputs[0]).ty.rank() == 2
        }
        Op::MatMul => {
            consts_ok(&[1])
                && annotated(1)
                && g.value(node.inputs[1]).ty.rank() == 2
                && g.value(node.inputs[0]).ty.rank() == 2
        }
        Op::Binary(b) => {
            let arith = matches!(
                b,
                trellis_ir::BinaryOp::Add | trellis_ir::BinaryOp::Sub | trellis_ir::BinaryOp::Mul
            ) && node.inputs.iter().all(|&i| g.value(i).quant.is_some());
            // MAXIMUM / MINIMUM of activations (inputs requantised onto the output).
            let select = matches!(b, trellis_ir::BinaryOp::Max | trellis_ir::BinaryOp::Min)
                && no_const_activations;
            arith || select
        }
        // TFLite averages only the taps inside the image: a padded count_include_pad
        // window has no int8 TFLite kernel and runs in float.
        Op::AveragePool {
            pool,
            count_include_pad,
        } => {
            no_const_activations
                && !(_numerics == Numerics::Tflite
                    && *count_include_pad
                    && pool.pads.iter().any(|&p| p > 0))
        }
        Op::GlobalAveragePool => no_const_activations,
        Op::MaxPool(_)
        | Op::Reshape { .. }
        | Op::Transpose { .. }
        | Op::Slice { .. }
        | Op::Identity
        | Op::Split { .. }
        | Op::Concat { .. } => no_const_activations,
        Op::Pad { mode, .. } => *mode == trellis_ir::PadMode::Constant && no_const_activations,
        Op::Resize(r) => {
            (r.mode == trellis_ir::ResizeMode::Nearest
                || (_numerics == Numerics::Tflite
                    && matches!(
                        r.coord,
                        trellis_ir::CoordTransform::HalfPixel
                            | trellis_ir::CoordTransform::PytorchHalfPixel
                            | trellis_ir::CoordTransform::AlignCorners
                            | trellis_ir::CoordTransform::Asymmetric
                    )))
                && no_const_activations
        }
        op if op.is_elementwise_unary() => no_const_activations,
        _ => false,
    }
}

/// Nodes that run in float under `numerics` (kept in float, no integer kernel, or a value
/// left in float).
pub fn float_nodes(g: &Graph, numerics: Numerics, keep_float: &BTreeSet<String>) -> Vec<NodeId> {
    g.topo_order()
        .unwrap_or_default()
        .into_iter()
        .filter(|&n| !has_integer_kernel(g, n, numerics, keep_float))
        .collect()
}

/// Runs an annotated graph in a target's integer arithmetic. Inputs and outputs are f32;
/// nodes named in `keep_float` run in float; `observe` receives the real value
/// (dequantised where integer) of every graph input and node output.
pub fn run_integer(
    g: &Graph,
    numerics: Numerics,
    keep_float: &BTreeSet<String>,
    inputs: &[Tensor],
    observe: Observe<'_>,
) -> Result<Vec<Tensor>, InterpError> {
    integer_run(g, numerics, keep_float, inputs, observe, None, None)
}

/// [`run_integer`] with the weights' integers taken from (and put into) `cache`: the same
/// results, without quantising the weights again on every run.
pub fn run_integer_cached(
    g: &Graph,
    numerics: Numerics,
    keep_float: &BTreeSet<String>,
    inputs: &[Tensor],
    observe: Observe<'_>,
    cache: &WeightCache,
) -> Result<Vec<Tensor>, InterpError> {
    integer_run(g, numerics, keep_float, inputs, observe, None, Some(cache))
}

/// [`run_integer`], timing every node: the outputs and each node's wall time (its inputs
/// gathered, its kernel, its outputs stored), in execution order.
pub fn run_integer_profiled(
    g: &Graph,
    numerics: Numerics,
    keep_float: &BTreeSet<String>,
    inputs: &[Tensor],
    cache: Option<&WeightCache>,
) -> Result<(Vec<Tensor>, Vec<crate::NodeTime>), InterpError> {
    let mut times = Vec::new();
    let outs = integer_run(
        g,
        numerics,
        keep_float,
        inputs,
        None,
        Some(&mut times),
        cache,
    )?;
    Ok((outs, times))
}

fn integer_run(
    g: &Graph,
    numerics: Numerics,
    keep_float: &BTreeSet<String>,
    inputs: &[Tensor],
    mut observe: Observe<'_>,
    mut times: Option<&mut Vec<crate::NodeTime>>,
    cache: Option<&WeightCache>,
) -> Result<Vec<Tensor>, InterpError> {
    let (order, mut remaining) = crate::schedule(g, inputs)?;
    // an observer sees every value as computed apart, so nothing is fused for it
    let fused = if observe.is_none() {
        fused_activations(g, &order, numerics, keep_float)
    } else {
        HashMap::new()
    };
    // activations whose clamp their producer's requantisation applied
    let mut passed: BTreeSet<NodeId> = BTreeSet::new();
    let mut env: HashMap<ValueId, Slot> = HashMap::new();
    let rounding = numerics.activation_rounding();
    for (&v, t) in g.inputs().iter().zip(inputs) {
        let val = g.value(v);
        let slot = match activation_quant(val.quant.as_ref()) {
            Some(q) => Slot::Q(Arc::new(quantize_activation(t, q, rounding).map_err(
                |m| InterpError::Node {
                    node: val.name.clone(),
                    op: "Quantize".into(),
                    message: m.0,
                },
            )?)),
            None => Slot::F(Arc::new(t.clone())),
        };
        if let Some(obs) = observe.as_mut() {
            obs(v, &real(&slot));
        }
        env.insert(v, slot);
    }
    for &n in &order {
        let started = std::time::Instant::now();
        let node = g.node(n);
        let err = |message: KernelError| InterpError::Node {
            node: node.name.clone(),
            op: node.op.kind().to_string(),
            message: message.0,
        };
        let slots: Vec<Option<Slot>> = node
            .inputs
            .iter()
            .map(|&i| match &g.value(i).def {
                ValueDef::Const(_) => Ok(None),
                _ => env.get(&i).cloned().map(Some).ok_or_else(|| {
                    err(format!("value {:?} is read before it is computed", g.value(i).name).into())
                }),
            })
            .collect::<Result<_, _>>()?;
        let out_types: Vec<&TensorType> = node.outputs.iter().map(|&o| &g.value(o).ty).collect();
        let out_q: Vec<Option<&Quant>> = node
            .outputs
            .iter()
            .map(|&o| activation_quant(g.value(o).quant.as_ref()))
            .collect();
        let integer = has_integer_kernel(g, n, numerics, keep_float)
            && slots.iter().all(|s| !matches!(s, Some(Slot::F(_))));
        let outs: Vec<Slot> = if passed.remove(&n) {
            slots.into_iter().flatten().collect()
        } else if integer {
            // a weighted node's weights from the cache, packed on first use
            let packed = match (cache, &node.op) {
                (Some(c), Op::Conv(_) | Op::Gemm(_) | Op::MatMul) if node.inputs.len() > 1 => {
                    let wv = g.value(node.inputs[1]);
                    match (wv.constant(), wv.quant.as_ref()) {
                        (Some(t), Some(q)) => Some(
                            c.get((node.inputs[1], numerics), || {
                                Ok(IntWeights::new(
                                    &node.op,
                                    &weight_ints(t, q, numerics)?,
                                    &t.shape,
                                ))
                            })
                            .map_err(err)?,
                        ),
                        _ => None,
                    }
                }
                _ => None,
            };
            let args: Vec<Arg> = node
                .inputs
                .iter()
                .zip(&slots)
                .enumerate()
                .map(|(k, (&i, s))| match (s, &packed) {
                    (Some(Slot::Q(q)), _) => Arg::Q(q),
                    (_, Some(p)) if k == 1 => Arg::Packed(
                        g.value(i).constant().expect("constant input"),
                        g.value(i).quant.as_ref().expect("annotated weights"),
                        p,
                    ),
                    _ => Arg::Const(
                        g.value(i).constant().expect("constant input"),
                        g.value(i).quant.as_ref(),
                    ),
                })
                .collect();
            let oq: Vec<&Quant> = out_q.iter().map(|q| q.expect("annotated output")).collect();
            // a weighted node's requantisation from the cache, made on first use
            let rq = match (numerics, cache, &packed, &args[0]) {
                (Numerics::Tflite, Some(c), Some(p), Arg::Q(_)) => Some(
                    c.requant(node.outputs[0], || tflite::requant(&args, oq[0], p.rows))
                        .map_err(err)?,
                ),
                _ => None,
            };
            let res = match (numerics, fused.get(&n)) {
                // a weighted node with a fused activation's clamp, or its cached requantisation
                (Numerics::Tflite, f) if f.is_some() || rq.is_some() => {
                    let bounds = match f {
                        Some(&(m, bounds)) => {
                            passed.insert(m);
                            bounds
                        }
                        None => oq[0].range(),
                    };
                    Some(
                        tflite::weighted(
                            &node.op,
                            &args,
                            oq[0],
                            out_types[0],
                            bounds,
                            rq.as_deref(),
                        )
                        .map(|q| vec![q]),
                    )
                }
                (Numerics::Tflite, _) => tflite::kernel(&node.op, &args, &oq, &out_types),
                (Numerics::Dpu, _) => dpu::kernel(&node.op, &args, &oq, &out_types),
            };
            let res = match res {
                Some(r) => r,
                None => shared_kernel(&node.op, &args, &oq, &out_types, numerics),
            };
            res.map_err(err)?
                .into_iter()
                .map(|q| Slot::Q(Arc::new(q)))
                .collect()
        } else {
            // Float between a dequantise and a quantise.
            let floats: Vec<Arc<Tensor>> = node
                .inputs
                .iter()
                .zip(&slots)
                .map(|(&i, s)| match s {
                    Some(Slot::F(t)) => t.clone(),
                    Some(Slot::Q(q)) => Arc::new(q.dequantize()),
                    None => g.value(i).constant().expect("constant input").clone(),
                })
                .collect();
            let refs: Vec<&Tensor> = floats.iter().map(|t| t.as_ref()).collect();
            let outs = eval(&node.op, &refs, &out_types).map_err(err)?;
            outs.into_iter()
                .zip(&out_q)
                .map(|(t, q)| match q {
                    Some(q) => quantize_activation(&t, q, rounding).map(|q| Slot::Q(Arc::new(q))),
                    None => Ok(Slot::F(Arc::new(t))),
                })
                .collect::<Result<_, _>>()
                .map_err(err)?
        };
        for (&v, slot) in node.outputs.iter().zip(outs) {
            let shape = match &slot {
                Slot::F(t) => t.shape.clone(),
                Slot::Q(q) => q.shape.clone(),
            };
            if shape != g.value(v).ty.shape {
                return Err(err(format!(
                    "kernel produced shape {:?} for output {:?} typed {}",
                    shape,
                    g.value(v).name,
                    g.value(v).ty
                )
                .into()));
            }
            if let Some(obs) = observe.as_mut() {
                obs(v, &real(&slot));
            }
            env.insert(v, slot);
        }
        if let Some(t) = times.as_mut() {
            t.push(crate::NodeTime {
                node: n,
                time: started.elapsed(),
            });
        }
        for &i in &node.inputs {
            if let Some(r) = remaining.get_mut(&i) {
                *r -= 1;
                if *r == 0 {
                    env.remove(&i);
                }
            }
        }
    }
    g.outputs()
        .iter()
        .map(|o| match &g.value(*o).def {
            ValueDef::Const(t) => Ok((**t).clone()),
            _ => env.get(o).map(real).ok_or_else(|| {
                InterpError::Malformed(format!("output {:?} not computed", g.value(*o).name))
            }),
        })
        .collect()
}

/// The real value of a slot.
fn real(s: &Slot) -> Tensor {
    match s {
        Slot::F(t) => (**t).clone(),
        Slot::Q(q) => q.dequantize(),
    }
}

/// Kernels whose integer semantics both targets share: data movement (values copied,
/// the output requantised when its mapping differs), max pooling, nearest resize,
/// concatenation (each input requantised onto the output's mapping), and element-wise
/// activations through a table of every input integer.
fn shared_kernel(
    op: &Op,
    args: &[Arg],
    oq: &[&Quant],
    out: &[&TensorType],
    numerics: Numerics,
) -> Result<Vec<QTensor>, KernelError> {
    let x = args[0].q().ok_or("the first input must be an activation")?;
    let moved = |t: Tensor| requantize(&x.with_f32_ints(&t), oq[0], numerics);
    // the data-movement kernels run on the integers held exactly in f32
    let ints = || x.as_f32_ints();
    Ok(match op {
        Op::Concat { axis } => {
            let parts: Vec<std::borrow::Cow<QTensor>> = args
                .iter()
                .map(|a| {
                    let q = a.q().ok_or("concat of a constant")?;
                    Ok(if q.q == *oq[0] {
                        std::borrow::Cow::Borrowed(q)
                    } else {
                        std::borrow::Cow::Owned(requantize(q, oq[0], numerics))
                    })
                })
                .collect::<Result<_, KernelError>>()?;
            vec![concat_ints(&parts, *axis, out[0], oq[0])?]
        }
        Op::Split { axis, sizes } => crate::movement::split(&ints(), *axis, sizes)
            .into_iter()
            .zip(oq)
            .map(|(t, q)| requantize(&x.with_f32_ints(&t), q, numerics))
            .collect(),
        Op::Pad { pads, mode, value } => {
            // The pad value is the real value's integer on the input's grid (the zero
            // point for zero padding).
            let (s, zp) = x.scale_zp();
            let qv = numerics.activation_rounding().round(*value as f64 / s) + zp as f64;
            let t = crate::movement::pad(&ints(), pads, *mode, qv as f32, out[0])?.remove(0);
            vec![moved(t)]
        }
        Op::MaxPool(_)
        | Op::Reshape { .. }
        | Op::Transpose { .. }
        | Op::Slice { .. }
        | Op::Identity
        | Op::Resize(_) => {
            let t = eval(op, &[&ints()], out)?.remove(0);
            vec![moved(t)]
        }
        Op::Unary(trellis_ir::UnaryOp::Relu) | Op::Clip { .. } => {
            vec![clamp_activation(op, x, oq[0], numerics)]
        }
        Op::Binary(b @ (trellis_ir::BinaryOp::Max | trellis_ir::BinaryOp::Min)) => {
            let a = requantize(x, oq[0], numerics);
            let c = args[1]
                .q()
                .ok_or("the second input must be an activation")?;
            let c = requantize(c, oq[0], numerics);
            let data = broadcast_pairs(&a, &c, &out[0].shape)
                .map(|(u, v)| {
                    if *b == trellis_ir::BinaryOp::Max {
                        u.max(v)
                    } else {
                        u.min(v)
                    }
                })
                .collect();
            vec![QTensor {
                shape: out[0].shape.clone(),
                data,
                q: oq[0].clone(),
            }]
        }
        op if op.is_elementwise_unary() => vec![table(op, x, oq[0], numerics)?],
        other => return Err(format!("no integer kernel for {}", other.kind()).into()),
    })
}

/// RELU / RELU6 / Clip: requantise onto the output, then clamp to the quantised bounds
/// (`Quantize(f) = zp + round(f / scale)` in f32, as TFLite's activation range).
/// Integer activations of one mapping joined along `axis` into `out`.
fn concat_ints(
    parts: &[std::borrow::Cow<QTensor>],
    axis: usize,
    out: &TensorType,
    q: &Quant,
) -> Result<QTensor, KernelError> {
    if axis >= out.shape.len() {
        return Err(format!("concat axis {axis} is outside rank {}", out.shape.len()).into());
    }
    let outer: usize = out.shape[..axis].iter().product();
    // each part's run per outer index: its extent along the axis times the inner size
    let runs: Vec<usize> = parts
        .iter()
        .map(|p| p.data.len().checked_div(outer).unwrap_or(0))
        .collect();
    let total: usize = runs.iter().sum::<usize>() * outer;
    if total != trellis_ir::numel(&out.shape) {
        return Err(format!("concat parts do not fill {:?}", out.shape).into());
    }
    let mut data = Vec::with_capacity(total);
    for o in 0..outer {
        for (p, &r) in parts.iter().zip(&runs) {
            data.extend_from_slice(&p.data[o * r..][..r]);
        }
    }
    Ok(QTensor {
        shape: out.shape.clone(),
        data,
        q: q.clone(),
    })
}

fn clamp_activation(op: &Op, x: &QTensor, to: &Quant, numerics: Numerics) -> QTensor {
    let (qlo, qhi) = activation_bounds(op, to);
    // min then max, as ONNX's Clip (a minimum above the maximum gives the maximum)
    let mut y = requantize(x, to, numerics);
    clip(&mut y.data, qlo as i32, qhi as i32);
    y
}

/// The integer bounds of a ReLU (`op` any other) or Clip on the output mapping `to`, each
/// within the type's range.
fn activation_bounds(op: &Op, to: &Quant) -> (i64, i64) {
    let (lo_f, hi_f) = match *op {
        Op::Clip { min, max } => (min, max),
        _ => (0.0, f32::INFINITY),
    };
    let (s, zp) = to.scale_zp(0);
    let (lo, hi) = to.range();
    let qlo = if lo_f.is_finite() {
        (arith::quantize_bound(lo_f, s as f32, zp as i32) as i64).max(lo)
    } else {
        lo
    };
    let qhi = if hi_f.is_finite() {
        (arith::quantize_bound(hi_f, s as f32, zp as i32) as i64).min(hi)
    } else {
        hi
    };
    (qlo, qhi)
}

/// TFLite's fused activations: for each weighted node (convolution, `Gemm`, `MatMul`)
/// whose output only a ReLU or Clip reads, on the same mapping, that activation and its
/// bounds. The node's requantisation then clamps to those bounds and the activation passes
/// its input on: `clamp(clamp(v, lo, hi), qlo, qhi) = clamp(v, qlo, qhi)` for the type's
/// range `lo…hi` around the activation's `qlo ≤ qhi`, so the integers are those of the
/// two nodes run apart. Both nodes must have integer kernels; bounds that cross (a Clip
/// whose minimum is above its maximum) are left to the Clip.
fn fused_activations(
    g: &Graph,
    order: &[NodeId],
    numerics: Numerics,
    keep_float: &BTreeSet<String>,
) -> HashMap<NodeId, (NodeId, (i64, i64))> {
    let mut fused = HashMap::new();
    if numerics != Numerics::Tflite {
        return fused;
    }
    for &n in order {
        let node = g.node(n);
        if !matches!(node.op, Op::Conv(_) | Op::Gemm(_) | Op::MatMul) || node.outputs.len() != 1 {
            continue;
        }
        let v = node.outputs[0];
        let uses = g.uses(v);
        let &[(m, 0)] = uses.as_slice() else {
            continue;
        };
        let act = g.node(m);
        if !matches!(
            act.op,
            Op::Unary(trellis_ir::UnaryOp::Relu) | Op::Clip { .. }
        ) || act.inputs.len() != 1
            || g.outputs().contains(&v)
            || !has_integer_kernel(g, n, numerics, keep_float)
            || !has_integer_kernel(g, m, numerics, keep_float)
        {
            continue;
        }
        let (vq, mq) = (
            activation_quant(g.value(v).quant.as_ref()),
            activation_quant(g.value(act.outputs[0]).quant.as_ref()),
        );
        if let (Some(vq), Some(mq)) = (vq, mq)
            && vq == mq
        {
            let bounds = activation_bounds(&act.op, mq);
            if bounds.0 <= bounds.1 {
                fused.insert(n, (m, bounds));
            }
        }
    }
    fused
}

/// A function of one stored integer, tabulated over every integer of its type.
pub(crate) struct Table {
    lo: i32,
    values: Vec<i32>,
}

impl Table {
    /// The tabulated value of `v` (an integer of the table's type).
    #[inline(always)]
    pub(crate) fn get(&self, v: i32) -> i32 {
        self.values[(v - self.lo) as usize]
    }
}

/// `f` tabulated over the stored integers of an 8-bit annotation (`None` for wider ones).
pub(crate) fn tabulate(q: &Quant, f: impl Fn(i32) -> i32) -> Option<Table> {
    if !matches!(q.dtype, DType::I8 | DType::U8) {
        return None;
    }
    let (lo, hi) = q.range();
    Some(Table {
        lo: lo as i32,
        values: (lo as i32..=hi as i32).map(f).collect(),
    })
}

/// `f` of every element, through a table of `f` when the tensor is larger than its type's
/// range (the same values either way).
pub(crate) fn map_by_table(data: &[i32], q: &Quant, f: impl Fn(i32) -> i32) -> Vec<i32> {
    match tabulate(q, &f).filter(|t| t.values.len() < data.len()) {
        Some(t) => data.iter().map(|&v| t.get(v)).collect(),
        None => data.iter().map(|&v| f(v)).collect(),
    }
}

crate::isa::by_level!(
    /// `v = min(max(v, lo), hi)` for every element.
    fn clip(data: &mut [i32], lo: i32, hi: i32) => clip_body
);

#[inline(always)]
fn clip_body(data: &mut [i32], lo: i32, hi: i32) {
    for v in data {
        *v = (*v).max(lo).min(hi);
    }
}

crate::isa::by_level!(
    /// TFLite's requantisation of a run of int32 values, in place: `v = clamp(zp + m · (v +
    /// add))` with `m` applied in its double rounding, clamped to `range`.
    pub(crate) fn rescale(
        data: &mut [i32],
        m: arith::Multiplier,
        add: i32,
        zp: i64,
        range: (i64, i64),
    ) => rescale_body
);

/// [`arith::Multiplier::apply`] written without branches, so that it vectorises: the
/// left shift, `SaturatingRoundingDoublingHighMul` (its sign-dependent nudge and its
/// division toward zero are, together, `⌊(ab + 2^30) / 2^31⌋` for either sign), then
/// `RoundingDivideByPOT`. The saturating case of the high multiply needs a multiplier of
/// `i32::MIN`, which `Multiplier::new` never makes; such a multiplier (or a zero point
/// beyond ±2^30) takes the scalar definition. Past the product the lanes are 32-bit.
#[inline(always)]
fn rescale_body(data: &mut [i32], m: arith::Multiplier, add: i32, zp: i64, (lo, hi): (i64, i64)) {
    if m.q == i32::MIN || !(-31..=31).contains(&m.shift) || zp.abs() > 1 << 30 {
        for v in data {
            *v = (m.apply(v.wrapping_add(add)) as i64 + zp).clamp(lo, hi) as i32;
        }
        return;
    }
    let left = m.shift.max(0) as u32;
    let right = (-m.shift).max(0) as u32;
    let q = i64::from(m.q);
    let mask = ((1i64 << right) - 1) as i32;
    let half = mask >> 1;
    // past the product everything fits 32-bit lanes: the clamp range lies inside int32,
    // so a saturating add of the zero point clamps to the same value as in int64
    let zp = zp as i32;
    let (lo, hi) = (
        lo.max(i32::MIN.into()) as i32,
        hi.min(i32::MAX.into()) as i32,
    );
    for v in data {
        let x = v.wrapping_add(add).wrapping_shl(left);
        // the nudge of a negative product, one short of a half, then the division toward
        // zero: together the floor of (ab + 2^30) / 2^31, as for a positive one
        let high = ((i64::from(x) * q + (1 << 30)) >> 31) as i32;
        let up = i32::from((high & mask) > half + (high >> 31 & 1));
        *v = ((high >> right) + up).saturating_add(zp).clamp(lo, hi);
    }
}

/// An element-wise activation through a table over every input integer: dequantise in
/// f32, apply the op, quantise onto the output (the way TFLite evaluates LOGISTIC and
/// TANH on int8, and how a DPU's CPU fallback would).
fn table(op: &Op, x: &QTensor, to: &Quant, numerics: Numerics) -> Result<QTensor, KernelError> {
    let (lo, hi) = x.q.range();
    if hi - lo > 1 << 16 {
        return Err(format!("a table over {} input levels is too large", hi - lo + 1).into());
    }
    let (s, zp) = x.scale_zp();
    let inputs: Vec<f32> = (lo..=hi).map(|q| s as f32 * (q - zp) as f32).collect();
    let n = inputs.len();
    let ys = eval(
        op,
        &[&Tensor::from_f32(vec![n], inputs)],
        &[&TensorType::f32(vec![n])],
    )?;
    let lut = to.quantize(
        ys[0].as_f32().unwrap(),
        &[n],
        numerics.activation_rounding(),
    );
    Ok(QTensor {
        shape: x.shape.clone(),
        data: x
            .data
            .iter()
            .map(|&v| lut[(v as i64 - lo) as usize])
            .collect(),
        q: to.clone(),
    })
}

/// Integer weights of a constant: its annotation applied with the weight rounding.
pub fn weight_ints(t: &Tensor, q: &Quant, numerics: Numerics) -> Result<Vec<i32>, KernelError> {
    let x = t
        .as_f32()
        .ok_or_else(|| format!("weights must be f32, got {}", t.dtype))?;
    Ok(q.quantize(x, &t.shape, numerics.weight_rounding()))
}

/// Index of `i` in a tensor read as broadcast to `out` (row-major), given its
/// [`trellis_ir::broadcast_strides`].
fn broadcast_source(i: usize, strides: &[usize], out: &[usize]) -> usize {
    let mut rem = i;
    let mut idx = 0;
    for d in (0..out.len()).rev() {
        let c = rem % out[d];
        rem /= out[d];
        idx += c * strides[d];
    }
    idx
}

/// The sum of the in-image taps of every pooling window and their count, for a
/// `[N, C, H, W]` activation and an output of `oh × ow` windows.
pub(crate) fn window_sums(
    x: &QTensor,
    (oh, ow): (usize, usize),
    kernel: [usize; 2],
    strides: [usize; 2],
    pads: [usize; 2],
) -> Vec<(i64, usize)> {
    let (n, c, h, w) = (x.shape[0], x.shape[1], x.shape[2], x.shape[3]);
    let mut out = Vec::with_capacity(n * c * oh * ow);
    for p in 0..n * c {
        let plane = &x.data[p * h * w..][..h * w];
        for oy in 0..oh {
            for ox in 0..ow {
                let y0 = (oy * strides[0]) as isize - pads[0] as isize;
                let x0 = (ox * strides[1]) as isize - pads[1] as isize;
                let (ys, ye) = (y0.max(0), (y0 + kernel[0] as isize).min(h as isize));
                let (xs, xe) = (x0.max(0), (x0 + kernel[1] as isize).min(w as isize));
                let mut sum = 0i64;
                for iy in ys..ye {
                    for ix in xs..xe {
                        sum += plane[iy as usize * w + ix as usize] as i64;
                    }
                }
                out.push((sum, ((ye - ys) * (xe - xs)).max(0) as usize));
            }
        }
    }
    out
}

/// Element `i` of a broadcast binary op over two integer operands.
pub(crate) fn broadcast_pairs<'a>(
    a: &'a QTensor,
    b: &'a QTensor,
    out: &'a [usize],
) -> impl Iterator<Item = (i32, i32)> + 'a {
    let (sa, sb) = (
        trellis_ir::broadcast_strides(&a.shape, out),
        trellis_ir::broadcast_strides(&b.shape, out),
    );
    let same = a.shape == out && b.shape == out;
    (0..trellis_ir::numel(out)).map(move |i| {
        if same {
            (a.data[i], b.data[i])
        } else {
            (
                a.data[broadcast_source(i, &sa, out)],
                b.data[broadcast_source(i, &sb, out)],
            )
        }
    })
}

/// Storage type checks shared by the kernels: 8-bit activations only.
pub(crate) fn require_8bit(q: &Quant) -> Result<(), KernelError> {
    match q.dtype {
        DType::I8 | DType::U8 => Ok(()),
        d => Err(format!("8-bit kernels cannot compute {d} activations").into()),
    }
}

/// `Σ w·(x − zp_x)` for every output of a Conv, Gemm (weights `[N,K]`, transB) or MatMul
/// (weights `[K,N]`); padding contributes nothing (TFLite skips taps outside the image,
/// the DPU pads with zero, which is its zero point). Each run of sums of output channel
/// `c` is passed through `finish(c, run)` as soon as it is complete.
pub(crate) fn accumulate(
    op: &Op,
    x: &QTensor,
    w: &IntWeights,
    w_shape: &[usize],
    out: &TensorType,
    finish: crate::igemm::Finish,
) -> Result<Vec<i32>, KernelError> {
    let (_, zp) = x.scale_zp();
    match op {
        Op::Conv(c) => accum::conv(
            c,
            &x.data,
            zp,
            &x.shape,
            w,
            w_shape,
            (out.shape[2], out.shape[3]),
            finish,
        ),
        // `w` holds one row per output channel for both ([`IntWeights`])
        Op::Gemm(_) | Op::MatMul => {
            if x.shape.len() != 2 || x.shape[1] != w.k {
                return Err(
                    format!("a {:?} input cannot meet weights of depth {}", x.shape, w.k).into(),
                );
            }
            accum::matmul(&x.data, zp, x.shape[0], w, finish)
        }
        other => Err(format!("{} has no weights to accumulate", other.kind()).into()),
    }
}

/// The scale of each of `channels` output channels of a weight annotation.
pub fn channel_scales(q: &Quant, channels: usize) -> Vec<f64> {
    match &q.params {
        QuantParams::PerAxis { scales, .. } => scales.iter().map(|&s| s as f64).collect(),
        _ => vec![q.scale_zp(0).0; channels],
    }
}

/// The weight argument of a weighted op, quantised.
pub(crate) fn weights<'a>(
    op: &Op,
    args: &'a [Arg],
    numerics: Numerics,
) -> Result<(std::borrow::Cow<'a, IntWeights>, &'a Tensor, &'a Quant), KernelError> {
    let (t, q) = weight_annotation(args)?;
    Ok(match args.get(1) {
        Some(Arg::Packed(_, _, w)) => (std::borrow::Cow::Borrowed(*w), t, q),
        _ => (
            std::borrow::Cow::Owned(IntWeights::new(op, &weight_ints(t, q, numerics)?, &t.shape)),
            t,
            q,
        ),
    })
}

/// A weighted op's weight tensor and its annotation.
pub(crate) fn weight_annotation<'a>(
    args: &'a [Arg],
) -> Result<(&'a Tensor, &'a Quant), KernelError> {
    match args.get(1) {
        Some(Arg::Packed(t, q, _) | Arg::Const(t, Some(q))) => Ok((t, q)),
        _ => Err("the weights must be an annotated constant".into()),
    }
}

/// The optional bias of a weighted op as f32 values, one per output channel.
pub(crate) fn bias_values<'a>(args: &'a [Arg], channels: usize) -> Result<Bias<'a>, KernelError> {
    match args.get(2) {
        None => Ok(None),
        Some(Arg::Const(t, q)) => bias_of(t, *q, channels),
        Some(Arg::Packed(t, q, _)) => bias_of(t, Some(*q), channels),
        Some(Arg::Q(_)) => Err("the bias must be a constant".into()),
    }
}

fn bias_of<'a>(
    t: &'a Tensor,
    q: Option<&'a Quant>,
    channels: usize,
) -> Result<Bias<'a>, KernelError> {
    let b = t.as_f32().ok_or("the bias must be f32")?;
    if b.len() != channels {
        return Err(format!("the bias has {} values for {channels} channels", b.len()).into());
    }
    Ok(Some((b, q)))
}

/// TFLite's int32 bias: `round(b / (input_scale · weight_scale[c]))`, half away from zero,
/// saturated to int32. The TFLite writer stores exactly these integers.
pub fn tflite_bias(b: &[f32], input_scale: f32, weight_scales: &[f64]) -> Vec<i32> {
    b.iter()
        .zip(weight_scales)
        .map(|(&v, &ws)| {
            let s = input_scale as f64 * ws;
            (v as f64 / s)
                .round()
                .clamp(i32::MIN as f64, i32::MAX as f64) as i32
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use trellis_ir::{Conv, QuantParams, UnaryOp};

    /// The vectorised QUANTIZE of a whole tensor gives [`Quant::quantize`]'s integers at
    /// every level: ties of both signs, values past 2^23, just under a half, the clamps,
    /// negative zero, infinities and NaN, on int8 and uint8.
    #[test]
    fn vector_quantise_is_the_definition() {
        let mut x: Vec<f32> = (-400..400).map(|i| i as f32 * 0.125).collect();
        x.extend([
            0.49999997,
            -0.49999997,
            2.5,
            -2.5,
            1.5e7,
            -9.0e6 - 0.5,
            -0.0,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
            1e30,
            -1e30,
        ]);
        let t = Tensor::from_f32(vec![x.len()], x.clone());
        for (dtype, scale, zero_point) in [(DType::I8, 0.25f32, -3), (DType::U8, 0.1, 128)] {
            let q = Quant {
                dtype,
                params: QuantParams::PerTensor { scale, zero_point },
            };
            let want = q.quantize(&x, &t.shape, Rounding::HalfAwayFromZero);
            for level in crate::isa::available() {
                let got = crate::isa::with_cap(level, || {
                    quantize_activation(&t, &q, Rounding::HalfAwayFromZero).unwrap()
                });
                assert_eq!(got.data, want, "{level}: {dtype}");
            }
        }
    }

    fn q(scale: f32, zero_point: i32) -> Quant {
        Quant::i8(QuantParams::PerTensor { scale, zero_point })
    }

    /// The vectorised requantisation is TFLite's `MultiplyByQuantizedMultiplier`, value
    /// for value at every level: multipliers with left and right shifts (and the
    /// largest ones), extreme and random accumulators, offsets that wrap.
    #[test]
    fn rescale_is_the_scalar_definition() {
        let mut seed = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed
        };
        let mut values: Vec<i32> = vec![i32::MIN, i32::MIN + 1, -1, 0, 1, i32::MAX - 1, i32::MAX];
        values.extend((0..3000).map(|k| {
            let r = next() as i32;
            // small accumulators too, where the rounding of ties shows
            if k % 2 == 0 { r >> (k % 31) } else { r }
        }));
        let reals = [
            1e-6,
            0.0003,
            0.00712,
            0.25,
            0.5,
            0.999_999_9,
            1.0,
            1.7,
            3.0,
            1000.5,
            123456.0,
        ];
        for &real in &reals {
            for (add, zp, range) in [
                (0, 0, (-128, 127)),
                (-37, 5, (-128, 127)),
                (i32::MAX, -3, (i64::from(i32::MIN), i64::from(i32::MAX))),
                // uint8, and sums past int32 once the zero point is added
                (11, 128, (0, 255)),
                (0, 1 << 20, (i64::from(i32::MIN), i64::from(i32::MAX))),
                (0, -(1 << 20), (i64::from(i32::MIN), i64::from(i32::MAX))),
            ] {
                let m = arith::Multiplier::new(real);
                let want: Vec<i32> = values
                    .iter()
                    .map(|&v| {
                        (m.apply(v.wrapping_add(add)) as i64 + zp).clamp(range.0, range.1) as i32
                    })
                    .collect();
                for level in crate::isa::available() {
                    let mut got = values.clone();
                    crate::isa::with_cap(level, || rescale(&mut got, m, add, zp, range));
                    assert_eq!(got, want, "{level}: {real} {add} {zp}");
                }
            }
        }
    }

    /// Convolutions followed by ReLU6, ReLU and a Clip whose bounds lie outside the int8
    /// grid, one of them with a second reader (not fused), one activation on another
    /// mapping (not fused): the fused run (no observer) gives the integers of the nodes run
    /// apart (an observer turns fusion off). Without the clamp in the requantisation the
    /// outputs differ, so the comparison sees what fusion does.
    #[test]
    fn fused_activations_change_no_integer() {
        let mut g = Graph::new("fused");
        let x = g.add_input("x", TensorType::f32(vec![1, 3, 9, 9]));
        g.value_mut(x).quant = Some(q(0.05, -3));
        let mut rng = 0x2545_f491_4f6c_dd1du64;
        let mut next = move || {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            (rng >> 40) as f32 / (1u64 << 24) as f32 - 0.5
        };
        let mut v = x;
        let mut channels = 3;
        let acts = [
            (Op::Clip { min: 0.0, max: 6.0 }, q(0.04, -20)),
            (Op::Unary(UnaryOp::Relu), q(0.03, -128)),
            (
                Op::Clip {
                    min: -400.0,
                    max: 400.0,
                },
                q(0.05, 2),
            ),
            (Op::Unary(UnaryOp::Relu), q(0.06, -128)),
        ];
        let mut outputs = Vec::new();
        for (k, (act, oq)) in acts.into_iter().enumerate() {
            let co = 6;
            let n = co * channels * 9;
            let w = g.add_const(
                format!("w{k}"),
                Tensor::from_f32(vec![co, channels, 3, 3], (0..n).map(|_| next()).collect()),
            );
            g.value_mut(w).quant = Some(Quant::i8(QuantParams::PerAxis {
                axis: 0,
                scales: (0..co)
                    .map(|c| 0.5 / 127.0 * (1.0 + c as f32 / 4.0))
                    .collect(),
                zero_points: vec![0; co],
            }));
            let conv = Op::Conv(Conv {
                kernel: [3, 3],
                strides: [1, 1],
                pads: [1; 4],
                dilations: [1, 1],
                group: 1,
            });
            let (_, c) = g
                .add_node(format!("conv{k}"), conv, vec![v, w], vec![format!("c{k}")])
                .unwrap();
            g.value_mut(c[0]).quant = Some(oq.clone());
            let (_, y) = g
                .add_node(format!("act{k}"), act, vec![c[0]], vec![format!("y{k}")])
                .unwrap();
            // the third activation is on another mapping: requantised, not fused
            g.value_mut(y[0]).quant = Some(if k == 3 { q(0.07, -128) } else { oq });
            if k == 1 {
                // a second reader of the convolution's output
                outputs.push(c[0]);
            }
            v = y[0];
            channels = co;
        }
        g.add_output(v);
        for o in outputs {
            g.add_output(o);
        }
        let keep = BTreeSet::new();
        let order = g.topo_order().unwrap();
        let fused = fused_activations(&g, &order, Numerics::Tflite, &keep);
        let name = |n: &NodeId| g.node(*n).name.clone();
        let mut names: Vec<String> = fused.keys().map(name).collect();
        names.sort();
        assert_eq!(names, ["conv0", "conv2"]);
        let input = Tensor::from_f32(vec![1, 3, 9, 9], (0..243).map(|_| 8.0 * next()).collect());
        let quiet = |_: ValueId, _: &Tensor| {};
        let mut observer = quiet;
        let apart = run_integer(
            &g,
            Numerics::Tflite,
            &keep,
            std::slice::from_ref(&input),
            Some(&mut observer),
        )
        .unwrap();
        let fast = run_integer(&g, Numerics::Tflite, &keep, &[input], None).unwrap();
        assert_eq!(apart.len(), fast.len());
        for (a, b) in apart.iter().zip(&fast) {
            let (a, b) = (a.as_f32().unwrap(), b.as_f32().unwrap());
            assert!(a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()));
        }
    }
}
