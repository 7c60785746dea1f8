//! `convert-to-hw`: the streamlined graph as FINN's hardware layers.
//!
//! Each node of a streamlined graph becomes the layer FINN's `step_convert_to_hw` makes of
//! it, with the implementation style FINN's `SpecializeLayers` picks on the ZCU104 (the
//! variant names of finn-plus 1.6.1): an integer `MatMul` or `XnorPopcountMatMul` with the
//! `MultiThreshold` that reads it is an `MVAU_hls` (thresholds fused, or `noActivation`
//! without one; binary XNOR mode for bipolar × bipolar), a depthwise one a `VVAU_hls`, an
//! `Im2Col` a `ConvolutionInputGenerator_rtl` behind an `FMPadding_rtl` where it pads, a
//! `MaxPoolNHWC` a depthwise sliding window and a `Pool_hls`, a `GlobalAccPool` a
//! `GlobalAccPool_hls`, any other multi-threshold a `Thresholding_rtl` (its threshold type
//! minimised from its values, as FINN's `minimize_weight_bit_width` does), the `TopK` a
//! `LabelSelect_hls`, an `Add` of two integer streams (a residual join) an
//! `ElementwiseAdd_hls`, and a flatten of a 1 × 1 map nothing; a stream read by several
//! layers (a residual fork) gets a `DuplicateStreams_hls` after its producer, as FINN's
//! `InferDuplicateStreamsLayer` inserts one. The layers form a graph: each names the
//! streams it reads. The layout transpose in front of the first layer stays on the host (as FINN
//! leaves the first `Transpose`), and so does float work after the last integer layer (a
//! logit scale and bias, as FINN leaves unmapped nodes at the end). Names are FINN's: op type and a counter per op type in
//! stream order (`MVAU_hls_3`). Data types follow FINN's bit-width minimisation (weights
//! from their values, accumulators from the weights and the input type), since its cost
//! models read them.
//!
//! The layers keep their integer weights and thresholds, so the HLS project computes what
//! the interpreter does; anything the accelerator has no layer for is refused, named.

use super::types::FinnType;
use std::collections::{BTreeMap, HashMap};
use trellis_ir::{BinaryOp, Graph, NodeId, Op, ValueId};

/// Why a streamlined graph has no dataflow form.
#[derive(Debug, thiserror::Error)]
pub enum DataflowError {
    /// A node the accelerator has no layer for.
    #[error(
        "node {node} ({op}) has no FINN hardware layer: {why}; the dataflow takes integer MatMul/XnorPopcountMatMul (+ MultiThreshold), Im2Col, MaxPoolNHWC, GlobalAccPool, MultiThreshold, an Add of two integer streams, a flatten of a 1x1 map and TopK"
    )]
    Unsupported {
        /// The node.
        node: String,
        /// Its op.
        op: String,
        /// What is wrong.
        why: String,
    },
    /// The graph cannot be walked.
    #[error(transparent)]
    Pass(#[from] trellis_passes::PassError),
}

/// One hardware layer.
#[derive(Clone, Debug)]
pub struct Layer {
    /// FINN's name (`MVAU_hls_0`).
    pub name: String,
    /// The IR node it came from (the matrix product for a fused layer).
    pub source: String,
    /// What it computes.
    pub kind: Kind,
    /// The type of the stream it reads.
    pub input_dt: FinnType,
    /// The type of the stream it writes.
    pub output_dt: FinnType,
    /// Output channels computed in parallel (MVAU, VVAU, Thresholding, Pool, LabelSelect).
    pub pe: usize,
    /// Input elements consumed in parallel (MVAU, VVAU, sliding window, padding).
    pub simd: usize,
    /// The streams it reads, in input order: the index of the layer writing each and that
    /// layer's output port (a `DuplicateStreams` has several). Empty for the one layer
    /// that reads the graph input.
    pub inputs: Vec<(usize, usize)>,
}

/// Per-channel thresholds: `steps` thresholds for each of `channels` channels (one shared
/// set expanded), ascending; an output is `act_val + #{t ≤ x}`.
#[derive(Clone, Debug)]
pub struct Thresholds {
    /// Channels.
    pub channels: usize,
    /// Thresholds per channel.
    pub steps: usize,
    /// Integer thresholds (integer input), row-major `[channels][steps]`, rounded up and
    /// clipped to the input's range plus one as FINN's `RoundAndClipThresholds` does.
    pub int: Vec<i64>,
    /// Float thresholds (float input), row-major `[channels][steps]`.
    pub float: Vec<f32>,
    /// FINN's threshold data type.
    pub dt: FinnType,
    /// The output for a value below every threshold (FINN's `ActVal`).
    pub act_val: i64,
}

