//! The verifier: structural and type checks that every pass must leave true.
//!
//! Checked: every input of every node is produced (by a graph input, a constant or a live
//! node), producer back-links agree, op arity and output types agree with shape inference,
//! constants match their types, quantisation annotations fit their values, names are
//! unique, graph outputs are live, and the graph is acyclic.

use crate::graph::{Graph, ValueDef, ValueId};
use std::collections::BTreeMap;
use std::fmt;

/// One problem found by the verifier, naming the node and op where there is one.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Problem {
    /// Node name, if the problem belongs to a node.
    pub node: Option<String>,
    /// Op kind of that node.
    pub op: Option<String>,
    /// What is wrong.
    pub message: String,
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match (&self.node, &self.op) {
            (Some(n), Some(o)) => write!(f, "node {n:?} ({o}): {}", self.message),
            _ => f.write_str(&self.message),
        }
    }
}

/// The verifier's verdict on a malformed graph: every problem it found.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub struct VerifyError {
    /// Problems, in a deterministic order.
    pub problems: Vec<Problem>,
}

impl fmt::Display for VerifyError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "the graph is malformed: ")?;
        for (i, p) in self.problems.iter().enumerate() {
            if i > 0 {
                f.write_str("; ")?;
            }
            write!(f, "{p}")?;
        }
        Ok(())
    }
}

/// Checks a graph; `Ok` means every invariant above holds.
pub fn verify(g: &Graph) -> Result<(), VerifyError> {
    let mut problems = Vec::new();
    let mut push = |node: Option<(&str, &str)>, message: String| {
        problems.push(Problem {
            node: node.map(|n| n.0.to_string()),
            op: node.map(|n| n.1.to_string()),
            message,
        })
    };
    let check_value = |v: ValueId| -> Result<(), String> {
        let Some(val) = g.values().nth(v.0 as usize).map(|(_, x)| x) else {
            return Err(format!("value #{} does not exist", v.0));
        };
        match &val.def {
            ValueDef::Dead => Err(format!("value {:?} has no producer", val.name)),
            ValueDef::Input => {
                if g.inputs().contains(&v) {
                    Ok(())
                } else {
                    Err(format!(
                        "value {:?} claims to be an input but is not one",
                        val.name
                    ))
                }
            }
            ValueDef::Const(t) => {
                if t.ty() != val.ty {
                    Err(format!(
                        "constant {:?} has type {} but data {}",
                        val.name,
                        val.ty,
                        t.ty()
                    ))
                } else if !t.data.storage_matches(t.dtype) || t.data.len() != t.numel() {
                    Err(format!("constant {:?} has inconsistent storage", val.name))
                } else {
                    Ok(())
                }
            }
            ValueDef::Node { node, slot } => {
                if !g.contains_node(*node) {
                    return Err(format!(
                        "value {:?} is produced by a removed node",
                        val.name
                    ));
                }
                if g.node(*node).outputs.get(*slot) != Some(&v) {
                    return Err(format!(
                        "value {:?} is not output {slot} of its producer",
                        val.name
                    ));
                }
                Ok(())
            }
        }
    };

    let mut node_names: BTreeMap<&str, usize> = BTreeMap::new();
    for n in g.dag().node_indices() {
        let node = g.node(n);
        let here = Some((node.name.as_str(), node.op.kind()));
        *node_names.entry(node.name.as_str()).or_default() += 1;
        let mut ok = true;
        for &i in &node.inputs {
            if let Err(e) = check_value(i) {
                push(here, format!("input: {e}"));
                ok = false;
            }
        }
        for (slot, &o) in node.outputs.iter().enumerate() {
            let val = g.value(o);
            if val.def != (ValueDef::Node { node: n, slot }) {
                push(
                    here,
                    format!("output {:?} does not point back at its node", val.name),
                );
                ok = false;
            }
        }
        if !ok {
            continue;
        }
        let tys: Vec<_> = node.inputs.iter().map(|&i| &g.value(i).ty).collect();
        match node.op.infer(&tys) {
            Err(e) => push(here, e.to_string()),
            Ok(out) => {
                if out.len() != node.outputs.len() {
                    push(
                        here,
                        format!(
                            "has {} outputs, its op makes {}",
                            node.outputs.len(),
                            out.len()
                        ),
                    );
                } else {
                    for (t, &o) in out.iter().zip(&node.outputs) {
                        let val = g.value(o);
                        if *t != val.ty {
                            push(
                                here,
                                format!(
                                    "output {:?} is typed {} but the op gives {t}",
                                    val.name, val.ty
                                ),
                            );
                        }
                    }
                }
            }
        }
    }
    for (name, count) in &node_names {
        if *count > 1 {
            push(None, format!("node name {name:?} is used {count} times"));
        }
    }
    for &o in g.outputs() {
        if let Err(e) = check_value(o) {
            push(None, format!("graph output: {e}"));
        }
    }
    let mut value_names: BTreeMap<&str, usize> = BTreeMap::new();
    for v in g.live_values() {
        let val = g.value(v);
        *value_names.entry(val.name.as_str()).or_default() += 1;
        if let Some(q) = &val.quant
            && let Err(e) = q.check(&val.ty.shape)
        {
            push(
                None,
                format!("value {:?}: quantisation annotation: {e}", val.name),
            );
        }
    }
    for (name, count) in &value_names {
        if *count > 1 {
            push(
                None,
                format!("value name {name:?} is used by {count} values"),
            );
        }
    }
    if let Err(n) = g.topo_order() {
        let node = g.node(n);
        push(
            Some((node.name.as_str(), node.op.kind())),
            "lies on a cycle".into(),
        );
    }
    if problems.is_empty() {
        Ok(())
    } else {
        Err(VerifyError { problems })
    }
}
