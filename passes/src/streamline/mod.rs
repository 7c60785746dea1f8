//! Streamlining: a quantised network rewritten until only integer matrix products and
//! multi-threshold activations remain (Umuroglu & Jahre, arXiv:1709.04060; FINN's
//! `Streamline`), one pass per file. [`streamline`] lists them in the order they run,
//! after [`quant_from_annotations`] has turned a Trellis n-bit quantisation into QONNX
//! quantisers (a QONNX model has them already):
//!
//! 1. [`fold_quant_weights`] — weight quantisers become integer initialisers and a `Mul`
//!    by their scale after the product (a Gemm becomes a MatMul, a bias an `Add`);
//! 2. [`batchnorm_to_affine`] — BatchNorm becomes `Mul` + `Add` per channel;
//! 3. [`quant_act_to_multithreshold`] — activation quantisers become a `MultiThreshold`
//!    that reproduces them exactly on every f32 input, then a `Mul` by their scale;
//! 4. [`move_mul_past_linear`] — scalar `Mul`s move past MatMul, Conv, MaxPool and the
//!    reshapes, so every product reads integers; then [`avgpool_to_sum`] makes an average
//!    pool of integers a depthwise sum by ones and a scale;
//! 5. [`absorb_into_multithreshold`] — the chain of per-channel `Mul`/`Add`/ReLU between an
//!    integer product and its `MultiThreshold` folds into integer thresholds, found by
//!    evaluating the chain exactly at every candidate integer (rounding and clipping are
//!    part of that search), with negative slopes moved into the weights;
//! 6. [`collapse_multithresholds`] — a threshold reading only another's integers (a
//!    quantised convolution output, then its quantised ReLU) composes with it into one,
//!    moving a max pool between them out of the way;
//! 7. [`collapse_mul_add`] — the float tail after the last product collapses to one `Mul`
//!    and one `Add`;
//! 8. [`check_streamlined`] — refuses, by node, any float work left that is not that tail;
//! 9. [`lower_conv_to_matmul`] — convolutions become NHWC `Im2Col` + `MatMul` between
//!    transposes, max pools `MaxPoolNHWC`;
//! 10. [`absorb_transposes`] — the transposes between layers move past thresholds, cancel,
//!     or fold into the first fully connected layer's weights;
//! 11. [`bipolar_to_xnor`] — bipolar × bipolar products become XNOR-popcount, whose
//!     `2P − K` the next threshold absorbs (a second [`absorb_into_multithreshold`] and
//!     [`collapse_mul_add`] follow);
//! 12. [`annotate_datatypes`] — every integer value gets its FINN data type.
//!
//! Numerics: passes 1–3, 5, 6 and 9–12 are exact (the same f32 results on every input); 4 and 7
//! re-associate float products (and `avgpool-to-sum` multiplies by `1/k` where a pool
//! divided by a window size `k` that is not a power of two), which the book measures
//! against qonnx's execution of the original model.

pub mod absorb_into_multithreshold;
pub mod absorb_transposes;
pub mod annotate_datatypes;
pub mod avgpool_to_sum;
pub mod batchnorm_to_affine;
pub mod bipolar_to_xnor;
pub mod check_streamlined;
pub mod collapse_mul_add;
pub mod collapse_multithresholds;
pub mod fold_quant_weights;
pub mod insert_topk;
pub mod lower_conv_to_matmul;
pub mod move_mul_past_linear;
pub mod quant_act_to_multithreshold;
pub mod quant_from_annotations;
pub mod transpose_to_input;

use crate::{Pass, PassError};
use std::collections::HashMap;
use trellis_ir::{
    BinaryOp, DType, Graph, NodeId, Op, Quant, QuantParams, ReduceOp, Tensor, ValueId,
};

