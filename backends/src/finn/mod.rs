//! # FINN dataflow target
//!
//! The ZCU104's programmable logic running a FINN accelerator. What exists: the front
//! half of FINN's flow. A QONNX model (a Brevitas export) keeps its own quantisers; a float
//! model is quantised by the n-bit scheme (`quantize-nbit`, bipolar at one bit) at the
//! board's `wNaM` precision. Either is then *streamlined* (`trellis_passes::streamline`)
//! into integer matrix products and multi-thresholds, and the bundle holds that graph as
//! FINN-ONNX (`model_streamlined.onnx`, `MultiThreshold` in the QONNX domain, every
//! integer tensor's `finn_datatype` annotated), which FINN's own flow takes from its
//! hardware-layer conversion on, and which qonnx's executor runs.
//!
//! From the streamlined graph the target builds what FINN builds: its hardware layers
//! ([`dataflow`], `convert-to-hw`), each folded by PE and SIMD within FINN's constraints
//! ([`folding`]: a folding file, a frame-rate target or the fastest folding that fits the
//! board), and FINN's analytical cycle and resource estimates ([`estimate`]), written as
//! FINN's own report files, and the accelerator's HLS C++ project ([`hls`]), which g++
//! simulates bit for bit against the interpreter.

pub mod dataflow;
pub mod estimate;
pub mod folding;
pub mod hls;
pub mod model_dataflow;
pub mod types;

use crate::target::{
    Bundle, CommonReport, EmitInput, Numerics, OpTime, Performance, Request, Target, TargetError,
    TargetReport, fields_of, requested_precision,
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

/// A FINN board's programmable logic.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FinnProfile {
    /// The FPGA part (`xczu7ev-ffvc1156-2-e`), for synthesis.
    pub part: String,
    /// Default clock period in nanoseconds.
    pub clock_ns: f64,
    /// The part's resources.
    pub resources: folding::Capacity,
    /// The share of each resource automatic folding may fill (room for FIFOs, width
    /// converters and the shell).
    pub max_utilisation: f64,
}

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
    pub next: String,
    /// Warnings.
    pub warnings: Vec<String>,
    /// The hardware layers with their folding, cycles and resources, in stream order.
    pub layers: Vec<LayerInfo>,
    /// Float nodes the host runs after the accelerator (none when the class comes
    /// straight from integers).
    pub host_tail: Vec<String>,
    /// How the folding was chosen.
    pub folding: String,
    /// The clock period the estimates use.
    pub clock_ns: f64,
    /// FINN's network estimate.
    pub network: estimate::NetworkPerformance,
    /// Estimated resources of all layers.
    pub resources_total: estimate::Resources,
    /// The board's resources, and the share automatic folding may fill.
    pub resources_available: folding::Capacity,
    /// The common performance summary.
    pub performance: Performance,
}

/// One hardware layer in the report.
#[derive(Clone, Debug, Serialize)]
pub struct LayerInfo {
    /// FINN's name.
    pub name: String,
    /// FINN's op type.
    pub op_type: &'static str,
    /// The IR node it computes.
    pub source: String,
    /// PE.
    #[serde(rename = "PE")]
    pub pe: usize,
    /// SIMD.
    #[serde(rename = "SIMD")]
    pub simd: usize,
    /// Input and output stream types.
    pub types: String,
    /// Cycles per frame.
    pub cycles: u64,
    /// Resources.
    pub resources: estimate::Resources,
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

    fn performance(&self) -> Option<&Performance> {
        Some(&self.performance)
    }

