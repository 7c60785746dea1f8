//! Input data for calibration and evaluation: a `.npy` batch already preprocessed, or a
//! folder of images with a preprocessing spec, streamed one image at a time.

use crate::{Result, bad, npy};
use std::path::{Path, PathBuf};
use trellis_ir::Tensor;
use trellis_perception::preprocess::{self, PreprocessSpec};

/// Where samples come from.
#[derive(Clone)]
pub enum Source {
    /// A preprocessed batch, split into samples along axis 0.
    Batch(Vec<Tensor>),
    /// Image files and the spec that turns each into one or more samples.
    Images {
        /// The files, sorted by name.
        files: Vec<PathBuf>,
        /// The preprocessing.
        spec: PreprocessSpec,
    },
}

impl Source {
    /// Opens `path` for a model whose single input has `shape`. A `.npy` file must hold
    /// that shape or `[N, …]` with the rest of it; a folder needs `spec`.
    pub fn open(
        path: &Path,
        shape: &[usize],
        spec: Option<&PreprocessSpec>,
        what: &str,
    ) -> Result<Source> {
        if path.is_dir() {
            let files = preprocess::image_files(path)
                .map_err(|e| bad(format!("{what} {}: {e}", path.display())))?;
            if files.is_empty() {
                return Err(bad(format!(
                    "{what} {}: no .png, .jpg or .jpeg files",
                    path.display()
                )));
            }
            let spec = spec.cloned().ok_or_else(|| {
                bad(format!(
                    "{what} {} is a folder of images: give --preprocess SPEC.json, or a model folder whose card.json has a preprocess section",
                    path.display()
                ))
            })?;
            spec.validate().map_err(|e| bad(e.to_string()))?;
            if spec.shape() != shape {
                return Err(bad(format!(
                    "the preprocessing gives {:?} but the model input is {:?}",
                    spec.shape(),
                    shape
                )));
            }
            return Ok(Source::Images { files, spec });
        }
        let bytes =
            std::fs::read(path).map_err(|e| bad(format!("{what} {}: {e}", path.display())))?;
        let t = npy::read(&bytes).map_err(|e| bad(format!("{what} {}: {e}", path.display())))?;
        let t = t.cast(trellis_ir::DType::F32);
        if t.shape == shape {
            return Ok(Source::Batch(vec![t]));
        }
        let per: usize = shape.iter().skip(1).product();
        if shape.first() == Some(&1) && t.shape.len() == shape.len() && t.shape[1..] == shape[1..] {
            let data = t.as_f32().unwrap();
            let samples = (0..t.shape[0])
                .map(|i| Tensor::from_f32(shape.to_vec(), data[i * per..(i + 1) * per].to_vec()))
                .collect();
            return Ok(Source::Batch(samples));
        }
        Err(bad(format!(
            "{what} {}: shape {:?} is neither the model input {:?} nor a batch [N, {}]",
            path.display(),
            t.shape,
            shape,
            shape
                .iter()
                .skip(1)
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        )))
    }

    /// How many samples the source gives (image headers are read for tiled folders).
    pub fn count(&self) -> Result<usize> {
        match self {
            Source::Batch(b) => Ok(b.len()),
            Source::Images { files, spec } if spec.tile.is_some() => {
                let mut n = 0;
                for f in files {
                    n += spec.samples_per_image(
                        preprocess::image_size(f).map_err(|e| bad(e.to_string()))?,
                    );
                }
                Ok(n)
            }
            Source::Images { files, .. } => Ok(files.len()),
        }
    }

    /// Streams samples, at most `limit` of them.
    pub fn samples<'a>(
        &'a self,
        limit: usize,
    ) -> Box<dyn Iterator<Item = Result<Vec<Tensor>>> + 'a> {
        match self {
            Source::Batch(b) => Box::new(b.iter().take(limit).map(|t| Ok(vec![t.clone()]))),
            Source::Images { files, spec } => {
                let shape = spec.shape();
                Box::new(
                    files
                        .iter()
                        .flat_map(move |f| match preprocess::load_image(f) {
                            Ok(img) => spec
                                .samples(&img)
                                .into_iter()
                                .map(|s| Ok(vec![Tensor::from_f32(shape.clone(), s)]))
                                .collect::<Vec<_>>(),
                            Err(e) => vec![Err(bad(e.to_string()))],
                        })
                        .take(limit),
                )
            }
        }
    }
}

/// Reads a preprocessing spec file.
pub fn read_spec(path: &Path) -> Result<PreprocessSpec> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| bad(format!("--preprocess {}: {e}", path.display())))?;
    let mut de = serde_json::Deserializer::from_str(&text);
    serde_path_to_error::deserialize(&mut de)
        .map_err(|e| bad(format!("--preprocess {}: {e}", path.display())))
}
