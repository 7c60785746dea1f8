//! The canonical text form of a graph: deterministic, diff-friendly, used by `--dump-after`,
//! `trellis inspect --ir` and snapshot tests.
//!
//! ```text
//! graph "tiny" opset 13
//!   input %x: f32[1,3,8,8]
//!   const %w: f32[4,3,3,3] {0.1, -0.2, …}
//!   %y: f32[1,4,8,8] = Conv {kernel=3x3 …}(%x, %w)  # conv0
//!   output %y
//! ```
//!
//! Nodes appear in [`Graph::topo_order`]; constants are listed once, before their first use,
//! with a short data preview; floats use Rust's shortest round-trip formatting.

use crate::graph::{Graph, ValueDef, ValueId};
use std::collections::BTreeSet;
use std::fmt::Write;

fn value_ref(g: &Graph, v: ValueId) -> String {
    format!("%{}", g.value(v).name)
}

fn annotated(g: &Graph, v: ValueId) -> String {
    let val = g.value(v);
    match &val.quant {
        Some(q) => format!("%{}: {} {q}", val.name, val.ty),
        None => format!("%{}: {}", val.name, val.ty),
    }
}

/// Prints the graph in canonical form. A cyclic graph prints its nodes in storage order
/// after a `# cyclic` marker, so the printer never fails.
pub fn print(g: &Graph) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "graph {:?} opset {}", g.name, g.opset);
    for &i in g.inputs() {
        let _ = writeln!(s, "  input {}", annotated(g, i));
    }
    let order = match g.topo_order() {
        Ok(o) => o,
        Err(_) => {
            let _ = writeln!(s, "  # cyclic");
            g.dag().node_indices().collect()
        }
    };
    let mut shown: BTreeSet<ValueId> = BTreeSet::new();
    for n in order {
        let node = g.node(n);
        for &i in &node.inputs {
            if let ValueDef::Const(t) = &g.value(i).def
                && shown.insert(i)
            {
                let _ = writeln!(s, "  const {} = {}", annotated(g, i), t.preview());
            }
        }
        let outs: Vec<String> = node.outputs.iter().map(|&o| annotated(g, o)).collect();
        let ins: Vec<String> = node.inputs.iter().map(|&i| value_ref(g, i)).collect();
        let _ = writeln!(
            s,
            "  {} = {}({})  # {}",
            outs.join(", "),
            node.op,
            ins.join(", "),
            node.name
        );
    }
    for &o in g.outputs() {
        let _ = writeln!(s, "  output {}", value_ref(g, o));
    }
    s
}
