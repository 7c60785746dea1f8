//! A one-line progress bar on stderr, shown only when stderr is a terminal so that logs
//! and pipes stay clean.

use std::io::IsTerminal;
use std::sync::Mutex;

/// A one-line progress indicator on stderr when it is a terminal.
pub struct Progress {
    on: bool,
    total: usize,
    label: String,
}

impl Progress {
    /// A bar for `total` steps labelled `label` (silent unless stderr is a terminal).
    pub fn new(total: usize, label: &str) -> Self {
        Progress {
            on: std::io::stderr().is_terminal(),
            total,
            label: label.to_string(),
        }
    }

    /// Shows `done` of the total steps.
    pub fn tick(&self, done: usize) {
        if self.on {
            let width = 30;
            let filled = (done * width)
                .checked_div(self.total)
                .unwrap_or(width)
                .min(width);
            eprint!(
                "\r{} [{}{}] {done}/{}",
                self.label,
                "#".repeat(filled),
                ".".repeat(width - filled),
                self.total
            );
            if done == self.total {
                eprintln!();
            }
        }
    }
}

/// The pipeline's progress reports drawn as a [`Progress`] bar per step.
#[derive(Default)]
pub struct Bars {
    current: Mutex<Option<Progress>>,
}

impl trellis_pipeline::progress::Progress for Bars {
    fn start(&self, label: &str, total: usize) {
        *self.current.lock().unwrap_or_else(|e| e.into_inner()) = Some(Progress::new(total, label));
    }

    fn tick(&self, done: usize) {
        if let Some(p) = self
            .current
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .as_ref()
        {
            p.tick(done);
        }
    }
}
