//! A one-line progress bar on stderr, shown only when stderr is a terminal so that logs
//! and pipes stay clean.

use std::io::IsTerminal;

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
