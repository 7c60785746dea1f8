//! # trellis-passes — graph rewrites and the pass manager
//!
//! A [`Pass`] is a small named rewrite of a [`Graph`]; a [`PassManager`] runs an explicit
//! list of them, verifying the graph after each one and optionally handing the IR after a
//! named pass to a dump callback (`--dump-after PASS`). Boards list their pipelines
//! explicitly; [`canonicalize`] is the pipeline every board starts with.
//!
//! Passes live one per module. A pass that changes numerics says so in its doc comment.

pub mod calibrate;
pub mod dead_code;
pub mod fold_batchnorm;
pub mod fold_constants;
pub mod legalize_edgetpu;
pub mod legalize_tflite;
pub mod quantize;
pub mod remove_noops;

use trellis_ir::{Graph, VerifyError, verify};

/// Why a pass failed.
#[derive(Debug, thiserror::Error)]
pub enum PassError {
    /// The pass could not rewrite a node.
    #[error("pass {pass}: node {node:?}: {message}")]
    Node {
        /// Pass name.
        pass: &'static str,
        /// Node name.
        node: String,
        /// What went wrong.
        message: String,
    },
    /// The graph failed verification after the pass (a bug in the pass).
    #[error("the graph is invalid after pass {pass}: {source}")]
    Verify {
        /// Pass name.
        pass: &'static str,
        /// The verifier's findings.
        source: VerifyError,
    },
    /// `--dump-after` named no pass of the pipeline.
    #[error("--dump-after {0}: no such pass in this pipeline (passes: {1})")]
    UnknownPass(String, String),
}

/// A graph rewrite.
pub trait Pass {
    /// Stable kebab-case name, used by `--dump-after` and in errors.
    fn name(&self) -> &'static str;
    /// Rewrites `g`; returns whether anything changed.
    fn run(&self, g: &mut Graph) -> Result<bool, PassError>;
}

/// Runs passes in order, verifying after each.
pub struct PassManager<'a> {
    passes: Vec<Box<dyn Pass + 'a>>,
}

impl<'a> PassManager<'a> {
    /// A manager for the given pipeline (passes may borrow, e.g. a calibration).
    pub fn new(passes: Vec<Box<dyn Pass + 'a>>) -> Self {
        PassManager { passes }
    }

    /// Names of the passes, in order.
    pub fn names(&self) -> Vec<&'static str> {
        self.passes.iter().map(|p| p.name()).collect()
    }

    /// Runs every pass; after a pass named in `dump_after`, calls `dump(name, graph)`.
    pub fn run(
        &self,
        g: &mut Graph,
        dump_after: &[String],
        dump: &mut dyn FnMut(&str, &Graph),
    ) -> Result<(), PassError> {
        let names = self.names();
        for d in dump_after {
            if !names.contains(&d.as_str()) {
                return Err(PassError::UnknownPass(d.clone(), names.join(", ")));
            }
        }
        for p in &self.passes {
            p.run(g)?;
            verify(g).map_err(|source| PassError::Verify {
                pass: p.name(),
                source,
            })?;
            if dump_after.iter().any(|d| d == p.name()) {
                dump(p.name(), g);
            }
        }
        Ok(())
    }
}

/// The pipeline a scheme runs after canonicalisation and before calibration: for TFLite
/// `legalize-tflite` then `dead-code`; for the Edge TPU also `legalize-edgetpu`; nothing
/// for the others.
pub fn legalize(scheme: quantize::Scheme) -> PassManager<'static> {
    match scheme {
        quantize::Scheme::Tflite => PassManager::new(vec![
            Box::new(legalize_tflite::LegalizeTflite),
            Box::new(dead_code::DeadCode),
        ]),
        quantize::Scheme::Edgetpu => PassManager::new(vec![
            Box::new(legalize_tflite::LegalizeTflite),
            Box::new(legalize_edgetpu::LegalizeEdgetpu),
            Box::new(dead_code::DeadCode),
        ]),
        _ => PassManager::new(vec![]),
    }
}

/// The canonicalisation pipeline: fold constants, fold BatchNorm into the preceding
/// convolution, remove no-ops, drop dead nodes.
pub fn canonicalize() -> PassManager<'static> {
    PassManager::new(vec![
        Box::new(fold_constants::FoldConstants),
        Box::new(fold_batchnorm::FoldBatchNorm),
        Box::new(remove_noops::RemoveNoops),
        Box::new(dead_code::DeadCode),
    ])
}