/// What a layer computes.
#[derive(Clone, Debug)]
pub enum Kind {
    /// Matrix × vector with optional thresholds: `[MW] × [MW, MH] → [MH]`.
    Mvau {
        /// Matrix width (input elements per vector).
        mw: usize,
        /// Matrix height (outputs per vector).
        mh: usize,
        /// Vectors per frame (FINN's `numInputVectors`).
        num_input_vectors: Vec<usize>,
        /// Weights, row-major `[MW][MH]` as the ONNX MatMul holds them (0/1 in XNOR mode).
        weights: Vec<i64>,
        /// Weight type after minimisation.
        weight_dt: FinnType,
        /// Accumulator type after minimisation.
        acc_dt: FinnType,
        /// Fused thresholds, or none (`noActivation`).
        thresholds: Option<Thresholds>,
        /// The exact range of the products (the interpreter's integer range).
        exact: (i64, i64),
        /// A bound on every partial sum's magnitude (Σ |w| · max |x| over a column).
        bound: i64,
        /// Binary inputs and weights standing for ±1: the product is an XNOR popcount.
        binary_xnor: bool,
        /// FINN's `mem_mode`.
        mem_mode: String,
        /// FINN's `ram_style` (weights).
        ram_style: String,
        /// FINN's `resType` (multipliers).
        res_type: String,
    },
    /// Depthwise: each channel's `kh·kw` window dotted with its own kernel.
    Vvau {
        /// Channels.
        channels: usize,
        /// Kernel height and width.
        kernel: [usize; 2],
        /// Output height and width.
        dim: [usize; 2],
        /// Weights, row-major `[channels][kh·kw]`.
        weights: Vec<i64>,
        /// Weight type after minimisation.
        weight_dt: FinnType,
        /// Accumulator type after minimisation.
        acc_dt: FinnType,
        /// Fused thresholds, or none.
        thresholds: Option<Thresholds>,
        /// The exact range of the products.
        exact: (i64, i64),
        /// A bound on every partial sum's magnitude.
        bound: i64,
        /// FINN's `mem_mode`.
        mem_mode: String,
        /// FINN's `ram_style`.
        ram_style: String,
        /// FINN's `resType`.
        res_type: String,
    },
    /// Standalone multi-threshold on a stream of `channels`-wide pixels.
    Thresholding {
        /// Vectors per frame (all but the channel axis).
        num_input_vectors: Vec<usize>,
        /// The thresholds.
        thresholds: Thresholds,
    },
    /// The sliding window (im2col) of an NHWC map: `kh·kw·C` values per output pixel, in
    /// kernel row, kernel column, channel order.
    Swg {
        /// Input channels.
        ifm_ch: usize,
        /// Input height and width (padding included).
        ifm_dim: [usize; 2],
        /// Output height and width.
        ofm_dim: [usize; 2],
        /// Kernel height and width.
        kernel: [usize; 2],
        /// Strides.
        stride: [usize; 2],
        /// Dilations.
        dilation: [usize; 2],
        /// Feeds a depthwise layer (a VVAU or a pool): channels fold outermost.
        depthwise: bool,
        /// FINN's `ram_style` (line buffer).
        ram_style: String,
    },
    /// Zero padding of an NHWC map.
    FmPadding {
        /// Unpadded height and width.
        img_dim: [usize; 2],
        /// Top, left, bottom, right.
        padding: [usize; 4],
        /// Channels.
        channels: usize,
    },
    /// Max pooling over the windows a depthwise sliding window gives.
    Pool {
        /// Channels.
        channels: usize,
        /// Window height and width.
        kernel: [usize; 2],
        /// Output height and width.
        out_dims: [usize; 2],
    },
    /// Each channel's sum over an NHWC map (FINN's `GlobalAccPool`; the `1/(H·W)` of the
    /// average is in the next threshold).
    GlobalAccPool {
        /// Channels.
        channels: usize,
        /// Input height and width.
        dims: [usize; 2],
    },
    /// One stream copied to `outputs` streams (a residual block's fork).
    DuplicateStreams {
        /// Channels.
        channels: usize,
        /// Vectors per frame (all but the channel axis).
        num_input_vectors: Vec<usize>,
        /// Copies written.
        outputs: usize,
    },
    /// The elementwise sum of two integer streams of one shape (a residual join); the
    /// first input's type is the layer's `input_dt`.
    ElementwiseAdd {
        /// The shape of each input and of the sum (NHWC, or `[N, C]`).
        shape: Vec<usize>,
        /// The second input's type.
        rhs_dt: FinnType,
        /// The exact range of the sums (FINN's output type, from the input types alone,
        /// is one bit short for a signed input first and an unsigned one as wide).
        exact: (i64, i64),
    },
    /// The index of the largest of `labels` values (first on ties).
    LabelSelect {
        /// Classes.
        labels: usize,
        /// Indices kept.
        k: usize,
    },
}

