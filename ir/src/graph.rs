//! The graph: ops as petgraph nodes, values in an arena, edges for every producer →
//! consumer use.
//!
//! Values are not nodes: a value is produced by a graph input, a constant, or one output
//! slot of a node, and consumed by any number of node input slots. The petgraph edges
//! mirror the node-to-node uses so graph algorithms (cycle checks, orderings) come from
//! petgraph; every mutation goes through [`Graph`]'s methods, which keep both in step.

use crate::IrError;
use crate::op::Op;
use crate::quant::Quant;
use crate::tensor::Tensor;
use crate::types::TensorType;
use petgraph::Direction;
use petgraph::stable_graph::{NodeIndex, StableDiGraph};
use petgraph::visit::EdgeRef;
use std::collections::{BTreeSet, HashMap};
use std::sync::Arc;

/// Largest element count of any value (2^31): beyond it a shape is taken to be corrupt.
pub const MAX_ELEMENTS: usize = 1 << 31;

/// Rejects a type with more than [`MAX_ELEMENTS`] elements (or an overflowing count).
pub fn check_size(t: &TensorType) -> Result<(), IrError> {
    let n = t.shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
    match n {
        Some(n) if n <= MAX_ELEMENTS => Ok(()),
        _ => Err(IrError::Size(format!(
            "output shape {:?} is absurdly large",
            t.shape
        ))),
    }
}

/// Handle of a node (an op instance).
pub type NodeId = NodeIndex<u32>;

/// Handle of a value.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ValueId(pub u32);

/// Where a value comes from.
#[derive(Clone, Debug, PartialEq)]
pub enum ValueDef {
    /// The `k`-th graph input.
    Input,
    /// A constant (weights, biases, folded shapes).
    Const(Arc<Tensor>),
    /// Output `slot` of `node`.
    Node {
        /// The producing node.
        node: NodeId,
        /// Its output slot.
        slot: usize,
    },
    /// No longer produced (its producer was removed); never reachable in a verified graph.
    Dead,
}

/// A value: a typed edge of the dataflow graph.
#[derive(Clone, Debug, PartialEq)]
pub struct Value {
    /// Unique name (ONNX tensor name where the value came from ONNX).
    pub name: String,
    /// Static type.
    pub ty: TensorType,
    /// Optional quantisation annotation.
    pub quant: Option<Quant>,
    /// Producer.
    pub def: ValueDef,
}

impl Value {
    /// The constant data, if the value is a constant.
    pub fn constant(&self) -> Option<&Arc<Tensor>> {
        match &self.def {
            ValueDef::Const(t) => Some(t),
            _ => None,
        }
    }
}

/// One op instance.
#[derive(Clone, Debug, PartialEq)]
pub struct Node {
    /// Unique node name.
    pub name: String,
    /// The operation.
    pub op: Op,
    /// Input values, by slot.
    pub inputs: Vec<ValueId>,
    /// Output values, by slot.
    pub outputs: Vec<ValueId>,
}

/// A dataflow graph with static shapes.
#[derive(Clone, Debug, Default)]
pub struct Graph {
    /// Model name.
    pub name: String,
    /// ONNX default-domain opset the model was imported from (0 if built by hand).
    pub opset: i64,
    dag: StableDiGraph<Node, ValueId, u32>,
    values: Vec<Value>,
    /// For each value, the nodes that read it, once per reading slot (any order): the use
    /// index that makes `uses` cost its answer, not a scan of the graph.
    readers: Vec<Vec<NodeId>>,
    /// How many values carry each name (looked up, never iterated): `fresh_name`'s index.
    names: HashMap<String, u32>,
    inputs: Vec<ValueId>,
    outputs: Vec<ValueId>,
}

impl Graph {
    /// An empty graph.
    pub fn new(name: impl Into<String>) -> Graph {
        Graph {
            name: name.into(),
            ..Graph::default()
        }
    }

