//! # trellis-interp — the reference interpreter
//!
//! Executes a [`trellis_ir::Graph`] in FP32, node by node in the graph's deterministic
//! topological order. It is the FP32 reference every backend is compared against and the
//! engine of calibration: [`run_observed`] hands every intermediate value to a callback.
//!
//! Kernels live one family per module: [`conv`] (im2col over our SGEMM, direct depthwise,
//! col2im transposed convolution), [`linalg`] (Gemm, MatMul),
//! [`pool`], [`elementwise`], [`reduce`] (reductions, softmax, normalisation) and
//! [`movement`] (reshape, transpose, concat, slice, pad, gather, resize …).
//! Work is spread with rayon across the current thread pool; a caller picks the thread
//! count by running inside its own pool.
//!
//! Results are the same bits on every machine: every output element is computed by one
//! fixed sequence of IEEE operations whatever the thread count and whatever the
//! instruction set the CPU offers ([`isa`]; `TRELLIS_ISA` caps it). Reductions run in one
//! order along their axis and are never split between threads or vector lanes; no multiply
//! is fused into an add; transcendental functions come from the pure-Rust `libm` (one
//! implementation on every CPU and operating system, where the C library picks a variant
//! by CPU).
//!
//! Intermediate values are freed after their last use, so memory follows the widest
//! point of the graph, not its length.

pub mod conv;
pub mod elementwise;
pub mod fp16;
mod gemm;
mod igemm;
pub mod isa;
pub mod linalg;
mod mac;
pub mod memory;
pub mod movement;
pub mod pool;
pub mod qonnx;
pub mod quant;
pub mod reduce;

use std::collections::HashMap;
use std::sync::Arc;
use trellis_ir::{Graph, NodeId, Op, Tensor, TensorType, ValueDef, ValueId};

/// Why a run failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InterpError {
    /// Wrong number of inputs supplied.
    #[error("the graph has {expected} inputs but {got} were given")]
    InputCount {
        /// Inputs the graph declares.
        expected: usize,
        /// Inputs supplied.
        got: usize,
    },
    /// An input does not have the declared type.
    #[error("input {name:?} must be {expected} but is {got}")]
    InputType {
        /// Input name.
        name: String,
        /// Declared type.
        expected: TensorType,
        /// Supplied type.
        got: TensorType,
    },
    /// A node could not be executed.
    #[error("node {node:?} ({op}): {message}")]
    Node {
        /// Node name.
        node: String,
        /// Op kind.
        op: String,
        /// What went wrong.
        message: String,
    },
    /// The graph is cyclic or references a removed value.
    #[error("the graph cannot be scheduled: {0}")]
    Malformed(String),
    /// Running the graph would need more memory than the budget allows.
    #[error("the run needs about {need}, more than the memory budget of {budget} (--max-memory)")]
    Memory {
        /// The estimate, in words ([`memory::MemoryNeed`]'s display).
        need: String,
        /// The budget, in words.
        budget: String,
    },
}

/// Why a kernel cannot compute: its inputs do not fit the op (a verified graph never gets
/// here; the message names what does not fit).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct KernelError(pub String);

impl From<String> for KernelError {
    fn from(s: String) -> Self {
        KernelError(s)
    }
}

impl From<&str> for KernelError {
    fn from(s: &str) -> Self {
        KernelError(s.to_string())
    }
}

/// Result of one kernel: output tensors or why not.
pub type KernelResult = Result<Vec<Tensor>, KernelError>;

/// Runs the graph on `inputs` (in graph-input order) and returns the graph outputs.
///
/// An element-wise activation that is the only reader of a node's output is applied to
/// that output in place as soon as it is computed — by a float convolution in its own
/// epilogue, with the bias ([`conv::conv_then`]) — since the intermediate is never observed
/// here; that saves a pass over memory, and the arithmetic is the same.
pub fn run(g: &Graph, inputs: &[Tensor]) -> Result<Vec<Tensor>, InterpError> {
    execute(g, inputs, None)
}

