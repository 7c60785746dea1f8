//! # trellis-frontend — ONNX import
//!
//! Reads an ONNX model (opsets 6–21 of the default domain; the models Trellis targets use
//! 9–21) into a verified [`trellis_ir::Graph`] with static shapes.
//!
//! * Protobuf types, tensor decoding and the exporter live in `trellis-onnx`, which this
//!   crate and the backends share.
//! * Dynamic dimensions are resolved from `--input-shape NAME=1x3x320x320`; a dynamic batch
//!   defaults to 1; any other unresolved dimension is an error naming the input and dim.
//! * Constant sub-graphs — the `Shape → Gather → Concat → Reshape` chains exporters write —
//!   are evaluated at import with the reference interpreter, so every IR attribute is
//!   static. Constant inputs that ONNX passes as tensors (Clip bounds, Reshape targets,
//!   Resize sizes, Slice bounds, Pad amounts) become typed attributes.
//! * External data is read only from regular files inside the model's own directory.

mod attrs;
mod ops;
pub mod qonnx;

use prost::Message;
use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use trellis_ir::budget::human_bytes;
use trellis_ir::{Graph, NameSet, Tensor, TensorType, ValueId, VerifyError};
use trellis_onnx::pb;
use trellis_onnx::tensor as proto;

pub use ops::{SUPPORTED_OPS, supported_ops};

/// Lowest and highest default-domain opset accepted.
pub const OPSET_RANGE: (i64, i64) = (6, 21);

/// Why a model could not be imported. Every variant names what is wrong.
#[derive(Debug, thiserror::Error)]
pub enum FrontendError {
    /// The file could not be read.
    #[error("cannot read {path}: {reason}")]
    Io {
        /// Path.
        path: String,
        /// OS error.
        reason: String,
    },
    /// The format itself: bytes that are not an ONNX protobuf, a model without a graph, a
    /// tensor or external data that cannot be decoded (`trellis-onnx`'s errors).
    #[error(transparent)]
    Onnx(#[from] trellis_onnx::OnnxError),
    /// The model needs more memory than the budget ([`trellis_ir::budget`]) allows.
    #[error("{what} {need}, more than the memory budget of {budget} (--max-memory)")]
    Memory {
        /// What needs it.
        what: String,
        /// The figure, in words.
        need: String,
        /// The budget, in words.
        budget: String,
    },
    /// The default-domain opset is outside the supported range.
    #[error("the model imports default-domain opset {0}; Trellis reads opsets {lo} to {hi}", lo = OPSET_RANGE.0, hi = OPSET_RANGE.1)]
    Opset(i64),
    /// An op Trellis does not implement.
    #[error(
        "node {node:?} uses op {op_type:?} (domain {domain:?}, opset {opset}), which Trellis does not support. {supported}"
    )]
    UnsupportedOp {
        /// Node name.
        node: String,
        /// ONNX op type.
        op_type: String,
        /// Domain ("" is the default domain).
        domain: String,
        /// Opset of that domain in the model.
        opset: i64,
        /// What Trellis supports instead: the ops of that domain, or the domains it reads.
        supported: String,
    },
    /// A supported op used in a form Trellis does not implement (3-D convolution, dynamic
    /// gather indices, …).
    #[error("node {node:?} ({op_type}): {feature} is not supported")]
    UnsupportedFeature {
        /// Node name.
        node: String,
        /// ONNX op type.
        op_type: String,
        /// The unsupported form.
        feature: String,
    },
    /// A node's attributes or inputs are not usable.
    #[error("node {node:?} ({op_type}): {reason}")]
    BadNode {
        /// Node name.
        node: String,
        /// ONNX op type.
        op_type: String,
        /// What is wrong.
        reason: String,
    },
    /// An input dimension is unknown and no `--input-shape` resolves it.
    #[error(
        "input {input:?} has an unresolved dimension {dim} ({name}); give its shape with --input-shape {input}=…"
    )]
    DynamicDim {
        /// Input name.
        input: String,
        /// Dimension index.
        dim: usize,
        /// The symbolic name, or "unknown".
        name: String,
    },
    /// A graph input's type is unusable, or an `--input-shape` override does not fit it.
    #[error("input {input:?}: {reason}")]
    InputShape {
        /// Input name.
        input: String,
        /// What is wrong.
        reason: String,
    },
    /// A value is used but never produced.
    #[error("node {node:?} reads {value:?}, which no node, input or initialiser produces")]
    MissingValue {
        /// Node name.
        node: String,
        /// Value name.
        value: String,
    },
    /// The imported graph failed verification (an importer bug or an inconsistent model).
    #[error(transparent)]
    Verify(#[from] VerifyError),
}

