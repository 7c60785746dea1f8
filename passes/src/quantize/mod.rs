//! # Quantisation schemes: one calibrated graph, one pass per target
//!
//! Each scheme is a [`Pass`](crate::Pass) that annotates the FP32 graph with the
//! [`Quant`] parameters its target stores; none of them changes an op (the DPU pass
//! also snaps LeakyReLU slopes to the DPU's 26/256 and says so). The annotated graph is
//! what the interpreter's quantised executors run and what the backends lower.
//!
//! | pass | activations | weights | bias |
//! |---|---|---|---|
//! | [`tflite::QuantizeTflite`] | int8 asymmetric per tensor | int8 symmetric [-127, 127], per channel (conv), per tensor (fully connected) | int32, scale s_in·s_w |
//! | [`tensorrt::QuantizeTensorrt`] | int8 symmetric at the Q/DQ points TensorRT recommends | int8 symmetric per channel | float |
//! | [`dpu::QuantizeDpu`] | int8 power of two | int8 power of two per tensor | int8 power of two |
//! | [`nbit::QuantizeNbit`] | n-bit symmetric (1 bit: bipolar) | n-bit symmetric per channel | float |
//!
//! Values that a target requires to share parameters (the input and output of pools,
//! reshapes, resizes and pads, every input of a concatenation, a producer and the ReLU
//! fused into it) are grouped (`Groups`) and the group takes the union of its members'
//! ranges.

pub mod dpu;
pub mod nbit;
pub mod separate_scales;
pub mod tensorrt;
pub mod tflite;

use crate::PassError;
use crate::calibrate::{Calibration, Method, Range};
use std::collections::{BTreeSet, HashMap};
use trellis_ir::{BinaryOp, DType, Graph, NodeId, Op, Quant, QuantParams, UnaryOp, ValueId};

/// Options every scheme shares.
#[derive(Clone, Debug)]
pub struct QuantizeOptions {
    /// Observer that turns statistics into ranges.
    pub method: Method,
    /// Percentile for [`Method::Percentile`].
    pub percentile: f64,
    /// Nodes left in float (by name).
    pub keep_float: BTreeSet<String>,
    /// Calibration samples per "diffs" batch.
    pub calib_batch: usize,
    /// Whether `separate-scales` may run a concatenation in float (not when the model's
    /// outputs must be int8 tensors: `--io int8`).
    pub separate_scales: bool,
}

impl Default for QuantizeOptions {
    fn default() -> Self {
        QuantizeOptions {
            method: Method::MinMax,
            percentile: 99.99,
            keep_float: BTreeSet::new(),
            calib_batch: crate::calibrate::DEFAULT_CALIB_BATCH,
            separate_scales: true,
        }
    }
}

/// Removes every quantisation annotation (so a scheme can be re-run on the same graph).
pub fn clear(g: &mut Graph) {
    let ids: Vec<ValueId> = g.values().map(|(id, _)| id).collect();
    for id in ids {
        g.value_mut(id).quant = None;
    }
}

/// The f32 activation values of a graph: inputs and node outputs, in topological order.
pub(crate) fn activations(g: &Graph) -> Result<Vec<ValueId>, PassError> {
    let mut out: Vec<ValueId> = g
        .inputs()
        .iter()
        .copied()
        .filter(|&v| g.value(v).ty.dtype == DType::F32)
        .collect();
    for n in crate::order(g)? {
        for &o in &g.node(n).outputs {
            if g.value(o).ty.dtype == DType::F32 {
                out.push(o);
            }
        }
    }
    Ok(out)
}

/// The range calibration gives a value (by name), or `None` if it was never observed.
pub(crate) fn observed(
    cal: &Calibration,
    g: &Graph,
    v: ValueId,
    opts: &QuantizeOptions,
) -> Option<Range> {
    cal.range(&g.value(v).name, opts.method, opts.percentile)
}

