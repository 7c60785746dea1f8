//! The Edge TPU profile: which operators of an int8 TFLite model Google's
//! `edgetpu_compiler` would map, predicted from its documented rules, and how the
//! parameters fit the on-chip cache.
//!
//! Rules checked, per operator (first failure wins, reported with the compiler's own
//! status wording):
//! - every activation tensor is int8 (float → "unsupported data type": QUANTIZE from
//!   float, DEQUANTIZE, float ops);
//! - the operator is in the supported table, at a version the compiler reads
//!   (RESIZE_NEAREST_NEIGHBOR with half-pixel centres is version 3 and is refused);
//! - only the three innermost dimensions of a tensor exceed 1 (so batch 1);
//! - per-op limits: no fused activation on pools and concatenations; a constant
//!   concatenation input only as one zero pad of two; equal x/y dilation; a fully
//!   connected output one-dimensional with the default weight format; MEAN not over the
//!   batch and over depth only for a multiple of 4; PAD, SPLIT not on the batch; SOFTMAX
//!   on a 1-D input of at most 16 000 elements.
//!
//! Partitioning follows the compiler's single-segment rule: leading unsupported
//! operators run on the CPU, then the run of mapped operators, and from the first
//! unsupported operator after it everything runs on the CPU ("More than one subgraph is
//! not supported"). Parameter bytes of the mapped operators fill the board's cache
//! (~8 MiB); the rest streams from host memory on every inference.
//!
//! What cannot be predicted: the compiler's "unspecified limitation" cases (resize and
//! reshape of large tensors among them) — the report flags those operators — and the
//! TPU executable itself, which only `edgetpu_compiler` produces.

use super::model::{Activation, Model, Operator, Options, TType};
use super::schema::BuiltinOperator as B;
use serde::Serialize;
use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write;

/// The compiler's status for a mapped operator.
pub const MAPPED: &str = "Mapped to Edge TPU";
/// A per-op limit the compiler reports without detail.
pub const UNSPECIFIED: &str =
    "Operation is otherwise supported, but not mapped due to some unspecified limitation";
/// A supported operator after the segment ended.
pub const MORE_THAN_ONE: &str = "More than one subgraph is not supported";
/// Float (or other non-int8) data.
pub const DATA_TYPE: &str = "Operation is working on an unsupported data type";
/// An operator version the compiler does not read.
pub const VERSION: &str = "Operation version not supported";
/// Not in the compiler's table.
pub const NOT_SUPPORTED: &str = "Operation not supported";
/// More than three non-unit innermost dimensions.
pub const RANK: &str = "Tensor has unsupported rank (up to 3 innermost dimensions mapped)";

/// Operators the Edge TPU compiler maps, with the highest version it reads.
const SUPPORTED: &[(B, i32)] = &[
    (B::ADD, 2),
    (B::SUB, 2),
    (B::MUL, 2),
    (B::MAXIMUM, 2),
    (B::MINIMUM, 2),
    (B::LOGISTIC, 2),
    (B::TANH, 2),
    (B::RELU, 2),
    (B::RELU6, 2),
    (B::RELU_N1_TO_1, 1),
    (B::AVERAGE_POOL_2D, 2),
    (B::MAX_POOL_2D, 2),
    (B::CONCATENATION, 2),
    (B::CONV_2D, 3),
    (B::DEPTHWISE_CONV_2D, 3),
    (B::EXPAND_DIMS, 1),
    (B::FULLY_CONNECTED, 4),
    (B::L2_NORMALIZATION, 2),
    (B::MEAN, 2),
    (B::PACK, 2),
    (B::PAD, 2),
    (B::PRELU, 1),
    (B::QUANTIZE, 1),
    (B::REDUCE_MAX, 2),
    (B::REDUCE_MIN, 2),
    (B::RESHAPE, 1),
    (B::RESIZE_BILINEAR, 2),
    (B::RESIZE_NEAREST_NEIGHBOR, 2),
    (B::SLICE, 2),
    (B::SOFTMAX, 2),
    (B::SPACE_TO_DEPTH, 2),
    (B::SPLIT, 2),
    (B::SQUEEZE, 1),
    (B::STRIDED_SLICE, 2),
    (B::TRANSPOSE_CONV, 3),
];

