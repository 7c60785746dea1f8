//! Progress of long steps (calibration, comparison, evaluation), reported to whoever runs
//! the pipeline: the command line draws a bar, a test ignores it.

/// Receives progress of long steps.
pub trait Progress: Sync {
    /// A step labelled `label` of `total` units starts.
    fn start(&self, _label: &str, _total: usize) {}
    /// `done` of its units are done.
    fn tick(&self, _done: usize) {}
}

/// Progress nobody watches.
pub struct Quiet;

impl Progress for Quiet {}