/// Ops whose output a target stores with its input's parameters (they move or select
/// values without arithmetic).
pub fn is_pass_through(op: &Op) -> bool {
    matches!(
        op,
        Op::MaxPool(_)
            | Op::Reshape { .. }
            | Op::Transpose { .. }
            | Op::Slice { .. }
            | Op::Identity
            | Op::Resize(_)
            | Op::Pad { .. }
            | Op::Split { .. }
            | Op::Concat { .. }
    )
}

/// A ReLU-like activation a target folds into the op before it (as its clamp).
pub fn is_fusable_activation(op: &Op) -> bool {
    match op {
        Op::Unary(UnaryOp::Relu) => true,
        Op::Clip { min, max } => {
            (*min == 0.0 && (*max == 6.0 || max.is_infinite())) || (*min == -1.0 && *max == 1.0)
        }
        _ => false,
    }
}

/// Ops that can absorb a following activation.
pub fn absorbs_activation(op: &Op) -> bool {
    matches!(
        op,
        Op::Conv(_)
            | Op::Gemm(_)
            | Op::MatMul
            | Op::Binary(BinaryOp::Add | BinaryOp::Sub | BinaryOp::Mul)
    )
}

/// Value groups that must share parameters, with the range of each.
pub(crate) struct Groups {
    parent: HashMap<ValueId, ValueId>,
    /// Values whose own statistics do not count (a producer whose fused activation
    /// clips it: the group's range is the activation's).
    rangeless: BTreeSet<ValueId>,
}

impl Groups {
    /// Groups for a graph: pass-through ops join output and inputs, fused activations join
    /// producer and activation; values in `fixed` (parameters set by the target) and
    /// nodes in `keep_float` join nothing.
    pub fn new(
        g: &Graph,
        fixed: &BTreeSet<ValueId>,
        keep_float: &BTreeSet<String>,
    ) -> Result<Groups, PassError> {
        let mut gr = Groups {
            parent: HashMap::new(),
            rangeless: BTreeSet::new(),
        };
        for n in crate::order(g)? {
            let node = g.node(n);
            if keep_float.contains(&node.name) {
                continue;
            }
            let acts = |v: &ValueId| g.value(*v).constant().is_none() && !fixed.contains(v);
            if is_pass_through(&node.op) {
                let ins: Vec<ValueId> = match node.op {
                    Op::Concat { .. } => node.inputs.clone(),
                    _ => vec![node.inputs[0]],
                };
                for i in ins.iter().filter(|v| acts(v)) {
                    for o in node.outputs.iter().filter(|v| acts(v)) {
                        gr.union(*i, *o);
                    }
                }
            }
            // MAXIMUM / MINIMUM compare raw integers: inputs and output share parameters.
            if matches!(node.op, Op::Binary(BinaryOp::Max | BinaryOp::Min)) {
                for i in node.inputs.iter().filter(|v| acts(v)) {
                    gr.union(*i, node.outputs[0]);
                }
            }
            if is_fusable_activation(&node.op)
                && let Some(p) = g.producer(node.inputs[0])
                && absorbs_activation(&g.node(p).op)
                && !keep_float.contains(&g.node(p).name)
                && g.use_count(node.inputs[0]) == 1
                && !g.outputs().contains(&node.inputs[0])
                && acts(&node.inputs[0])
                && acts(&node.outputs[0])
            {
                gr.union(node.inputs[0], node.outputs[0]);
                gr.rangeless.insert(node.inputs[0]);
            }
        }
        Ok(gr)
    }

    fn find(&mut self, v: ValueId) -> ValueId {
        let p = *self.parent.get(&v).unwrap_or(&v);
        if p == v {
            return v;
        }
        let r = self.find(p);
        self.parent.insert(v, r);
        r
    }

    fn union(&mut self, a: ValueId, b: ValueId) {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra != rb {
            // The smaller id becomes the root, so grouping is deterministic.
            let (root, child) = if ra < rb { (ra, rb) } else { (rb, ra) };
            self.parent.insert(child, root);
        }
    }