/// One operator's predicted placement.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct OpPlacement {
    /// Index in the model's operator list.
    pub index: usize,
    /// Operator name (`CONV_2D` …).
    pub op: String,
    /// Runs on the Edge TPU.
    pub tpu: bool,
    /// The compiler's status string.
    pub status: String,
    /// Which rule decided it, in our words (empty when mapped without remark).
    pub detail: String,
}

/// The predicted compilation of a model.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct EdgeTpuReport {
    /// Every operator, in order.
    pub ops: Vec<OpPlacement>,
    /// Operators on the TPU.
    pub tpu_ops: usize,
    /// Operators on the CPU.
    pub cpu_ops: usize,
    /// Edge TPU subgraphs (0 or 1).
    pub subgraphs: usize,
    /// Parameter bytes of the mapped operators.
    pub parameter_bytes: u64,
    /// Of which cached on chip.
    pub on_chip_bytes: u64,
    /// Cache left.
    pub on_chip_remaining_bytes: u64,
    /// Streamed from host memory on every inference.
    pub off_chip_bytes: u64,
    /// The cache size assumed.
    pub cache_bytes: u64,
    /// Size of the input `.tflite`.
    pub model_bytes: u64,
    /// Mapped operators whose mapping depends on sizes the documentation does not give.
    pub uncertain: Vec<usize>,
}

fn is_int8(t: TType) -> bool {
    matches!(t, TType::I8 | TType::U8)
}

fn effective_1d(shape: &[i32]) -> bool {
    shape.iter().rev().skip(1).all(|&d| d == 1)
}