/// The streamlining passes, in order, `quant-from-annotations` first.
pub fn streamline() -> Vec<Box<dyn Pass>> {
    vec![
        Box::new(quant_from_annotations::QuantFromAnnotations),
        Box::new(fold_quant_weights::FoldQuantWeights),
        Box::new(batchnorm_to_affine::BatchnormToAffine),
        Box::new(quant_act_to_multithreshold::QuantActToMultithreshold),
        Box::new(move_mul_past_linear::MoveMulPastLinear),
        Box::new(avgpool_to_sum::AvgpoolToSum),
        Box::new(absorb_into_multithreshold::AbsorbIntoMultithreshold),
        Box::new(collapse_multithresholds::CollapseMultithresholds),
        Box::new(collapse_mul_add::CollapseMulAdd),
        Box::new(crate::dead_code::DeadCode),
        Box::new(check_streamlined::CheckStreamlined),
        Box::new(lower_conv_to_matmul::LowerConvToMatmul),
        Box::new(absorb_transposes::AbsorbTransposes),
        Box::new(bipolar_to_xnor::BipolarToXnor),
        Box::new(absorb_into_multithreshold::AbsorbIntoMultithreshold),
        Box::new(collapse_mul_add::CollapseMulAdd),
        Box::new(annotate_datatypes::AnnotateDatatypes),
    ]
}

/// Applies `rewrite` to every node in topological order, again and again until a whole
/// sweep changes nothing; returns whether anything changed. `rewrite` returns whether it
/// rewrote its node (which may remove it: removed nodes are skipped).
pub(crate) fn rewrite_until_fixed(
    g: &mut Graph,
    mut rewrite: impl FnMut(&mut Graph, NodeId) -> Result<bool, PassError>,
) -> Result<bool, PassError> {
    let mut changed = false;
    loop {
        let mut step = false;
        for n in crate::order(g)? {
            if g.contains_node(n) && rewrite(g, n)? {
                step = true;
            }
        }
        if !step {
            return Ok(changed);
        }
        changed = true;
    }
}

/// A node of the model that streamlining cannot rewrite (bad input: exit 2).
pub(crate) fn node_error(pass: &'static str, node: &str, message: impl Into<String>) -> PassError {
    PassError::Refused {
        pass,
        node: node.to_string(),
        message: message.into(),
    }
}

/// An edit the IR refused (a bug in the pass).
pub(crate) fn edit_error(pass: &'static str, node: &str, e: trellis_ir::IrError) -> PassError {
    PassError::Node {
        pass,
        node: node.to_string(),
        message: e.to_string(),
    }
}

/// The one node reading `v` (and the slot), when `v` has exactly one reader and is not a
/// graph output.
pub(crate) fn only_reader(g: &Graph, v: ValueId) -> Option<(NodeId, usize)> {
    match g.uses(v)[..] {
        [one] if !g.outputs().contains(&v) => Some(one),
        _ => None,
    }
}

/// The values of a constant broadcast onto `shape` when it varies along `axis` at most:
/// one number per index of that axis (a scalar repeats). `None` when it varies elsewhere
/// or does not broadcast.
pub(crate) fn per_axis(t: &Tensor, shape: &[usize], axis: usize) -> Option<Vec<f32>> {
    let v = t.as_f32()?;
    if t.shape.len() > shape.len() {
        return None;
    }
    let off = shape.len() - t.shape.len();
    let mut along = None;
    for (i, &d) in t.shape.iter().enumerate() {
        let p = off + i;
        if d == 1 {
            continue;
        }
        if p != axis || d != shape[p] {
            return None;
        }
        along = Some(i);
    }
    let n = shape[axis];
    Some(match along {
        None => vec![v[0]; n],
        Some(_) => v.to_vec(),
    })
}

/// `v` as a constant shaped to broadcast along `axis` of a rank-`rank` tensor
/// (`[C, 1, 1]` for axis 1 of rank 4; `[C]` for the last axis), or a scalar when every
/// entry is the same.
pub(crate) fn along(v: Vec<f32>, rank: usize, axis: usize) -> Tensor {
    if v.iter().all(|x| x.to_bits() == v[0].to_bits()) {
        return Tensor::from_f32(vec![], vec![v[0]]);
    }
    let mut shape = vec![1; rank - axis];
    shape[0] = v.len();
    Tensor::from_f32(shape, v)
}

