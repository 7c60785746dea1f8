//! Model folders and quantised folders: where a model's ONNX file, card and preprocessing
//! are, how it is imported and canonicalised, and how a folder written by `trellis
//! quantize` loads back into exactly the graph that was quantised.

use crate::{PipelineError, Result, bad};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use trellis_frontend::{ImportOptions, OnnxModel};
use trellis_ir::Graph;
use trellis_passes::quantize::QuantizedModel;
use trellis_passes::{PassManager, PassObserver};
use trellis_perception::preprocess::PreprocessSpec;

/// A model on disk: the ONNX file and, when it has one, its card.
pub struct ModelFiles {
    /// The ONNX file.
    pub onnx: PathBuf,
    /// The model card (`card.json`), if found.
    pub card: Option<Value>,
}

fn read_card(p: &Path) -> Result<Option<Value>> {
    if !p.is_file() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(p).map_err(|e| bad(format!("{}: {e}", p.display())))?;
    serde_json::from_str(&text)
        .map(Some)
        .map_err(|e| bad(format!("{}: {e}", p.display())))
}

/// Resolves a model argument: a folder with model.onnx (and card.json), or an ONNX file
/// (with a card.json beside it that names it).
pub fn resolve(path: &Path) -> Result<ModelFiles> {
    if path.is_dir() {
        let onnx = path.join("model.onnx");
        if !onnx.is_file() {
            return Err(bad(format!(
                "{} is a folder without model.onnx",
                path.display()
            )));
        }
        return Ok(ModelFiles {
            onnx,
            card: read_card(&path.join("card.json"))?,
        });
    }
    let card = match path.parent() {
        Some(dir) => read_card(&dir.join("card.json"))?.filter(|c| {
            c.get("model").and_then(Value::as_str) == path.file_name().and_then(|n| n.to_str())
        }),
        None => None,
    };
    Ok(ModelFiles {
        onnx: path.to_path_buf(),
        card,
    })
}

/// The preprocessing spec of a model card, if it has one.
pub fn card_spec(card: Option<&Value>) -> Result<Option<PreprocessSpec>> {
    match card.and_then(|c| c.get("preprocess")) {
        None => Ok(None),
        Some(v) => serde_path_to_error::deserialize(v.clone())
            .map(Some)
            .map_err(|e| bad(format!("card.json preprocess: {e}"))),
    }
}

/// `--input-shape NAME=DxDx…` specifications as a map.
pub fn parse_shapes(specs: &[String]) -> Result<BTreeMap<String, Vec<usize>>> {
    let mut out = BTreeMap::new();
    for s in specs {
        let (name, dims) = s.split_once('=').ok_or_else(|| {
            bad(format!(
                "--input-shape {s:?}: expected NAME=DxDx…, e.g. images=1x3x320x320"
            ))
        })?;
        let dims: std::result::Result<Vec<usize>, _> = dims
            .split(['x', 'X', ','])
            .map(|d| d.trim().parse::<usize>())
            .collect();
        match dims {
            Ok(d) if !d.is_empty() && !d.contains(&0) => {
                out.insert(name.to_string(), d);
            }
            _ => {
                return Err(bad(
                    "--input-shape {s:?}: dimensions must be positive integers separated by 'x'",
                ));
            }
        }
    }
    Ok(out)
}

/// Reads and decodes an ONNX file.
pub fn open(path: &Path) -> Result<OnnxModel> {
    OnnxModel::open(path).map_err(|source| PipelineError::Model {
        action: "load",
        path: path.display().to_string(),
        source: Box::new(source),
    })
}

/// Imports a decoded model.
pub fn import(model: &OnnxModel, path: &Path, opts: &ImportOptions) -> Result<Graph> {
    let t0 = std::time::Instant::now();
    let g = model.import(opts).map_err(|source| PipelineError::Model {
        action: "import",
        path: path.display().to_string(),
        source: Box::new(source),
    })?;
    log::info!(
        "imported {} ({} nodes) in {:.2} s",
        path.display(),
        g.node_count(),
        t0.elapsed().as_secs_f64()
    );
    Ok(g)
}

/// Runs a pass list over `g`, showing every pass to `observer`.
pub fn run_passes(
    g: &mut Graph,
    passes: PassManager<'_>,
    observer: &mut dyn PassObserver,
) -> Result<Vec<&'static str>> {
    let names = passes.names();
    passes.run(g, observer)?;
    Ok(names)
}

