//! The TFLite targets: TFLite on a CPU (`tflite`) and the Edge TPU (`edgetpu`), which
//! adds its compiler's rewrites before calibration and the predicted partition, the
//! compiler log and the compile script to the bundle.

use super::{Io, LowerOptions, edgetpu, lower::IoInfo, perf};
use crate::target::{
    Bundle, CommonReport, EmitInput, Numerics, Performance, Request, Target, TargetError,
    TargetReport, fields_of, requested_precision,
};
use crate::{Board, Precision, Profile};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use trellis_passes::quantize::Scheme;

/// A TFLite target.
pub struct TfliteTarget {
    edgetpu: bool,
}

/// The Edge TPU (Coral boards).
pub static EDGETPU: TfliteTarget = TfliteTarget { edgetpu: true };
/// TFLite on a CPU.
pub static TFLITE: TfliteTarget = TfliteTarget { edgetpu: false };

/// An Edge TPU board's limits.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EdgetpuProfile {
    /// On-chip parameter memory; parameters beyond it stream from the host.
    pub parameter_cache_bytes: u64,
    /// Batch the board runs.
    pub batch: u32,
    /// The performance model's parameters (`[target.perf]`; without them a bundle has
    /// no performance prediction).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub perf: Option<super::perf::EdgetpuPerf>,
}

/// A TFLite CPU board: the CPU its performance model assumes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TfliteProfile {
    /// The performance model's parameters (`[target.perf]`; without them a bundle has
    /// no performance prediction).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub perf: Option<super::perf::CpuPerf>,
}

/// `compile_edgetpu.sh`.
const COMPILE_EDGETPU: &str = "#!/bin/sh
# Compiles model.tflite for the Edge TPU with Google's compiler (x86-64 Debian/Ubuntu,
# apt package `edgetpu-compiler` from packages.cloud.google.com). It writes
# model_edgetpu.tflite and model_edgetpu.log here; compare its operation table with
# edgetpu_report.txt, which Trellis predicted from the documented rules.
set -eu
cd \"$(dirname \"$0\")\"
edgetpu_compiler -s -o . model.tflite
";