/// Inserts `op` after value `v` (its first input `v`, then `extra`): every reader of `v`
/// and the graph outputs read the new node's output instead. Returns that output.
pub(crate) fn insert_after(
    g: &mut Graph,
    pass: &'static str,
    v: ValueId,
    name: &str,
    op: Op,
    extra: Vec<ValueId>,
) -> Result<ValueId, PassError> {
    let out_name = g.fresh_name(name);
    let node_name = format!("{out_name}/op");
    let mut inputs = vec![v];
    inputs.extend(extra);
    let (n, outs) = g
        .add_node(node_name.clone(), op, inputs, vec![out_name])
        .map_err(|e| edit_error(pass, &node_name, e))?;
    g.replace_uses(v, outs[0]);
    g.set_input(n, 0, v);
    Ok(outs[0])
}

/// Puts a `Mul` by the constant `scale` (named `scale_name`) behind value `out`, then, if
/// given, an `Add` of `bias` (named `bias_name`): every reader of `out` reads the result.
pub(crate) fn scale_then_bias(
    g: &mut Graph,
    pass: &'static str,
    out: ValueId,
    (scale_name, scale): (&str, Tensor),
    bias: Option<(&str, Tensor)>,
) -> Result<(), PassError> {
    let base = g.value(out).name.clone();
    let sc = constant(g, scale_name, scale);
    let scaled = insert_after(
        g,
        pass,
        out,
        &format!("{base}.scaled"),
        Op::Binary(BinaryOp::Mul),
        vec![sc],
    )?;
    if let Some((bias_name, b)) = bias {
        let bc = constant(g, bias_name, b);
        insert_after(
            g,
            pass,
            scaled,
            &format!("{base}.biased"),
            Op::Binary(BinaryOp::Add),
            vec![bc],
        )?;
    }
    Ok(())
}

/// Adds `op` reading `inputs` under a fresh name built from `name`; returns its output.
pub(crate) fn append(
    g: &mut Graph,
    pass: &'static str,
    name: &str,
    op: Op,
    inputs: Vec<ValueId>,
) -> Result<ValueId, PassError> {
    let out_name = g.fresh_name(name);
    let node_name = format!("{out_name}/op");
    let (_, outs) = g
        .add_node(node_name.clone(), op, inputs, vec![out_name])
        .map_err(|e| edit_error(pass, &node_name, e))?;
    Ok(outs[0])
}

/// The annotation of a value that holds integers of type `dtype` (scale 1).
pub(crate) fn integer(dtype: DType) -> Quant {
    Quant {
        dtype,
        params: QuantParams::PerTensor {
            scale: 1.0,
            zero_point: 0,
        },
    }
}

/// The narrowest integer type holding `lo..=hi`.
pub(crate) fn int_type(lo: f64, hi: f64) -> Option<DType> {
    let signed = lo < 0.0;
    (1..=32u8).find_map(|b| {
        let d = DType::int(b, signed)?;
        let (a, z) = d.int_range()?;
        (a as f64 <= lo && hi <= z as f64).then_some(d)
    })
}

/// A fresh constant named after `base`.
pub(crate) fn constant(g: &mut Graph, base: &str, t: Tensor) -> ValueId {
    let name = g.fresh_name(base);
    g.add_const(name, t)
}

/// Largest magnitude an f32 sum of integers stays exact up to.
pub(crate) const EXACT: i64 = 1 << 24;

/// The range of integers value `v` holds, when it provably holds integers that f32
/// represents exactly: an input or constant annotated with an integer type, a
/// `MultiThreshold` with integer scale and bias, a convolution or matrix product of such
/// a value with annotated integer weights (every partial sum within ±2^24), pools,
/// reshapes and transposes of one, and the sum of two (a residual add).
///
/// Each call walks back to the graph's inputs; [`integer_ranges`] gives every value's
/// range in one pass.
pub fn integer_range(g: &Graph, v: ValueId) -> Option<(i64, i64)> {
    range_from(g, v, &mut |u| integer_range(g, u))
}