/// Runs the graph, calling `observe(value, tensor)` for every graph input and every node
/// output as soon as it is computed (constants are not reported).
pub fn run_observed(
    g: &Graph,
    inputs: &[Tensor],
    observe: &mut dyn FnMut(ValueId, &Tensor),
) -> Result<Vec<Tensor>, InterpError> {
    execute(g, inputs, Some(&mut |v, t: &mut Tensor| observe(v, t)))
}

/// Runs the graph, letting `hook(value, tensor)` rewrite every graph input and node output
/// as soon as it is computed and before any reader sees it (constants are not passed).
/// This is how quantisation is simulated: the hook rounds a value onto its integer grid.
pub fn run_hooked(
    g: &Graph,
    inputs: &[Tensor],
    hook: &mut dyn FnMut(ValueId, &mut Tensor),
) -> Result<Vec<Tensor>, InterpError> {
    execute(g, inputs, Some(hook))
}

/// Checks the inputs' count and types and returns the execution order and, per value, how many reads
/// remain (so each intermediate is dropped after its last reader).
pub(crate) fn schedule(
    g: &Graph,
    inputs: &[Tensor],
) -> Result<(Vec<NodeId>, HashMap<ValueId, usize>), InterpError> {
    if inputs.len() != g.inputs().len() {
        return Err(InterpError::InputCount {
            expected: g.inputs().len(),
            got: inputs.len(),
        });
    }
    for (&v, t) in g.inputs().iter().zip(inputs) {
        let val = g.value(v);
        if t.ty() != val.ty {
            return Err(InterpError::InputType {
                name: val.name.clone(),
                expected: val.ty.clone(),
                got: t.ty(),
            });
        }
    }
    memory::check_budget(g)?;
    let order = g.topo_order().map_err(|n| {
        InterpError::Malformed(format!("node {:?} lies on a cycle", g.node(n).name))
    })?;
    let mut remaining: HashMap<ValueId, usize> = HashMap::new();
    for &n in &order {
        for &i in &g.node(n).inputs {
            *remaining.entry(i).or_default() += 1;
        }
    }
    for &o in g.outputs() {
        *remaining.entry(o).or_default() += 1;
    }
    Ok((order, remaining))
}

/// For each node whose single output is read only by an element-wise activation (and is
/// not a graph output), that activation node.
fn fusable_activations(g: &Graph, order: &[NodeId]) -> HashMap<NodeId, NodeId> {
    let mut readers: HashMap<ValueId, Vec<NodeId>> = HashMap::new();
    for &n in order {
        for &i in &g.node(n).inputs {
            readers.entry(i).or_default().push(n);
        }
    }
    let mut fused = HashMap::new();
    for &n in order {
        let node = g.node(n);
        let [o] = node.outputs[..] else { continue };
        if g.outputs().contains(&o) || g.value(o).ty.dtype != trellis_ir::DType::F32 {
            continue;
        }
        if let Some([r]) = readers.get(&o).map(|v| &v[..])
            && g.node(*r).op.is_elementwise_unary()
            && g.node(*r).op != Op::Unary(trellis_ir::UnaryOp::Not)
        {
            fused.insert(n, *r);
        }
    }
    fused
}

/// A callback receiving (and possibly rewriting) every computed value.
type Observer<'a> = &'a mut dyn FnMut(ValueId, &mut Tensor);