/// Checks one operator: `Err((status, detail))` when the compiler would not map it.
fn check(m: &Model, op: &Operator) -> Result<Option<String>, (&'static str, String)> {
    let code = m.opcode_of(op);
    if code.custom.is_some() {
        return Err((NOT_SUPPORTED, format!("custom op {}", code.name())));
    }
    let b = B(code.code);
    let acts: Vec<i32> = op
        .inputs
        .iter()
        .chain(&op.outputs)
        .copied()
        .filter(|&t| t >= 0 && !m.is_constant(t))
        .collect();
    for &t in &acts {
        let d = &m.tensors[t as usize];
        if !is_int8(d.ty) {
            return Err((DATA_TYPE, format!("tensor {:?} is {}", d.name, d.ty.name())));
        }
    }
    for &t in &op.inputs {
        if t >= 0 && m.is_constant(t) {
            let d = &m.tensors[t as usize];
            if matches!(d.ty, TType::F32 | TType::F16) {
                return Err((
                    DATA_TYPE,
                    format!("constant {:?} is {}", d.name, d.ty.name()),
                ));
            }
        }
    }
    let Some(&(_, max_version)) = SUPPORTED.iter().find(|(s, _)| *s == b) else {
        return Err((
            NOT_SUPPORTED,
            format!("{} is not in the Edge TPU's op table", code.name()),
        ));
    };
    if code.version > max_version {
        return Err((
            VERSION,
            format!(
                "version {} (the compiler reads up to {max_version})",
                code.version
            ),
        ));
    }
    for &t in &acts {
        let d = &m.tensors[t as usize];
        let r = d.shape.len();
        if r > 3 && d.shape[..r - 3].iter().any(|&x| x != 1) {
            return Err((RANK, format!("tensor {:?} has shape {:?}", d.name, d.shape)));
        }
    }
    let shape = |t: i32| m.tensors[t as usize].shape.clone();
    let limit = |why: String| Err((UNSPECIFIED, why));
    match (&op.options, b) {
        (Options::Pool { act, .. }, _) if *act != Activation::None => {
            return limit("a pool with a fused activation".into());
        }
        (Options::Concat { act, .. }, _) if *act != Activation::None => {
            return limit("a concatenation with a fused activation".into());
        }
        (Options::Conv2D { dilation, .. } | Options::Depthwise { dilation, .. }, _)
            if dilation[0] != dilation[1] =>
        {
            return limit(format!(
                "dilation {}x{} differs in x and y",
                dilation[0], dilation[1]
            ));
        }
        (Options::FullyConnected { shuffled: true, .. }, _) => {
            return limit("weights not in the default format".into());
        }
        (Options::FullyConnected { .. }, _) if !effective_1d(&shape(op.outputs[0])) => {
            return limit(format!(
                "output {:?} is not one-dimensional",
                shape(op.outputs[0])
            ));
        }
        _ => {}
    }
    if b == B::CONCATENATION {
        let consts: Vec<i32> = op
            .inputs
            .iter()
            .copied()
            .filter(|&t| m.is_constant(t))
            .collect();
        if !consts.is_empty() {
            let zero = |t: i32| {
                let d = &m.tensors[t as usize];
                let zp = d.quant.as_ref().map_or(0, |q| q.zero_point[0]);
                m.data(t).iter().all(|&v| v as i8 as i64 == zp)
            };
            if op.inputs.len() != 2 || consts.len() != 1 || !zero(consts[0]) {
                return limit("a constant input other than one zero pad of two inputs".into());
            }
        }
    }
    let const_ints = |t: i32| -> Vec<i32> {
        m.data(t)
            .chunks(4)
            .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    };
    match b {
        B::MEAN => {
            if let Some(&a) = op.inputs.get(1).filter(|&&a| m.is_constant(a)) {
                let rank = shape(op.inputs[0]).len() as i32;
                let axes: Vec<i32> = const_ints(a).iter().map(|&x| (x + rank) % rank).collect();
                if axes.contains(&0) && rank > 1 {
                    return limit("MEAN over the batch dimension".into());
                }
                let depth = *shape(op.inputs[0]).last().unwrap_or(&1);
                if axes.contains(&(rank - 1)) && depth % 4 != 0 {
                    return limit(format!(
                        "MEAN over a depth of {depth} (a multiple of 4 maps)"
                    ));
                }
            }
        }
        B::PAD => {
            if let Some(&p) = op.inputs.get(1).filter(|&&p| m.is_constant(p)) {
                let v = const_ints(p);
                if v.len() >= 2 && (v[0] != 0 || v[1] != 0) && shape(op.inputs[0]).len() >= 3 {
                    return limit("padding in the batch dimension".into());
                }
            }
        }
        B::SPLIT => {
            if let Some(&a) = op.inputs.first().filter(|&&a| m.is_constant(a))
                && const_ints(a).first() == Some(&0)
            {
                return limit("a split of the batch dimension".into());
            }
        }
        B::SOFTMAX => {
            let s = shape(op.inputs[0]);
            let n: i64 = s.iter().map(|&d| d as i64).product();
            if !effective_1d(&s) || n > 16_000 {
                return limit(format!(
                    "SOFTMAX needs a 1-D input of at most 16000 elements, got {s:?}"
                ));
            }
        }
        B::RESIZE_BILINEAR | B::RESIZE_NEAREST_NEIGHBOR => {
            return Ok(Some(
                "maps only at some sizes (undocumented); confirm with edgetpu_compiler".into(),
            ));
        }
        _ => {}
    }
    Ok(None)
}