    /// Every value's group representative.
    pub fn classes(&mut self, values: &[ValueId]) -> HashMap<ValueId, ValueId> {
        values.iter().map(|&v| (v, self.find(v))).collect()
    }

    /// Whether the value's own statistics are ignored.
    pub fn is_rangeless(&self, v: ValueId) -> bool {
        self.rangeless.contains(&v)
    }
}

/// Symmetric per-channel (or per-tensor when `axis` is `None`) scales `max|w| / qmax`
/// of a weight tensor; an all-zero channel gets scale 1.
pub(crate) fn symmetric_scales(
    w: &[f32],
    shape: &[usize],
    axis: Option<usize>,
    qmax: f32,
) -> Vec<f32> {
    let scale = |m: f32| if m > 0.0 { m / qmax } else { 1.0 };
    match axis {
        None => vec![scale(w.iter().fold(0f32, |m, v| m.max(v.abs())))],
        Some(a) => {
            let inner: usize = shape[a + 1..].iter().product();
            let n = shape[a];
            let mut m = vec![0f32; n];
            for (i, v) in w.iter().enumerate() {
                let c = (i / inner) % n;
                m[c] = m[c].max(v.abs());
            }
            m.into_iter().map(scale).collect()
        }
    }
}

/// A symmetric int8 weight annotation (zero points 0).
pub(crate) fn weight_quant(scales: Vec<f32>, axis: Option<usize>, dtype: DType) -> Quant {
    let params = match axis {
        None => QuantParams::PerTensor {
            scale: scales[0],
            zero_point: 0,
        },
        Some(axis) => QuantParams::PerAxis {
            axis,
            zero_points: vec![0; scales.len()],
            scales,
        },
    };
    Quant { dtype, params }
}

/// Annotates the weights of every weighted node outside `keep_float` symmetrically per
/// output channel on a grid of `qmax` steps each side, stored as `dtype`.
pub(crate) fn annotate_weights_per_channel(
    g: &mut Graph,
    keep_float: &BTreeSet<String>,
    qmax: f32,
    dtype: DType,
) -> Result<(), PassError> {
    for n in crate::order(g)? {
        if keep_float.contains(&g.node(n).name) {
            continue;
        }
        if let Some((w, axis)) = weight_axis(g, n) {
            let t = g.value(w).constant().unwrap().clone();
            let Some(x) = t.as_f32() else { continue };
            let scales = symmetric_scales(x, &t.shape, Some(axis), qmax);
            g.value_mut(w).quant = Some(weight_quant(scales, Some(axis), dtype));
        }
    }
    Ok(())
}

/// The weight input of a weighted node and the axis its output channels run along.
pub(crate) fn weight_axis(g: &Graph, n: NodeId) -> Option<(ValueId, usize)> {
    let node = g.node(n);
    let w = *node.inputs.get(1)?;
    g.value(w).constant()?;
    let axis = match &node.op {
        Op::Conv(_) => 0,
        Op::ConvTranspose(_) => 1,
        Op::Gemm(gm) => usize::from(!gm.trans_b),
        Op::MatMul if g.value(w).ty.rank() == 2 => 1,
        _ => return None,
    };
    Some((w, axis))
}

/// The head's tail: nodes that are not weighted layers and from which no weighted layer
/// is reachable (the reshapes, transposes and concatenations after the last convolution
/// of a detector). TensorRT leaves them in float; on a DPU board they run on the CPU.
pub fn tail_nodes(g: &Graph) -> Result<BTreeSet<NodeId>, PassError> {
    let order = crate::order(g)?;
    let mut feeds_weighted: BTreeSet<NodeId> = BTreeSet::new();
    for &n in order.iter().rev() {
        let node = g.node(n);
        let is_weighted = matches!(
            node.op,
            Op::Conv(_) | Op::ConvTranspose(_) | Op::Gemm(_) | Op::MatMul
        );
        let downstream = node
            .outputs
            .iter()
            .any(|&o| g.uses(o).iter().any(|(r, _)| feeds_weighted.contains(r)));
        if is_weighted || downstream {
            feeds_weighted.insert(n);
        }
    }
    Ok(order
        .into_iter()
        .filter(|n| !feeds_weighted.contains(n))
        .collect())
}