fn execute(
    g: &Graph,
    inputs: &[Tensor],
    mut observe: Option<Observer<'_>>,
) -> Result<Vec<Tensor>, InterpError> {
    let (order, mut remaining) = schedule(g, inputs)?;
    let mut env: HashMap<ValueId, Arc<Tensor>> = HashMap::new();
    for (&v, t) in g.inputs().iter().zip(inputs) {
        let mut t = t.clone();
        if let Some(obs) = observe.as_mut() {
            obs(v, &mut t);
        }
        env.insert(v, Arc::new(t));
    }
    let fused = if observe.is_none() {
        fusable_activations(g, &order)
    } else {
        HashMap::new()
    };
    let mut skip: std::collections::HashSet<NodeId> = std::collections::HashSet::new();
    let mut no_observer = |_: ValueId, _: &mut Tensor| {};
    for &n in &order {
        if skip.contains(&n) {
            continue;
        }
        let obs: &mut dyn FnMut(ValueId, &mut Tensor) = match observe.as_mut() {
            Some(o) => *o,
            None => &mut no_observer,
        };
        let act = fused.get(&n).copied();
        run_node(g, n, act, &mut env, &mut remaining, obs)?;
        if let Some(a) = act {
            skip.insert(a);
        }
    }
    g.outputs()
        .iter()
        .map(|o| {
            fetch(g, &env, *o)
                .map(|t| (*t).clone())
                .map_err(|e| InterpError::Malformed(e.0))
        })
        .collect()
}

/// Time spent in one node.
#[derive(Clone, Debug)]
pub struct NodeTime {
    /// The node.
    pub node: NodeId,
    /// Wall time from the previous value's arrival to this node's first output.
    pub time: std::time::Duration,
}

/// Runs the graph and times every node through [`run_observed`]. Returns the outputs and
/// the per-node times in execution order.
pub fn run_profiled(
    g: &Graph,
    inputs: &[Tensor],
) -> Result<(Vec<Tensor>, Vec<NodeTime>), InterpError> {
    let mut arrived: HashMap<ValueId, std::time::Duration> = HashMap::new();
    let mut last = std::time::Instant::now();
    let outs = run_observed(g, inputs, &mut |v, _| {
        arrived.insert(v, last.elapsed());
        last = std::time::Instant::now();
    })?;
    let order = g
        .topo_order()
        .map_err(|_| InterpError::Malformed("cyclic graph".into()))?;
    let times = order
        .into_iter()
        .filter_map(|n| {
            arrived
                .get(&g.node(n).outputs[0])
                .map(|&time| NodeTime { node: n, time })
        })
        .collect();
    Ok((outs, times))
}

fn fetch(
    g: &Graph,
    env: &HashMap<ValueId, Arc<Tensor>>,
    v: ValueId,
) -> Result<Arc<Tensor>, KernelError> {
    match &g.value(v).def {
        ValueDef::Const(t) => Ok(t.clone()),
        _ => env.get(&v).cloned().ok_or_else(|| {
            format!("value {:?} is read before it is computed", g.value(v).name).into()
        }),
    }
}

