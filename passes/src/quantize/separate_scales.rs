//! `separate-scales`: a concatenation whose inputs' ranges differ by more than one int8
//! grid can carry stops sharing one scale.
//!
//! TFLite stores a concatenation's inputs and output with one set of parameters, so the
//! group takes the union of its members' ranges. When one input's values span a small part
//! of that union, they land on a few steps of the shared grid: a detector whose FPN levels
//! are concatenated, one level's class logits reaching −2167 while the others stay within
//! −46…1, keeps about six steps for the scores it lives on, and its mAP goes to zero
//! although every layer on its own is fine.
//!
//! The pass measures, from the calibration statistics alone (never from names), how many
//! bits of the shared grid each input loses: `log2(width(shared) / width(own))`, where
//! `own` is the range the input's group has when the concatenation joins nothing. Above
//! [`MAX_BITS_LOST`] the concatenation is separated when it belongs to the head's tail (no
//! weighted layer after it, see [`super::tail_nodes`]): it and every node after it run in
//! float, each input keeping its own scale and dequantised on the way in. On the Edge TPU
//! that part is after the last operator the accelerator maps, so the mapping stays one
//! segment; on a CPU it is a few DEQUANTIZE ops and a float concatenation. A concatenation
//! before a weighted layer is reported, not changed (floating it would cut the
//! accelerator's segment in two; `--keep-float` forces it).
//!
//! **Changes numerics**: the separated nodes compute in float.

use super::tflite::{QuantizeTflite, group_ranges};
use super::{QuantizeOptions, tail_nodes};
use crate::calibrate::{Calibration, Range};
use crate::{Pass, PassError};
use std::collections::{BTreeSet, HashMap};
use trellis_ir::{Graph, NodeId, Op};

/// Bits of the int8 grid an input of a concatenation may lose to the shared scale before
/// the concatenation is separated: with 2 bits the narrowest input still spans a quarter
/// of the grid (64 steps).
pub const MAX_BITS_LOST: f64 = 2.0;

/// A concatenation whose inputs' ranges differ by more than [`MAX_BITS_LOST`] bits.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Separation {
    /// The concatenation.
    pub node: String,
    /// Each input's value name and the range its own group has.
    pub inputs: Vec<(String, Range)>,
    /// The range the inputs would share.
    pub shared: Range,
    /// Bits of the shared grid the narrowest input loses.
    pub bits_lost: f64,
    /// Whether the pass separated it (it is in the head's tail); otherwise it is only
    /// reported.
    pub separated: bool,
    /// What was done, or why it still shares one scale.
    pub action: String,
    /// The nodes the separation runs in float: the concatenation and every node after it,
    /// in topological order (empty when not separated).
    pub float_nodes: Vec<String>,
}

impl Separation {
    /// One line for a report or the terminal.
    pub fn describe(&self) -> String {
        format!(
            "{}: inputs' ranges differ by {:.1} bits of the int8 grid (shared {:.4}…{:.4}); {}",
            self.node, self.bits_lost, self.shared.lo, self.shared.hi, self.action
        )
    }
}

/// The width of the interval a TFLite grid must cover for `r` (zero always included).
fn width(r: Range) -> f64 {
    (r.hi.max(0.0) as f64 - r.lo.min(0.0) as f64).max(1e-12)
}

