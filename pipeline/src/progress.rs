//! Progress of long steps (calibration, comparison, evaluation, a deployment's boards),
//! reported to whoever runs the pipeline: the command line draws bars, a test ignores it.

/// Receives progress of long steps.
pub trait Progress: Sync {
    /// A step labelled `label` of `total` units starts.
    fn start(&self, _label: &str, _total: usize) {}
    /// `done` of its units are done.
    fn tick(&self, _done: usize) {}
    /// The current step ended; `message` says how.
    fn finish(&self, _message: &str) {}
    /// The progress of one part of a job that runs beside others (a board of `deploy`).
    fn part(&self, _name: &str) -> Box<dyn Progress + '_> {
        Box::new(Quiet)
    }
}

/// Progress nobody watches.
pub struct Quiet;

impl Progress for Quiet {}