/// Names of nodes in `keep_float` that the graph does not have.
pub fn unknown_nodes(g: &Graph, keep_float: &BTreeSet<String>) -> Vec<String> {
    let names: BTreeSet<&str> = g
        .dag()
        .node_indices()
        .map(|n| g.node(n).name.as_str())
        .collect();
    keep_float
        .iter()
        .filter(|k| !names.contains(k.as_str()))
        .cloned()
        .collect()
}

/// The outputs of a profiled run and every node's time, or why the run failed.
pub type Profiled =
    Result<(Vec<trellis_ir::Tensor>, Vec<trellis_interp::NodeTime>), trellis_interp::InterpError>;

/// A target's quantisation scheme.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "name", rename_all = "kebab-case")]
pub enum Scheme {
    /// TFLite int8 (TFLite on a CPU).
    Tflite,
    /// TFLite int8 after the Edge TPU's legalisation (`legalize-edgetpu`: LeakyReLU and
    /// HardSwish rewritten into operators the Edge TPU maps); the same arithmetic.
    Edgetpu,
    /// TensorRT explicit int8 (Q/DQ).
    Tensorrt,
    /// Vitis AI DPU power-of-two int8.
    Dpu,
    /// FINN n-bit.
    Nbit {
        /// Weight bits.
        weight_bits: u8,
        /// Activation bits.
        act_bits: u8,
    },
}

impl Scheme {
    /// The names `--scheme` takes (`nbit` with its bit widths given apart).
    pub const NAMES: [&'static str; 5] = ["tflite", "edgetpu", "tensorrt", "dpu", "nbit"];

    /// The scheme a name means (`nbit` at 4 bits).
    pub fn parse(name: &str) -> Option<Scheme> {
        Some(match name {
            "tflite" => Scheme::Tflite,
            "edgetpu" => Scheme::Edgetpu,
            "tensorrt" => Scheme::Tensorrt,
            "dpu" => Scheme::Dpu,
            "nbit" => Scheme::Nbit {
                weight_bits: 4,
                act_bits: 4,
            },
            _ => return None,
        })
    }

    /// Whether the scheme stores 8-bit integers (every scheme but n-bit).
    pub fn is_int8(self) -> bool {
        !matches!(self, Scheme::Nbit { .. })
    }

    /// The CLI spelling.
    pub fn name(self) -> &'static str {
        match self {
            Scheme::Tflite => "tflite",
            Scheme::Edgetpu => "edgetpu",
            Scheme::Tensorrt => "tensorrt",
            Scheme::Dpu => "dpu",
            Scheme::Nbit { .. } => "nbit",
        }
    }

    /// The observer a scheme's own toolchain uses by default: TFLite's converter takes
    /// min/max, TensorRT's calibrator entropy, Vitis AI "diffs".
    pub fn own_method(self) -> Method {
        match self {
            Scheme::Tflite | Scheme::Edgetpu | Scheme::Nbit { .. } => Method::MinMax,
            Scheme::Tensorrt => Method::Entropy,
            Scheme::Dpu => Method::Diffs,
        }
    }

    /// The observer Trellis uses unless told otherwise: [`Method::Auto`], for every scheme.
    pub fn default_method(self) -> Method {
        Method::Auto
    }

    /// The observers [`Method::Auto`] chooses among for this scheme, its own first (it wins
    /// ties).
    pub fn candidates(self) -> Vec<Method> {
        let mut c = vec![self.own_method()];
        for m in [
            Method::MinMax,
            Method::Percentile,
            Method::Mse,
            Method::Entropy,
        ] {
            if !c.contains(&m) {
                c.push(m);
            }
        }
        c
    }