impl Layer {
    /// FINN's op type (`MVAU_hls`, `ConvolutionInputGenerator_rtl`, …).
    pub fn op_type(&self) -> &'static str {
        match self.kind {
            Kind::Mvau { .. } => "MVAU_hls",
            Kind::Vvau { .. } => "VVAU_hls",
            Kind::Thresholding { .. } => "Thresholding_rtl",
            Kind::Swg { .. } => "ConvolutionInputGenerator_rtl",
            Kind::FmPadding { .. } => "FMPadding_rtl",
            Kind::Pool { .. } => "Pool_hls",
            Kind::LabelSelect { .. } => "LabelSelect_hls",
            Kind::GlobalAccPool { .. } => "GlobalAccPool_hls",
            Kind::DuplicateStreams { .. } => "DuplicateStreams_hls",
            Kind::ElementwiseAdd { .. } => "ElementwiseAdd_hls",
        }
    }

    /// Elements of one input pixel or vector (the folded axis).
    pub fn in_channels(&self) -> usize {
        match &self.kind {
            Kind::Mvau { mw, .. } => *mw,
            Kind::Vvau {
                channels, kernel, ..
            } => channels * kernel[0] * kernel[1],
            Kind::Thresholding { thresholds, .. } => thresholds.channels,
            Kind::Swg { ifm_ch, .. } => *ifm_ch,
            Kind::FmPadding { channels, .. } => *channels,
            Kind::Pool {
                channels, kernel, ..
            } => channels * kernel[0] * kernel[1],
            Kind::LabelSelect { labels, .. } => *labels,
            Kind::GlobalAccPool { channels, .. } => *channels,
            Kind::DuplicateStreams { channels, .. } => *channels,
            Kind::ElementwiseAdd { shape, .. } => *shape.last().unwrap_or(&1),
        }
    }

    /// The shape of what the layer writes per frame (NHWC, or `[N, C]` for a vector).
    pub fn out_shape(&self) -> Vec<usize> {
        match &self.kind {
            Kind::Mvau {
                mh,
                num_input_vectors,
                ..
            } => {
                let mut s = num_input_vectors.clone();
                s.push(*mh);
                s
            }
            Kind::Vvau { channels, dim, .. } => vec![1, dim[0], dim[1], *channels],
            Kind::Thresholding {
                num_input_vectors,
                thresholds,
            } => {
                let mut s = num_input_vectors.clone();
                s.push(thresholds.channels);
                s
            }
            Kind::Swg {
                ifm_ch,
                ofm_dim,
                kernel,
                ..
            } => vec![1, ofm_dim[0], ofm_dim[1], ifm_ch * kernel[0] * kernel[1]],
            Kind::FmPadding {
                img_dim,
                padding,
                channels,
            } => vec![
                1,
                img_dim[0] + padding[0] + padding[2],
                img_dim[1] + padding[1] + padding[3],
                *channels,
            ],
            Kind::Pool {
                channels, out_dims, ..
            } => vec![1, out_dims[0], out_dims[1], *channels],
            Kind::LabelSelect { k, .. } => vec![1, *k],
            Kind::GlobalAccPool { channels, .. } => vec![1, 1, 1, *channels],
            Kind::DuplicateStreams {
                channels,
                num_input_vectors,
                ..
            } => {
                let mut s = num_input_vectors.clone();
                s.push(*channels);
                s
            }
            Kind::ElementwiseAdd { shape, .. } => shape.clone(),
        }
    }

    /// Output streams written (one but for a `DuplicateStreams`).
    pub fn output_ports(&self) -> usize {
        match &self.kind {
            Kind::DuplicateStreams { outputs, .. } => *outputs,
            _ => 1,
        }
    }

    /// Bits of one input stream word at the layer's folding (FINN's `get_instream_width`).
    pub fn instream_width(&self) -> usize {
        let a = self.input_dt.bits() as usize;
        match &self.kind {
            Kind::Mvau { .. } => self.simd * a,
            Kind::Vvau { .. } => self.simd * self.pe * a,
            Kind::Thresholding { .. }
            | Kind::Pool { .. }
            | Kind::LabelSelect { .. }
            | Kind::GlobalAccPool { .. }
            | Kind::DuplicateStreams { .. }
            | Kind::ElementwiseAdd { .. } => self.pe * a,
            Kind::Swg { .. } | Kind::FmPadding { .. } => self.simd * a,
        }
    }

    /// Bits of one output stream word (FINN's `get_outstream_width`).
    pub fn outstream_width(&self) -> usize {
        let o = self.output_dt.bits() as usize;
        match &self.kind {
            Kind::Mvau { .. } | Kind::Vvau { .. } | Kind::Thresholding { .. } => self.pe * o,
            Kind::Pool { .. }
            | Kind::GlobalAccPool { .. }
            | Kind::DuplicateStreams { .. }
            | Kind::ElementwiseAdd { .. } => self.pe * o,
            Kind::Swg { .. } | Kind::FmPadding { .. } => self.simd * o,
            Kind::LabelSelect { .. } => o,
        }
    }
}

/// The layers reading layer `i`'s output streams: `(reader, its input slot)` per port.
pub fn readers(layers: &[Layer], i: usize) -> Vec<Vec<(usize, usize)>> {
    let mut r = vec![Vec::new(); layers[i].output_ports()];
    for (j, l) in layers.iter().enumerate() {
        for (slot, &(p, port)) in l.inputs.iter().enumerate() {
            if p == i {
                r[port].push((j, slot));
            }
        }
    }
    r
}

/// The accelerator: its layers in stream order, and what the host does around it.
#[derive(Clone, Debug)]
pub struct Dataflow {
    /// The layers in a topological order of their streams, the one reading the graph
    /// input first and the one writing the graph output last.
    pub layers: Vec<Layer>,
    /// The graph input's name, shape and the permutation the host applies before the
    /// first layer (NCHW → NHWC), if any.
    pub input: (String, Vec<usize>, Option<Vec<usize>>),
    /// The graph output's name and shape.
    pub output: (String, Vec<usize>),
    /// Float nodes after the last layer, which the host runs on the accelerator's output
    /// (a classifier's logit scale and per-class bias).
    pub host_tail: Vec<String>,
}

fn unsupported(g: &Graph, n: NodeId, why: impl Into<String>) -> DataflowError {
    DataflowError::Unsupported {
        node: g.node(n).name.clone(),
        op: g.node(n).op.kind().to_string(),
        why: why.into(),
    }
}

/// The FINN type of a value: its integer annotation, else FLOAT32.
fn dt_of(g: &Graph, v: ValueId) -> FinnType {
    g.value(v)
        .quant
        .as_ref()
        .filter(|q| q.is_unit())
        .map_or(FinnType::Float32, |q| FinnType::from_ir(q.dtype))
}

fn const_f32(g: &Graph, v: ValueId) -> Option<Vec<f32>> {
    g.const_of(v).and_then(|t| t.as_f32().map(<[f32]>::to_vec))
}

fn sole_consumer(g: &Graph, v: ValueId) -> Option<NodeId> {
    match g.uses(v)[..] {
        [(n, 0)] if !g.outputs().contains(&v) => Some(n),
        _ => None,
    }
}

