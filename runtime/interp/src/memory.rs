//! What a run will allocate, computed from the graph before anything is allocated, and
//! the check against the memory budget ([`trellis_ir::budget`]).
//!
//! Three parts, in bytes:
//!
//! * **constants**: every constant value's data (held for the whole run);
//! * **activations**: the peak of the live set when the nodes run in the interpreter's
//!   order — graph inputs from the start, each node's outputs from the node on, each value
//!   freed after its last reader (graph outputs never) — exactly the interpreter's policy;
//! * **scratch**: the largest kernel working buffer, once per worker thread: a
//!   convolution's zero-padded input of one group and its product at the padded width
//!   (or, on small planes, its written-out im2col matrix, `C/group · kh · kw · oh · ow`
//!   floats), a transposed convolution's column matrix, plus one copy of the largest node
//!   output for kernels that write a fresh tensor while their input is still alive.
//!
//! Element sizes are the IR's (4 bytes for f32/i32, 8 for i64, 2 for f16, 1 for i8/u8/bool).
//! The figure is an upper estimate of the tensors; the allocator's own overhead and the
//! program (tens of MiB) come on top, which is why budgets are a fraction of memory.

use crate::InterpError;
use std::collections::HashMap;
use trellis_ir::budget::human_bytes;
use trellis_ir::{Graph, Op, ValueDef};

/// Bytes a run needs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MemoryNeed {
    /// Constant data.
    pub constants: u64,
    /// Peak of the live activations.
    pub activations: u64,
    /// Kernel scratch over all worker threads.
    pub scratch: u64,
}

impl MemoryNeed {
    /// The sum of the three parts.
    pub fn total(&self) -> u64 {
        self.constants
            .saturating_add(self.activations)
            .saturating_add(self.scratch)
    }
}

impl std::fmt::Display for MemoryNeed {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} ({} of constants, {} of activations at the peak, {} of kernel scratch)",
            human_bytes(self.total()),
            human_bytes(self.constants),
            human_bytes(self.activations),
            human_bytes(self.scratch)
        )
    }
}

/// The working buffer of one node's kernel, bytes.
fn node_scratch(g: &Graph, n: trellis_ir::NodeId) -> u64 {
    let node = g.node(n);
    let shape = |k: usize| &g.value(node.inputs[k]).ty.shape;
    let out = |k: usize| &g.value(node.outputs[k]).ty.shape;
    let floats = match &node.op {
        Op::Conv(c) if shape(1).len() == 4 && out(0).len() == 4 => {
            let (w, (oh, ow)) = (shape(1), (out(0)[2], out(0)[3]));
            // The zero-padded stride-phase layout of one input plane, at least one output.
            let (oh1, ow1) = (oh.max(1), ow.max(1));
            let (ph, pw) = (
                (oh1 - 1) * c.strides[0] + (c.kernel[0].max(1) - 1) * c.dilations[0] + 1,
                (ow1 - 1) * c.strides[1] + (c.kernel[1].max(1) - 1) * c.dilations[1] + 1,
            );
            let qw = pw.div_ceil(c.strides[1].max(1));
            let layout = ph.div_ceil(c.strides[0].max(1)) * c.strides[0] * qw * c.strides[1];
            if w[1] == 1 && c.group > 1 && w[0] == c.group && ow < crate::conv::CHANNELS_LAST_BELOW
            {
                // depthwise on short rows, channels-last: the whole zero-padded input, the
                // weights tap-major and one pixel's sums
                let kk = c.kernel[0] * c.kernel[1];
                c.group * (ph * pw + kk + 1)
            } else if w[1] == 1 && c.group > 1 {
                // depthwise: one plane's layout and its sums
                2 * layout
            } else {
                // every input channel of a group laid out, and the product at the phase
                // width or the written-out im2col matrix of small planes
                let mg = w[0] / c.group.max(1);
                let wide = mg * ((oh1 - 1) * qw + ow1);
                w[1] * layout + wide.max(w[1] * w[2] * w[3] * oh * ow)
            }
        }
        Op::ConvTranspose(_) if shape(1).len() == 4 && shape(0).len() == 4 => {
            let (w, x) = (shape(1), shape(0));
            w[1] * w[2] * w[3] * x[2] * x[3]
        }
        _ => 0,
    };
    floats as u64 * 4
}