/// Predicts how `edgetpu_compiler` partitions `m` (`model_bytes` long) with a parameter
/// cache of `cache_bytes`.
pub fn analyse(m: &Model, model_bytes: u64, cache_bytes: u64) -> EdgeTpuReport {
    let mut ops = Vec::new();
    let mut state = 0; // 0: before the segment, 1: in it, 2: after it
    let mut uncertain = Vec::new();
    for (i, op) in m.operators.iter().enumerate() {
        let name = m.opcode_of(op).name();
        let checked = check(m, op);
        let (tpu, status, detail) = match (state, checked) {
            (0, Err((s, d))) => (false, s, d),
            (0 | 1, Ok(note)) => {
                state = 1;
                if note.is_some() {
                    uncertain.push(i);
                }
                (true, MAPPED, note.unwrap_or_default())
            }
            (1, Err((s, d))) => {
                state = 2;
                (false, s, d)
            }
            (_, Err((s, d))) => (false, s, d),
            (_, Ok(_)) => (
                false,
                MORE_THAN_ONE,
                "after the first operator the TPU cannot run".into(),
            ),
        };
        ops.push(OpPlacement {
            index: i,
            op: name,
            tpu,
            status: status.to_string(),
            detail,
        });
    }
    // Parameter bytes of mapped operators (each buffer once).
    let mut buffers = BTreeSet::new();
    for (op, p) in m.operators.iter().zip(&ops) {
        if p.tpu {
            for &t in &op.inputs {
                if t >= 0 && m.is_constant(t) {
                    buffers.insert(m.tensors[t as usize].buffer);
                }
            }
        }
    }
    let parameter_bytes: u64 = buffers
        .iter()
        .map(|&b| m.buffers[b as usize].len() as u64)
        .sum();
    let on_chip = parameter_bytes.min(cache_bytes);
    let tpu_ops = ops.iter().filter(|p| p.tpu).count();
    EdgeTpuReport {
        cpu_ops: ops.len() - tpu_ops,
        tpu_ops,
        subgraphs: usize::from(tpu_ops > 0),
        ops,
        parameter_bytes,
        on_chip_bytes: on_chip,
        on_chip_remaining_bytes: cache_bytes - on_chip,
        off_chip_bytes: parameter_bytes - on_chip,
        cache_bytes,
        model_bytes,
        uncertain,
    }
}

/// A size as the compiler prints it (`7.37MiB`, `2.25KiB`, `0.00B`).
pub fn size(b: u64) -> String {
    let x = b as f64;
    if x >= 1024.0 * 1024.0 {
        format!("{:.2}MiB", x / (1024.0 * 1024.0))
    } else if x >= 1024.0 {
        format!("{:.2}KiB", x / 1024.0)
    } else {
        format!("{x:.2}B")
    }
}

impl EdgeTpuReport {
    /// The per-operator table (`Operator / Count / Status`), one row per (op, status).
    fn table(&self) -> String {
        let mut rows: BTreeMap<(String, String), usize> = BTreeMap::new();
        for p in &self.ops {
            *rows.entry((p.op.clone(), p.status.clone())).or_default() += 1;
        }
        let mut s = format!("{:<31}{:<11}{}\n\n", "Operator", "Count", "Status");
        for ((op, status), count) in rows {
            let _ = writeln!(s, "{op:<31}{count:<11}{status}");
        }
        s
    }