    /// The annotation this scheme's pass gives activation `v` of `g` for range `r` (what
    /// [`Method::Auto`] rounds a value onto to score an observer).
    pub fn activation_quant(self, g: &Graph, v: ValueId, r: Range) -> Quant {
        match self {
            Scheme::Tflite | Scheme::Edgetpu => Quant::i8(tflite::asymmetric_int8(r)),
            Scheme::Tensorrt => tensorrt::activation_quant(r),
            Scheme::Dpu => Quant::i8(QuantParams::PowerOfTwo {
                fix_pos: dpu::fix_pos_for_range(r),
            }),
            Scheme::Nbit { act_bits, .. } => nbit::activation_quant(g, v, r, act_bits),
        }
    }

    /// The integer executor that computes this scheme exactly, or `None` for the schemes
    /// simulated with Q/DQ pairs.
    pub fn numerics(self) -> Option<trellis_interp::quant::Numerics> {
        match self {
            Scheme::Tflite | Scheme::Edgetpu => Some(trellis_interp::quant::Numerics::Tflite),
            Scheme::Dpu => Some(trellis_interp::quant::Numerics::Dpu),
            Scheme::Tensorrt | Scheme::Nbit { .. } => None,
        }
    }

    /// The scheme's passes over a calibrated graph, in order: its annotation, then (for
    /// the TFLite schemes) `separate-scales`.
    pub fn passes<'a>(
        self,
        calibration: &'a Calibration,
        options: QuantizeOptions,
    ) -> Vec<Box<dyn crate::Pass + 'a>> {
        match self {
            Scheme::Tflite | Scheme::Edgetpu => vec![
                Box::new(tflite::QuantizeTflite {
                    calibration,
                    options: options.clone(),
                }),
                Box::new(separate_scales::SeparateScales {
                    calibration,
                    options,
                }),
            ],
            Scheme::Tensorrt => vec![Box::new(tensorrt::QuantizeTensorrt {
                calibration,
                options,
            })],
            Scheme::Dpu => vec![Box::new(dpu::QuantizeDpu {
                calibration,
                options,
            })],
            Scheme::Nbit {
                weight_bits,
                act_bits,
            } => vec![Box::new(nbit::QuantizeNbit {
                calibration,
                options,
                weight_bits,
                act_bits,
            })],
        }
    }

    /// The names of [`Scheme::passes`].
    pub fn pass_names(self) -> Vec<&'static str> {
        self.passes(&Calibration::default(), QuantizeOptions::default())
            .iter()
            .map(|p| p.name())
            .collect()
    }

    /// Runs the quantised graph on f32 inputs in this scheme's numerics; `observe` sees
    /// every graph input and node output as the target holds it (dequantised).
    pub fn execute(
        self,
        g: &Graph,
        keep_float: &BTreeSet<String>,
        inputs: &[trellis_ir::Tensor],
        observe: trellis_interp::quant::Observe<'_>,
    ) -> Result<Vec<trellis_ir::Tensor>, trellis_interp::InterpError> {
        match self.numerics() {
            Some(n) => trellis_interp::quant::run_integer(g, n, keep_float, inputs, observe),
            None => trellis_interp::quant::qdq::run_qdq_prepared(g, inputs, observe),
        }
    }

    /// [`Scheme::execute`] with an integer execution's weights kept in `cache` between
    /// runs of the same prepared graph (the same results; a Q/DQ simulation ignores it).
    pub fn execute_cached(
        self,
        g: &Graph,
        keep_float: &BTreeSet<String>,
        inputs: &[trellis_ir::Tensor],
        observe: trellis_interp::quant::Observe<'_>,
        cache: &trellis_interp::quant::WeightCache,
    ) -> Result<Vec<trellis_ir::Tensor>, trellis_interp::InterpError> {
        match self.numerics() {
            Some(n) => {
                trellis_interp::quant::run_integer_cached(g, n, keep_float, inputs, observe, cache)
            }
            None => trellis_interp::quant::qdq::run_qdq_prepared(g, inputs, observe),
        }
    }

    /// [`Scheme::execute_cached`] timing every node, for a scheme with an exact integer
    /// execution (`None` for a Q/DQ scheme, whose simulation is not profiled).
    pub fn execute_profiled(
        self,
        g: &Graph,
        keep_float: &BTreeSet<String>,
        inputs: &[trellis_ir::Tensor],
        cache: &trellis_interp::quant::WeightCache,
    ) -> Option<Profiled> {
        self.numerics().map(|n| {
            trellis_interp::quant::run_integer_profiled(g, n, keep_float, inputs, Some(cache))
        })
    }

    /// The graph [`Scheme::execute`] should be given: Q/DQ schemes fake-quantise their
    /// constants once here.
    pub fn prepare(self, g: &Graph) -> Graph {
        match self.numerics() {
            Some(_) => g.clone(),
            None => trellis_interp::quant::qdq::fake_quantize_constants(g),
        }
    }
}