/// Options of an import.
#[derive(Clone, Debug, Default)]
pub struct ImportOptions {
    /// Static shapes for graph inputs, by name; they override the model's shapes.
    pub input_shapes: BTreeMap<String, Vec<usize>>,
    /// Shapes used only to fill dimensions the model leaves dynamic (e.g. from the `.npy`
    /// files given to `trellis run`); dims the model fixes keep the model's value.
    pub shape_hints: BTreeMap<String, Vec<usize>>,
}

/// Reads and imports an ONNX file. External data is looked up next to it.
pub fn load_file(path: &Path, opts: &ImportOptions) -> Result<Graph, FrontendError> {
    OnnxModel::open(path)?.import(opts)
}

/// A decoded ONNX file, before import: enough to ask for its inputs and metadata.
pub struct OnnxModel {
    proto: pb::ModelProto,
    base: Option<PathBuf>,
}

/// What a file that is certainly not an ONNX protobuf is, by its first bytes: the files
/// users hand a model argument by mistake (an image, a bundle's TFLite model, an array, an
/// archive, a text file); asked only of bytes that do not decode as a protobuf.
fn sniff(bytes: &[u8]) -> Option<&'static str> {
    let starts = |magic: &[u8]| bytes.starts_with(magic);
    if starts(&[0xFF, 0xD8, 0xFF]) {
        Some("a JPEG image")
    } else if starts(b"\x89PNG\r\n\x1a\n") {
        Some("a PNG image")
    } else if bytes.get(4..8) == Some(b"TFL3") {
        Some("a TFLite model (`trellis inspect` reads it)")
    } else if starts(b"\x93NUMPY") {
        Some("a NumPy .npy array")
    } else if starts(b"PK\x03\x04") {
        Some("a zip archive")
    } else if starts(&[0x1F, 0x8B]) {
        Some("a gzip archive")
    } else if starts(b"{") || starts(b"[") || starts(b"<") || starts(b"#") {
        Some("a text file (JSON, XML or a script)")
    } else {
        None
    }
}