    /// The summary in the layout `edgetpu_compiler` prints, for a model file `input`.
    pub fn summary(&self, input: &str) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "Edge TPU partition predicted by Trellis from the documented rules (not a compilation;\nthe TPU model comes from `edgetpu_compiler -s {input}`).\n"
        );
        let _ = writeln!(s, "Input model: {input}");
        let _ = writeln!(s, "Input size: {}", size(self.model_bytes));
        let _ = writeln!(
            s,
            "On-chip memory used for caching model parameters: {}",
            size(self.on_chip_bytes)
        );
        let _ = writeln!(
            s,
            "On-chip memory remaining for caching model parameters: {}",
            size(self.on_chip_remaining_bytes)
        );
        let _ = writeln!(
            s,
            "Off-chip memory used for streaming uncached model parameters: {}",
            size(self.off_chip_bytes)
        );
        let _ = writeln!(s, "Number of Edge TPU subgraphs: {}", self.subgraphs);
        let _ = writeln!(s, "Total number of operations: {}", self.ops.len());
        let _ = writeln!(s);
        if self.cpu_ops > 0 {
            let _ = writeln!(
                s,
                "Not all operations are supported by the Edge TPU: those not mapped run on the CPU, which is slower (requirements: g.co/coral/model-reqs)."
            );
        }
        let _ = writeln!(
            s,
            "Number of operations that will run on Edge TPU: {}",
            self.tpu_ops
        );
        let _ = writeln!(
            s,
            "Number of operations that will run on CPU: {}",
            self.cpu_ops
        );
        let _ = writeln!(s);
        s.push_str(&self.table());
        if !self.uncertain.is_empty() {
            let _ = writeln!(
                s,
                "\n{} mapped operation(s) depend on sizes the documentation does not give (see the log).",
                self.uncertain.len()
            );
        }
        s
    }

    /// The per-operator log: every operator with its status and the rule behind it.
    pub fn log(&self, input: &str) -> String {
        let mut s = format!(
            "Edge TPU partition predicted by Trellis\nInput: {input}\n\n{:<6}{:<26}{:<5}{}\n",
            "#", "Operator", "TPU", "Status / rule"
        );
        for p in &self.ops {
            let _ = write!(
                s,
                "{:<6}{:<26}{:<5}{}",
                p.index,
                p.op,
                if p.tpu { "yes" } else { "no" },
                p.status
            );
            if !p.detail.is_empty() {
                let _ = write!(s, " ({})", p.detail);
            }
            s.push('\n');
        }
        s
    }
}

#[cfg(test)]
mod tests {
    //! Hand-made models, one per documented rule.
    use super::*;
    use crate::tflite::model::{OpCode, Padding, QParams, TensorDef};

    /// A small model builder: int8 activations unless told otherwise.
    struct M(Model);

    impl M {
        fn new() -> M {
            M(Model::new("t", "hand-made"))
        }

        fn t(&mut self, shape: &[i32], ty: TType) -> i32 {
            self.0.tensors.push(TensorDef {
                name: format!("t{}", self.0.tensors.len()),
                shape: shape.to_vec(),
                ty,
                buffer: 0,
                quant: (ty == TType::I8).then(|| QParams {
                    scale: vec![0.1],
                    zero_point: vec![0],
                    dim: 0,
                }),
            });
            (self.0.tensors.len() - 1) as i32
        }

        fn c(&mut self, shape: &[i32], ty: TType, data: Vec<u8>) -> i32 {
            let t = self.t(shape, ty);
            self.0.buffers.push(data);
            self.0.tensors[t as usize].buffer = (self.0.buffers.len() - 1) as u32;
            t
        }

        fn op(&mut self, code: B, version: i32, ins: Vec<i32>, outs: Vec<i32>, o: Options) {
            let idx = self
                .0
                .opcodes
                .iter()
                .position(|c| c.code == code.0 && c.version == version)
                .unwrap_or_else(|| {
                    self.0.opcodes.push(OpCode {
                        code: code.0,
                        version,
                        custom: None,
                    });
                    self.0.opcodes.len() - 1
                });
            self.0.operators.push(Operator {
                opcode: idx as u32,
                inputs: ins,
                outputs: outs,
                options: o,
            });
        }

        /// A mapped 1×1 CONV_2D from `x` (8 channels, NHWC).
        fn conv(&mut self, x: i32) -> i32 {
            let s = self.0.tensors[x as usize].shape.clone();
            let w = self.c(&[8, 1, 1, 8], TType::I8, vec![1; 64]);
            let b = self.c(&[8], TType::I32, vec![0; 32]);
            let y = self.t(&s, TType::I8);
            let conv = Options::Conv2D {
                padding: Padding::Same,
                stride: [1, 1],
                dilation: [1, 1],
                act: Activation::None,
            };
            self.op(B::CONV_2D, 3, vec![x, w, b], vec![y], conv);
            y
        }