impl Target for TfliteTarget {
    fn name(&self) -> &'static str {
        if self.edgetpu { "edgetpu" } else { "tflite" }
    }

    fn supports(&self, p: Precision) -> bool {
        match p {
            Precision::Int8 => true,
            Precision::Fp16 | Precision::Fp32 => !self.edgetpu,
            Precision::Bits { .. } => false,
        }
    }

    fn precision_forms(&self) -> &'static str {
        if self.edgetpu {
            "int8"
        } else {
            "int8, fp16, fp32"
        }
    }

    fn validate(&self, p: &Profile) -> Result<(), TargetError> {
        match p {
            Profile::Edgetpu(e) => e.perf.as_ref().map_or(Ok(()), |t| t.check()),
            Profile::Tflite(t) => t.perf.as_ref().map_or(Ok(()), |c| c.check()),
            _ => Ok(()),
        }
    }

    fn scheme(&self, _board: &Board, _precision: Precision) -> Scheme {
        if self.edgetpu {
            Scheme::Edgetpu
        } else {
            Scheme::Tflite
        }
    }

    fn numerics(&self, board: &Board, precision: Precision) -> Numerics {
        match precision {
            Precision::Fp32 => Numerics::Fp32,
            Precision::Fp16 => Numerics::Fp16Weights,
            _ => Numerics::Quantized(self.scheme(board, precision)),
        }
    }

    fn check(&self, board: &Board, request: &Request) -> Result<Precision, TargetError> {
        let precision = requested_precision(board, request)?;
        if request.int8_io && precision != Precision::Int8 {
            return Err(TargetError::Request(
                "--io int8 needs --precision int8".into(),
            ));
        }
        if request.runtime_version.is_some() {
            return Err(TargetError::Request(format!(
                "--tensorrt applies to TensorRT boards; {} is not one",
                board.name
            )));
        }
        request.refuse_dataflow(board)?;
        Ok(precision)
    }

    fn emit(&self, input: &EmitInput<'_>) -> Result<Bundle, TargetError> {
        let io = if input.request.int8_io {
            Io::Int8
        } else {
            Io::Float
        };
        let lopts = LowerOptions {
            precision: input.precision,
            io,
            keep_float: input.quantize.keep_float.clone(),
            // The target, not the board: boards of one target get the same bytes.
            description: format!(
                "Trellis {} {} {}",
                env!("CARGO_PKG_VERSION"),
                self.name(),
                input.precision
            )
            .to_lowercase(),
        };
        let (mut artefacts, lowered) = super::emit(input.graph, &lopts)?;
        let tfl_bytes = artefacts[0].bytes.len();
        let mut operators: BTreeMap<String, usize> = BTreeMap::new();
        for o in &lowered.model.operators {
            *operators
                .entry(lowered.model.opcode_of(o).name())
                .or_default() += 1;
        }
        let mut parameter_bytes: BTreeMap<String, usize> = BTreeMap::new();
        for t in &lowered.model.tensors {
            if t.buffer != 0 {
                *parameter_bytes.entry(t.ty.name()).or_default() +=
                    lowered.model.buffers[t.buffer as usize].len();
            }
        }
        let mut report = TfliteReport {
            io: match io {
                Io::Float => "float",
                Io::Int8 => "int8",
            },
            artefact: FileSize {
                file: "model.tflite",
                bytes: tfl_bytes,
            },
            inputs: lowered.inputs.iter().map(IoLayout::of).collect(),
            outputs: lowered.outputs.iter().map(IoLayout::of).collect(),
            operators,
            parameter_bytes,
            placement: Placement::Cpu {
                cpu: "everything (TFLite)",
            },
            edgetpu: None,
            performance: None,
        };
        if let (false, Profile::Tflite(p)) = (self.edgetpu, &input.board.profile) {
            report.performance = p
                .perf
                .as_ref()
                .map(|cpu| perf::predict_cpu(&lowered.model, cpu, &perf::CPU_FIT));
        }
        if let (true, Profile::Edgetpu(p)) = (self.edgetpu, &input.board.profile) {
            let r = edgetpu::analyse(&lowered.model, tfl_bytes as u64, p.parameter_cache_bytes);
            report.performance = p.perf.as_ref().map(|tpu| {
                perf::predict_edgetpu(&lowered.model, &r, tpu, &perf::EDGETPU_FIT, &perf::CPU_FIT)
            });
            report.placement = Placement::Split {
                edgetpu: r.tpu_ops,
                cpu: r.cpu_ops,
            };
            report.edgetpu = Some(EdgetpuSummary::of(&r));
            artefacts.push(crate::Artefact {
                name: "edgetpu_report.txt".into(),
                bytes: r.summary("model.tflite").into_bytes(),
            });
            artefacts.push(crate::Artefact {
                name: "edgetpu.log".into(),
                bytes: r.log("model.tflite").into_bytes(),
            });
            artefacts.push(crate::Artefact {
                name: "compile_edgetpu.sh".into(),
                bytes: COMPILE_EDGETPU.as_bytes().to_vec(),
            });
        }
        let outputs = serde_json::to_value(&report.outputs).unwrap_or_default();
        let input_channels_last = report
            .inputs
            .first()
            .is_some_and(|i| i.perm_from_onnx == [0, 2, 3, 1]);
        Ok(Bundle {
            input_channels_last,
            artefacts,
            report: Box::new(report),
            warnings: Vec::new(),
            outputs,
            outputs_note: "outputs are stored as `shape`; perm_from_onnx maps them to the ONNX layout the decoding describes",
        })
    }
}

/// A file and its size.
#[derive(Clone, Debug, Serialize)]
pub struct FileSize {
    /// File name.
    pub file: &'static str,
    /// Bytes.
    pub bytes: usize,
}