/// The thresholds of a multi-threshold node reading values of `in_dt`, in FINN's form.
/// Integer thresholds are rounded up and clipped to `range` plus one (the values the input
/// can hold; clipping there changes no output), their FINN type taken from `in_dt` as
/// `RoundAndClipThresholds` does.
fn thresholds_of(
    g: &Graph,
    n: NodeId,
    channels: usize,
    in_dt: FinnType,
    range: (i64, i64),
) -> Result<(Thresholds, FinnType), DataflowError> {
    let node = g.node(n);
    let Op::MultiThreshold(mt) = &node.op else {
        return Err(unsupported(g, n, "not a multi-threshold"));
    };
    let t = g
        .const_of(node.inputs[1])
        .ok_or_else(|| unsupported(g, n, "its thresholds are not constant"))?;
    let data = t
        .as_f32()
        .ok_or_else(|| unsupported(g, n, "its thresholds are not float32"))?;
    let (sets, steps) = (t.shape[0], t.shape[1]);
    if sets != 1 && sets != channels {
        return Err(unsupported(
            g,
            n,
            format!("{sets} threshold sets for {channels} channels"),
        ));
    }
    let out_dt = FinnType::from_ir(mt.out_dtype);
    let bipolar = mt.out_scale == 2.0 && mt.out_bias == -1.0;
    if mt.out_scale != 1.0 && !bipolar {
        return Err(unsupported(
            g,
            n,
            format!(
                "out_scale {} (a hardware threshold counts in steps of one, or gives bipolar values)",
                mt.out_scale
            ),
        ));
    }
    if mt.out_bias.fract() != 0.0 {
        return Err(unsupported(
            g,
            n,
            format!("out_bias {} is not an integer", mt.out_bias),
        ));
    }
    let (act_val, out_dt) = if bipolar {
        (
            0,
            FinnType::Int {
                bits: 1,
                signed: false,
            },
        )
    } else {
        (mt.out_bias as i64, out_dt)
    };
    if out_dt.signed() && act_val >= 0 {
        return Err(unsupported(
            g,
            n,
            "a signed output needs a negative out_bias",
        ));
    }
    let expanded: Vec<f32> = (0..channels)
        .flat_map(|c| {
            let s = if sets == 1 { 0 } else { c };
            data[s * steps..(s + 1) * steps].to_vec()
        })
        .collect();
    let (int, float, dt) = match in_dt {
        FinnType::Float32 => (Vec::new(), expanded, FinnType::Float32),
        _ => {
            let (lo, hi) = range;
            let int: Vec<i64> = expanded
                .iter()
                .map(|&x| (x.ceil() as f64).clamp(lo as f64, hi as f64 + 1.0) as i64)
                .collect();
            let max_val = in_dt.max() + 1;
            let dt = if in_dt.signed() {
                FinnType::smallest(-max_val - 1)
            } else {
                FinnType::smallest(max_val)
            };
            (int, Vec::new(), dt)
        }
    };
    Ok((
        Thresholds {
            channels,
            steps,
            int,
            float,
            dt,
            act_val,
        },
        out_dt,
    ))
}

/// FINN's accumulator type for `x · W` with `W` given as `[rows][cols]` and `x` of `idt`
/// (`calculate_matvec_accumulator_range`, then the smallest type holding it).
fn accumulator(weights: &[i64], rows: usize, cols: usize, idt: FinnType) -> FinnType {
    let (imin, imax) = (idt.min(), idt.max());
    let (mut lo, mut hi) = (i64::MAX, i64::MIN);
    for c in 0..cols {
        let (mut s_max, mut s_min) = (0i64, 0i64);
        for r in 0..rows {
            let w = weights[r * cols + c];
            if w > 0 {
                s_max += w * imax;
                s_min += w * imin;
            } else {
                s_max += w * imin;
                s_min += w * imax;
            }
        }
        hi = hi.max(s_max);
        lo = lo.min(s_min);
    }
    if lo >= 0 {
        let bits = (64 - (hi as u64).leading_zeros()).max(1);
        FinnType::Int {
            bits,
            signed: false,
        }
    } else {
        let m = (-lo).max(1 + hi) as u64;
        // ceil(log2(m)) + 1
        let log = 64 - (m - 1).leading_zeros();
        FinnType::Int {
            bits: log + 1,
            signed: true,
        }
    }
}

/// FINN's weight type from the values (`minimize_weight_bit_width`).
fn weight_type(weights: &[i64]) -> FinnType {
    let lo = weights.iter().copied().min().unwrap_or(0);
    let hi = weights.iter().copied().max().unwrap_or(0);
    if lo < 0 {
        if -lo > hi {
            FinnType::smallest(lo)
        } else {
            FinnType::smallest(-hi - 1)
        }
    } else {
        FinnType::smallest(hi)
    }
}

fn int_weights(g: &Graph, n: NodeId, v: ValueId) -> Result<Vec<i64>, DataflowError> {
    let w = const_f32(g, v).ok_or_else(|| unsupported(g, n, "its weights are not constant"))?;
    w.iter()
        .map(|&x| {
            (x.fract() == 0.0 && x.abs() < 1e9)
                .then_some(x as i64)
                .ok_or_else(|| unsupported(g, n, format!("weight {x} is not an integer")))
        })
        .collect()
}

