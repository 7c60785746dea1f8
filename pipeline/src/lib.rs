//! # trellis-pipeline — from a model folder to a board's bundle
//!
//! What strings import, passes, interpreter and targets together, so that the command
//! line stays argument parsing and printing, and so that later front ends (a deployment
//! file, a service) reuse the same steps:
//!
//! * [`model`]: model folders (`model.onnx` + `card.json`), quantised folders written by
//!   `quantize` and their records, import and canonicalisation;
//! * [`data`]: calibration and test data (a preprocessed `.npy` batch, or images with a
//!   preprocessing spec);
//! * [`quantize`]: calibrate and quantise for a scheme, compare a scheme's execution with
//!   FP32 value by value, the quantisation report;
//! * [`eval`]: labelled datasets and the accuracy of any numerics on them;
//! * [`max_drop`]: accuracy-aware mixed precision, the fewest layers kept in float to meet
//!   `--max-drop` on a labelled folder;
//! * [`compile`]: [`compile::Pipeline`], one board's import → canonicalise → legalise →
//!   calibrate → quantise → lower → emit, with a [`PassObserver`](trellis_passes::PassObserver)
//!   seeing every pass;
//! * [`deploy`]: one model to many boards, calibrated once, with the boards compared;
//! * [`dumps`]: `--dump-before`/`--dump-after`, checked against the pipeline that runs;
//! * [`inspect`]: a model's summary and its Graphviz form; [`run`]: a model on `.npy` inputs;
//!   [`bench`]: its latency, prepared once and run many times;
//! * [`npy`], [`output`] (atomic writes), [`plot`] (SVG), [`progress`].
//!
//! Every function returns [`PipelineError`], which says whether the input or Trellis is
//! at fault.

pub mod bench;
pub mod compile;
pub mod data;
pub mod deploy;
pub mod dumps;
pub mod eval;
pub mod inspect;
pub mod max_drop;
pub mod model;
pub mod npy;
pub mod output;
pub mod plot;
pub mod progress;
pub mod quantize;
pub mod run;

use trellis_backends::boards::BoardError;
use trellis_backends::target::TargetError;
use trellis_frontend::FrontendError;
use trellis_interp::InterpError;
use trellis_passes::PassError;

/// Why a pipeline step failed. [`PipelineError::is_bad_input`] tells the user's fault
/// (a file, an option, a model or data Trellis cannot take) from Trellis' own.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// An option, a file or the data is not usable.
    #[error("{0}")]
    Input(String),
    /// A model file cannot be loaded or imported.
    #[error("cannot {action} {path}: {source}")]
    Model {
        /// `load` or `import`.
        action: &'static str,
        /// The model file.
        path: String,
        /// Why.
        source: Box<FrontendError>,
    },
    /// A board profile is invalid or unknown.
    #[error(transparent)]
    Board(#[from] BoardError),
    /// The board's target refuses the request or the graph.
    #[error(transparent)]
    Target(#[from] TargetError),
    /// An output cannot be written.
    #[error("cannot write {path}: {source}")]
    Write {
        /// The file or folder.
        path: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// A pass failed on a graph that verified before it (a bug in the pass).
    #[error(transparent)]
    Pass(#[from] PassError),
    /// The interpreter failed on a verified graph.
    #[error("{what}: {source}")]
    Interp {
        /// What was running.
        what: String,
        /// Why it failed.
        source: InterpError,
    },
    /// Any other failure of Trellis itself.
    #[error("{0}")]
    Internal(String),
}

impl PipelineError {
    /// Whether the input is at fault (exit 2), not Trellis (exit 1).
    pub fn is_bad_input(&self) -> bool {
        match self {
            PipelineError::Input(_)
            | PipelineError::Model { .. }
            | PipelineError::Board(_)
            | PipelineError::Target(_)
            | PipelineError::Write { .. }
            | PipelineError::Pass(PassError::Memory(_) | PassError::Refused { .. }) => true,
            PipelineError::Interp { source, .. } => matches!(
                source,
                InterpError::InputCount { .. }
                    | InterpError::InputType { .. }
                    | InterpError::Memory { .. }
            ),
            PipelineError::Pass(_) | PipelineError::Internal(_) => false,
        }
    }
}

/// A field of `/proc/meminfo` (`MemTotal`, `MemAvailable`, …) in bytes; `None` where the
/// file or the field is missing (not Linux).
pub fn meminfo(field: &str) -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    text.lines()
        .find_map(|l| l.strip_prefix(field)?.strip_prefix(':'))
        .and_then(|rest| rest.split_whitespace().next()?.parse::<u64>().ok())
        .map(|kib| kib.saturating_mul(1024))
}

/// A bad-input error with a message.
pub fn bad(message: impl Into<String>) -> PipelineError {
    PipelineError::Input(message.into())
}

/// An internal error with a message.
pub fn internal(message: impl std::fmt::Display) -> PipelineError {
    PipelineError::Internal(message.to_string())
}

/// Result of a pipeline step.
pub type Result<T, E = PipelineError> = std::result::Result<T, E>;

/// Runs `f` in a rayon pool of `threads` threads (`None`: one per core).
pub fn with_threads<T: Send>(threads: Option<usize>, f: impl FnOnce() -> T + Send) -> Result<T> {
    let pool = rayon_pool(threads)?;
    Ok(pool.install(f))
}

/// A rayon pool of `threads` threads (`None`: one per core).
pub fn rayon_pool(threads: Option<usize>) -> Result<rayon::ThreadPool> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads.unwrap_or(0))
        .build()
        .map_err(internal)
}