/// Canonicalises `g` (the pipeline every board starts with).
pub fn canonicalize(g: &mut Graph, observer: &mut dyn PassObserver) -> Result<Vec<&'static str>> {
    let names = run_passes(g, trellis_passes::canonicalize(), observer)?;
    log::debug!(
        "canonicalised by {}: {} nodes",
        names.join(", "),
        g.node_count()
    );
    Ok(names)
}

/// `dir/name` for a file name recorded in an artefact, refusing anything that is not a
/// plain name (absolute paths, separators, `..`).
pub fn confined(dir: &Path, name: &str) -> Result<PathBuf> {
    let p = Path::new(name);
    let plain = p.components().count() == 1
        && matches!(p.components().next(), Some(std::path::Component::Normal(_)));
    if !plain {
        return Err(bad(format!(
            "{}: {name:?} is not a plain file name inside the folder",
            dir.display()
        )));
    }
    Ok(dir.join(p))
}

/// A folder written by `trellis quantize`: its ONNX file and record.
pub struct QuantizedFolder {
    /// The folder.
    pub dir: PathBuf,
    /// Its ONNX file (named by the record).
    pub onnx: PathBuf,
    /// The record.
    pub record: QuantizedModel,
}

/// Parses the text of a `quantized.json` record, naming the JSON path of any error.
pub fn parse_record(text: &str) -> std::result::Result<QuantizedModel, String> {
    let mut de = serde_json::Deserializer::from_str(text);
    serde_path_to_error::deserialize(&mut de).map_err(|e| e.to_string())
}

/// The quantised folder at `path`, if it is one (a folder holding `quantized.json`).
pub fn quantized_folder(path: &Path) -> Result<Option<QuantizedFolder>> {
    let rec_path = path.join("quantized.json");
    if !(path.is_dir() && rec_path.is_file()) {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&rec_path)
        .map_err(|e| bad(format!("{}: {e}", rec_path.display())))?;
    let record = parse_record(&text).map_err(|e| bad(format!("{}: {e}", rec_path.display())))?;
    let onnx = confined(path, &record.model)?;
    Ok(Some(QuantizedFolder {
        dir: path.to_path_buf(),
        onnx,
        record,
    }))
}

impl QuantizedFolder {
    /// Applies the record to the canonicalised graph of its model: the scheme's
    /// legalisation, then every annotation; failures name the record.
    pub fn apply(&self, g: &mut Graph, observer: &mut dyn PassObserver) -> Result<()> {
        let rec = &self.record;
        let passes = PassManager::new(trellis_passes::legalize(rec.scheme, &rec.keep_float));
        run_passes(g, passes, observer)?;
        rec.apply(g).map_err(|e| {
            bad(format!(
                "{}: {e}",
                self.dir.join("quantized.json").display()
            ))
        })
    }
}

/// A model ready to run: a plain ONNX model or a quantised folder, imported,
/// canonicalised and (for a folder) annotated.
pub struct Loaded {
    /// The decoded ONNX model.
    pub model: OnnxModel,
    /// Its file.
    pub onnx: PathBuf,
    /// The quantised folder it came from, if any.
    pub folder: Option<QuantizedFolder>,
    /// The graph.
    pub graph: Graph,
}

/// Loads `path` (an ONNX file or a quantised folder) for `inspect` and `run`: import with
/// `opts` (the folder's recorded shapes added), canonicalise unless `raw` (a folder is
/// always canonicalised), then apply a folder's record.
pub fn load(
    path: &Path,
    mut opts: ImportOptions,
    raw: bool,
    observer: &mut dyn PassObserver,
) -> Result<Loaded> {
    let folder = quantized_folder(path)?;
    let onnx = folder
        .as_ref()
        .map_or(path.to_path_buf(), |f| f.onnx.clone());
    let model = open(&onnx)?;
    if let Some(f) = &folder {
        opts.input_shapes.extend(f.record.input_shapes.clone());
    }
    let mut graph = import(&model, &onnx, &opts)?;
    if !raw || folder.is_some() {
        canonicalize(&mut graph, observer)?;
    }
    if let Some(f) = &folder {
        f.apply(&mut graph, observer)?;
    }
    Ok(Loaded {
        model,
        onnx,
        folder,
        graph,
    })
}
