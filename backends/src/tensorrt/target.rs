//! The TensorRT target: Jetsons and desktop or data-centre GPUs. Its bundle is ONNX shaped
//! for TensorRT's parser, the calibration cache of the TensorRT that still reads one, and
//! the `trtexec` recipe of each TensorRT generation the board runs.

use super::{TensorrtOptions, TrtVersion, cache};
use crate::target::{
    Bundle, CommonReport, EmitInput, Numerics, Performance, Request, Target, TargetError,
    TargetReport, fields_of, requested_precision,
};
use crate::{Board, Precision, Profile};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use trellis_ir::{Graph, ValueId};
use trellis_passes::calibrate::Method;
use trellis_passes::quantize::Scheme;

/// The TensorRT target.
pub struct TensorrtTarget;

/// The TensorRT target.
pub static TENSORRT: TensorrtTarget = TensorrtTarget;

/// A TensorRT board's limits.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TensorrtProfile {
    /// The TensorRT versions the bundle is made for (the calibration cache is stamped with
    /// the one that still reads caches).
    #[serde(with = "versions")]
    pub versions: Vec<TrtVersion>,
    /// CUDA compute capability (`8.6`).
    pub compute_capability: String,
    /// Whether the GPU has int8 instructions.
    pub fast_int8: bool,
    /// GPU memory.
    pub memory_bytes: u64,
    /// The performance model's parameters (`[target.perf]`; without them a bundle has
    /// no performance prediction).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub perf: Option<super::perf::GpuPerf>,
}

/// TensorRT versions as the strings a profile writes, parsed once at load.
mod versions {
    use super::TrtVersion;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &[TrtVersion], s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(v.iter().map(|v| v.to_string()))
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<TrtVersion>, D::Error> {
        Vec::<String>::deserialize(d)?
            .iter()
            .map(|s| TrtVersion::parse(s).map_err(serde::de::Error::custom))
            .collect()
    }
}

fn profile(board: &Board) -> Option<&TensorrtProfile> {
    match &board.profile {
        Profile::Tensorrt(p) => Some(p),
        _ => None,
    }
}

