//! # TensorRT backend
//!
//! The backend shape: [`TensorrtOptions`], writers (the ONNX exporter of
//! `trellis-onnx`, [`cache::write`], [`recipe::script`]), an error enum
//! ([`TensorrtError`]), [`emit`] returning named artefacts, and [`dump`] for the canonical
//! text of each.
//!
//! TensorRT consumes ONNX, so the artefacts are ONNX files shaped for its parser, and the
//! engine itself is built on the board (a plan file is specific to one GPU and one
//! TensorRT version):
//!
//! | artefact | precision | consumed by |
//! |---|---|---|
//! | `model_fp32.onnx` | always | every TensorRT; with `calibration.cache` the implicit int8 path of TensorRT ≤ 10 |
//! | `model_fp16.onnx` | fp16 | TensorRT 10 `--stronglyTyped`, TensorRT 11 (float16 inside, float32 I/O) |
//! | `model_qdq.onnx` (+ `.txt` dump) | int8 | explicit quantisation: TensorRT 8 `--int8`, 10 `--stronglyTyped`, 11 |
//! | `calibration.cache` | int8, TensorRT ≤ 10 | `trtexec --int8 --calib=` (implicit quantisation) |
//! | `build_engine.sh` | always | the board: the `trtexec` lines for its TensorRT version |
//!
//! The Q/DQ model is the annotated graph of `quantize-tensorrt` written in ONNX's
//! explicit form, so TensorRT quantises exactly where the interpreter's Q/DQ simulation
//! does. The opset is 13 when a TensorRT 8 is among the versions (its parser reads no
//! later opset), else 17.

pub mod cache;
pub mod perf;
pub mod recipe;
mod target;

pub use target::{
    Build, CacheInfo, OnnxIo, Placement, Qdq, TENSORRT, TensorrtProfile, TensorrtReport,
    TensorrtTarget,
};

use crate::{Artefact, Precision};
use std::collections::BTreeSet;
use trellis_ir::{DType, Graph, QuantParams};
use trellis_onnx::export::{self, ExportOptions, FloatType};

/// A TensorRT release, `major.minor.patch`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub struct TrtVersion {
    /// Major version (8, 10 or 11).
    pub major: u32,
    /// Minor version.
    pub minor: u32,
    /// Patch version.
    pub patch: u32,
}

impl TrtVersion {
    /// Parses `8.2.1` (or `8.2`, patch 0). Trellis writes for TensorRT 8, 10 and 11.
    pub fn parse(s: &str) -> Result<TrtVersion, TensorrtError> {
        let bad = |why: &str| TensorrtError::Version(s.to_string(), why.to_string());
        let parts: Vec<&str> = s.trim().split('.').collect();
        if !(2..=3).contains(&parts.len()) {
            return Err(bad("write it as MAJOR.MINOR.PATCH, e.g. 8.2.1 or 10.16.1"));
        }
        let num = |p: &str| p.parse::<u32>().map_err(|_| bad("each part is a number"));
        let v = TrtVersion {
            major: num(parts[0])?,
            minor: num(parts[1])?,
            patch: parts.get(2).map_or(Ok(0), |p| num(p))?,
        };
        if ![8, 10, 11].contains(&v.major) {
            return Err(bad("Trellis writes for TensorRT 8, 10 and 11"));
        }
        if v.minor > 99 || v.patch > 99 {
            return Err(bad("minor and patch run from 0 to 99"));
        }
        Ok(v)
    }

    /// The number TensorRT stamps into calibration caches and prints as `[TensorRT vN]`:
    /// `major·1000 + minor·100 + patch` for TensorRT 8 (8.2.1 → 8201),
    /// `major·10000 + minor·100 + patch` from TensorRT 10 (10.16.1 → 101601).
    pub fn number(self) -> u32 {
        if self.major < 10 {
            self.major * 1000 + self.minor * 100 + self.patch
        } else {
            self.major * 10000 + self.minor * 100 + self.patch
        }
    }

    /// Whether this TensorRT still reads calibration caches (implicit quantisation was
    /// deprecated in 10.1 and removed in 11.0).
    pub fn implicit_calibration(self) -> bool {
        self.major <= 10
    }

    /// The highest ONNX opset its parser reads, of those Trellis writes.
    pub fn opset(self) -> i64 {
        if self.major < 10 { 13 } else { 17 }
    }
}

impl std::fmt::Display for TrtVersion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}.{}.{}", self.major, self.minor, self.patch)
    }
}

