//! `trellis run`: a model, or a quantised folder in its scheme's arithmetic, on `.npy`
//! inputs.

use crate::model::{self, Loaded};
use crate::{Result, bad, npy};
use std::collections::BTreeMap;
use std::path::PathBuf;
use trellis_frontend::ImportOptions;
use trellis_interp::NodeTime;
use trellis_ir::Tensor;

/// How the interpreter computes a float model.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FloatForm {
    /// FP32.
    Fp32,
    /// Convolution and matrix weights rounded to float16, FP32 arithmetic.
    Fp16Weights,
    /// float16 storage of every tensor.
    Fp16Storage,
}

/// What `trellis run` is asked.
pub struct RunJob {
    /// An ONNX file or a quantised folder.
    pub model: PathBuf,
    /// `NAME=FILE.npy` or `FILE.npy` (the first input).
    pub inputs: Vec<String>,
    /// `--input-shape` specifications.
    pub input_shapes: Vec<String>,
    /// The float form (a float model only).
    pub float: FloatForm,
    /// Time every node (FP32 only).
    pub profile: bool,
    /// Run a quantised folder as its Q/DQ form computes.
    pub qdq: bool,
}

/// What a run computed.
pub struct RunOutcome {
    /// The model as run.
    pub loaded: Loaded,
    /// The graph outputs, in order.
    pub outputs: Vec<Tensor>,
    /// Per-node times, when profiled.
    pub times: Option<Vec<NodeTime>>,
    /// Milliseconds the execution took (loading, import and a scheme's preparation of its
    /// weights not counted).
    pub run_ms: f64,
}

/// Reads the `--input` bindings: `NAME=FILE.npy`, or `FILE.npy` for the first input.
fn bind(specs: &[String], names: &[String]) -> Result<BTreeMap<String, Tensor>> {
    let mut bound: BTreeMap<String, Tensor> = BTreeMap::new();
    for spec in specs {
        let (name, file) = match spec.split_once('=') {
            Some((n, f)) => (n.to_string(), f.to_string()),
            None => {
                let first = names
                    .first()
                    .ok_or_else(|| bad(format!("the model has no inputs to bind {spec:?} to")))?;
                (first.clone(), spec.clone())
            }
        };
        if !names.contains(&name) {
            return Err(bad(format!(
                "--input {spec}: the model has no input {name:?} (inputs: {})",
                names.join(", ")
            )));
        }
        let bytes = std::fs::read(&file)
            .map_err(|e| bad(format!("--input {spec}: cannot read {file}: {e}")))?;
        let t = npy::read(&bytes).map_err(|e| bad(format!("--input {spec}: {file}: {e}")))?;
        if bound.insert(name.clone(), t).is_some() {
            return Err(bad(format!("input {name:?} is given twice")));
        }
    }
    Ok(bound)
}

/// Whether a path is an xmodel (by extension).
pub fn is_xmodel(p: &std::path::Path) -> bool {
    p.extension().is_some_and(|e| e == "xmodel")
}

/// Largest xmodel read (a quantised xmodel is its weights in float32 plus a little).
const MAX_XMODEL_BYTES: u64 = 1 << 31;

/// Reads a quantised xmodel into the IR (its inputs and outputs in the xmodel's layout).
pub fn load_xmodel(path: &std::path::Path) -> Result<trellis_ir::Graph> {
    let len = std::fs::metadata(path)
        .map_err(|e| bad(format!("cannot read {}: {e}", path.display())))?
        .len();
    if len > MAX_XMODEL_BYTES {
        return Err(bad(format!(
            "{} is {len} bytes, more than the {MAX_XMODEL_BYTES} an xmodel Trellis reads may have",
            path.display()
        )));
    }
    let bytes =
        std::fs::read(path).map_err(|e| bad(format!("cannot read {}: {e}", path.display())))?;
    let x = trellis_backends::dpu::xmodel::decode(&bytes)
        .map_err(|e| bad(format!("{}: {e}", path.display())))?;
    trellis_backends::dpu::read::read(&x).map_err(|e| bad(format!("{}: {e}", path.display())))
}