impl Target for TensorrtTarget {
    fn name(&self) -> &'static str {
        "tensorrt"
    }

    fn supports(&self, p: Precision) -> bool {
        !matches!(p, Precision::Bits { .. })
    }

    fn precision_forms(&self) -> &'static str {
        "int8, fp16, fp32"
    }

    fn validate(&self, p: &Profile) -> Result<(), TargetError> {
        match p {
            Profile::Tensorrt(t) if t.versions.is_empty() => Err(TargetError::Request(
                "a TensorRT board names no TensorRT version".into(),
            )),
            Profile::Tensorrt(t) => t.perf.as_ref().map_or(Ok(()), |g| g.check()),
            _ => Ok(()),
        }
    }

    fn scheme(&self, _board: &Board, _precision: Precision) -> Scheme {
        Scheme::Tensorrt
    }

    fn default_method(&self, _board: &Board, _precision: Precision) -> Method {
        Scheme::Tensorrt.default_method()
    }

    fn numerics(&self, _board: &Board, precision: Precision) -> Numerics {
        match precision {
            Precision::Fp32 => Numerics::Fp32,
            Precision::Fp16 => Numerics::Fp16Storage,
            _ => Numerics::Quantized(Scheme::Tensorrt),
        }
    }

    fn check(&self, board: &Board, request: &Request) -> Result<Precision, TargetError> {
        let precision = requested_precision(board, request)?;
        if request.int8_io {
            return Err(TargetError::Request(
                "--io int8 is for TFLite boards; TensorRT engines take float32 inputs (int8 is inside, between the Q/DQ pairs)".into(),
            ));
        }
        if let Some(v) = &request.runtime_version {
            TrtVersion::parse(v)?;
        }
        request.refuse_dataflow(board)?;
        Ok(precision)
    }

    fn emit(&self, input: &EmitInput<'_>) -> Result<Bundle, TargetError> {
        let board = input.board;
        let p = profile(board).ok_or_else(|| {
            TargetError::Request(format!("board {} has no TensorRT profile", board.name))
        })?;
        let versions = match &input.request.runtime_version {
            Some(v) => vec![TrtVersion::parse(v)?],
            None => p.versions.clone(),
        };
        let int8 = input.precision == Precision::Int8;
        let cache_scales = match input.calibration {
            Some(cal) if int8 => {
                trellis_passes::quantize::tensorrt::cache_scales(input.graph, cal, input.quantize)?
            }
            _ => Vec::new(),
        };
        let opts = TensorrtOptions {
            precision: input.precision,
            versions: versions.clone(),
            cache_scales,
            producer_version: env!("CARGO_PKG_VERSION").into(),
            doc: format!(
                "Trellis {} tensorrt {}",
                env!("CARGO_PKG_VERSION"),
                input.precision
            ),
        };
        let (artefacts, e) = super::emit(input.graph, &opts)?;
        let mut warnings: Vec<String> = Vec::new();
        if int8 && !p.fast_int8 {
            warnings.push(format!(
                "{}'s GPU (compute capability {}) has no int8 instructions: TensorRT builds the int8 engine but runs its layers in float16/float32, so expect float16 speed; fp16 is this board's fast precision",
                board.name, p.compute_capability
            ));
        }
        if let Some(worst) = input.common.accuracy_estimate.worst_sqnr()
            && worst < 20.0
            && input.quantize.method == Method::Entropy
        {
            warnings.push(format!(
                "the entropy observer (TensorRT's calibrator, the default) leaves an output at {worst:.1} dB SQNR; on networks with saturating activations it clips too much: compare --method percentile, mse or minmax"
            ));
        }
        let g = input.graph;
        let outputs = onnx_io(g, g.outputs());
        let performance = match &p.perf {
            Some(gpu) => Some(super::perf::predict(
                g,
                input.precision,
                gpu,
                super::perf::fit_for(gpu),
            )?),
            None => None,
        };
        let report = TensorrtReport {
            performance,
            tensorrt: versions.iter().map(|v| v.to_string()).collect(),
            opset: e.opset,
            artefacts: artefacts
                .iter()
                .map(|a| (a.name.clone(), a.bytes.len()))
                .collect(),
            inputs: onnx_io(g, g.inputs()),
            outputs: outputs.clone(),
            build: Build {
                script: "build_engine.sh",
                modes: e.modes.clone(),
                default: input.precision.name(),
            },
            warnings: warnings.clone(),
            placement: Placement {
                gpu: "everything (TensorRT)",
            },
            qdq: int8.then_some(Qdq {
                activation_pairs: e.activation_pairs,
                quantized_weights: e.quantized_weights,
                placement: "Q/DQ on the inputs of Conv/ConvTranspose/Gemm/MatMul, on the skip branch of residual Adds, around Concat and average pools; the head's tail in float",
            }),
            calibration_cache: e.cache_version.filter(|_| int8).map(|v| CacheInfo {
                file: "calibration.cache",
                header: cache::header(v),
                tensorrt: v.to_string(),
                tensors: e.cache_tensors,
                note: "implicit quantisation: TensorRT chooses per layer where to use these scales, so the Q/DQ simulation predicts model_qdq.onnx exactly and this path only approximately",
            }),
        };
        Ok(Bundle {
            artefacts,
            report: Box::new(report),
            warnings,
            outputs: serde_json::to_value(&outputs).unwrap_or_default(),
            outputs_note: "outputs are in the ONNX layout the decoding describes",
            input_channels_last: false,
        })
    }
}

/// An ONNX graph input or output.
#[derive(Clone, Debug, Serialize)]
pub struct OnnxIo {
    /// Name.
    pub name: String,
    /// Shape.
    pub shape: Vec<usize>,
    /// ONNX element type name.
    pub dtype: String,
}

/// The layout of ONNX graph values.
fn onnx_io(g: &Graph, values: &[ValueId]) -> Vec<OnnxIo> {
    values
        .iter()
        .map(|&v| {
            let val = g.value(v);
            let dtype = trellis_onnx::export::onnx_dtype(val.ty.dtype)
                .map_or_else(|| val.ty.dtype.to_string(), trellis_onnx::dump::type_name);
            OnnxIo {
                name: val.name.clone(),
                shape: val.ty.shape.clone(),
                dtype,
            }
        })
        .collect()
}