/// Estimates what running `g` needs; `threads` is the worker count (each has its scratch).
pub fn estimate(g: &Graph, threads: usize) -> Result<MemoryNeed, InterpError> {
    let order = g.topo_order().map_err(|n| {
        InterpError::Malformed(format!("node {:?} lies on a cycle", g.node(n).name))
    })?;
    let mut need = MemoryNeed::default();
    for (_, v) in g.values() {
        if let ValueDef::Const(_) = v.def {
            need.constants = need.constants.saturating_add(v.ty.storage_bytes());
        }
    }
    let mut remaining: HashMap<trellis_ir::ValueId, usize> = HashMap::new();
    for &n in &order {
        for &i in &g.node(n).inputs {
            *remaining.entry(i).or_default() += 1;
        }
    }
    let outputs: std::collections::HashSet<_> = g.outputs().iter().copied().collect();
    let mut live: u64 = g
        .inputs()
        .iter()
        .map(|&v| g.value(v).ty.storage_bytes())
        .sum();
    let mut peak = live;
    let (mut scratch, mut widest) = (0u64, 0u64);
    for &n in &order {
        let node = g.node(n);
        let made: u64 = node
            .outputs
            .iter()
            .map(|&o| g.value(o).ty.storage_bytes())
            .sum();
        live = live.saturating_add(made);
        peak = peak.max(live);
        scratch = scratch.max(node_scratch(g, n));
        widest = widest.max(made);
        for &i in &node.inputs {
            if g.const_of(i).is_some() {
                continue;
            }
            let r = remaining.get_mut(&i).expect("counted above");
            *r -= 1;
            if *r == 0 && !outputs.contains(&i) {
                live = live.saturating_sub(g.value(i).ty.storage_bytes());
            }
        }
        for &o in &node.outputs {
            if !remaining.contains_key(&o) && !outputs.contains(&o) {
                live = live.saturating_sub(g.value(o).ty.storage_bytes());
            }
        }
    }
    need.activations = peak;
    need.scratch = scratch
        .saturating_mul(threads.max(1) as u64)
        .saturating_add(widest);
    Ok(need)
}

/// Estimates `g`'s run (at rayon's current thread count) and refuses it if it exceeds
/// `budget` bytes.
pub fn check(g: &Graph, budget: u64) -> Result<MemoryNeed, InterpError> {
    let need = estimate(g, rayon::current_num_threads())?;
    if need.total() > budget {
        return Err(InterpError::Memory {
            need: need.to_string(),
            budget: human_bytes(budget),
        });
    }
    Ok(need)
}

/// [`check`] against the process-wide budget, if one is set.
pub fn check_budget(g: &Graph) -> Result<(), InterpError> {
    match trellis_ir::budget::memory_budget() {
        Some(b) => check(g, b).map(|_| ()),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use trellis_ir::{DType, Tensor, TensorType, UnaryOp};

    fn f32s(shape: &[usize]) -> TensorType {
        TensorType::new(DType::F32, shape.to_vec())
    }

    /// A chain of three ReLUs on `[1, 1024]` holds at most two activations at once (a
    /// node's input until it has run, and its output), plus the graph output at the end.
    #[test]
    fn a_chain_holds_two_activations() {
        let mut g = Graph::new("chain");
        let mut v = g.add_input("x", f32s(&[1, 1024]));
        for i in 0..3 {
            v = g
                .add_node(
                    format!("r{i}"),
                    Op::Unary(UnaryOp::Relu),
                    vec![v],
                    vec![format!("v{i}")],
                )
                .expect("relu")
                .1[0];
        }
        g.add_output(v);
        let need = estimate(&g, 1).expect("estimate");
        assert_eq!(need.activations, 2 * 4096);
        assert_eq!(need.constants, 0);
        assert_eq!(need.scratch, 4096, "one fresh output");
    }

    /// A depthwise 3 × 3 convolution on 8 × 8 planes runs channels-last, over the whole
    /// zero-padded input (10 × 10 pixels of every channel) with its weights tap-major and
    /// one pixel's sums; on 16 × 16 planes it runs plane by plane (a phase layout and its
    /// sums). The estimate charges each path what it holds.
    #[test]
    fn depthwise_scratch_follows_the_kernel_path() {
        let scratch = |hw: usize| {
            let ch = 32;
            let mut g = Graph::new("dw");
            let x = g.add_input("x", f32s(&[1, ch, hw, hw]));
            let w = g.add_const("w", Tensor::from_f32(vec![ch, 1, 3, 3], vec![0.5; ch * 9]));
            let conv = trellis_ir::Conv {
                kernel: [3, 3],
                strides: [1, 1],
                pads: [1, 1, 1, 1],
                dilations: [1, 1],
                group: ch,
            };
            let (n, y) = g
                .add_node("dw", Op::Conv(conv), vec![x, w], vec!["y".into()])
                .expect("conv");
            g.add_output(y[0]);
            node_scratch(&g, n)
        };
        const { assert!(8 < crate::conv::CHANNELS_LAST_BELOW && 16 >= crate::conv::CHANNELS_LAST_BELOW) };
        assert_eq!(scratch(8), 4 * 32 * (10 * 10 + 9 + 1));
        assert_eq!(scratch(16), 4 * 2 * 18 * 18);
    }

    #[test]
    fn constants_count_and_the_budget_refuses_with_figures() {
        let mut g = Graph::new("c");
        let x = g.add_input("x", f32s(&[1, 256]));
        let w = g.add_const("w", Tensor::from_f32(vec![256], vec![0.5; 256]));
        let y = g
            .add_node(
                "m",
                Op::Binary(trellis_ir::BinaryOp::Mul),
                vec![x, w],
                vec!["y".into()],
            )
            .expect("mul")
            .1[0];
        g.add_output(y);
        let need = estimate(&g, 1).expect("estimate");
        assert_eq!(need.constants, 1024);
        let err = check(&g, 100).expect_err("over budget");
        let text = err.to_string();
        assert!(text.contains("1.0 KiB of constants"), "{text}");
        assert!(text.contains("100 B"), "{text}");
        assert!(check(&g, 1 << 20).is_ok());
    }
}