struct Namer(BTreeMap<&'static str, usize>);

impl Namer {
    fn name(&mut self, op_type: &'static str) -> String {
        let k = self.0.entry(op_type).or_insert(0);
        let s = format!("{op_type}_{k}");
        *k += 1;
        s
    }
}

fn spatial(g: &Graph, v: ValueId) -> [usize; 3] {
    let s = &g.value(v).ty.shape;
    match s.len() {
        4 => [s[1], s[2], s[3]],
        2 => [1, 1, s[1]],
        _ => [1, 1, *s.last().unwrap_or(&1)],
    }
}

/// The threshold type FINN's `minimize_weight_bit_width` gives a standalone thresholding
/// layer on integers: the smallest type holding its (rounded and clipped) thresholds,
/// signed when they or the input are.
fn minimised_threshold_type(int: &[i64], input_signed: bool) -> FinnType {
    let lo = int.iter().copied().min().unwrap_or(0);
    let hi = int.iter().copied().max().unwrap_or(0);
    if lo == 0 && hi == 0 {
        return FinnType::Int {
            bits: if input_signed { 2 } else { 1 },
            signed: input_signed,
        };
    }
    if lo < 0 {
        FinnType::smallest(if lo.abs() > hi { lo } else { -hi - 1 })
    } else if input_signed {
        FinnType::smallest(-hi - 1)
    } else {
        FinnType::smallest(hi)
    }
}

/// Whether transposing `shape` by `perm` leaves the elements in the same order (only axes
/// of size one move relative to the others).
fn keeps_order(shape: &[usize], perm: &[usize]) -> bool {
    let moved: Vec<usize> = perm.iter().copied().filter(|&a| shape[a] > 1).collect();
    moved.windows(2).all(|w| w[0] < w[1])
}

/// FINN's type of the sum of `lhs` and `rhs` (`ElementwiseAdd._derive_out_dtype`, after
/// UG1399): one bit more than the wider input, two when the wider is unsigned and the
/// narrower signed; signed when either is.
fn sum_type(lhs: FinnType, rhs: FinnType) -> FinnType {
    let (lw, rw) = (lhs.bits(), rhs.bits());
    let signed = lhs.signed() || rhs.signed();
    let (wider, narrower) = if rw > lw { (rhs, lhs) } else { (lhs, rhs) };
    let extra = if signed && !wider.signed() && narrower.signed() {
        2
    } else {
        1
    };
    FinnType::Int {
        bits: lw.max(rw) + extra,
        signed,
    }
}

/// The layers with a `DuplicateStreams` after every stream read by more than one layer
/// (FINN's `InferDuplicateStreamsLayer`), each layer's inputs as `(layer, port)`;
/// `reads[i]` names what layer `i` reads (`None`: the graph input, read once).
fn with_duplicates(
    layers: Vec<Layer>,
    reads: &[Vec<Option<usize>>],
    namer: &mut Namer,
) -> Vec<Layer> {
    let mut readers: BTreeMap<Option<usize>, usize> = BTreeMap::new();
    for r in reads.iter().flatten() {
        *readers.entry(*r).or_insert(0) += 1;
    }
    let mut out: Vec<Layer> = Vec::new();
    // where each original stream is read from now: (layer, next port, a duplicate's ports)
    let mut source: BTreeMap<Option<usize>, (usize, usize, bool)> = BTreeMap::new();
    // a copy of stream `from` (shape `shape`, type `dt`) for each of its readers
    let mut duplicate = |out: &mut Vec<Layer>, from: usize, shape: Vec<usize>, dt, src: &str| {
        let copies = readers.get(&Some(from)).copied().unwrap_or(0);
        if copies < 2 {
            return None;
        }
        let (vectors, channels) = shape.split_at(shape.len() - 1);
        out.push(Layer {
            name: namer.name("DuplicateStreams_hls"),
            source: src.to_string(),
            kind: Kind::DuplicateStreams {
                channels: channels[0],
                num_input_vectors: vectors.to_vec(),
                outputs: copies,
            },
            input_dt: dt,
            output_dt: dt,
            pe: 1,
            simd: 1,
            inputs: vec![(out.len() - 1, 0)],
        });
        Some(out.len() - 1)
    };
    let mut reads_of: Vec<(usize, Vec<Option<usize>>)> = Vec::new();
    for (i, l) in layers.into_iter().enumerate() {
        reads_of.push((out.len(), reads[i].clone()));
        let (shape, dt, src) = (l.out_shape(), l.output_dt, l.source.clone());
        out.push(l);
        source.insert(Some(i), (out.len() - 1, 0, false));
        if let Some(d) = duplicate(&mut out, i, shape, dt, &src) {
            source.insert(Some(i), (d, 0, true));
        }
    }
    for (j, rs) in reads_of {
        let mut ins = Vec::new();
        for r in rs {
            if let Some((layer, port, dup)) = source.get_mut(&r) {
                ins.push((*layer, *port));
                *port += usize::from(*dup);
            }
        }
        out[j].inputs = ins;
    }
    out
}

/// Converts a streamlined graph (one input, one output; forks and joins as above).
pub fn convert_to_hw(g: &Graph) -> Result<Dataflow, DataflowError> {
    let order = trellis_passes::order(g)?;
    let [input] = g.inputs()[..] else {
        return Err(DataflowError::Unsupported {
            node: g.name.clone(),
            op: "graph".into(),
            why: format!(
                "{} inputs (a dataflow accelerator streams one)",
                g.inputs().len()
            ),
        });
    };
    let [output] = g.outputs()[..] else {
        return Err(DataflowError::Unsupported {
            node: g.name.clone(),
            op: "graph".into(),
            why: format!(
                "{} outputs (a dataflow accelerator streams one)",
                g.outputs().len()
            ),
        });
    };
    let mut namer = Namer(BTreeMap::new());
    let mut layers: Vec<Layer> = Vec::new();
    let mut host_perm = None;
    let mut host_tail = Vec::new();
    let mut done: std::collections::HashSet<NodeId> = Default::default();
    // the layer writing each value's stream (none: the graph input's stream), and what
    // each layer reads (a layer index, or the graph input)
    let mut stream: HashMap<ValueId, usize> = HashMap::new();
    let mut reads: Vec<Vec<Option<usize>>> = Vec::new();
    for (i, &n) in order.iter().enumerate() {
        if done.contains(&n) {
            continue;
        }
        let node = g.node(n);
        let x = node.inputs.first().copied();
        let before = layers.len();
        // values the node's last layer writes besides its own outputs (a fused threshold's)
        let mut fused: Vec<ValueId> = Vec::new();
        match &node.op {
            Op::Transpose { perm } if i == 0 && x == Some(input) => {
                host_perm = Some(perm.clone());
            }
            Op::Reshape { .. } => {
                // an NHWC map flattened to [N, H·W·C] keeps its stream order (channels
                // fastest; the next product's rows are in that order)
                let s = &g.value(node.inputs[0]).ty.shape;
                let o = &g.value(node.outputs[0]).ty.shape;
                let flat = o.len() == 2 && o[0] == s[0] && (s.len() == 4 || s.len() == 2);
                if !flat {
                    return Err(unsupported(
                        g,
                        n,
                        format!(
                            "a reshape of {s:?} to {o:?} (only a flatten of an NHWC map to [N, H·W·C] streams unchanged)"
                        ),
                    ));
                }
            }
            Op::Transpose { perm } if keeps_order(&g.value(node.inputs[0]).ty.shape, perm) => {
                // moves only axes of size one: the stream is unchanged
            }
            Op::Binary(BinaryOp::Add) if node.inputs.iter().all(|&v| g.const_of(v).is_none()) => {
                let (a, b) = (node.inputs[0], node.inputs[1]);
                let shape = g.value(a).ty.shape.clone();
                if g.value(b).ty.shape != shape {
                    return Err(unsupported(
                        g,
                        n,
                        "a sum of two streams of different shapes",
                    ));
                }
                let (lhs, rhs) = (dt_of(g, a), dt_of(g, b));
                if matches!(lhs, FinnType::Float32) || matches!(rhs, FinnType::Float32) {
                    return Err(unsupported(g, n, "a sum of streams that are not integers"));
                }
                let shape = match shape.len() {
                    4 | 2 => shape.to_vec(),
                    _ => {
                        return Err(unsupported(
                            g,
                            n,
                            "a sum of streams that are not NHWC maps or vectors",
                        ));
                    }
                };
                let exact = trellis_passes::streamline::integer_range(g, node.outputs[0])
                    .ok_or_else(|| unsupported(g, n, "its sums are not exact integers"))?;
                layers.push(Layer {
                    name: namer.name("ElementwiseAdd_hls"),
                    source: node.name.clone(),
                    kind: Kind::ElementwiseAdd {
                        shape,
                        rhs_dt: rhs,
                        exact,
                    },
                    input_dt: lhs,
                    output_dt: sum_type(lhs, rhs),
                    pe: 1,
                    simd: 1,
                    inputs: Vec::new(),
                });
            }
            Op::GlobalAccPool => {
                let [h, w, c] = spatial(g, node.inputs[0]);
                let idt = dt_of(g, node.inputs[0]);
                if matches!(idt, FinnType::Float32) {
                    return Err(unsupported(g, n, "its input is not integer"));
                }
                // FINN types the sum from the input type and the pixel count
                let pixels = (h * w) as i64;
                let extreme = if idt.signed() {
                    pixels * idt.min()
                } else {
                    pixels * idt.max()
                };
                layers.push(Layer {
                    name: namer.name("GlobalAccPool_hls"),
                    source: node.name.clone(),
                    kind: Kind::GlobalAccPool {
                        channels: c,
                        dims: [h, w],
                    },
                    input_dt: idt,
                    output_dt: FinnType::smallest(extreme),
                    pe: 1,
                    simd: 1,
                    inputs: Vec::new(),
                });
            }
            Op::MultiThreshold(_) => {
                let x = node.inputs[0];
                // after a global sum FINN reads the type the sum's layer gives it
                let in_dt = match stream.get(&x).map(|&p| &layers[p]) {
                    Some(l) if matches!(l.kind, Kind::GlobalAccPool { .. }) => l.output_dt,
                    _ => dt_of(g, x),
                };
                let shape = g.value(x).ty.shape.clone();
                let channels = *shape.last().unwrap_or(&1);
                let range = (in_dt.min(), in_dt.max());
                let (mut thresholds, out_dt) = thresholds_of(g, n, channels, in_dt, range)?;
                if !matches!(in_dt, FinnType::Float32) {
                    thresholds.dt = minimised_threshold_type(&thresholds.int, in_dt.signed());
                }
                layers.push(Layer {
                    name: namer.name("Thresholding_rtl"),
                    source: node.name.clone(),
                    kind: Kind::Thresholding {
                        num_input_vectors: shape[..shape.len() - 1].to_vec(),
                        thresholds,
                    },
                    input_dt: in_dt,
                    output_dt: out_dt,
                    pe: 1,
                    simd: 1,
                    inputs: Vec::new(),
                });
            }
            Op::Im2Col(ic) => {
                let [h, w, c] = spatial(g, node.inputs[0]);
                let dt = dt_of(g, node.inputs[0]);
                let [t, l, b, r] = ic.pads;
                if ic.pads.iter().any(|&p| p > 0) {
                    if ic.pad_value != 0 {
                        return Err(unsupported(g, n, "padding with a value other than zero"));
                    }
                    layers.push(Layer {
                        name: namer.name("FMPadding_rtl"),
                        source: node.name.clone(),
                        kind: Kind::FmPadding {
                            img_dim: [h, w],
                            padding: ic.pads,
                            channels: c,
                        },
                        input_dt: dt,
                        output_dt: dt,
                        pe: 1,
                        simd: c,
                        inputs: Vec::new(),
                    });
                }
                let out = spatial(g, node.outputs[0]);
                layers.push(Layer {
                    name: namer.name("ConvolutionInputGenerator_rtl"),
                    source: node.name.clone(),
                    kind: Kind::Swg {
                        ifm_ch: c,
                        ifm_dim: [h + t + b, w + l + r],
                        ofm_dim: [out[0], out[1]],
                        kernel: ic.kernel,
                        stride: ic.strides,
                        dilation: ic.dilations,
                        depthwise: ic.depthwise,
                        ram_style: "distributed".into(),
                    },
                    input_dt: dt,
                    output_dt: dt,
                    pe: 1,
                    simd: c,
                    inputs: Vec::new(),
                });
            }
            Op::MaxPoolNhwc(p) => {
                if p.pads.iter().any(|&x| x > 0) || p.ceil_mode || p.dilations != [1, 1] {
                    return Err(unsupported(g, n, "a padded, dilated or ceil-mode max pool"));
                }
                let [h, w, c] = spatial(g, node.inputs[0]);
                let out = spatial(g, node.outputs[0]);
                let dt = dt_of(g, node.inputs[0]);
                layers.push(Layer {
                    name: namer.name("ConvolutionInputGenerator_rtl"),
                    source: node.name.clone(),
                    kind: Kind::Swg {
                        ifm_ch: c,
                        ifm_dim: [h, w],
                        ofm_dim: [out[0], out[1]],
                        kernel: p.kernel,
                        stride: p.strides,
                        dilation: [1, 1],
                        depthwise: true,
                        ram_style: "distributed".into(),
                    },
                    input_dt: dt,
                    output_dt: dt,
                    pe: 1,
                    simd: c,
                    inputs: Vec::new(),
                });
                layers.push(Layer {
                    name: namer.name("Pool_hls"),
                    source: node.name.clone(),
                    kind: Kind::Pool {
                        channels: c,
                        kernel: p.kernel,
                        out_dims: [out[0], out[1]],
                    },
                    input_dt: dt,
                    output_dt: dt,
                    pe: c,
                    simd: 1,
                    inputs: Vec::new(),
                });
            }
            Op::MatMul | Op::XnorPopcountMatMul => {
                let xnor = matches!(node.op, Op::XnorPopcountMatMul);
                let x = node.inputs[0];
                let idt = dt_of(g, x);
                if matches!(idt, FinnType::Float32) {
                    return Err(unsupported(g, n, "its input is not integer"));
                }
                let wv = node.inputs[1];
                let wshape = g.value(wv).ty.shape.clone();
                if wshape.len() != 2 {
                    return Err(unsupported(g, n, "its weights are not a matrix"));
                }
                let (mw, mh) = (wshape[0], wshape[1]);
                let weights = int_weights(g, n, wv)?;
                let xs = g.value(x).ty.shape.clone();
                let from = g.producer(x).map(|p| &g.node(p).op);
                let depthwise = match from {
                    Some(Op::Im2Col(ic)) if ic.depthwise => Some(ic.kernel),
                    _ => None,
                };
                let consumer = sole_consumer(g, node.outputs[0])
                    .filter(|&c| matches!(g.node(c).op, Op::MultiThreshold(_)));
                let (thresholds, out_dt, acc_dt, weight_dt, kind_weights);
                if let Some(kernel) = depthwise {
                    // block-diagonal [kh·kw·C, C] → each channel's own kernel
                    let k = kernel[0] * kernel[1];
                    let c = mh;
                    if mw != k * c {
                        return Err(unsupported(
                            g,
                            n,
                            "a depthwise product whose weights are not block-diagonal",
                        ));
                    }
                    let mut dense = vec![0i64; c * k];
                    for (r, row) in weights.chunks(mh).enumerate() {
                        for (col, &v) in row.iter().enumerate() {
                            let (kk, ch) = (r / c, r % c);
                            if ch == col {
                                dense[ch * k + kk] = v;
                            } else if v != 0 {
                                return Err(unsupported(
                                    g,
                                    n,
                                    "a depthwise product whose weights are not block-diagonal",
                                ));
                            }
                        }
                    }
                    // accumulator over each channel's k products: weights as [k][C]
                    let mut by_tap = vec![0i64; k * c];
                    for ch in 0..c {
                        for kk in 0..k {
                            by_tap[kk * c + ch] = dense[ch * k + kk];
                        }
                    }
                    acc_dt = accumulator(&by_tap, k, c, idt);
                    weight_dt = weight_type(&dense);
                    kind_weights = dense;
                } else {
                    let bip: Vec<i64> = if xnor {
                        weights.iter().map(|&w| 2 * w - 1).collect()
                    } else {
                        weights.clone()
                    };
                    acc_dt = accumulator(&bip, mw, mh, idt);
                    weight_dt = weight_type(&weights);
                    kind_weights = weights;
                }
                if let Some(c) = consumer {
                    let range = trellis_passes::streamline::integer_range(g, node.outputs[0])
                        .unwrap_or((acc_dt.min(), acc_dt.max()));
                    let (t, odt) = thresholds_of(g, c, mh, acc_dt, range)?;
                    thresholds = Some(t);
                    out_dt = odt;
                    done.insert(c);
                    fused.extend(g.node(c).outputs.iter().copied());
                } else {
                    // (the last layer's is widened to whole bytes below)
                    thresholds = None;
                    out_dt = acc_dt;
                }
                let source = node.name.clone();
                let exact = trellis_passes::streamline::integer_range(g, node.outputs[0])
                    .unwrap_or((acc_dt.min(), acc_dt.max()));
                let xabs = idt.min().abs().max(idt.max().abs());
                let (rows, cols) = if depthwise.is_some() {
                    (kind_weights.len() / mh, mh)
                } else {
                    (mw, mh)
                };
                let bound = if xnor {
                    mw as i64
                } else {
                    (0..cols)
                        .map(|c| {
                            (0..rows)
                                .map(|r| {
                                    // dense: [MW][MH]; depthwise: [C][K] (channel-major)
                                    let w = if depthwise.is_some() {
                                        kind_weights[c * rows + r]
                                    } else {
                                        kind_weights[r * cols + c]
                                    };
                                    w.abs() * xabs
                                })
                                .sum::<i64>()
                        })
                        .max()
                        .unwrap_or(0)
                };
                if let Some(kernel) = depthwise {
                    layers.push(Layer {
                        name: namer.name("VVAU_hls"),
                        source,
                        kind: Kind::Vvau {
                            channels: mh,
                            kernel,
                            dim: [xs[1], xs[2]],
                            weights: kind_weights,
                            weight_dt,
                            acc_dt,
                            thresholds,
                            exact,
                            bound,
                            mem_mode: "internal_decoupled".into(),
                            ram_style: "auto".into(),
                            res_type: "lut".into(),
                        },
                        input_dt: idt,
                        output_dt: out_dt,
                        pe: mh,
                        simd: 1,
                        inputs: Vec::new(),
                    });
                } else {
                    layers.push(Layer {
                        name: namer.name("MVAU_hls"),
                        source,
                        kind: Kind::Mvau {
                            mw,
                            mh,
                            num_input_vectors: xs[..xs.len() - 1].to_vec(),
                            weights: kind_weights,
                            weight_dt,
                            acc_dt,
                            thresholds,
                            exact,
                            bound,
                            binary_xnor: xnor,
                            mem_mode: "internal_decoupled".into(),
                            ram_style: "auto".into(),
                            res_type: "lut".into(),
                        },
                        input_dt: idt,
                        output_dt: out_dt,
                        pe: 1,
                        simd: 1,
                        inputs: Vec::new(),
                    });
                }
            }
            Op::TopK { k, largest, .. } => {
                let x = node.inputs[0];
                let s = &g.value(x).ty.shape;
                if !largest || s.len() != 2 {
                    return Err(unsupported(
                        g,
                        n,
                        "a TopK other than the largest of [N, classes]",
                    ));
                }
                let labels = s[1];
                layers.push(Layer {
                    name: namer.name("LabelSelect_hls"),
                    source: node.name.clone(),
                    kind: Kind::LabelSelect { labels, k: *k },
                    input_dt: dt_of(g, x),
                    output_dt: FinnType::smallest(labels as i64 - 1),
                    pe: 1,
                    simd: 1,
                    inputs: Vec::new(),
                });
            }
            _ => {
                // float work after the last integer layer runs on the host (FINN leaves
                // unmapped nodes at the end of the graph to software); anywhere else it
                // would split the accelerator
                let rest = &order[i..];
                let float_tail = rest.iter().all(|&m| {
                    g.node(m)
                        .outputs
                        .iter()
                        .all(|&o| matches!(dt_of(g, o), FinnType::Float32))
                });
                if !float_tail || layers.is_empty() {
                    return Err(unsupported(g, n, "no hardware layer computes it"));
                }
                host_tail = rest.iter().map(|&m| g.node(m).name.clone()).collect();
                break;
            }
        }
        if layers.len() == before {
            // a pass-through: the output is the input's stream
            if let Some(&p) = x.and_then(|x| stream.get(&x)) {
                for &o in &node.outputs {
                    stream.insert(o, p);
                }
            }
            continue;
        }
        // the node's layers form a chain: the first reads the node's streams
        let data = if matches!(node.op, Op::Binary(_)) {
            node.inputs.clone()
        } else {
            vec![node.inputs[0]]
        };
        for k in before..layers.len() {
            reads.push(if k == before {
                data.iter().map(|v| stream.get(v).copied()).collect()
            } else {
                vec![Some(k - 1)]
            });
        }
        for &o in node.outputs.iter().chain(&fused) {
            stream.insert(o, layers.len() - 1);
        }
    }
    if reads.iter().flatten().filter(|r| r.is_none()).count() > 1 {
        return Err(DataflowError::Unsupported {
            node: g.value(input).name.clone(),
            op: "graph input".into(),
            why: "it is read by more than one layer (fork it after a first layer)".into(),
        });
    }
    let mut layers = with_duplicates(layers, &reads, &mut namer);
    // the accelerator's output leaves in whole bytes: a last matrix unit without
    // thresholds has its accumulator, and so its output, rounded up to a multiple of 8
    // bits (FINN's minimize_accumulator_width for a node without successors)
    if let Some(l) = layers.last_mut()
        && let Kind::Mvau {
            acc_dt,
            thresholds: None,
            ..
        }
        | Kind::Vvau {
            acc_dt,
            thresholds: None,
            ..
        } = &mut l.kind
    {
        *acc_dt = acc_dt.round_up_to_bytes();
        l.output_dt = *acc_dt;
    }
    // each layer reads the type its producer writes (a last matrix unit's accumulator
    // type is FINN's, wider than the graph's exact range); pass-through layers keep it
    for i in 0..layers.len() {
        let dts: Vec<FinnType> = layers[i]
            .inputs
            .iter()
            .map(|&(p, _)| layers[p].output_dt)
            .collect();
        let l = &mut layers[i];
        if let Some(&dt) = dts.first() {
            l.input_dt = dt;
        }
        match &mut l.kind {
            Kind::Swg { .. }
            | Kind::FmPadding { .. }
            | Kind::Pool { .. }
            | Kind::DuplicateStreams { .. } => l.output_dt = l.input_dt,
            Kind::ElementwiseAdd { rhs_dt, .. } => {
                if let Some(&dt) = dts.get(1) {
                    *rhs_dt = dt;
                }
                l.output_dt = sum_type(l.input_dt, *rhs_dt);
            }
            _ => {}
        }
    }
    // one sink: every stream but the last layer's is read
    for i in 0..layers.len().saturating_sub(1) {
        if readers(&layers, i).iter().any(Vec::is_empty) {
            return Err(DataflowError::Unsupported {
                node: layers[i].source.clone(),
                op: layers[i].op_type().into(),
                why: "its output leaves the accelerator before the end (a dataflow streams one output)".into(),
            });
        }
    }
    if layers.is_empty() {
        return Err(DataflowError::Unsupported {
            node: g.name.clone(),
            op: "graph".into(),
            why: "nothing to put on the accelerator".into(),
        });
    }
    Ok(Dataflow {
        layers,
        input: (
            g.value(input).name.clone(),
            g.value(input).ty.shape.to_vec(),
            host_perm,
        ),
        output: (
            g.value(output).name.clone(),
            g.value(output).ty.shape.to_vec(),
        ),
        host_tail,
    })
}

#[cfg(test)]
mod tests {
    use super::{FinnType, sum_type};

    fn int(bits: u32, signed: bool) -> FinnType {
        FinnType::Int { bits, signed }
    }

    /// FINN's `ElementwiseAdd._derive_out_dtype` (finn-plus 1.6.1): one bit more than the
    /// wider input, two when the wider is unsigned and the narrower signed.
    #[test]
    fn sums_are_typed_as_finn_types_them() {
        let cases = [
            ((4, false), (4, true), "INT6"),
            ((4, false), (4, false), "UINT5"),
            ((8, true), (4, false), "INT9"),
            ((8, false), (4, true), "INT10"),
            ((4, true), (8, false), "INT10"),
            ((3, true), (5, true), "INT6"),
        ];
        for ((a, sa), (b, sb), want) in cases {
            assert_eq!(
                sum_type(int(a, sa), int(b, sb)).name(),
                want,
                "{a} {sa} + {b} {sb}"
            );
        }
    }
}
