//! # FINN dataflow target
//!
//! The ZCU104's programmable logic running a FINN accelerator. What exists: the front
//! half of FINN's flow. A QONNX model (a Brevitas export) keeps its own quantisers; a float
//! model is quantised by the n-bit scheme (`quantize-nbit`, bipolar at one bit) at the
//! board's `wNaM` precision. Either is then *streamlined* (`trellis_passes::streamline`)
//! into integer matrix products and multi-thresholds, and the bundle holds that graph as
//! FINN-ONNX (`model_streamlined.onnx`, `MultiThreshold` in the QONNX domain, every
//! integer tensor's `finn_datatype` annotated), which FINN's own flow takes from its
//! hardware-layer conversion on, and which qonnx's executor runs. The hardware layers,
//! folding and the HLS project are not built yet.

use crate::target::{
    Bundle, CommonReport, EmitInput, Numerics, Request, Target, TargetError, TargetReport,
    fields_of, requested_precision,
};
use crate::{Artefact, Board, Precision};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use trellis_ir::{Graph, Op};
use trellis_onnx::export::{ExportOptions, export};
use trellis_passes::Pass;
use trellis_passes::quantize::Scheme;

/// The FINN target.
pub struct FinnTarget;

/// The FINN target.
pub static FINN: FinnTarget = FinnTarget;

/// A FINN board's limits (none yet).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FinnProfile {}

/// What a FINN bundle reports.
#[derive(Clone, Debug, Serialize)]
pub struct FinnReport {
    /// Nodes of the streamlined graph by op kind.
    pub streamlined_ops: BTreeMap<String, usize>,
    /// Each multi-threshold: node → `{channels, thresholds, out_dtype}`.
    pub thresholds: BTreeMap<String, ThresholdInfo>,
    /// Each integer weight: value → its FINN data type.
    pub weights: BTreeMap<String, String>,
    /// Where the bit widths come from: `qonnx` (the model's quantisers) or `nbit` (Trellis'
    /// post-training quantisation at the board's precision).
    pub quantised_by: &'static str,
    /// Artefact sizes in bytes.
    pub artefacts: BTreeMap<String, usize>,
    /// What the graph outputs: logits as the model gives them, or its top-1 class.
    pub output: &'static str,
    /// What the bundle is for.
    pub next: &'static str,
    /// Warnings.
    pub warnings: Vec<String>,
}

/// One multi-threshold of the streamlined graph.
#[derive(Clone, Debug, Serialize)]
pub struct ThresholdInfo {
    /// Threshold sets (channels, or 1 for a shared set).
    pub channels: usize,
    /// Thresholds per set.
    pub thresholds: usize,
    /// Output type (FINN's name).
    pub out_dtype: String,
    /// The range of integers its input holds (a product of integers, another threshold's
    /// output); `None` for a float input (the network's input quantiser).
    pub input_range: Option<(i64, i64)>,
}

impl TargetReport for FinnReport {
    fn fields(&self) -> serde_json::Map<String, serde_json::Value> {
        fields_of(self)
    }

    fn render(&self, c: &CommonReport) -> String {
        let mut s = format!(
            "board {} (FINN dataflow, streamlined graph only), {} {}\n",
            c.board, c.model, c.precision
        );
        s += &format!(
            "  model_streamlined.onnx {} B (FINN-ONNX), quantised by {}\n",
            self.artefacts
                .get("model_streamlined.onnx")
                .copied()
                .unwrap_or(0),
            self.quantised_by
        );
        let ops: Vec<String> = self
            .streamlined_ops
            .iter()
            .map(|(k, v)| format!("{k} {v}"))
            .collect();
        s += &format!("  streamlined: {}\n", ops.join(", "));
        for (name, t) in &self.thresholds {
            s += &format!(
                "  {name}: {} x {} thresholds -> {}{}\n",
                t.channels,
                t.thresholds,
                t.out_dtype,
                match t.input_range {
                    Some((lo, hi)) => format!(" (input {lo}..={hi})"),
                    None => " (float input)".to_string(),
                }
            );
        }
        s += &format!("  {}\n", self.output);
        s += &c.render_accuracy();
        for w in &self.warnings {
            s += &format!("warning: {w}\n");
        }
        s += &format!("{}\n", self.next);
        s
    }
}