/// [`integer_range`] of every live value, computed once in topological order.
pub fn integer_ranges(g: &Graph) -> HashMap<ValueId, (i64, i64)> {
    let mut known: HashMap<ValueId, (i64, i64)> = HashMap::new();
    let order = g.topo_order().unwrap_or_default();
    let sources = g.inputs().iter().copied().chain(
        g.live_values()
            .into_iter()
            .filter(|&v| g.value(v).constant().is_some()),
    );
    for v in sources {
        if let Some(r) = range_from(g, v, &mut |_| None) {
            known.insert(v, r);
        }
    }
    for n in order {
        for &o in &g.node(n).outputs {
            if let Some(r) = range_from(g, o, &mut |u| known.get(&u).copied()) {
                known.insert(o, r);
            }
        }
    }
    known
}

/// The rule of [`integer_range`] for one value, its inputs' ranges given by `input`.
fn range_from(
    g: &Graph,
    v: ValueId,
    input: &mut dyn FnMut(ValueId) -> Option<(i64, i64)>,
) -> Option<(i64, i64)> {
    let val = g.value(v);
    let annotated = || {
        val.quant
            .as_ref()
            .filter(|q| q.is_unit())?
            .dtype
            .int_range()
    };
    let Some(p) = g.producer(v) else {
        return annotated();
    };
    let node = g.node(p);
    match &node.op {
        Op::MultiThreshold(m) => {
            let n = g.value(node.inputs[1]).ty.shape[1] as f32;
            let (a, b) = (m.out_bias, m.out_bias + m.out_scale * n);
            let int = |x: f32| x.fract() == 0.0 && x.abs() < EXACT as f32;
            (int(a) && int(b) && int(m.out_scale)).then(|| (a.min(b) as i64, a.max(b) as i64))
        }
        Op::MaxPool(_) | Op::MaxPoolNhwc(_) | Op::Reshape { .. } | Op::Transpose { .. } => {
            input(node.inputs[0])
        }
        Op::Im2Col(c) => {
            let (a, b) = input(node.inputs[0])?;
            if c.pads.iter().any(|&p| p > 0) {
                Some((a.min(c.pad_value), b.max(c.pad_value)))
            } else {
                Some((a, b))
            }
        }
        Op::XnorPopcountMatMul => Some((0, g.value(node.inputs[1]).ty.shape[0] as i64)),
        // two integer streams joined (a residual add)
        Op::Binary(BinaryOp::Add)
            if node.inputs.iter().all(|&i| g.const_of(i).is_none())
                && g.value(node.inputs[0]).ty.shape == g.value(node.inputs[1]).ty.shape =>
        {
            let (a, b) = input(node.inputs[0])?;
            let (c, d) = input(node.inputs[1])?;
            let (lo, hi) = (a + c, b + d);
            (lo.abs().max(hi.abs()) <= EXACT).then_some((lo, hi))
        }
        // a sum of `count` integers of a..=b
        Op::GlobalAccPool
        | Op::Reduce {
            op: ReduceOp::Sum, ..
        } => {
            let (a, b) = input(node.inputs[0])?;
            let x = &g.value(node.inputs[0]).ty.shape;
            let count = match &node.op {
                Op::Reduce { axes, .. } => axes.iter().map(|&a| x[a]).product::<usize>(),
                _ => x[1] * x[2],
            } as i64;
            let (lo, hi) = (a.checked_mul(count)?, b.checked_mul(count)?);
            (lo.abs().max(hi.abs()) <= EXACT).then_some((lo, hi))
        }
        Op::Conv(c) if node.inputs.len() == 2 => {
            let (a, b) = input(node.inputs[0])?;
            let padded = c.pads.iter().any(|&p| p > 0);
            let (a, b) = if padded { (a.min(0), b.max(0)) } else { (a, b) };
            let w = g.const_of(node.inputs[1])?;
            g.value(node.inputs[1]).quant.as_ref()?;
            let m = w.shape[0];
            product_range(w.as_f32()?, m, w.numel() / m, 1, (a, b))
        }
        Op::MatMul => {
            let (a, b) = input(node.inputs[0])?;
            let w = g.const_of(node.inputs[1])?;
            g.value(node.inputs[1]).quant.as_ref()?;
            if w.shape.len() != 2 {
                return None;
            }
            let (k, n) = (w.shape[0], w.shape[1]);
            product_range(w.as_f32()?, n, k, n, (a, b))
        }
        _ => None,
    }
}