    fn push_value(&mut self, name: String, ty: TensorType, def: ValueDef) -> ValueId {
        let id = ValueId(self.values.len() as u32);
        *self.names.entry(name.clone()).or_default() += 1;
        self.values.push(Value {
            name,
            ty,
            quant: None,
            def,
        });
        self.readers.push(Vec::new());
        id
    }

    /// Adds a graph input.
    pub fn add_input(&mut self, name: impl Into<String>, ty: TensorType) -> ValueId {
        let id = self.push_value(name.into(), ty, ValueDef::Input);
        self.inputs.push(id);
        id
    }

    /// Adds a constant value.
    pub fn add_const(&mut self, name: impl Into<String>, t: Tensor) -> ValueId {
        let ty = t.ty();
        self.push_value(name.into(), ty, ValueDef::Const(Arc::new(t)))
    }

    /// Adds a node whose outputs get the given names; output types are inferred.
    /// Returns the node and its output values.
    pub fn add_node(
        &mut self,
        name: impl Into<String>,
        op: Op,
        inputs: Vec<ValueId>,
        output_names: Vec<String>,
    ) -> Result<(NodeId, Vec<ValueId>), IrError> {
        let name = name.into();
        let tys: Vec<&TensorType> = inputs.iter().map(|&v| &self.value(v).ty).collect();
        let node_err = |message: String| IrError::Node {
            node: name.clone(),
            op: op.kind().to_string(),
            message,
        };
        let out_tys = op.infer(&tys).map_err(|e| node_err(e.to_string()))?;
        for t in &out_tys {
            check_size(t).map_err(|e| node_err(e.to_string()))?;
        }
        if out_tys.len() != output_names.len() {
            return Err(node_err(format!(
                "produces {} outputs, {} names given",
                out_tys.len(),
                output_names.len()
            )));
        }
        let node = self.dag.add_node(Node {
            name,
            op,
            inputs: inputs.clone(),
            outputs: vec![],
        });
        let outs: Vec<ValueId> = out_tys
            .into_iter()
            .zip(output_names)
            .enumerate()
            .map(|(slot, (ty, n))| self.push_value(n, ty, ValueDef::Node { node, slot }))
            .collect();
        self.dag[node].outputs = outs.clone();
        for v in inputs {
            self.readers[v.0 as usize].push(node);
            if let ValueDef::Node { node: p, .. } = self.values[v.0 as usize].def {
                self.dag.add_edge(p, node, v);
            }
        }
        Ok((node, outs))
    }

    /// Marks a value as a graph output.
    pub fn add_output(&mut self, v: ValueId) {
        self.outputs.push(v);
    }

    /// Graph inputs, in order.
    pub fn inputs(&self) -> &[ValueId] {
        &self.inputs
    }

    /// Graph outputs, in order.
    pub fn outputs(&self) -> &[ValueId] {
        &self.outputs
    }

    /// A value by handle.
    pub fn value(&self, v: ValueId) -> &Value {
        &self.values[v.0 as usize]
    }

    /// A value by handle, mutable (for annotations and constant data; use the graph's
    /// methods to rewire, and `rename_value` to rename: a name changed here is not seen by
    /// `fresh_name`, and the verifier then reports the clash).
    pub fn value_mut(&mut self, v: ValueId) -> &mut Value {
        &mut self.values[v.0 as usize]
    }

    /// Every value ever created, live or not, with its handle.
    pub fn values(&self) -> impl Iterator<Item = (ValueId, &Value)> {
        self.values
            .iter()
            .enumerate()
            .map(|(i, v)| (ValueId(i as u32), v))
    }

    /// A node by handle.
    pub fn node(&self, n: NodeId) -> &Node {
        &self.dag[n]
    }

    /// A node's op, mutable. The caller must keep the output types valid (the verifier checks).
    pub fn op_mut(&mut self, n: NodeId) -> &mut Op {
        &mut self.dag[n].op
    }