fn run_node(
    g: &Graph,
    n: NodeId,
    fused: Option<NodeId>,
    env: &mut HashMap<ValueId, Arc<Tensor>>,
    remaining: &mut HashMap<ValueId, usize>,
    observe: &mut dyn FnMut(ValueId, &mut Tensor),
) -> Result<(), InterpError> {
    let node = g.node(n);
    let err = |message: KernelError| InterpError::Node {
        node: node.name.clone(),
        op: node.op.kind().to_string(),
        message: message.0,
    };
    let mut args: Vec<Arc<Tensor>> = node
        .inputs
        .iter()
        .map(|&i| fetch(g, env, i))
        .collect::<Result<_, _>>()
        .map_err(err)?;
    let out_types: Vec<&TensorType> = node.outputs.iter().map(|&o| &g.value(o).ty).collect();
    // Element-wise ops overwrite their first input when this node is its last reader.
    let first = node.inputs[0];
    let last_reader = remaining.get(&first) == Some(&1) && !node.inputs[1..].contains(&first);
    let mut in_place = None;
    if last_reader && matches!(g.value(first).def, ValueDef::Node { .. }) {
        env.remove(&first);
        if let Ok(mut owned) = Arc::try_unwrap(args.remove(0)) {
            let done = match &node.op {
                Op::Binary(b) => elementwise::binary_inplace(*b, &mut owned, &args[0]),
                op => op.is_elementwise_unary() && elementwise::apply_inplace(op, &mut owned),
            };
            if done && owned.ty() == *out_types[0] {
                in_place = Some(owned);
            } else {
                args.insert(0, Arc::new(owned));
            }
        } else {
            return Err(err("an intermediate value is still shared".into()));
        }
    }
    // A float convolution applies a fused activation in its own epilogue.
    let mut applied = false;
    let outs = match in_place {
        Some(t) => vec![t],
        None => {
            let refs: Vec<&Tensor> = args.iter().map(|a| a.as_ref()).collect();
            match (&node.op, fused) {
                (Op::Conv(c), Some(a))
                    if refs.iter().all(|t| t.dtype == trellis_ir::DType::F32) =>
                {
                    applied = true;
                    conv::conv_then(c, &refs, out_types[0], Some(&g.node(a).op)).map_err(err)?
                }
                _ => eval(&node.op, &refs, &out_types).map_err(err)?,
            }
        }
    };
    drop(args);
    // A fused activation overwrites this node's output and stands in for its own node.
    let (outputs, outs) = match fused {
        Some(a) => {
            let mut outs = outs;
            let act = g.node(a);
            if !(applied || outs.len() == 1 && elementwise::apply_inplace(&act.op, &mut outs[0])) {
                return Err(err(
                    format!("cannot fuse {} into this node", act.op.kind()).into()
                ));
            }
            (act.outputs.clone(), outs)
        }
        None => (node.outputs.clone(), outs),
    };
    for (&v, mut t) in outputs.iter().zip(outs) {
        if t.ty() != g.value(v).ty {
            return Err(err(format!(
                "kernel produced {} for output {:?} typed {}",
                t.ty(),
                g.value(v).name,
                g.value(v).ty
            )
            .into()));
        }
        observe(v, &mut t);
        env.insert(v, Arc::new(t));
    }
    for &i in &node.inputs {
        if let Some(r) = remaining.get_mut(&i) {
            *r -= 1;
            if *r == 0 {
                env.remove(&i);
            }
        }
    }
    Ok(())
}

/// Executes one op on concrete inputs. `out` gives the output types shape inference
/// assigned (kernels use them for sizes).
pub fn eval(op: &Op, x: &[&Tensor], out: &[&TensorType]) -> KernelResult {
    match op {
        Op::Conv(c) => conv::conv(c, x, out[0]),
        Op::ConvTranspose(c) => conv::conv_transpose(c, x, out[0]),
        Op::BatchNorm { epsilon } => reduce::batch_norm(*epsilon, x),
        Op::Unary(u) => elementwise::unary(*u, x[0]),
        Op::Clip { .. }
        | Op::LeakyRelu { .. }
        | Op::HardSigmoid { .. }
        | Op::Elu { .. }
        | Op::Selu { .. } => elementwise::activation(op, x[0]),
        Op::PRelu => elementwise::prelu(x[0], x[1]),
        Op::Binary(b) => elementwise::binary(*b, x[0], x[1], out[0]),
        Op::Where => elementwise::where_(x[0], x[1], x[2], out[0]),
        Op::MaxPool(p) => pool::max_pool(p, x[0], out[0]),
        Op::AveragePool {
            pool,
            count_include_pad,
        } => pool::avg_pool(pool, *count_include_pad, x[0], out[0]),
        Op::GlobalAveragePool => pool::global(false, x[0]),
        Op::GlobalMaxPool => pool::global(true, x[0]),
        Op::Gemm(gm) => linalg::gemm(gm, x, out[0]),
        Op::MatMul => linalg::matmul(x[0], x[1], out[0]),
        Op::Reshape { shape } => Ok(vec![x[0].reshaped(shape.clone()).ok_or("bad reshape")?]),
        Op::Identity => Ok(vec![x[0].clone()]),
        Op::Cast { to } => Ok(vec![x[0].cast(*to)]),
        Op::Transpose { perm } => Ok(vec![movement::transpose(x[0], perm)]),
        Op::Concat { axis } => movement::concat(x, *axis, out[0]),
        Op::Split { axis, sizes } => Ok(movement::split(x[0], *axis, sizes)),
        Op::Slice { axes } => Ok(vec![movement::slice(x[0], axes, out[0])]),
        Op::Pad { pads, mode, value } => movement::pad(x[0], pads, *mode, *value, out[0]),
        Op::Resize(r) => movement::resize(r, x[0]),
        Op::Gather {
            axis,
            indices,
            indices_shape,
        } => Ok(vec![movement::gather(x[0], *axis, indices, indices_shape)]),
        Op::Expand { .. } => Ok(vec![movement::broadcast_to(x[0], &out[0].shape)]),
        Op::Tile { repeats } => Ok(vec![movement::tile(x[0], repeats)]),
        Op::Softmax { axis } => reduce::softmax(x[0], *axis, false),
        Op::LogSoftmax { axis } => reduce::softmax(x[0], *axis, true),
        Op::Reduce { op, axes, .. } => reduce::reduce(*op, x[0], axes, out[0]),
        Op::ArgMax { axis, .. } => reduce::argmax(x[0], *axis, out[0]),
        Op::Quant(q) => qonnx::int_quant(q, x),
        Op::BipolarQuant => qonnx::bipolar_quant(x),
        Op::Trunc(t) => qonnx::trunc(t, x),
        Op::MultiThreshold(m) => qonnx::multithreshold(m, x),
        Op::Im2Col(c) => qonnx::im2col(c, x[0], out[0]),
        Op::MaxPoolNhwc(p) => qonnx::max_pool_nhwc(p, x[0], out[0]),
        Op::XnorPopcountMatMul => qonnx::xnor_popcount(x[0], x[1]),
        Op::GlobalAccPool => qonnx::global_acc_pool(x[0]),
        Op::TopK {
            k, axis, largest, ..
        } => qonnx::top_k(x[0], *k, *axis, *largest),
    }
}