impl Target for FinnTarget {
    fn name(&self) -> &'static str {
        "finn"
    }

    fn reads_qonnx(&self) -> bool {
        true
    }

    fn supports(&self, p: Precision) -> bool {
        matches!(p, Precision::Bits { .. })
    }

    fn precision_forms(&self) -> &'static str {
        "wNaM, N and M from 1 to 8"
    }

    fn scheme(&self, _board: &Board, precision: Precision) -> Scheme {
        let (weight_bits, act_bits) = match precision {
            Precision::Bits {
                weights,
                activations,
            } => (weights, activations),
            _ => (4, 4),
        };
        Scheme::Nbit {
            weight_bits,
            act_bits,
        }
    }

    /// Nothing before calibration: QONNX weight quantisers stay for streamlining.
    fn legalize(
        &self,
        _board: &Board,
        _precision: Precision,
        _request: &Request,
        _keep_float: &BTreeSet<String>,
    ) -> Vec<Box<dyn Pass>> {
        Vec::new()
    }

    /// Streamlining, then a classifier's top-1 class as the output (the accelerator's
    /// `LabelSelect`), then the data types of what the class reads.
    fn lower(&self, _board: &Board, _precision: Precision) -> Vec<Box<dyn Pass>> {
        let mut passes = trellis_passes::streamline::streamline();
        passes.push(Box::new(
            trellis_passes::streamline::insert_topk::InsertTopk,
        ));
        passes.push(Box::new(
            trellis_passes::streamline::annotate_datatypes::AnnotateDatatypes,
        ));
        passes
    }

    fn numerics(&self, board: &Board, precision: Precision) -> Numerics {
        Numerics::Quantized(self.scheme(board, precision))
    }

    fn check(&self, board: &Board, request: &Request) -> Result<Precision, TargetError> {
        let precision = requested_precision(board, request)?;
        if request.int8_io {
            return Err(TargetError::Request(
                "--io int8 is for TFLite boards; a FINN accelerator streams the integers its first threshold makes".into(),
            ));
        }
        if request.runtime_version.is_some() {
            return Err(TargetError::Request(
                "--tensorrt is for TensorRT boards".into(),
            ));
        }
        Ok(precision)
    }

    fn emits(&self) -> bool {
        true
    }

    fn emit(&self, input: &EmitInput<'_>) -> Result<Bundle, TargetError> {
        let g = input.graph;
        let onnx = export(
            g,
            &ExportOptions {
                opset: 13,
                finn_datatypes: true,
                producer_version: env!("CARGO_PKG_VERSION").into(),
                ..Default::default()
            },
        )
        .map_err(|e| {
            TargetError::Request(format!("the streamlined graph has no FINN-ONNX form: {e}"))
        })?;
        let classifies = g.outputs().iter().any(|&o| {
            g.producer(o)
                .is_some_and(|p| matches!(g.node(p).op, Op::TopK { .. }))
        });
        let output = if classifies {
            "the output is the top-1 class index (a TopK of the logits, the accelerator's LabelSelect), int64 [N, 1]"
        } else {
            "outputs as the ONNX model gives them (the streamlined graph keeps the model's layout)"
        };
        let quantised_by = if input.calibration.is_some() {
            "nbit"
        } else {
            "qonnx"
        };
        let mut warnings = Vec::new();
        if quantised_by == "qonnx" && input.request.precision.is_some() {
            warnings.push(format!(
                "--precision {} is not applied: the model's own quantisers set its bit widths",
                input.precision
            ));
        }
        let report = FinnReport {
            streamlined_ops: op_counts(g)?,
            thresholds: thresholds(g)?,
            weights: weights(g),
            quantised_by,
            artefacts: BTreeMap::from([("model_streamlined.onnx".to_string(), onnx.len())]),
            output,
            next: "the dataflow layers, folding and the HLS project are not built yet; FINN's flow takes model_streamlined.onnx from its hardware-layer conversion (step_convert_to_hw) on, and qonnx.core.onnx_exec runs it",
            warnings: warnings.clone(),
        };
        Ok(Bundle {
            artefacts: vec![Artefact {
                name: "model_streamlined.onnx".into(),
                bytes: onnx,
            }],
            report: Box::new(report),
            warnings,
            outputs: serde_json::Value::Array(
                g.outputs()
                    .iter()
                    .map(|&o| {
                        serde_json::json!({
                            "name": g.value(o).name,
                            "shape": g.value(o).ty.shape,
                            "dtype": g.value(o).ty.dtype.to_string(),
                        })
                    })
                    .collect(),
            ),
            outputs_note: output,
            input_channels_last: false,
        })
    }
}

fn op_counts(g: &Graph) -> Result<BTreeMap<String, usize>, TargetError> {
    let mut m = BTreeMap::new();
    for n in trellis_passes::order(g)? {
        *m.entry(g.node(n).op.kind().to_string()).or_insert(0) += 1;
    }
    Ok(m)
}

fn thresholds(g: &Graph) -> Result<BTreeMap<String, ThresholdInfo>, TargetError> {
    let mut m = BTreeMap::new();
    for n in trellis_passes::order(g)? {
        let node = g.node(n);
        let Op::MultiThreshold(mt) = &node.op else {
            continue;
        };
        let t = g.value(node.inputs[1]);
        m.insert(
            node.name.clone(),
            ThresholdInfo {
                channels: t.ty.shape[0],
                thresholds: t.ty.shape[1],
                out_dtype: trellis_ir::qonnx::finn_dtype_name(mt.out_dtype).unwrap_or_default(),
                input_range: trellis_passes::streamline::integer_range(g, node.inputs[0]),
            },
        );
    }
    Ok(m)
}

fn weights(g: &Graph) -> BTreeMap<String, String> {
    g.live_values()
        .into_iter()
        .map(|id| g.value(id))
        .filter(|v| v.constant().is_some())
        .filter_map(|v| {
            let q = v.quant.as_ref()?;
            Some((v.name.clone(), trellis_ir::qonnx::finn_dtype_name(q.dtype)?))
        })
        .collect()
}