    /// Whether a node handle is live.
    pub fn contains_node(&self, n: NodeId) -> bool {
        self.dag.contains_node(n)
    }

    /// Number of live nodes.
    pub fn node_count(&self) -> usize {
        self.dag.node_count()
    }

    /// The underlying petgraph graph (read-only).
    pub fn dag(&self) -> &StableDiGraph<Node, ValueId, u32> {
        &self.dag
    }

    /// The constant data of a value, if it is a constant.
    pub fn const_of(&self, v: ValueId) -> Option<&Arc<Tensor>> {
        self.value(v).constant()
    }

    /// The node producing a value, if any.
    pub fn producer(&self, v: ValueId) -> Option<NodeId> {
        match self.value(v).def {
            ValueDef::Node { node, .. } => Some(node),
            _ => None,
        }
    }

    /// Every (node, input slot) that reads `v`, in node order.
    pub fn uses(&self, v: ValueId) -> Vec<(NodeId, usize)> {
        let mut nodes = self.readers[v.0 as usize].clone();
        nodes.sort_unstable();
        nodes.dedup();
        let mut out = Vec::new();
        for n in nodes {
            for (slot, &i) in self.dag[n].inputs.iter().enumerate() {
                if i == v {
                    out.push((n, slot));
                }
            }
        }
        out
    }

    /// Forgets one reading of `v` by `node` in the use index.
    fn unread(&mut self, v: ValueId, node: NodeId) {
        let r = &mut self.readers[v.0 as usize];
        if let Some(k) = r.iter().position(|&n| n == node) {
            r.swap_remove(k);
        }
    }

    /// Number of uses of `v` by nodes plus graph outputs.
    pub fn use_count(&self, v: ValueId) -> usize {
        self.uses(v).len() + self.outputs.iter().filter(|&&o| o == v).count()
    }

    /// Replaces input `slot` of `node` by `v`, keeping edges in step.
    pub fn set_input(&mut self, node: NodeId, slot: usize, v: ValueId) {
        let old = std::mem::replace(&mut self.dag[node].inputs[slot], v);
        self.unread(old, node);
        self.readers[v.0 as usize].push(node);
        self.rebuild_in_edges(node);
    }

    /// Replaces all inputs of `node`.
    pub fn set_inputs(&mut self, node: NodeId, inputs: Vec<ValueId>) {
        let old = std::mem::replace(&mut self.dag[node].inputs, inputs.clone());
        for v in old {
            self.unread(v, node);
        }
        for v in inputs {
            self.readers[v.0 as usize].push(node);
        }
        self.rebuild_in_edges(node);
    }

    fn rebuild_in_edges(&mut self, node: NodeId) {
        let old: Vec<_> = self
            .dag
            .edges_directed(node, Direction::Incoming)
            .map(|e| e.id())
            .collect();
        for e in old {
            self.dag.remove_edge(e);
        }
        let ins = self.dag[node].inputs.clone();
        for v in ins {
            if let ValueDef::Node { node: p, .. } = self.values[v.0 as usize].def {
                self.dag.add_edge(p, node, v);
            }
        }
    }

    /// Makes every reader of `old` (nodes and graph outputs) read `new` instead.
    /// When `old` is a graph output and `new` is not, `new` takes `old`'s name so the
    /// graph's interface keeps its names.
    pub fn replace_uses(&mut self, old: ValueId, new: ValueId) {
        if old == new {
            return;
        }
        for (n, slot) in self.uses(old) {
            self.set_input(n, slot, new);
        }
        let mut renamed = false;
        for o in self.outputs.iter_mut() {
            if *o == old {
                *o = new;
                renamed = true;
            }
        }
        if renamed && !self.inputs.contains(&new) {
            let name = self.values[old.0 as usize].name.clone();
            let spare = self.fresh_name(&format!("{name}.replaced"));
            self.rename_value(old, spare);
            self.rename_value(new, name);
        }
    }