/// The f32 data of a kernel argument, or an error naming the dtype.
pub(crate) fn f32s(t: &Tensor) -> Result<&[f32], KernelError> {
    t.as_f32()
        .ok_or_else(|| format!("the interpreter computes in f32, got a {} tensor", t.dtype).into())
}

/// [`sgemm`] with `B` (`k × n`) given row by row: row `p` is the `n` contiguous elements
/// from `base + offsets[p]` (a convolution's implicit im2col). The same bits as if `B` had
/// been written out and passed to [`sgemm`].
///
/// # Safety
/// `a` must address an `m × k` matrix of the stated strides, each row of `B` must hold `n`
/// elements, and `c` must alias neither.
pub(crate) unsafe fn sgemm_rows(
    dims: (usize, usize, usize),
    a: (*const f32, isize, isize),
    (base, offsets): (*const f32, &[usize]),
    c: (*mut f32, isize, isize),
    accumulate: bool,
    parallel: bool,
) {
    debug_assert_eq!(c.2, 1, "C must have unit column stride");
    let a = gemm::Mat {
        ptr: a.0,
        rs: a.1,
        cs: a.2,
    };
    let b = gemm::BSource::Rows { base, offsets };
    // SAFETY: forwarded from the caller.
    unsafe { gemm::gemm(dims, a, b, c.0, c.1 as usize, accumulate, parallel) }
}