/// Runs a quantised xmodel in the DPU's fixed point, as VART would on the board: inputs
/// and outputs in the xmodel's own layout (NHWC feature maps). Returns the graph, its
/// outputs and the milliseconds the execution took.
pub fn run_xmodel(job: &RunJob) -> Result<(trellis_ir::Graph, Vec<Tensor>, f64)> {
    if job.profile || job.qdq || job.float != FloatForm::Fp32 {
        return Err(bad(
            "--profile, --qdq, --fp16 and --fp16-weights do not apply to an xmodel: it runs in the DPU's fixed point",
        ));
    }
    let g = load_xmodel(&job.model)?;
    let names: Vec<String> = g
        .inputs()
        .iter()
        .map(|&i| g.value(i).name.clone())
        .collect();
    let mut bound = bind(&job.inputs, &names)?;
    let mut inputs = vec![];
    for &i in g.inputs() {
        let val = g.value(i);
        let t = bound.remove(&val.name).ok_or_else(|| {
            bad(format!(
                "input {:?} ({}, the xmodel's NHWC layout) is not given; pass --input {}=FILE.npy",
                val.name, val.ty, val.name
            ))
        })?;
        let t = if t.dtype != val.ty.dtype && t.dtype.is_float() {
            t.cast(val.ty.dtype)
        } else {
            t
        };
        if t.ty() != val.ty {
            return Err(bad(format!(
                "input {:?} must be {} (the xmodel's layout) but the .npy holds {}",
                val.name,
                val.ty,
                t.ty()
            )));
        }
        inputs.push(t);
    }
    let started = std::time::Instant::now();
    let outputs = trellis_interp::quant::run_integer(
        &g,
        trellis_interp::quant::Numerics::Dpu,
        &Default::default(),
        &inputs,
        None,
    )
    .map_err(|source| crate::PipelineError::Interp {
        what: "the interpreter failed".into(),
        source,
    })?;
    Ok((g, outputs, started.elapsed().as_secs_f64() * 1e3))
}

/// A model loaded, its inputs bound and its executed form prepared (a scheme's weights
/// quantised once): ready to execute any number of times (`run` once, `bench` many).
pub struct Prepared {
    /// The model as loaded.
    pub loaded: Loaded,
    /// The graph inputs, in order.
    pub inputs: Vec<Tensor>,
    /// The graph as executed: a quantised folder's prepared form, else the loaded graph.
    exec: Option<trellis_ir::Graph>,
    /// The integer execution's weights, made on the first run.
    weights: trellis_interp::quant::WeightCache,
    float: FloatForm,
    qdq: bool,
}

/// Makes up a graph input a job leaves unbound.
pub type Fill<'a> = &'a dyn Fn(&Loaded, trellis_ir::ValueId) -> Tensor;

/// Loads `job.model`, binds `job.inputs`, and fills every input they leave unbound with
/// `fill` (an error without one); checks the job's options against the model.
pub fn prepare(job: &RunJob, fill: Option<Fill<'_>>) -> Result<Prepared> {
    let folder = model::quantized_folder(&job.model)?;
    if let Some(f) = &folder
        && job.profile
        && (job.qdq || f.record.scheme.numerics().is_none())
    {
        return Err(bad(format!(
            "--profile times the FP32 interpreter and the exact integer executions; the Q/DQ simulation of {} (--qdq, or the tensorrt scheme) is not profiled",
            job.model.display()
        )));
    }
    if folder.is_none() && job.qdq {
        return Err(bad(
            "--qdq runs a quantised folder (written by `trellis quantize`), not a float model",
        ));
    }
    if folder.is_some() && job.float != FloatForm::Fp32 {
        return Err(bad(
            "--fp16 and --fp16-weights apply to a float model, not a quantised folder",
        ));
    }
    let onnx = folder
        .as_ref()
        .map_or(job.model.clone(), |f| f.onnx.clone());
    let names = model::open(&onnx)?.input_names();
    let mut bound = bind(&job.inputs, &names)?;
    let opts = ImportOptions {
        input_shapes: model::parse_shapes(&job.input_shapes)?,
        shape_hints: bound
            .iter()
            .map(|(n, t)| (n.clone(), t.shape.clone()))
            .collect(),
    };
    let mut loaded = model::load(&job.model, opts, false, &mut trellis_passes::NoObserver)?;
    match job.float {
        FloatForm::Fp32 => {}
        FloatForm::Fp16Weights => trellis_interp::fp16::round_weights(&mut loaded.graph),
        FloatForm::Fp16Storage => trellis_interp::fp16::round_constants(&mut loaded.graph),
    }
    let g = &loaded.graph;
    let mut inputs = Vec::new();
    for &i in g.inputs() {
        let val = g.value(i);
        let t = match (bound.remove(&val.name), fill) {
            (Some(t), _) => t,
            (None, Some(fill)) => fill(&loaded, i),
            (None, None) => {
                return Err(bad(format!(
                    "input {:?} ({}) is not given; pass --input {}=FILE.npy",
                    val.name, val.ty, val.name
                )));
            }
        };
        let t = if t.dtype != val.ty.dtype && t.dtype.is_float() && val.ty.dtype.is_float() {
            t.cast(val.ty.dtype)
        } else {
            t
        };
        if t.ty() != val.ty {
            return Err(bad(format!(
                "input {:?} must be {} but the .npy holds {}",
                val.name,
                val.ty,
                t.ty()
            )));
        }
        inputs.push(t);
    }
    let exec = match &loaded.folder {
        Some(f) if !job.qdq => Some(f.record.scheme.prepare(g)),
        _ => None,
    };
    Ok(Prepared {
        loaded,
        inputs,
        exec,
        weights: Default::default(),
        float: job.float,
        qdq: job.qdq,
    })
}