/// The concatenations of `g` (outside `options.keep_float`) whose inputs lose more than
/// [`MAX_BITS_LOST`] bits to a shared scale under calibration `cal`, in topological order.
pub fn plan(
    g: &Graph,
    cal: &Calibration,
    options: &QuantizeOptions,
) -> Result<Vec<Separation>, PassError> {
    let order = crate::order(g)?;
    let keep = &options.keep_float;
    let concats: Vec<NodeId> = order
        .iter()
        .copied()
        .filter(|&n| matches!(g.node(n).op, Op::Concat { .. }) && !keep.contains(&g.node(n).name))
        .collect();
    if concats.is_empty() {
        return Ok(Vec::new());
    }
    let shared = group_ranges(g, cal, options, keep)?;
    let mut apart = keep.clone();
    apart.extend(concats.iter().map(|&n| g.node(n).name.clone()));
    let own = group_ranges(g, cal, options, &apart)?;
    let tail = tail_nodes(g)?;
    let position: HashMap<NodeId, usize> = order.iter().enumerate().map(|(i, &n)| (n, i)).collect();
    let mut out = Vec::new();
    for n in concats {
        let node = g.node(n);
        let Some(&s) = shared.get(&node.outputs[0]) else {
            continue;
        };
        let inputs: Vec<(String, Range)> = node
            .inputs
            .iter()
            .filter(|&&v| g.value(v).constant().is_none())
            .filter_map(|&v| own.get(&v).map(|&r| (g.value(v).name.clone(), r)))
            .collect();
        let bits_lost = inputs
            .iter()
            .map(|(_, r)| (width(s) / width(*r)).log2())
            .fold(0.0, f64::max);
        if bits_lost <= MAX_BITS_LOST {
            continue;
        }
        let in_tail = tail.contains(&n);
        let separated = in_tail && options.separate_scales;
        let float_nodes = if separated {
            let mut seen: BTreeSet<NodeId> = BTreeSet::from([n]);
            let mut stack = vec![n];
            while let Some(m) = stack.pop() {
                for &o in &g.node(m).outputs {
                    for (r, _) in g.uses(o) {
                        if seen.insert(r) {
                            stack.push(r);
                        }
                    }
                }
            }
            let mut nodes: Vec<NodeId> = seen.into_iter().collect();
            nodes.sort_by_key(|m| position[m]);
            nodes.iter().map(|&m| g.node(m).name.clone()).collect()
        } else {
            Vec::new()
        };
        let action = if separated {
            format!(
                "runs in float with each input at its own scale ({} node{})",
                float_nodes.len(),
                if float_nodes.len() == 1 { "" } else { "s" }
            )
        } else if in_tail {
            format!(
                "shares one scale because the outputs must be int8 tensors (without `--io int8`, or with `--keep-float {}`, each input keeps its own)",
                node.name
            )
        } else {
            format!(
                "shares one scale: a weighted layer follows, so floating it would split the accelerator's segment (`--keep-float {}` forces it)",
                node.name
            )
        };
        out.push(Separation {
            node: node.name.clone(),
            inputs,
            shared: s,
            bits_lost,
            separated,
            action,
            float_nodes,
        });
    }
    Ok(out)
}

/// The scale-separation pass over a graph `quantize-tflite` annotated: re-annotates it with
/// every separated concatenation (and what follows it) in float.
pub struct SeparateScales<'a> {
    /// Calibration statistics (the same the scheme's pass used).
    pub calibration: &'a Calibration,
    /// The scheme's options.
    pub options: QuantizeOptions,
}