        fn report(&self) -> EdgeTpuReport {
            analyse(&self.0, 1000, 8 << 20)
        }
    }

    fn status(r: &EdgeTpuReport, i: usize) -> (&str, bool) {
        (r.ops[i].status.as_str(), r.ops[i].tpu)
    }

    #[test]
    fn float_edges_stay_on_the_cpu_and_the_middle_maps() {
        let mut m = M::new();
        let f = m.t(&[1, 4, 4, 8], TType::F32);
        let q = m.t(&[1, 4, 4, 8], TType::I8);
        m.op(B::QUANTIZE, 1, vec![f], vec![q], Options::Empty(0));
        let y = m.conv(q);
        let z = m.conv(y);
        let o = m.t(&[1, 4, 4, 8], TType::F32);
        m.op(B::DEQUANTIZE, 2, vec![z], vec![o], Options::Empty(0));
        let r = m.report();
        assert_eq!(status(&r, 0), (DATA_TYPE, false));
        assert_eq!(status(&r, 1), (MAPPED, true));
        assert_eq!(status(&r, 2), (MAPPED, true));
        assert_eq!(status(&r, 3), (DATA_TYPE, false));
        assert_eq!((r.tpu_ops, r.cpu_ops, r.subgraphs), (2, 2, 1));
        // Parameters: two 64-byte filters and two 32-byte biases.
        assert_eq!(r.parameter_bytes, 192);
        assert_eq!(r.off_chip_bytes, 0);
    }

    #[test]
    fn everything_after_an_unsupported_op_runs_on_the_cpu() {
        let mut m = M::new();
        let x = m.t(&[1, 4, 4, 8], TType::I8);
        let y = m.conv(x);
        let z = m.t(&[1, 4, 4, 8], TType::I8);
        m.op(
            B::LEAKY_RELU,
            2,
            vec![y],
            vec![z],
            Options::LeakyRelu { alpha: 0.1 },
        );
        let w = m.conv(z);
        let _ = m.conv(w);
        let r = m.report();
        assert_eq!(status(&r, 0), (MAPPED, true));
        assert_eq!(status(&r, 1), (NOT_SUPPORTED, false));
        assert_eq!(status(&r, 2), (MORE_THAN_ONE, false));
        assert_eq!(status(&r, 3), (MORE_THAN_ONE, false));
        // Only the mapped conv's parameters count.
        assert_eq!(r.parameter_bytes, 96);
        let text = r.summary("m.tflite");
        assert!(
            text.contains("Number of operations that will run on Edge TPU: 1"),
            "{text}"
        );
        assert!(text.contains("Number of operations that will run on CPU: 3"));
        assert!(text.contains(&format!("{:<31}{:<11}{}", "CONV_2D", 2, MORE_THAN_ONE)));
        assert!(text.contains(&format!("{:<31}{:<11}{}", "LEAKY_RELU", 1, NOT_SUPPORTED)));
    }

    #[test]
    fn only_the_three_innermost_dimensions_may_exceed_one() {
        let mut m = M::new();
        let x = m.t(&[2, 4, 4, 8], TType::I8);
        let _ = m.conv(x);
        let r = m.report();
        assert_eq!(status(&r, 0), (RANK, false));
        let mut m = M::new();
        let x = m.t(&[1, 4, 4, 8], TType::I8);
        let y = m.t(&[1, 4, 4, 2, 4], TType::I8);
        let s = m.c(&[5], TType::I32, vec![0; 20]);
        m.op(
            B::RESHAPE,
            1,
            vec![x, s],
            vec![y],
            Options::Reshape { new_shape: vec![] },
        );
        assert_eq!(status(&m.report(), 0), (RANK, false));
    }