/// Version tag of [`QuantizedModel`] files.
pub const QUANTIZED_FORMAT: &str = "trellis-quantized/1";

/// The machine-readable quantised model: the source ONNX (by file name, next to this
/// record), how it was quantised, and every annotation by value name. Loading re-imports
/// the ONNX, canonicalises it and applies the record, which gives back exactly the graph
/// that was quantised.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct QuantizedModel {
    /// Always [`QUANTIZED_FORMAT`].
    pub format: String,
    /// The ONNX file, relative to this record.
    pub model: String,
    /// The scheme.
    pub scheme: Scheme,
    /// The observer.
    pub method: Method,
    /// Percentile used by the percentile observer.
    pub percentile: f64,
    /// Nodes left in float.
    pub keep_float: BTreeSet<String>,
    /// Static input shapes given at import.
    pub input_shapes: std::collections::BTreeMap<String, Vec<usize>>,
    /// Every annotation, by value name.
    pub values: std::collections::BTreeMap<String, Quant>,
}

impl QuantizedModel {
    /// The record of a quantised graph.
    pub fn from_graph(
        g: &Graph,
        model: &str,
        scheme: Scheme,
        options: &QuantizeOptions,
        input_shapes: std::collections::BTreeMap<String, Vec<usize>>,
    ) -> QuantizedModel {
        QuantizedModel {
            format: QUANTIZED_FORMAT.into(),
            model: model.into(),
            scheme,
            method: options.method,
            percentile: options.percentile,
            keep_float: options.keep_float.clone(),
            input_shapes,
            values: g
                .values()
                .filter(|(id, _)| g.live_values().contains(id))
                .filter_map(|(_, v)| v.quant.clone().map(|q| (v.name.clone(), q)))
                .collect(),
        }
    }

    /// Applies the record to the canonicalised and legalised graph of its ONNX model (the
    /// scheme's [`crate::legalize`] passes already run): every annotation. Fails if the format is unknown, a named value is
    /// missing, or the annotated graph does not verify.
    pub fn apply(&self, g: &mut Graph) -> Result<(), PassError> {
        if self.format != QUANTIZED_FORMAT {
            return Err(PassError::Record(format!(
                "format {:?} is not {QUANTIZED_FORMAT:?}",
                self.format
            )));
        }
        clear(g);
        let by_name: HashMap<String, ValueId> = g
            .live_values()
            .into_iter()
            .map(|v| (g.value(v).name.clone(), v))
            .collect();
        for (name, q) in &self.values {
            let v = by_name
                .get(name)
                .ok_or_else(|| PassError::Record(format!("the model has no value {name:?}")))?;
            g.value_mut(*v).quant = Some(q.clone());
        }
        let unknown = unknown_nodes(g, &self.keep_float);
        if !unknown.is_empty() {
            return Err(PassError::Record(format!(
                "keep_float names unknown nodes: {}",
                unknown.join(", ")
            )));
        }
        trellis_ir::verify(g).map_err(|e| PassError::Record(e.to_string()))
    }
}