impl Prepared {
    /// What the model computes on it (a quantised folder: its scheme's exact integer
    /// execution, or its Q/DQ simulation), in the current rayon pool; per-node times when
    /// `profile` (FP32 and the integer executions: [`prepare`] refuses it elsewhere).
    pub fn execute(&self, profile: bool) -> Result<(Vec<Tensor>, Option<Vec<NodeTime>>)> {
        let interp_err = |source| crate::PipelineError::Interp {
            what: match source {
                trellis_interp::InterpError::Memory { .. } => "cannot run the model",
                _ => "the interpreter failed",
            }
            .into(),
            source,
        };
        let g = &self.loaded.graph;
        let inputs = &self.inputs;
        Ok(if let Some(f) = &self.loaded.folder {
            let scheme = f.record.scheme;
            match &self.exec {
                Some(prepared) if profile => {
                    let (o, t) = scheme
                        .execute_profiled(prepared, &f.record.keep_float, inputs, &self.weights)
                        .ok_or_else(|| bad("a Q/DQ simulation is not profiled"))?
                        .map_err(interp_err)?;
                    (o, Some(t))
                }
                Some(prepared) => (
                    scheme
                        .execute_cached(prepared, &f.record.keep_float, inputs, None, &self.weights)
                        .map_err(interp_err)?,
                    None,
                ),
                None => (
                    trellis_interp::quant::qdq::run_qdq(g, inputs, None).map_err(interp_err)?,
                    None,
                ),
            }
        } else if self.float == FloatForm::Fp16Storage {
            let o = trellis_interp::fp16::run_f16_storage(g, inputs).map_err(interp_err)?;
            (o, None)
        } else if profile {
            let (o, t) = trellis_interp::run_profiled(g, inputs).map_err(interp_err)?;
            (o, Some(t))
        } else {
            (trellis_interp::run(g, inputs).map_err(interp_err)?, None)
        })
    }

    /// A label for the numerics it runs in: `fp32`, `fp16`, `fp16-weights`, a scheme's
    /// name, or `SCHEME qdq`.
    pub fn numerics(&self) -> String {
        match (&self.loaded.folder, self.float) {
            (Some(f), _) if self.qdq => format!("{} qdq", f.record.scheme.name()),
            (Some(f), _) => f.record.scheme.name().to_string(),
            (None, FloatForm::Fp32) => "fp32".into(),
            (None, FloatForm::Fp16Weights) => "fp16-weights".into(),
            (None, FloatForm::Fp16Storage) => "fp16".into(),
        }
    }

    /// Whether it is a quantised folder run in its scheme's integer execution.
    pub fn is_quantized(&self) -> bool {
        self.loaded.folder.is_some()
    }
}

/// Loads, binds and runs (in the current rayon pool).
pub fn run(job: &RunJob) -> Result<RunOutcome> {
    let prepared = prepare(job, None)?;
    let started = std::time::Instant::now();
    let (outputs, times) = prepared.execute(job.profile)?;
    let run_ms = started.elapsed().as_secs_f64() * 1e3;
    Ok(RunOutcome {
        loaded: prepared.loaded,
        outputs,
        times,
        run_ms,
    })
}