    /// Removes a node. Its outputs become dead; they must have no remaining uses.
    pub fn remove_node(&mut self, n: NodeId) -> Result<(), IrError> {
        let outs = self.dag[n].outputs.clone();
        for &o in &outs {
            if self.use_count(o) > 0 {
                return Err(IrError::Edit(format!(
                    "cannot remove node {:?}: output {:?} is still used",
                    self.dag[n].name, self.values[o.0 as usize].name
                )));
            }
        }
        self.detach(n);
        Ok(())
    }

    /// Removes a node none of whose outputs is used.
    fn detach(&mut self, n: NodeId) {
        let outs = self.dag[n].outputs.clone();
        for v in self.dag[n].inputs.clone() {
            self.unread(v, n);
        }
        self.dag.remove_node(n);
        for o in outs {
            self.values[o.0 as usize].def = ValueDef::Dead;
        }
    }

    /// Removes nodes whose outputs reach no graph output. Returns how many were removed.
    pub fn remove_dead_nodes(&mut self) -> usize {
        let is_dead = |g: &Graph, n: NodeId| g.dag[n].outputs.iter().all(|&o| g.use_count(o) == 0);
        let mut removed = 0;
        // In rounds, each in node order: a node dies in round k + 1 only when round k
        // removed its last reader, so only the producers of round k's inputs are checked.
        let mut dead: Vec<NodeId> = self
            .dag
            .node_indices()
            .filter(|&n| is_dead(self, n))
            .collect();
        while !dead.is_empty() {
            let mut next = Vec::new();
            for n in dead {
                next.extend(self.dag[n].inputs.iter().filter_map(|&v| self.producer(v)));
                self.detach(n);
                removed += 1;
            }
            next.sort_unstable();
            next.dedup();
            next.retain(|&n| self.dag.contains_node(n) && is_dead(self, n));
            dead = next;
        }
        removed
    }

    /// Nodes in a deterministic topological order: among ready nodes the one whose name
    /// sorts first goes next. Returns `Err` with a node on a cycle if there is one.
    pub fn topo_order(&self) -> Result<Vec<NodeId>, NodeId> {
        let mut indeg: HashMap<NodeId, usize> = HashMap::new();
        for n in self.dag.node_indices() {
            indeg.insert(n, self.dag.edges_directed(n, Direction::Incoming).count());
        }
        let mut ready: BTreeSet<(&str, NodeId)> = indeg
            .iter()
            .filter(|(_, d)| **d == 0)
            .map(|(&n, _)| (self.dag[n].name.as_str(), n))
            .collect();
        let mut order = Vec::with_capacity(indeg.len());
        while let Some(first) = ready.pop_first() {
            let n = first.1;
            order.push(n);
            for e in self.dag.edges_directed(n, Direction::Outgoing) {
                let d = indeg.get_mut(&e.target()).expect("edge target is a node");
                *d -= 1;
                if *d == 0 {
                    ready.insert((self.dag[e.target()].name.as_str(), e.target()));
                }
            }
        }
        if order.len() == indeg.len() {
            Ok(order)
        } else {
            let stuck = indeg
                .keys()
                .copied()
                .filter(|n| !order.contains(n))
                .min_by(|a, b| self.dag[*a].name.cmp(&self.dag[*b].name))
                .expect("some node is left");
            Err(stuck)
        }
    }

    /// Renames a value.
    pub fn rename_value(&mut self, v: ValueId, name: String) {
        let old = std::mem::replace(&mut self.values[v.0 as usize].name, name.clone());
        if let Some(c) = self.names.get_mut(&old) {
            *c -= 1;
            if *c == 0 {
                self.names.remove(&old);
            }
        }
        *self.names.entry(name).or_default() += 1;
    }

    /// A fresh value or node name built from `base` that no value (live or dead) uses.
    pub fn fresh_name(&self, base: &str) -> String {
        let taken = |n: &str| self.names.contains_key(n);
        if !taken(base) {
            return base.to_string();
        }
        (1..)
            .map(|i| format!("{base}.{i}"))
            .find(|n| !taken(n))
            .expect("an unused name exists")
    }