/// A graph input or output as the `.tflite` stores it.
#[derive(Clone, Debug, Serialize)]
pub struct IoLayout {
    /// Tensor name.
    pub name: String,
    /// TFLite shape.
    pub shape: Vec<usize>,
    /// The ONNX shape.
    pub onnx_shape: Vec<usize>,
    /// `shape[i] = onnx_shape[perm_from_onnx[i]]`.
    pub perm_from_onnx: Vec<usize>,
    /// TFLite element type.
    pub dtype: String,
    /// Scale and zero point of int8 I/O.
    pub quantization: Option<IoQuant>,
}

/// Scale and zero point.
#[derive(Clone, Debug, Serialize)]
pub struct IoQuant {
    /// Scale.
    pub scale: f32,
    /// Zero point.
    pub zero_point: i64,
}

impl IoLayout {
    fn of(i: &IoInfo) -> IoLayout {
        IoLayout {
            name: i.name.clone(),
            shape: i.shape.clone(),
            onnx_shape: i.ir_shape.clone(),
            perm_from_onnx: i.perm.clone(),
            dtype: i.ty.name(),
            quantization: i
                .quant
                .map(|(scale, zero_point)| IoQuant { scale, zero_point }),
        }
    }
}

/// Where the model's operators run.
#[derive(Clone, Debug, Serialize)]
#[serde(untagged)]
pub enum Placement {
    /// All on the CPU.
    Cpu {
        /// What runs there.
        cpu: &'static str,
    },
    /// Split between the Edge TPU and the CPU (operator counts).
    Split {
        /// Operators on the TPU.
        edgetpu: usize,
        /// Operators on the CPU.
        cpu: usize,
    },
}

/// The Edge TPU prediction in the report.
#[derive(Clone, Debug, Serialize)]
pub struct EdgetpuSummary {
    /// Operators on the TPU.
    pub tpu_operations: usize,
    /// Operators on the CPU.
    pub cpu_operations: usize,
    /// TPU subgraphs.
    pub subgraphs: usize,
    /// Parameter bytes of the mapped operators.
    pub parameter_bytes: u64,
    /// Of which cached on chip.
    pub on_chip_bytes: u64,
    /// Streamed on every inference.
    pub off_chip_bytes: u64,
    /// The cache assumed.
    pub cache_bytes: u64,
    /// Mapped operators whose mapping depends on undocumented sizes.
    pub uncertain_operations: Vec<usize>,
    /// The operators left on the CPU.
    pub cpu: Vec<CpuOp>,
    /// The command that makes the TPU model.
    pub compiler_command: &'static str,
    /// What the prediction is.
    pub note: &'static str,
}

/// An operator left on the CPU, and why.
#[derive(Clone, Debug, Serialize)]
pub struct CpuOp {
    /// Operator index.
    pub index: usize,
    /// Operator name.
    pub op: String,
    /// The compiler's status.
    pub status: String,
    /// The rule, in our words.
    pub rule: String,
}

impl EdgetpuSummary {
    fn of(r: &edgetpu::EdgeTpuReport) -> EdgetpuSummary {
        EdgetpuSummary {
            tpu_operations: r.tpu_ops,
            cpu_operations: r.cpu_ops,
            subgraphs: r.subgraphs,
            parameter_bytes: r.parameter_bytes,
            on_chip_bytes: r.on_chip_bytes,
            off_chip_bytes: r.off_chip_bytes,
            cache_bytes: r.cache_bytes,
            uncertain_operations: r.uncertain.clone(),
            cpu: r
                .ops
                .iter()
                .filter(|p| !p.tpu)
                .map(|p| CpuOp {
                    index: p.index,
                    op: p.op.clone(),
                    status: p.status.clone(),
                    rule: p.detail.clone(),
                })
                .collect(),
            compiler_command: "edgetpu_compiler -s -o . model.tflite",
            note: "predicted from the documented rules; the TPU model (model_edgetpu.tflite) comes only from Google's edgetpu_compiler",
        }
    }
}