    #[test]
    fn versions_beyond_the_compilers_are_refused() {
        let mut m = M::new();
        let x = m.t(&[1, 4, 4, 8], TType::I8);
        let y = m.t(&[1, 8, 8, 8], TType::I8);
        let s = m.c(&[2], TType::I32, vec![8, 0, 0, 0, 8, 0, 0, 0]);
        let o = Options::Resize {
            align_corners: false,
            half_pixel_centers: true,
        };
        m.op(
            B::RESIZE_NEAREST_NEIGHBOR,
            3,
            vec![x, s],
            vec![y],
            o.clone(),
        );
        assert_eq!(status(&m.report(), 0), (VERSION, false));
        // Version 2 maps, flagged as size-dependent.
        let mut m = M::new();
        let x = m.t(&[1, 4, 4, 8], TType::I8);
        let y = m.t(&[1, 8, 8, 8], TType::I8);
        let s = m.c(&[2], TType::I32, vec![8, 0, 0, 0, 8, 0, 0, 0]);
        m.op(B::RESIZE_NEAREST_NEIGHBOR, 2, vec![x, s], vec![y], o);
        let r = m.report();
        assert_eq!(status(&r, 0), (MAPPED, true));
        assert_eq!(r.uncertain, vec![0]);
    }

    #[test]
    fn per_op_limits() {
        let pool = |act| Options::Pool {
            padding: Padding::Valid,
            stride: [2, 2],
            filter: [2, 2],
            act,
        };
        // A pool with a fused activation.
        let mut m = M::new();
        let x = m.t(&[1, 4, 4, 8], TType::I8);
        let y = m.t(&[1, 2, 2, 8], TType::I8);
        m.op(B::MAX_POOL_2D, 2, vec![x], vec![y], pool(Activation::Relu));
        assert_eq!(status(&m.report(), 0), (UNSPECIFIED, false));
        // Unequal dilation.
        let mut m = M::new();
        let x = m.t(&[1, 4, 4, 8], TType::I8);
        let w = m.c(&[8, 3, 3, 8], TType::I8, vec![0; 576]);
        let b = m.c(&[8], TType::I32, vec![0; 32]);
        let y = m.t(&[1, 4, 4, 8], TType::I8);
        let o = Options::Conv2D {
            padding: Padding::Same,
            stride: [1, 1],
            dilation: [2, 1],
            act: Activation::None,
        };
        m.op(B::CONV_2D, 3, vec![x, w, b], vec![y], o);
        assert_eq!(status(&m.report(), 0), (UNSPECIFIED, false));
        // A fully connected layer with a two-dimensional output.
        let mut m = M::new();
        let x = m.t(&[2, 8], TType::I8);
        let w = m.c(&[4, 8], TType::I8, vec![0; 32]);
        let b = m.c(&[4], TType::I32, vec![0; 16]);
        let y = m.t(&[2, 4], TType::I8);
        let fc = Options::FullyConnected {
            act: Activation::None,
            keep_num_dims: false,
            shuffled: false,
        };
        m.op(B::FULLY_CONNECTED, 4, vec![x, w, b], vec![y], fc);
        assert_eq!(status(&m.report(), 0), (UNSPECIFIED, false));
        // A concatenation with a non-zero constant.
        let mut m = M::new();
        let x = m.t(&[1, 4, 4, 8], TType::I8);
        let k = m.c(&[1, 4, 4, 8], TType::I8, vec![3; 128]);
        let y = m.t(&[1, 4, 4, 16], TType::I8);
        let cat = Options::Concat {
            axis: 3,
            act: Activation::None,
        };
        m.op(B::CONCATENATION, 2, vec![x, k], vec![y], cat.clone());
        assert_eq!(status(&m.report(), 0), (UNSPECIFIED, false));
        // ... but a zero pad of two inputs maps.
        let mut m = M::new();
        let x = m.t(&[1, 4, 4, 8], TType::I8);
        let k = m.c(&[1, 4, 4, 8], TType::I8, vec![0; 128]);
        let y = m.t(&[1, 4, 4, 16], TType::I8);
        m.op(B::CONCATENATION, 2, vec![x, k], vec![y], cat);
        assert_eq!(status(&m.report(), 0), (MAPPED, true));
        // MEAN over the batch, and over a depth that is not a multiple of 4.
        for (axes, depth, ok) in [
            (vec![0], 8, false),
            (vec![3], 6, false),
            (vec![3], 8, true),
            (vec![1, 2], 6, true),
        ] {
            let mut m = M::new();
            let x = m.t(&[1, 4, 4, depth], TType::I8);
            let a: Vec<u8> = axes.iter().flat_map(|&v: &i32| v.to_le_bytes()).collect();
            let a = m.c(&[axes.len() as i32], TType::I32, a);
            let y = m.t(&[1, 1, 1, depth], TType::I8);
            m.op(
                B::MEAN,
                2,
                vec![x, a],
                vec![y],
                Options::Reducer { keep_dims: true },
            );
            let want = if ok {
                (MAPPED, true)
            } else {
                (UNSPECIFIED, false)
            };
            assert_eq!(
                status(&m.report(), 0),
                want,
                "MEAN over {axes:?}, depth {depth}"
            );
        }
        // PAD of the batch dimension.
        let mut m = M::new();
        let x = m.t(&[1, 4, 8], TType::I8);
        let p: Vec<u8> = [1i32, 0, 0, 0, 0, 0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let p = m.c(&[3, 2], TType::I32, p);
        let y = m.t(&[2, 4, 8], TType::I8);
        m.op(B::PAD, 2, vec![x, p], vec![y], Options::Empty(0));
        assert_eq!(status(&m.report(), 0), (UNSPECIFIED, false));
        // SOFTMAX beyond 16 000 elements.
        for (n, ok) in [(16_000, true), (16_001, false)] {
            let mut m = M::new();
            let x = m.t(&[1, n], TType::I8);
            let y = m.t(&[1, n], TType::I8);
            m.op(
                B::SOFTMAX,
                2,
                vec![x],
                vec![y],
                Options::Softmax { beta: 1.0 },
            );
            let want = if ok {
                (MAPPED, true)
            } else {
                (UNSPECIFIED, false)
            };
            assert_eq!(status(&m.report(), 0), want, "SOFTMAX of {n}");
        }
        // SPLIT of the batch dimension.
        let mut m = M::new();
        let a = m.c(&[], TType::I32, vec![0; 4]);
        let x = m.t(&[2, 4, 4, 8], TType::I8);
        let y0 = m.t(&[1, 4, 4, 8], TType::I8);
        let y1 = m.t(&[1, 4, 4, 8], TType::I8);
        m.op(
            B::SPLIT,
            2,
            vec![a, x],
            vec![y0, y1],
            Options::Split { num_splits: 2 },
        );
        // (The batch-2 input also breaks the rank rule, which is checked first.)
        assert!(!m.report().ops[0].tpu);
    }

    #[test]
    fn parameters_beyond_the_cache_stream_off_chip() {
        let mut m = M::new();
        let x = m.t(&[1, 8], TType::I8);
        let w = m.c(&[1000, 8], TType::I8, vec![0; 8000]);
        let b = m.c(&[1000], TType::I32, vec![0; 4000]);
        let y = m.t(&[1, 1000], TType::I8);
        let fc = Options::FullyConnected {
            act: Activation::None,
            keep_num_dims: false,
            shuffled: false,
        };
        m.op(B::FULLY_CONNECTED, 4, vec![x, w, b], vec![y], fc);
        let r = analyse(&m.0, 12_345, 10_000);
        assert_eq!(r.parameter_bytes, 12_000);
        assert_eq!(
            (r.on_chip_bytes, r.off_chip_bytes, r.on_chip_remaining_bytes),
            (10_000, 2_000, 0)
        );
        assert_eq!(size(2_000), "1.95KiB");
        assert_eq!(size(7_728_000), "7.37MiB");
        assert_eq!(size(0), "0.00B");
    }
}