/// The range of `Σ w·x` over the `outputs` weight rows (row `o`'s `k` weights at
/// `o·(stride == 1 ? k : 1) + i·stride`) for `x` in `a..=b`, when every partial sum is
/// within ±2^24.
fn product_range(
    w: &[f32],
    outputs: usize,
    k: usize,
    stride: usize,
    (a, b): (i64, i64),
) -> Option<(i64, i64)> {
    let (mut lo, mut hi) = (i64::MAX, i64::MIN);
    for o in 0..outputs {
        let (mut l, mut h, mut mag) = (0i64, 0i64, 0i64);
        for i in 0..k {
            let wv = w[if stride == 1 {
                o * k + i
            } else {
                i * stride + o
            }];
            if wv.fract() != 0.0 {
                return None;
            }
            let wv = wv as i64;
            let (p, q) = (wv * a, wv * b);
            l += p.min(q);
            h += p.max(q);
            mag += p.abs().max(q.abs());
        }
        if mag > EXACT {
            return None;
        }
        lo = lo.min(l);
        hi = hi.max(h);
    }
    (outputs > 0).then_some((lo, hi))
}

/// An f32 as a key that orders like the number (−∞ first, +∞ last; NaN excluded).
fn key(x: f32) -> u32 {
    let b = x.to_bits();
    if b >> 31 == 1 { !b } else { b | 0x8000_0000 }
}

/// The f32 of a [`key`].
fn unkey(k: u32) -> f32 {
    f32::from_bits(if k >> 31 == 1 { k & 0x7fff_ffff } else { !k })
}

/// The least f32 `x` (−∞ and +∞ included) for which the monotone predicate holds; `None`
/// when it holds nowhere.
pub(crate) fn least_f32(pred: impl Fn(f32) -> bool) -> Option<f32> {
    let (mut lo, mut hi) = (key(f32::NEG_INFINITY), key(f32::INFINITY));
    if !pred(unkey(hi)) {
        return None;
    }
    if pred(unkey(lo)) {
        return Some(f32::NEG_INFINITY);
    }
    // pred(lo) false, pred(hi) true
    while hi - lo > 1 {
        let mid = lo + (hi - lo) / 2;
        if pred(unkey(mid)) {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    Some(unkey(hi))
}

/// The least integer of `lo..=hi` for which the monotone predicate holds, `hi + 1` when
/// none does.
pub(crate) fn least_int(lo: i64, hi: i64, pred: impl Fn(i64) -> bool) -> i64 {
    if pred(lo) {
        return lo;
    }
    let (mut a, mut b) = (lo, hi + 1); // pred(a) false; b is the answer if pred holds nowhere below
    while b - a > 1 {
        let mid = a + (b - a) / 2;
        if pred(mid) {
            b = mid;
        } else {
            a = mid;
        }
    }
    b
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn searches_find_the_least_point() {
        assert_eq!(least_f32(|x| x >= 0.25), Some(0.25));
        assert_eq!(
            least_f32(|x| x > 0.25),
            Some(f32::from_bits(0.25f32.to_bits() + 1))
        );
        assert_eq!(least_f32(|x| x >= -3.0), Some(-3.0));
        assert_eq!(least_f32(|_| true), Some(f32::NEG_INFINITY));
        assert_eq!(least_f32(|_| false), None);
        assert_eq!(least_f32(|x| x > 0.0), Some(f32::from_bits(1)));
        assert_eq!(least_int(-10, 10, |v| v >= 3), 3);
        assert_eq!(least_int(-10, 10, |v| v >= 30), 11);
        assert_eq!(least_int(-10, 10, |_| true), -10);
        let keys: Vec<f32> = [-1.5f32, -0.0, 0.0, 1e-30, 2.0]
            .iter()
            .map(|&x| unkey(key(x)))
            .collect();
        assert_eq!(keys, [-1.5, -0.0, 0.0, 1e-30, 2.0]);
        assert!(key(-1.5) < key(-0.0) && key(-0.0) < key(0.0) && key(0.0) < key(1e-30));
    }
}