/// The TFLite targets' part of the compile report.
#[derive(Clone, Debug, Serialize)]
pub struct TfliteReport {
    /// `float` or `int8` graph I/O.
    pub io: &'static str,
    /// The model file.
    pub artefact: FileSize,
    /// Graph inputs.
    pub inputs: Vec<IoLayout>,
    /// Graph outputs.
    pub outputs: Vec<IoLayout>,
    /// Operator counts.
    pub operators: BTreeMap<String, usize>,
    /// Parameter bytes per element type.
    pub parameter_bytes: BTreeMap<String, usize>,
    /// Where operators run.
    #[serde(rename = "where")]
    pub placement: Placement,
    /// The Edge TPU prediction (Edge TPU boards).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub edgetpu: Option<EdgetpuSummary>,
    /// The performance prediction (boards whose profile has `[target.perf]`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub performance: Option<Performance>,
}

/// `k v{unit}` entries, comma-separated.
fn key_values<V: std::fmt::Display>(m: &BTreeMap<String, V>, unit: &str) -> String {
    m.iter()
        .map(|(k, v)| format!("{k} {v}{unit}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// A shape as JSON prints it (`[1,3,300,300]`).
fn json_list(v: &[usize]) -> String {
    serde_json::to_string(v).unwrap_or_default()
}

impl TargetReport for TfliteReport {
    fn fields(&self) -> serde_json::Map<String, serde_json::Value> {
        fields_of(self)
    }

    fn model_bytes(&self) -> Option<u64> {
        Some(self.artefact.bytes as u64)
    }

    fn off_accelerator_ops(&self) -> Option<usize> {
        self.edgetpu.as_ref().map(|e| e.cpu_operations)
    }

    fn performance(&self) -> Option<&Performance> {
        self.performance.as_ref()
    }

    fn render(&self, c: &CommonReport) -> String {
        let mut s = format!(
            "board {} ({}), {} {}, I/O {}\n",
            c.board, c.target, c.model, c.precision, self.io
        );
        s += &format!(
            "model.tflite: {} bytes, {} operators\n",
            self.artefact.bytes,
            self.operators.values().sum::<usize>()
        );
        s += &format!("  {}\n", key_values(&self.operators, ""));
        s += &format!("parameters: {}\n", key_values(&self.parameter_bytes, " B"));
        for (label, list) in [("input", &self.inputs), ("output", &self.outputs)] {
            for i in list {
                s += &format!(
                    "{label} {}: {} {} (ONNX {}, perm {})\n",
                    i.name,
                    i.dtype,
                    json_list(&i.shape),
                    json_list(&i.onnx_shape),
                    json_list(&i.perm_from_onnx)
                );
            }
        }
        s += &c.render_accuracy();
        if let Some(e) = &self.edgetpu {
            s += &format!(
                "Edge TPU (predicted): {} operations on the TPU, {} on the CPU, {} subgraph(s); parameters {} on chip, {} streamed\n",
                e.tpu_operations,
                e.cpu_operations,
                e.subgraphs,
                edgetpu::size(e.on_chip_bytes),
                edgetpu::size(e.off_chip_bytes),
            );
            if e.cpu.len() > 12 {
                s += &format!(
                    "  first 12 of {} CPU operations (all in edgetpu.log):\n",
                    e.cpu.len()
                );
            }
            for op in e.cpu.iter().take(12) {
                s += &format!(
                    "  CPU: #{} {} — {}{}\n",
                    op.index,
                    op.op,
                    op.status,
                    if op.rule.is_empty() {
                        String::new()
                    } else {
                        format!(" ({})", op.rule)
                    }
                );
            }
            s += "  the TPU binary: run compile_edgetpu.sh (edgetpu_compiler -s -o . model.tflite)\n";
        }
        if let Some(p) = &self.performance {
            s += &p.render(5);
        }
        s
    }
}