/// The engine recipe.
#[derive(Clone, Debug, Serialize)]
pub struct Build {
    /// The script.
    pub script: &'static str,
    /// Its modes.
    pub modes: Vec<&'static str>,
    /// Its default mode.
    pub default: String,
}

/// Where the network runs.
#[derive(Clone, Debug, Serialize)]
pub struct Placement {
    /// All of it on the GPU.
    pub gpu: &'static str,
}

/// The explicit quantisation.
#[derive(Clone, Debug, Serialize)]
pub struct Qdq {
    /// Q/DQ pairs on activations.
    pub activation_pairs: usize,
    /// int8 weight tensors.
    pub quantized_weights: usize,
    /// Where the pairs are.
    pub placement: &'static str,
}

/// The implicit calibration cache.
#[derive(Clone, Debug, Serialize)]
pub struct CacheInfo {
    /// File name.
    pub file: &'static str,
    /// Its first line.
    pub header: String,
    /// The TensorRT version it is stamped with.
    pub tensorrt: String,
    /// Tensors in it.
    pub tensors: usize,
    /// What it is.
    pub note: &'static str,
}

/// The TensorRT target's part of the compile report.
#[derive(Clone, Debug, Serialize)]
pub struct TensorrtReport {
    /// TensorRT versions.
    pub tensorrt: Vec<String>,
    /// ONNX opset written.
    pub opset: i64,
    /// Artefact sizes.
    pub artefacts: BTreeMap<String, usize>,
    /// Graph inputs.
    pub inputs: Vec<OnnxIo>,
    /// Graph outputs.
    pub outputs: Vec<OnnxIo>,
    /// The engine recipe.
    pub build: Build,
    /// Warnings.
    pub warnings: Vec<String>,
    /// Where it runs.
    #[serde(rename = "where")]
    pub placement: Placement,
    /// The Q/DQ model (int8).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub qdq: Option<Qdq>,
    /// The calibration cache (int8, TensorRT ≤ 10).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub calibration_cache: Option<CacheInfo>,
    /// The performance prediction (boards whose profile has `[target.perf]`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub performance: Option<Performance>,
}

impl TargetReport for TensorrtReport {
    fn fields(&self) -> serde_json::Map<String, serde_json::Value> {
        fields_of(self)
    }

    fn model_bytes(&self) -> Option<u64> {
        let file = match self.build.default.as_str() {
            "int8" => "model_qdq.onnx",
            "fp16" => "model_fp16.onnx",
            _ => "model_fp32.onnx",
        };
        self.artefacts.get(file).map(|&b| b as u64)
    }

    fn off_accelerator_ops(&self) -> Option<usize> {
        Some(0)
    }

    fn performance(&self) -> Option<&Performance> {
        self.performance.as_ref()
    }

    fn render(&self, c: &CommonReport) -> String {
        let mut s = format!(
            "board {} (tensorrt {}), {} {}, ONNX opset {}\n",
            c.board,
            self.tensorrt.join(", "),
            c.model,
            c.precision,
            self.opset
        );
        let sizes: Vec<String> = self
            .artefacts
            .iter()
            .map(|(k, v)| format!("{k} {v} B"))
            .collect();
        s += &format!("  {}\n", sizes.join(", "));
        let list = |v: &[usize]| serde_json::to_string(v).unwrap_or_default();
        for (label, io) in [("input", &self.inputs), ("output", &self.outputs)] {
            for i in io {
                s += &format!("{label} {}: {} {}\n", i.name, i.dtype, list(&i.shape));
            }
        }
        if let Some(q) = &self.qdq {
            s += &format!(
                "Q/DQ: {} activation pairs, {} int8 weight tensors\n",
                q.activation_pairs, q.quantized_weights
            );
        }
        if let Some(cc) = &self.calibration_cache {
            s += &format!("calibration.cache: {}, {} tensors\n", cc.header, cc.tensors);
        }
        s += &c.render_accuracy();
        if let Some(p) = &self.performance {
            s += &p.render(5);
        }
        for w in &self.warnings {
            s += &format!("warning: {w}\n");
        }
        s += &format!(
            "on the board: ./build_engine.sh [{}] (default {})\n",
            self.build.modes.join("|"),
            self.build.default
        );
        s
    }
}