impl Pass for SeparateScales<'_> {
    fn name(&self) -> &'static str {
        "separate-scales"
    }

    fn run(&self, g: &mut Graph) -> Result<bool, PassError> {
        if !self.options.separate_scales {
            return Ok(false);
        }
        let floated: BTreeSet<String> = plan(g, self.calibration, &self.options)?
            .into_iter()
            .flat_map(|s| s.float_nodes)
            .collect();
        if floated.is_empty() {
            return Ok(false);
        }
        let mut options = self.options.clone();
        options.keep_float.extend(floated);
        QuantizeTflite {
            calibration: self.calibration,
            options,
        }
        .run(g)?;
        Ok(true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use trellis_ir::{Conv, QuantParams, Tensor, TensorType, ValueId};

    /// `x` → two 1×1 convolutions (`a`, `b`) → Concat `cat` → (`head` conv when `mid`)
    /// → output; `a`'s output spans ±`wide`, `b`'s ±1.
    fn two_branches(wide: f32, mid: bool) -> (Graph, Calibration) {
        let mut g = Graph::new("t");
        let x = g.add_input("x", TensorType::f32(vec![1, 2, 4, 4]));
        let a = conv1x1(&mut g, "a", x, 2);
        let b = conv1x1(&mut g, "b", x, 2);
        let (_, c) = g
            .add_node("cat", Op::Concat { axis: 1 }, vec![a, b], vec!["c".into()])
            .unwrap();
        let out = if mid {
            conv1x1(&mut g, "head", c[0], 4)
        } else {
            c[0]
        };
        g.add_output(out);
        let mut values = vec![
            ("x".to_string(), -1.0, 1.0, true),
            ("a.y".to_string(), -wide, wide, false),
            ("b.y".to_string(), -1.0, 1.0, false),
            ("c".to_string(), -wide, wide, false),
        ];
        if mid {
            values.push(("head.y".to_string(), -1.0, 1.0, false));
        }
        (g, Calibration::from_extremes(values))
    }

    /// A 1×1 convolution from `cin` channels to 2, output `<name>.y`.
    fn conv1x1(g: &mut Graph, name: &str, x: ValueId, cin: usize) -> ValueId {
        let w = g.add_const(
            format!("{name}.w"),
            Tensor::from_f32(vec![2, cin, 1, 1], vec![0.25; 2 * cin]),
        );
        let op = Op::Conv(Conv {
            kernel: [1, 1],
            strides: [1, 1],
            pads: [0, 0, 0, 0],
            dilations: [1, 1],
            group: 1,
        });
        g.add_node(name, op, vec![x, w], vec![format!("{name}.y")])
            .unwrap()
            .1[0]
    }

    fn scale(g: &Graph, name: &str) -> Option<f32> {
        let v = g
            .live_values()
            .into_iter()
            .find(|&v| g.value(v).name == name)?;
        match g.value(v).quant.as_ref()?.params {
            QuantParams::PerTensor { scale, .. } => Some(scale),
            _ => None,
        }
    }

    fn quantise(g: &mut Graph, cal: &Calibration, options: &QuantizeOptions) -> bool {
        QuantizeTflite {
            calibration: cal,
            options: options.clone(),
        }
        .run(g)
        .unwrap();
        SeparateScales {
            calibration: cal,
            options: options.clone(),
        }
        .run(g)
        .unwrap()
    }

    #[test]
    fn a_tail_concatenation_of_disparate_ranges_runs_in_float() {
        let (mut g, cal) = two_branches(100.0, false);
        let options = QuantizeOptions::default();
        let plan = plan(&g, &cal, &options).unwrap();
        assert_eq!(plan.len(), 1);
        // ±100 shared against ±1 own: log2(200 / 2) bits
        assert!((plan[0].bits_lost - 100f64.log2()).abs() < 1e-9, "{plan:?}");
        assert!(plan[0].separated);
        assert_eq!(plan[0].float_nodes, ["cat"]);
        assert!(quantise(&mut g, &cal, &options));
        // each input on its own grid, the concatenation in float
        assert!((scale(&g, "a.y").unwrap() - 200.0 / 255.0).abs() < 1e-6);
        assert!((scale(&g, "b.y").unwrap() - 2.0 / 255.0).abs() < 1e-6);
        assert_eq!(scale(&g, "c"), None);
    }

    #[test]
    fn close_ranges_keep_one_scale() {
        // 2 bits exactly (±4 against ±1) is still carried
        let (mut g, cal) = two_branches(4.0, false);
        let options = QuantizeOptions::default();
        assert!(plan(&g, &cal, &options).unwrap().is_empty());
        assert!(!quantise(&mut g, &cal, &options));
        assert_eq!(scale(&g, "b.y"), scale(&g, "c"));
        assert_eq!(scale(&g, "a.y"), scale(&g, "c"));
    }

    #[test]
    fn a_concatenation_before_a_weighted_layer_is_only_reported() {
        let (mut g, cal) = two_branches(100.0, true);
        let options = QuantizeOptions::default();
        let plan = plan(&g, &cal, &options).unwrap();
        assert_eq!(plan.len(), 1);
        assert!(!plan[0].separated && plan[0].float_nodes.is_empty());
        assert!(
            plan[0].action.contains("--keep-float cat"),
            "{}",
            plan[0].action
        );
        assert!(!quantise(&mut g, &cal, &options));
        assert_eq!(scale(&g, "b.y"), scale(&g, "c"));
    }

    #[test]
    fn int8_outputs_keep_one_scale() {
        let (mut g, cal) = two_branches(100.0, false);
        let options = QuantizeOptions {
            separate_scales: false,
            ..Default::default()
        };
        let plan = plan(&g, &cal, &options).unwrap();
        assert!(!plan[0].separated);
        assert!(
            plan[0].action.contains("int8 tensors"),
            "{}",
            plan[0].action
        );
        assert!(!quantise(&mut g, &cal, &options));
        assert_eq!(scale(&g, "b.y"), scale(&g, "c"));
    }

    #[test]
    fn a_node_kept_in_float_is_not_planned() {
        let (g, cal) = two_branches(100.0, false);
        let options = QuantizeOptions {
            keep_float: ["cat".to_string()].into(),
            ..Default::default()
        };
        assert!(plan(&g, &cal, &options).unwrap().is_empty());
    }
}
