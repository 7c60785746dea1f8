//! `partition-dpu`: the USER / DPU / CPU subgraphs of a quantised graph, as `vai_c_xir`
//! cuts it.
//!
//! Every node gets a device from [`trellis_passes::legalize_dpu::place`]: the DPU when an
//! engine runs it (an activation fused into its producer counts as the producer's engine),
//! the CPU with the reason otherwise (unsupported op, limits, an un-fusable activation, a
//! node kept in float, the float tail after the last quantised layer). Graph inputs are
//! the USER subgraph's `data` ops. Subgraphs are the fewest that keep the condensed graph
//! acyclic: a node's *level* is the number of device changes on the longest path from an
//! input to it, and the nodes of one device and one level form one subgraph, in level
//! order. A DPU subgraph's outputs are fixed-point, so when one is a graph output the
//! compiler adds a `fix2float` on the CPU; the partition counts it as Vitis AI prints it
//! ("Total device subgraph number 3, DPU subgraph number 1" for a network that runs
//! whole on the DPU).

use serde::Serialize;
use std::collections::BTreeMap;
use trellis_ir::{Graph, NodeId};
use trellis_passes::PassError;
use trellis_passes::legalize_dpu::{DpuRules, Placement, place};

/// One subgraph.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Subgraph {
    /// `subgraph_<first op>` as Vitis AI names them.
    pub name: String,
    /// `USER`, `DPU` or `CPU`.
    pub device: &'static str,
    /// Its ops (IR node names; graph input names for USER; `<output>_fix2float` for the
    /// conversions of DPU outputs), in topological order.
    pub ops: Vec<String>,
}

/// A CPU op and why it is not on the DPU.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CpuOp {
    /// The node.
    pub op: String,
    /// Its op kind.
    pub kind: &'static str,
    /// Why.
    pub reason: String,
}

/// The partition of a graph.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Partition {
    /// The subgraphs in execution order.
    pub subgraphs: Vec<Subgraph>,
    /// How many are DPU subgraphs.
    pub dpu_subgraphs: usize,
    /// Every CPU op with its reason (the `fix2float` conversions excluded).
    pub cpu_ops: Vec<CpuOp>,
    /// Each node's placement, by node name.
    #[serde(skip)]
    pub placements: BTreeMap<String, Placement>,
}