/// `C (m×n) = A (m×k) · B (k×n)`, plus the old `C` when `accumulate`; every operand given
/// by a pointer and its row and column strides in elements (`C`'s column stride must be 1).
/// Parallel over the current rayon pool; see [`gemm`] for why the result depends neither on
/// the thread count nor on the instruction set.
///
/// # Safety
/// Each pointer must address a matrix of the stated shape and strides, and `c` must not
/// alias `a` or `b`.
pub(crate) unsafe fn sgemm(
    dims: (usize, usize, usize),
    a: (*const f32, isize, isize),
    b: (*const f32, isize, isize),
    c: (*mut f32, isize, isize),
    accumulate: bool,
    parallel: bool,
) {
    debug_assert_eq!(c.2, 1, "C must have unit column stride");
    let mat = |(ptr, rs, cs): (*const f32, isize, isize)| gemm::Mat { ptr, rs, cs };
    // SAFETY: forwarded from the caller.
    unsafe {
        gemm::gemm(
            dims,
            mat(a),
            gemm::BSource::Mat(mat(b)),
            c.0,
            c.1 as usize,
            accumulate,
            parallel,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use trellis_ir::{Conv, DType, UnaryOp};

    /// Values of mixed sign and magnitude (a thousandth to a thousand), a seventh of them
    /// zeros, so that a different summation order or a lost signed zero shows.
    pub(crate) fn values(len: usize, seed: u32) -> Vec<f32> {
        let mut s = seed.wrapping_mul(2_654_435_761).max(1);
        (0..len)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                if s.is_multiple_of(7) {
                    return 0.0;
                }
                let mant = (s % 2001) as f32 / 1000.0 - 1.0;
                mant * [1e-3, 1.0, 37.0, 1e3][(s >> 20) as usize % 4]
            })
            .collect()
    }

    /// Convolutions of every path (padded 3×3, strided, small planes, pointwise,
    /// depthwise; with and without bias), each followed by an activation that `run` fuses
    /// into the convolution's epilogue, give the same bits as running each op on its own
    /// (`run_observed`, which fuses nothing), at every instruction-set level.
    #[test]
    fn fused_activations_change_no_bit() {
        let mut g = Graph::new("fused");
        let x = g.add_input("x", TensorType::new(DType::F32, vec![1, 8, 19, 19]));
        let layers: [(usize, usize, usize, usize, bool, Op); 6] = [
            // (kernel, stride, pad, group, bias, activation)
            (3, 1, 1, 1, true, Op::Unary(UnaryOp::Relu)),
            (3, 2, 1, 1, false, Op::Clip { min: 0.0, max: 6.0 }),
            (3, 1, 0, 1, true, Op::LeakyRelu { alpha: 0.1 }),
            (1, 1, 0, 1, false, Op::Unary(UnaryOp::HardSwish)),
            (3, 2, 1, 8, true, Op::Clip { min: 0.0, max: 6.0 }),
            (3, 1, 1, 8, false, Op::Unary(UnaryOp::Relu)),
        ];
        let mut v = x;
        for (i, (k, s, p, group, bias, act)) in layers.into_iter().enumerate() {
            let w = g.add_const(
                format!("w{i}"),
                Tensor::from_f32(
                    vec![8, 8 / group, k, k],
                    values(64 / group * k * k, i as u32),
                ),
            );
            let mut inputs = vec![v, w];
            if bias {
                inputs.push(g.add_const(format!("b{i}"), Tensor::from_f32(vec![8], values(8, 99))));
            }
            let conv = Op::Conv(Conv {
                kernel: [k, k],
                strides: [s, s],
                pads: [p; 4],
                dilations: [1, 1],
                group,
            });
            let y = g.add_node(format!("conv{i}"), conv, inputs, vec![format!("y{i}")]);
            let y = y.expect("conv").1[0];
            let a = g.add_node(format!("act{i}"), act, vec![y], vec![format!("a{i}")]);
            v = a.expect("activation").1[0];
        }
        g.add_output(v);
        let input = Tensor::from_f32(vec![1, 8, 19, 19], values(8 * 19 * 19, 7));
        for level in isa::available() {
            isa::with_cap(level, || {
                let fused = run(&g, std::slice::from_ref(&input)).expect("run");
                let apart = run_observed(&g, std::slice::from_ref(&input), &mut |_, _| {});
                let (fused, apart) = (fused[0].as_f32().unwrap(), apart.expect("run")[0].clone());
                let same = fused
                    .iter()
                    .zip(apart.as_f32().unwrap())
                    .all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "{level}: a fused activation changed the result");
            });
        }
    }
}