    /// Values that are reachable: graph inputs, outputs and every node input and output.
    pub fn live_values(&self) -> BTreeSet<ValueId> {
        let mut s: BTreeSet<ValueId> = self.inputs.iter().chain(&self.outputs).copied().collect();
        for n in self.dag.node_indices() {
            s.extend(self.dag[n].inputs.iter().copied());
            s.extend(self.dag[n].outputs.iter().copied());
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::op::{BinaryOp, UnaryOp};

    /// `uses` read from the index equals a scan of every node's inputs, for every value.
    fn check_index(g: &Graph) {
        for (v, _) in g.values() {
            let mut scan = Vec::new();
            for n in g.dag.node_indices() {
                for (slot, &i) in g.dag[n].inputs.iter().enumerate() {
                    if i == v {
                        scan.push((n, slot));
                    }
                }
            }
            assert_eq!(g.uses(v), scan, "value {:?}", g.value(v).name);
        }
        for (_, v) in g.values() {
            assert_ne!(g.fresh_name(&v.name), v.name, "{} is taken", v.name);
        }
    }

    /// The use and name indices stay equal to what a scan finds through every kind of
    /// edit: adding nodes (a value read twice by one node), rewiring one slot, all slots
    /// and every reader, renaming, removing a node and removing dead chains.
    #[test]
    fn the_use_and_name_indices_follow_every_edit() {
        let t = TensorType::f32(vec![1, 4]);
        let mut g = Graph::new("g");
        let x = g.add_input("x", t.clone());
        let relu = |g: &mut Graph, name: &str, v: ValueId| {
            let (n, o) = g
                .add_node(
                    name,
                    Op::Unary(UnaryOp::Relu),
                    vec![v],
                    vec![format!("{name}.y")],
                )
                .unwrap();
            (n, o[0])
        };
        let (_, a) = relu(&mut g, "a", x);
        let (sq, s) = g
            .add_node(
                "sq",
                Op::Binary(BinaryOp::Mul),
                vec![a, a],
                vec!["sq.y".into()],
            )
            .map(|(n, o)| (n, o[0]))
            .unwrap();
        let (b, bv) = relu(&mut g, "b", s);
        let (_, c) = relu(&mut g, "c", bv);
        let (_, d) = relu(&mut g, "d", c);
        g.add_output(d);
        check_index(&g);
        assert_eq!(g.uses(a), vec![(sq, 0), (sq, 1)]);

        g.set_input(sq, 1, x);
        check_index(&g);
        g.set_inputs(sq, vec![x, x]);
        check_index(&g);
        assert!(g.uses(a).is_empty());
        g.set_inputs(sq, vec![a, a]);
        g.replace_uses(c, bv);
        check_index(&g);
        assert_eq!(g.uses(bv).len(), 2, "c and d read b");

        // d is the output: its replacement takes its name
        let (_, e) = relu(&mut g, "e", bv);
        g.replace_uses(d, e);
        check_index(&g);
        assert_eq!(g.value(e).name, "d.y");
        assert_eq!(g.value(d).name, "d.y.replaced");
        assert_eq!(g.fresh_name("d.y"), "d.y.1");
        g.rename_value(e, "out".into());
        check_index(&g);
        assert_eq!(g.fresh_name("d.y"), "d.y", "the old name is free again");

        assert_eq!(g.remove_dead_nodes(), 2, "c and d");
        check_index(&g);
        // the output moves to a: e, then b, then sq die, one round each
        g.replace_uses(e, a);
        assert_eq!(g.remove_dead_nodes(), 3, "e, b and sq");
        check_index(&g);
        assert!(!g.contains_node(b) && !g.contains_node(sq));
        assert_eq!(g.node_count(), 1);
    }
}