    fn render(&self, c: &CommonReport) -> String {
        let mut s = format!(
            "board {} (FINN dataflow), {} {}\n",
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
        s += &format!(
            "dataflow: {} hardware layers, folding {}, clock {} ns\n",
            self.layers.len(),
            self.folding,
            self.clock_ns
        );
        s += &format!(
            "  {:<34} {:>5} {:>5} {:>10} {:>8} {:>7} {:>5} {:>5}  types\n",
            "layer", "PE", "SIMD", "cycles", "LUT", "BRAM18", "URAM", "DSP"
        );
        for l in &self.layers {
            s += &format!(
                "  {:<34} {:>5} {:>5} {:>10} {:>8} {:>7} {:>5} {:>5}  {}\n",
                l.name,
                l.pe,
                l.simd,
                l.cycles,
                l.resources.lut,
                l.resources.bram_18k,
                l.resources.uram,
                l.resources.dsp,
                l.types
            );
        }
        if !self.host_tail.is_empty() {
            s += &format!(
                "  on the host after the accelerator: {}\n",
                self.host_tail.join(", ")
            );
        }
        let t = &self.resources_total;
        let a = &self.resources_available;
        s += &format!(
            "  total: LUT {} of {} ({:.1} %), BRAM18 {} of {}, URAM {} of {}, DSP {} of {}\n",
            t.lut,
            a.lut,
            100.0 * t.lut / a.lut as f64,
            t.bram_18k,
            a.bram18,
            t.uram,
            a.uram,
            t.dsp,
            a.dsp
        );
        let n = &self.network;
        s += &format!(
            "estimate (FINN's model): {:.1} FPS (bottleneck {} at {} cycles per frame), latency {:.3} ms ({} cycles)\n",
            n.estimated_throughput_fps,
            n.max_cycles_node_name,
            n.max_cycles,
            n.estimated_latency_ns / 1e6,
            n.critical_path_cycles
        );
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

    fn validate(&self, profile: &crate::Profile) -> Result<(), TargetError> {
        let crate::Profile::Finn(p) = profile else {
            return Ok(());
        };
        let r = &p.resources;
        let ok = p.clock_ns.is_finite()
            && p.clock_ns > 0.0
            && p.max_utilisation > 0.0
            && p.max_utilisation <= 1.0
            && [r.lut, r.ff, r.bram18, r.dsp].iter().all(|&x| x > 0);
        if ok {
            Ok(())
        } else {
            Err(TargetError::Request(
                "[target] clock_ns must be positive, max_utilisation in (0, 1], and lut, ff, bram18, dsp positive".into(),
            ))
        }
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
            trellis_passes::streamline::transpose_to_input::TransposeToInput,
        ));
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
        for (flag, v) in [
            ("--target-fps", request.target_fps),
            ("--clock-ns", request.clock_ns),
        ] {
            if let Some(v) = v
                && !(v.is_finite() && v > 0.0)
            {
                return Err(TargetError::Request(format!(
                    "{flag} {v}: must be a positive number"
                )));
            }
        }
        profile(board)?;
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
        let p = profile(input.board)?;
        let clock_ns = input.request.clock_ns.unwrap_or(p.clock_ns);
        let mut df = dataflow::convert_to_hw(g).map_err(|e| TargetError::Request(e.to_string()))?;
        let cap = p.resources;
        let budget = folding::Capacity {
            lut: (cap.lut as f64 * p.max_utilisation) as u64,
            ff: (cap.ff as f64 * p.max_utilisation) as u64,
            bram18: (cap.bram18 as f64 * p.max_utilisation) as u64,
            uram: (cap.uram as f64 * p.max_utilisation) as u64,
            dsp: (cap.dsp as f64 * p.max_utilisation) as u64,
        };
        let folding_note = match (&input.request.folding, input.request.target_fps) {
            (Some(path), _) => {
                let text = std::fs::read_to_string(path).map_err(|e| {
                    TargetError::Request(format!("cannot read {}: {e}", path.display()))
                })?;
                folding::apply(&mut df.layers, &text)
                    .map_err(|e| TargetError::Request(format!("{}: {e}", path.display())))?;
                format!("from {}", path.display())
            }
            (None, target) => {
                let a = folding::auto(&mut df.layers, target, clock_ns, &budget);
                if !a.missed.is_empty() {
                    warnings.push(format!(
                        "{} layer(s) cannot reach {} cycles per frame at any folding: {}",
                        a.missed.len(),
                        a.target_cycles,
                        a.missed.join(", ")
                    ));
                }
                if !a.fits {
                    warnings.push(format!(
                        "the folding for {} FPS does not fit {} (estimated resources above {:.0} % of the part); lower --target-fps",
                        target.unwrap_or(0.0),
                        input.board.name,
                        100.0 * p.max_utilisation
                    ));
                }
                match target {
                    Some(fps) => format!(
                        "for --target-fps {fps} ({} cycles per frame)",
                        a.target_cycles
                    ),
                    None => format!(
                        "automatic: the fastest that fits {:.0} % of the part ({} cycles per frame)",
                        100.0 * p.max_utilisation,
                        a.target_cycles
                    ),
                }
            }
        };
        folding::check(&df.layers).map_err(|e| TargetError::Request(e.to_string()))?;
        let host_tail = df.host_tail.clone();
        let (cycles, res, total, network) = estimate::estimate(&df.layers, clock_ns);
        if !folding::fits(&total, &cap) {
            warnings.push(format!(
                "the estimated resources exceed {}'s (LUT {} of {}, BRAM18 {} of {}, URAM {} of {}, DSP {} of {})",
                input.board.name, total.lut, cap.lut, total.bram_18k, cap.bram18, total.uram, cap.uram, total.dsp, cap.dsp
            ));
        }
        let layers: Vec<LayerInfo> = df
            .layers
            .iter()
            .map(|l| LayerInfo {
                name: l.name.clone(),
                op_type: l.op_type(),
                source: l.source.clone(),
                pe: l.pe,
                simd: l.simd,
                types: format!("{} -> {}", l.input_dt.name(), l.output_dt.name()),
                cycles: cycles[&l.name],
                resources: res[&l.name],
            })
            .collect();
        let performance = Performance {
            latency_ms: network.estimated_latency_ns / 1e6,
            fps: network.estimated_throughput_fps,
            bound_by: network.max_cycles_node_name.clone(),
            per_op: layers
                .iter()
                .map(|l| OpTime {
                    name: l.name.clone(),
                    engine: l.op_type.to_string(),
                    ms: l.cycles as f64 * clock_ns / 1e6,
                    bound_by: "compute".into(),
                })
                .collect(),
            split_ms: BTreeMap::from([("pl_ms".to_string(), network.estimated_latency_ns / 1e6)]),
            assumptions: format!(
                "FINN's analytical cycle model at {clock_ns} ns; frames pipelined through the layers, so the frame rate is the clock over the slowest layer's cycles and the latency the sum of all layers' cycles"
            ),
        };
        let mut files = vec![Artefact {
            name: "model_streamlined.onnx".into(),
            bytes: onnx,
        }];
        files.push(Artefact {
            name: "model_dataflow.onnx".into(),
            bytes: model_dataflow::write(&df, env!("CARGO_PKG_VERSION")),
        });
        files.push(Artefact {
            name: "folding_config.json".into(),
            bytes: folding::to_json(&df.layers).into_bytes(),
        });
        files.push(Artefact {
            name: "specialize_layers_config.json".into(),
            bytes: specialize_config(&df.layers).into_bytes(),
        });
        files.push(Artefact {
            name: "estimate_layer_cycles.json".into(),
            bytes: ordered_json(&ordered(&df.layers, |n| serde_json::json!(cycles[n])))
                .into_bytes(),
        });
        let mut res_json = ordered(&df.layers, |n| {
            serde_json::to_value(res[n]).unwrap_or_default()
        });
        res_json.push((
            "total".into(),
            serde_json::to_value(total).unwrap_or_default(),
        ));
        files.push(Artefact {
            name: "estimate_layer_resources.json".into(),
            bytes: ordered_json(&res_json).into_bytes(),
        });
        files.push(Artefact {
            name: "estimate_network_performance.json".into(),
            bytes: (serde_json::to_string_pretty(&network).unwrap_or_default() + "\n").into_bytes(),
        });
        const FINN_NEXT: &str = "FINN reproduces these layers and estimates from model_streamlined.onnx with folding_config.json and specialize_layers_config.json (its estimate-only steps from step_convert_to_hw)";
        let next = match hls::project(&df, g, &p.part, clock_ns) {
            Ok(hls_files) => {
                files.extend(
                    hls_files
                        .into_iter()
                        .map(|(name, bytes)| Artefact { name, bytes }),
                );
                format!(
                    "hls/ is the accelerator's Vitis HLS project: AP_INCLUDE=DIR hls/csim.sh IN.npy OUT.npy simulates it with g++ (IN.npy as trellis run takes it), vitis_hls -f build_hls.tcl synthesises it; {FINN_NEXT}"
                )
            }
            Err(e) => {
                warnings.push(e.to_string());
                FINN_NEXT.to_string()
            }
        };
        let report = FinnReport {
            streamlined_ops: op_counts(g)?,
            thresholds: thresholds(g)?,
            weights: weights(g),
            quantised_by,
            artefacts: files
                .iter()
                .map(|a| (a.name.clone(), a.bytes.len()))
                .collect(),
            output,
            next,
            warnings: warnings.clone(),
            layers,
            host_tail,
            folding: folding_note,
            clock_ns,
            network,
            resources_total: total,
            resources_available: cap,
            performance,
        };
        Ok(Bundle {
            artefacts: files,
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

fn profile(board: &Board) -> Result<&FinnProfile, TargetError> {
    match &board.profile {
        crate::Profile::Finn(p) => Ok(p),
        _ => Err(TargetError::Request(format!(
            "board {} has no FINN profile",
            board.name
        ))),
    }
}

/// A JSON object of the layers' values in stream order (serde_json's map keeps insertion
/// order only with `preserve_order`; FINN's files list layers in graph order, so the
/// object is written by hand in that order).
fn ordered(
    layers: &[dataflow::Layer],
    value: impl Fn(&str) -> serde_json::Value,
) -> Vec<(String, serde_json::Value)> {
    layers
        .iter()
        .map(|l| (l.name.clone(), value(&l.name)))
        .collect()
}

/// `specialize_layers_config.json`: each layer's implementation style, so that FINN's
/// `step_specialize_layers` picks the variants these estimates are for.
fn specialize_config(layers: &[dataflow::Layer]) -> String {
    let mut v: Vec<(String, serde_json::Value)> = vec![("Defaults".into(), serde_json::json!({}))];
    for l in layers {
        let style = if l.op_type().ends_with("_rtl") {
            "rtl"
        } else {
            "hls"
        };
        let generic = l
            .op_type()
            .trim_end_matches("_rtl")
            .trim_end_matches("_hls");
        // FINN names layers before specialisation by their generic op type
        let name = l.name.replacen(l.op_type(), generic, 1);
        v.push((name, serde_json::json!({ "preferred_impl_style": style })));
    }
    ordered_json(&v)
}

/// Pretty JSON of an object whose keys keep the given order (two-space indent, a final
/// newline).
pub(crate) fn ordered_json(entries: &[(String, serde_json::Value)]) -> String {
    let mut s = String::from("{\n");
    for (i, (k, v)) in entries.iter().enumerate() {
        let body = serde_json::to_string_pretty(v)
            .unwrap_or_default()
            .replace('\n', "\n  ");
        s += &format!(
            "  {}: {}{}\n",
            serde_json::Value::String(k.clone()),
            body,
            if i + 1 < entries.len() { "," } else { "" }
        );
    }
    s + "}\n"
}