impl Partition {
    /// Cuts `g`; nodes named in `cpu` go to the CPU with the given reason.
    pub fn of(
        g: &Graph,
        rules: &DpuRules,
        cpu: &BTreeMap<String, String>,
    ) -> Result<Partition, PassError> {
        let placed = place(g, rules, cpu)?;
        let order = trellis_passes::order(g)?;
        let dev = |n: NodeId| if placed[&n].on_dpu() { "DPU" } else { "CPU" };
        let mut level: BTreeMap<NodeId, usize> = BTreeMap::new();
        for &n in &order {
            let d = dev(n);
            let l = g
                .node(n)
                .inputs
                .iter()
                .map(|&v| match g.producer(v) {
                    Some(p) => level[&p] + usize::from(dev(p) != d),
                    // a graph input is the USER subgraph, level 0
                    None if g.const_of(v).is_none() => 1,
                    None => 0,
                })
                .max()
                .unwrap_or(1)
                .max(1);
            level.insert(n, l);
        }
        let mut groups: BTreeMap<(usize, &'static str), Vec<String>> = BTreeMap::new();
        for &n in &order {
            groups
                .entry((level[&n], dev(n)))
                .or_default()
                .push(g.node(n).name.clone());
        }
        // fix2float of DPU graph outputs: one level after their producer, on the CPU
        for &o in g.outputs() {
            if let Some(p) = g.producer(o)
                && dev(p) == "DPU"
            {
                groups
                    .entry((level[&p] + 1, "CPU"))
                    .or_default()
                    .push(format!("{}_fix2float", g.value(o).name));
            }
        }
        let mut subgraphs = vec![];
        for &i in g.inputs() {
            let name = g.value(i).name.clone();
            subgraphs.push(Subgraph {
                name: format!("subgraph_{name}"),
                device: "USER",
                ops: vec![name],
            });
        }
        for ((_, device), ops) in groups {
            subgraphs.push(Subgraph {
                name: format!("subgraph_{}", ops[0]),
                device,
                ops,
            });
        }
        let dpu_subgraphs = subgraphs.iter().filter(|s| s.device == "DPU").count();
        let cpu_ops = order
            .iter()
            .filter_map(|&n| match &placed[&n] {
                Placement::Cpu { reason } => Some(CpuOp {
                    op: g.node(n).name.clone(),
                    kind: g.node(n).op.kind(),
                    reason: reason.clone(),
                }),
                Placement::Dpu { .. } => None,
            })
            .collect();
        let placements = placed
            .into_iter()
            .map(|(n, p)| (g.node(n).name.clone(), p))
            .collect();
        Ok(Partition {
            subgraphs,
            dpu_subgraphs,
            cpu_ops,
            placements,
        })
    }

    /// The partition as `vai_c_xir` prints it: the total and DPU subgraph counts, then the
    /// subgraphs with their devices and each CPU op with its reason.
    pub fn render(&self) -> String {
        let mut s = format!(
            "Total device subgraph number {}, DPU subgraph number {}\n",
            self.subgraphs.len(),
            self.dpu_subgraphs
        );
        for sg in &self.subgraphs {
            s += &format!(
                "  {} [device={}] {} op{}\n",
                sg.name,
                sg.device,
                sg.ops.len(),
                if sg.ops.len() == 1 { "" } else { "s" }
            );
        }
        // CPU ops grouped by reason, in order of first appearance
        let mut reasons: Vec<(&str, Vec<&CpuOp>)> = vec![];
        for c in &self.cpu_ops {
            match reasons.iter_mut().find(|(r, _)| *r == c.reason) {
                Some((_, ops)) => ops.push(c),
                None => reasons.push((&c.reason, vec![c])),
            }
        }
        for (reason, ops) in reasons {
            if let [c] = ops[..] {
                s += &format!("  {} ({}) assigned to CPU: {reason}\n", c.op, c.kind);
            } else {
                let names: Vec<&str> = ops.iter().map(|c| c.op.as_str()).collect();
                let shown = if names.len() > 3 {
                    format!("{}, … ({} more)", names[..3].join(", "), names.len() - 3)
                } else {
                    names.join(", ")
                };
                s += &format!("  {} ops assigned to CPU: {reason}: {shown}\n", ops.len());
            }
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use trellis_ir::{Conv, Op, Tensor, TensorType, UnaryOp};

    #[test]
    fn a_cpu_op_in_the_middle_splits_the_dpu_part_in_two() {
        let mut g = Graph::new("t");
        let x = g.add_input("x", TensorType::f32(vec![1, 4, 5, 5]));
        let w = g.add_const("w", Tensor::from_f32(vec![4, 4, 1, 1], vec![0.5; 16]));
        let op = Op::Conv(Conv {
            kernel: [1, 1],
            strides: [1, 1],
            pads: [0; 4],
            dilations: [1, 1],
            group: 1,
        });
        let (_, a) = g
            .add_node("a", op.clone(), vec![x, w], vec!["a".into()])
            .unwrap();
        let (_, s) = g
            .add_node(
                "sig",
                Op::Unary(UnaryOp::Sigmoid),
                vec![a[0]],
                vec!["s".into()],
            )
            .unwrap();
        let (_, b) = g
            .add_node("b", op, vec![s[0], w], vec!["b".into()])
            .unwrap();
        g.add_output(b[0]);
        let p = Partition::of(&g, &DpuRules::default(), &BTreeMap::new()).unwrap();
        let devices: Vec<&str> = p.subgraphs.iter().map(|s| s.device).collect();
        assert_eq!(devices, ["USER", "DPU", "CPU", "DPU", "CPU"]);
        assert_eq!(p.dpu_subgraphs, 2);
        assert_eq!(p.subgraphs[4].ops, ["b_fix2float"]);
        assert_eq!(p.cpu_ops.len(), 1);
        assert!(
            p.render()
                .starts_with("Total device subgraph number 5, DPU subgraph number 2\n")
        );
    }
}