impl OnnxModel {
    /// Reads and decodes a file; external data will be looked up in its directory.
    pub fn open(path: &Path) -> Result<OnnxModel, FrontendError> {
        if let (Some(budget), Ok(meta)) = (trellis_ir::budget::memory_budget(), path.metadata()) {
            // the file's bytes and their decoded copy are held together while decoding
            let need = meta.len().saturating_mul(2);
            if need > budget {
                return Err(FrontendError::Memory {
                    what: format!("decoding {} needs about", path.display()),
                    need: human_bytes(need),
                    budget: human_bytes(budget),
                });
            }
        }
        let bytes = std::fs::read(path).map_err(|e| FrontendError::Io {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        let base = path.parent().map(|p| {
            if p.as_os_str().is_empty() {
                PathBuf::from(".")
            } else {
                p.to_path_buf()
            }
        });
        let proto = pb::ModelProto::decode(bytes.as_slice()).map_err(|e| {
            trellis_onnx::OnnxError::Decode(match sniff(&bytes) {
                Some(kind) => format!("this is {kind}, not an ONNX model"),
                None => e.to_string(),
            })
        })?;
        Ok(OnnxModel { proto, base })
    }

    /// Names of the graph inputs that are not initialisers, in order.
    pub fn input_names(&self) -> Vec<String> {
        let Some(g) = &self.proto.graph else {
            return vec![];
        };
        let inits: HashSet<&str> = g.initializer.iter().map(|t| t.name.as_str()).collect();
        g.input
            .iter()
            .filter(|i| !inits.contains(i.name.as_str()))
            .map(|i| i.name.clone())
            .collect()
    }

    /// The default-domain opset.
    pub fn opset(&self) -> i64 {
        default_opset(&self.proto)
    }

    /// `producer_name producer_version`.
    pub fn producer(&self) -> String {
        format!(
            "{} {}",
            self.proto.producer_name, self.proto.producer_version
        )
        .trim()
        .to_string()
    }

    /// Imports the model.
    pub fn import(&self, opts: &ImportOptions) -> Result<Graph, FrontendError> {
        import_model(&self.proto, self.base.as_deref(), opts)
    }
}

/// Imports ONNX bytes; `base_dir` is where external data may live (none if `None`).
pub fn load_bytes(
    bytes: &[u8],
    base_dir: Option<&Path>,
    opts: &ImportOptions,
) -> Result<Graph, FrontendError> {
    let model = pb::ModelProto::decode(bytes)
        .map_err(|e| trellis_onnx::OnnxError::Decode(e.to_string()))?;
    import_model(&model, base_dir, opts)
}

/// Bytes an initialiser will occupy once decoded, from its declared dims and type alone
/// (before any of its data is read).
fn declared_bytes(t: &pb::TensorProto) -> u64 {
    let width = trellis_onnx::tensor::dtype_of(t.data_type).map_or(4, |d| d.storage_bytes() as u64);
    t.dims
        .iter()
        .map(|&d| d.max(0) as u64)
        .fold(width, u64::saturating_mul)
}

/// The default-domain opset a model imports.
pub fn default_opset(model: &pb::ModelProto) -> i64 {
    model
        .opset_import
        .iter()
        .find(|o| o.domain.is_empty() || o.domain == "ai.onnx")
        .map_or(1, |o| o.version)
}

/// Imports a decoded model.
pub fn import_model(
    model: &pb::ModelProto,
    base_dir: Option<&Path>,
    opts: &ImportOptions,
) -> Result<Graph, FrontendError> {
    let graph = model
        .graph
        .as_ref()
        .ok_or(trellis_onnx::OnnxError::NoGraph)?;
    let opset = default_opset(model);
    if !(OPSET_RANGE.0..=OPSET_RANGE.1).contains(&opset) {
        return Err(FrontendError::Opset(opset));
    }
    let name = if graph.name.is_empty() {
        "model".to_string()
    } else {
        graph.name.clone()
    };
    let mut imp = Importer {
        g: Graph::new(name),
        vals: HashMap::new(),
        materialised: HashMap::new(),
        node_names: NameSet::new("."),
        opset,
        opsets: model
            .opset_import
            .iter()
            .map(|o| (o.domain.clone(), o.version))
            .collect(),
    };
    imp.g.opset = opset;
    if let Some(budget) = trellis_ir::budget::memory_budget() {
        let need = graph
            .initializer
            .iter()
            .map(declared_bytes)
            .fold(0u64, u64::saturating_add);
        if need > budget {
            return Err(FrontendError::Memory {
                what: match graph.initializer.len() {
                    1 => "its initialiser declares".to_string(),
                    n => format!("its {n} initialisers declare"),
                },
                need: human_bytes(need),
                budget: human_bytes(budget),
            });
        }
    }
    for t in &graph.initializer {
        let tensor = proto::tensor_from_proto(t, base_dir)?;
        imp.vals
            .insert(t.name.clone(), Val::Const(Arc::new(tensor)));
    }
    for known in opts.input_shapes.keys() {
        let exists = graph
            .input
            .iter()
            .any(|i| &i.name == known && !imp.vals.contains_key(&i.name));
        if !exists {
            let names: Vec<&str> = graph
                .input
                .iter()
                .filter(|i| !imp.vals.contains_key(&i.name))
                .map(|i| i.name.as_str())
                .collect();
            return Err(FrontendError::InputShape {
                input: known.clone(),
                reason: format!(
                    "--input-shape names an input the model does not have (inputs: {})",
                    names.join(", ")
                ),
            });
        }
    }
    for vi in &graph.input {
        if imp.vals.contains_key(&vi.name) {
            continue; // IR < 4 lists initialisers among inputs.
        }
        let ty = input_type(vi, opts)?;
        let v = imp.g.add_input(vi.name.clone(), ty);
        imp.vals.insert(vi.name.clone(), Val::Dyn(v));
    }
    for (k, node) in graph.node.iter().enumerate() {
        imp.import_node(k, node)?;
    }
    for o in &graph.output {
        let val = imp
            .vals
            .get(&o.name)
            .cloned()
            .ok_or_else(|| FrontendError::MissingValue {
                node: "graph output".into(),
                value: o.name.clone(),
            })?;
        let v = imp.materialise(&o.name, &val);
        imp.g.add_output(v);
    }
    annotate(&mut imp, graph)?;
    imp.g.remove_dead_nodes();
    trellis_ir::verify(&imp.g)?;
    Ok(imp.g)
}

/// FINN-ONNX's data-type annotations on the values they name: an integer type with scale 1
/// (the value holds integers of that type in a float container). Names of values the
/// import folded away are ignored.
fn annotate(imp: &mut Importer, graph: &pb::GraphProto) -> Result<(), FrontendError> {
    let found = qonnx::annotations(graph).map_err(|reason| FrontendError::BadNode {
        node: "quantization_annotation".into(),
        op_type: "annotation".into(),
        reason,
    })?;
    for (name, dtype) in found {
        let v = match imp.vals.get(&name) {
            Some(Val::Dyn(v)) => *v,
            Some(Val::Const(_)) => match imp.materialised.get(&name) {
                Some(&v) => v,
                None => continue,
            },
            None => continue,
        };
        imp.g.value_mut(v).quant = Some(trellis_ir::Quant {
            dtype,
            params: trellis_ir::QuantParams::PerTensor {
                scale: 1.0,
                zero_point: 0,
            },
        });
    }
    Ok(())
}

fn input_type(vi: &pb::ValueInfoProto, opts: &ImportOptions) -> Result<TensorType, FrontendError> {
    use pb::tensor_shape_proto::dimension::Value as D;
    let bad = |reason: String| FrontendError::InputShape {
        input: vi.name.clone(),
        reason,
    };
    let Some(pb::type_proto::Value::TensorType(tt)) =
        vi.r#type.as_ref().and_then(|t| t.value.as_ref())
    else {
        return Err(bad("the input is not a tensor".into()));
    };
    let dtype = proto::dtype_of(tt.elem_type).ok_or_else(|| {
        bad(format!(
            "element type {} is not supported",
            proto::dtype_name(tt.elem_type)
        ))
    })?;
    if let Some(shape) = opts.input_shapes.get(&vi.name) {
        if let Some(s) = &tt.shape
            && s.dim.len() != shape.len()
        {
            return Err(bad(format!(
                "the model gives rank {} but --input-shape {shape:?} has rank {}",
                s.dim.len(),
                shape.len()
            )));
        }
        if let Some(s) = &tt.shape {
            for (i, (d, &want)) in s.dim.iter().zip(shape).enumerate() {
                if let Some(D::DimValue(v)) = d.value
                    && v > 0
                    && v as usize != want
                {
                    return Err(bad(format!(
                        "dimension {i} is fixed at {v} in the model, not {want} as --input-shape says"
                    )));
                }
            }
        }
        return checked(TensorType::new(dtype, shape.clone()), &vi.name);
    }
    let Some(s) = &tt.shape else {
        return Err(FrontendError::DynamicDim {
            input: vi.name.clone(),
            dim: 0,
            name: "the whole shape is unknown".into(),
        });
    };
    let mut shape = Vec::with_capacity(s.dim.len());
    let hint = opts
        .shape_hints
        .get(&vi.name)
        .filter(|h| h.len() == s.dim.len());
    for (i, d) in s.dim.iter().enumerate() {
        match &d.value {
            Some(D::DimValue(v)) if *v > 0 => shape.push(*v as usize),
            _ if let Some(h) = hint => shape.push(h[i]),
            other => {
                if i == 0 && s.dim.len() > 1 {
                    shape.push(1); // a dynamic batch defaults to 1
                } else {
                    let name = match other {
                        Some(D::DimParam(p)) if !p.is_empty() => p.clone(),
                        _ => "unknown".into(),
                    };
                    return Err(FrontendError::DynamicDim {
                        input: vi.name.clone(),
                        dim: i,
                        name,
                    });
                }
            }
        }
    }
    checked(TensorType::new(dtype, shape), &vi.name)
}

fn checked(t: TensorType, input: &str) -> Result<TensorType, FrontendError> {
    let n = t.shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
    if n.is_none_or(|n| n > trellis_ir::graph::MAX_ELEMENTS) {
        return Err(FrontendError::InputShape {
            input: input.to_string(),
            reason: format!("shape {:?} is absurdly large", t.shape),
        });
    }
    Ok(t)
}

/// An ONNX value during import: known data, or a value of the graph.
#[derive(Clone, Debug)]
pub(crate) enum Val {
    Const(Arc<Tensor>),
    Dyn(ValueId),
}

pub(crate) struct Importer {
    pub(crate) g: Graph,
    vals: HashMap<String, Val>,
    materialised: HashMap<String, ValueId>,
    node_names: NameSet,
    pub(crate) opset: i64,
    opsets: BTreeMap<String, i64>,
}

impl Importer {
    /// The graph value for `val`, adding a constant under `name` the first time.
    pub(crate) fn materialise(&mut self, name: &str, val: &Val) -> ValueId {
        match val {
            Val::Dyn(v) => *v,
            Val::Const(t) => {
                if let Some(&v) = self.materialised.get(name) {
                    return v;
                }
                let n = self.g.fresh_name(name);
                let v = self.g.add_const(n, (**t).clone());
                self.materialised.insert(name.to_string(), v);
                v
            }
        }
    }

    pub(crate) fn ty(&self, val: &Val) -> TensorType {
        match val {
            Val::Dyn(v) => self.g.value(*v).ty.clone(),
            Val::Const(t) => t.ty(),
        }
    }

    fn import_node(&mut self, index: usize, node: &pb::NodeProto) -> Result<(), FrontendError> {
        let base = if node.name.is_empty() {
            format!("{}_{index}", node.op_type)
        } else {
            node.name.clone()
        };
        let name = self.node_names.claim(&base);
        let default_domain = node.domain.is_empty() || node.domain == "ai.onnx";
        let domain_opset = self.opsets.get(&node.domain).copied().unwrap_or(0);
        let custom = qonnx::is_qonnx_domain(&node.domain);
        let supported = || {
            if custom {
                format!(
                    "Supported ops of that domain: {}",
                    qonnx::SUPPORTED.join(", ")
                )
            } else if default_domain {
                format!(
                    "Supported ops of the default domain: {}",
                    supported_ops().join(", ")
                )
            } else {
                format!(
                    "Trellis reads the default domain and the QONNX/FINN domains ({})",
                    qonnx::DOMAINS.join(", ")
                )
            }
        };
        if !default_domain && !custom {
            return Err(FrontendError::UnsupportedOp {
                node: name,
                op_type: node.op_type.clone(),
                domain: node.domain.clone(),
                opset: domain_opset,
                supported: supported(),
            });
        }
        let mut inputs = Vec::with_capacity(node.input.len());
        for i in &node.input {
            if i.is_empty() {
                inputs.push(None);
                continue;
            }
            let v = self
                .vals
                .get(i)
                .cloned()
                .ok_or_else(|| FrontendError::MissingValue {
                    node: name.clone(),
                    value: i.clone(),
                })?;
            inputs.push(Some((i.clone(), v)));
        }
        let mut cx = ops::NodeCx {
            imp: self,
            node,
            name: name.clone(),
            inputs,
        };
        let translated = if custom {
            qonnx::translate(&mut cx, domain_opset)
        } else {
            ops::translate(&mut cx)
        };
        let outs = translated.map_err(|e| match e {
            ops::OpError::Unsupported => FrontendError::UnsupportedOp {
                node: name.clone(),
                op_type: node.op_type.clone(),
                domain: node.domain.clone(),
                opset: if custom { domain_opset } else { self.opset },
                supported: supported(),
            },
            ops::OpError::Feature(feature) => FrontendError::UnsupportedFeature {
                node: name.clone(),
                op_type: node.op_type.clone(),
                feature,
            },
            ops::OpError::Bad(reason) => FrontendError::BadNode {
                node: name.clone(),
                op_type: node.op_type.clone(),
                reason,
            },
            ops::OpError::Frontend(f) => f,
        })?;
        for (k, o) in node.output.iter().enumerate() {
            if o.is_empty() {
                continue;
            }
            match outs.get(k) {
                Some(v) => {
                    self.vals.insert(o.clone(), v.clone());
                }
                None => {
                    // Optional outputs Trellis does not compute (Dropout mask, MaxPool
                    // indices, BatchNorm training statistics) must stay unused.
                    self.vals.remove(o);
                }
            }
        }
        Ok(())
    }
}