/// Options of the TensorRT backend.
#[derive(Clone, Debug)]
pub struct TensorrtOptions {
    /// Numeric form.
    pub precision: Precision,
    /// The TensorRT versions the bundle is for (the board's).
    pub versions: Vec<TrtVersion>,
    /// Per-tensor scales for the implicit calibration cache, in the order to write them
    /// (int8 only; see `trellis_passes::quantize::tensorrt::cache_scales`).
    pub cache_scales: Vec<(String, f32)>,
    /// `producer_version` written into the ONNX files.
    pub producer_version: String,
    /// Model documentation string of the ONNX files.
    pub doc: String,
}

/// Why the backend cannot write a bundle, or a cache does not parse.
#[derive(Debug, thiserror::Error)]
pub enum TensorrtError {
    /// A version string is not one Trellis writes for.
    #[error("TensorRT version {0:?}: {1}")]
    Version(String, String),
    /// The graph cannot be written as ONNX.
    #[error(transparent)]
    Export(#[from] export::ExportError),
    /// A quantisation annotation is outside what TensorRT accepts.
    #[error("value {value:?}: {message}")]
    Quantisation {
        /// Value name.
        value: String,
        /// What TensorRT would refuse.
        message: String,
    },
    /// The options contradict each other or the graph.
    #[error("{0}")]
    Options(String),
    /// A bundle file cannot be read back (for its dump).
    #[error("{0}")]
    Malformed(String),
    /// A calibration cache is malformed.
    #[error("calibration cache line {line}: {message}")]
    Cache {
        /// One-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },
}

/// What [`emit`] wrote, for the report.
#[derive(Clone, Debug, Default)]
pub struct Emitted {
    /// ONNX opset of the models.
    pub opset: i64,
    /// Q/DQ pairs on activations.
    pub activation_pairs: usize,
    /// Weights written as int8 behind a DequantizeLinear.
    pub quantized_weights: usize,
    /// The TensorRT version stamped into `calibration.cache`, when written.
    pub cache_version: Option<TrtVersion>,
    /// Tensors in `calibration.cache`.
    pub cache_tensors: usize,
    /// The modes `build_engine.sh` offers.
    pub modes: Vec<&'static str>,
}

/// Checks that every annotation is one TensorRT's ONNX parser accepts: int8, zero points
/// 0, positive finite scales, activations per tensor, weights per tensor or per output
/// channel. Returns the number of annotated activations and weights.
pub fn check_annotations(g: &Graph) -> Result<(usize, usize), TensorrtError> {
    let live = g.live_values();
    let (mut acts, mut weights) = (0, 0);
    for (id, v) in g.values() {
        let Some(q) = &v.quant else { continue };
        if !live.contains(&id) {
            continue;
        }
        let bad = |message: String| TensorrtError::Quantisation {
            value: v.name.clone(),
            message,
        };
        if q.dtype != DType::I8 {
            return Err(bad(format!(
                "stored as {}; TensorRT quantises to int8 only",
                q.dtype
            )));
        }
        let (scales, zps): (Vec<f32>, Vec<i32>) = match &q.params {
            QuantParams::PerTensor { scale, zero_point } => (vec![*scale], vec![*zero_point]),
            QuantParams::PerAxis {
                scales,
                zero_points,
                ..
            } => {
                if v.constant().is_none() {
                    return Err(bad(
                        "an activation quantised per channel; TensorRT quantises activations per tensor".into(),
                    ));
                }
                (scales.clone(), zero_points.clone())
            }
            other => return Err(bad(format!("{other:?} is not a scale and zero point"))),
        };
        if zps.iter().any(|&z| z != 0) {
            return Err(bad(
                "a non-zero zero point; TensorRT quantises symmetrically".into(),
            ));
        }
        if let Some(s) = scales.iter().find(|s| !(s.is_finite() && **s > 0.0)) {
            return Err(bad(format!("scale {s} is not positive")));
        }
        if v.constant().is_some() {
            weights += 1;
        } else {
            acts += 1;
        }
    }
    Ok((acts, weights))
}

/// Writes the bundle's model files, cache and build recipe.
pub fn emit(g: &Graph, o: &TensorrtOptions) -> Result<(Vec<Artefact>, Emitted), TensorrtError> {
    if o.versions.is_empty() {
        return Err(TensorrtError::Options("no TensorRT version given".into()));
    }
    let opset = o.versions.iter().map(|v| v.opset()).min().unwrap_or(13);
    let eo = |float: FloatType, qdq: bool| ExportOptions {
        opset,
        float,
        qdq,
        producer_version: o.producer_version.clone(),
        doc: o.doc.clone(),
        finn_datatypes: false,
    };
    let mut out = vec![Artefact {
        name: "model_fp32.onnx".into(),
        bytes: export::export(g, &eo(FloatType::F32, false))?,
    }];
    let mut e = Emitted {
        opset,
        ..Default::default()
    };
    match o.precision {
        Precision::Bits { .. } => {
            return Err(TensorrtError::Options(format!(
                "TensorRT has no {} form; it runs int8, fp16 and fp32",
                o.precision
            )));
        }
        Precision::Fp32 => {}
        Precision::Fp16 => out.push(Artefact {
            name: "model_fp16.onnx".into(),
            bytes: export::export(g, &eo(FloatType::F16, false))?,
        }),
        Precision::Int8 => {
            let (acts, weights) = check_annotations(g)?;
            if acts == 0 || weights == 0 {
                return Err(TensorrtError::Options(
                    "int8 needs a graph quantised by quantize-tensorrt (it carries no Q/DQ annotations)"
                        .into(),
                ));
            }
            e.activation_pairs = acts;
            e.quantized_weights = weights;
            let bytes = export::export(g, &eo(FloatType::F32, true))?;
            let text = trellis_onnx::dump(&bytes)
                .map_err(|err| TensorrtError::Malformed(err.to_string()))?;
            out.push(Artefact {
                name: "model_qdq.onnx".into(),
                bytes,
            });
            out.push(Artefact {
                name: "model_qdq.onnx.txt".into(),
                bytes: text.into_bytes(),
            });
            let implicit: BTreeSet<TrtVersion> = o
                .versions
                .iter()
                .copied()
                .filter(|v| v.implicit_calibration())
                .collect();
            if implicit.len() > 1 {
                return Err(TensorrtError::Options(format!(
                    "a calibration cache is stamped with one TensorRT version; got {}",
                    implicit
                        .iter()
                        .map(|v| v.to_string())
                        .collect::<Vec<_>>()
                        .join(", ")
                )));
            }
            if let Some(&v) = implicit.first() {
                if o.cache_scales.is_empty() {
                    return Err(TensorrtError::Options(
                        "int8 for TensorRT ≤ 10 needs the calibrated scales of the implicit cache"
                            .into(),
                    ));
                }
                out.push(Artefact {
                    name: "calibration.cache".into(),
                    bytes: cache::write(v, &o.cache_scales)?.into_bytes(),
                });
                e.cache_version = Some(v);
                e.cache_tensors = o.cache_scales.len();
            }
        }
    }
    let files: Vec<&str> = out.iter().map(|a| a.name.as_str()).collect();
    let (script, modes) = recipe::script(&o.versions, o.precision, &files);
    e.modes = modes;
    out.push(Artefact {
        name: "build_engine.sh".into(),
        bytes: script.into_bytes(),
    });
    Ok((out, e))
}

/// The canonical text of a bundle file: ONNX models as their dump, the calibration cache
/// decoded (every scale with its amax), text files as they are.
pub fn dump(name: &str, bytes: &[u8]) -> Result<String, TensorrtError> {
    if name.ends_with(".onnx") {
        return trellis_onnx::dump(bytes).map_err(|e| TensorrtError::Malformed(e.to_string()));
    }
    let text = std::str::from_utf8(bytes)
        .map_err(|_| TensorrtError::Malformed(format!("{name} is not UTF-8 text")))?;
    if name.ends_with(".cache") {
        return Ok(cache::parse(text)?.describe());
    }
    Ok(text.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn versions_parse_and_stamp_like_tensorrt() {
        let v = |s: &str| TrtVersion::parse(s).unwrap();
        assert_eq!(v("8.2.1").number(), 8201);
        assert_eq!(v("8.6").number(), 8600);
        assert_eq!(v("10.3.0").number(), 100300);
        assert_eq!(v("10.16.1").number(), 101601);
        assert_eq!(v("11.4.0").number(), 110400);
        assert!(v("10.16.1").implicit_calibration());
        assert!(!v("11.4.0").implicit_calibration());
        assert_eq!(v("8.2.1").opset(), 13);
        assert_eq!(v("10.16.1").opset(), 17);
        for bad in ["9.0.0", "10", "ten.1", "10.1.2.3", "10.100.0", ""] {
            assert!(TrtVersion::parse(bad).is_err(), "{bad}");
        }
    }
}
