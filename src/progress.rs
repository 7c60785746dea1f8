//! Progress bars and log messages on stderr.
//!
//! Every bar belongs to one [`indicatif::MultiProgress`], so the boards of a deployment
//! draw one display, and log lines (`--verbose`, `RUST_LOG`) are printed with the bars
//! suspended so that neither tears the other. Bars are drawn only when stderr is a
//! terminal and `--quiet` is off; a bar dropped before it completes (an error ended its
//! step) is cleared, so the error prints on a clean line.

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::sync::{Mutex, OnceLock};
use std::time::Duration;

static MULTI: OnceLock<MultiProgress> = OnceLock::new();

/// The display all bars are drawn in.
fn multi() -> &'static MultiProgress {
    MULTI.get_or_init(MultiProgress::new)
}

/// Sets up stderr for a command: bars hidden with `quiet`; log messages at `error` with
/// `quiet`, `warn` by default, `info` with `-v`, `debug` with `-vv` and `trace` beyond,
/// unless `RUST_LOG` says otherwise.
pub fn init(quiet: bool, verbose: u8) {
    if quiet {
        multi().set_draw_target(ProgressDrawTarget::hidden());
    }
    let level = match (quiet, verbose) {
        (true, _) => log::LevelFilter::Error,
        (false, 0) => log::LevelFilter::Warn,
        (false, 1) => log::LevelFilter::Info,
        (false, 2) => log::LevelFilter::Debug,
        _ => log::LevelFilter::Trace,
    };
    let logger = env_logger::Builder::new()
        .filter_level(level)
        .parse_default_env()
        .format(|buf, r| {
            use std::io::Write;
            let level = r.level().as_str().to_ascii_lowercase();
            if r.level() <= log::Level::Info {
                writeln!(buf, "{level}: {}", r.args())
            } else {
                writeln!(buf, "{level} [{}]: {}", r.target(), r.args())
            }
        })
        .build();
    let max = logger.filter();
    if log::set_boxed_logger(Box::new(Suspending(logger))).is_ok() {
        log::set_max_level(max);
    }
}

/// A logger that prints with the bars out of the way.
struct Suspending(env_logger::Logger);

impl log::Log for Suspending {
    fn enabled(&self, m: &log::Metadata) -> bool {
        self.0.enabled(m)
    }

    fn log(&self, r: &log::Record) {
        if self.0.matches(r) {
            multi().suspend(|| self.0.log(r));
        }
    }

    fn flush(&self) {
        self.0.flush();
    }
}

fn style(with_prefix: bool) -> ProgressStyle {
    let template = if with_prefix {
        "{prefix:>14} {msg:<12} [{bar:30}] {pos}/{len} {elapsed} (ETA {eta})"
    } else {
        "{msg} [{bar:30}] {pos}/{len} {elapsed} (ETA {eta})"
    };
    ProgressStyle::with_template(template)
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> ")
}

/// One bar of `total` steps labelled `label`.
pub struct Progress {
    bar: ProgressBar,
}

impl Progress {
    /// A bar for `total` steps labelled `label`.
    pub fn new(total: usize, label: &str) -> Self {
        let bar = multi().add(ProgressBar::new(total as u64));
        bar.set_style(style(false));
        bar.set_message(label.to_string());
        bar.enable_steady_tick(Duration::from_millis(250));
        Progress { bar }
    }

    /// Shows `done` of the total steps; the bar ends at the total.
    pub fn tick(&self, done: usize) {
        self.bar.set_position(done as u64);
        if Some(done as u64) >= self.bar.length() {
            self.bar.finish();
        }
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        if !self.bar.is_finished() {
            self.bar.finish_and_clear();
        }
    }
}

/// The pipeline's progress reports, one bar per step; its `part` gives each board of
/// a deployment its own line, prefixed with its name.
#[derive(Default)]
pub struct Bars {
    prefix: Option<String>,
    current: Mutex<Option<ProgressBar>>,
}

impl Bars {
    fn lock(&self) -> std::sync::MutexGuard<'_, Option<ProgressBar>> {
        self.current.lock().unwrap_or_else(|e| e.into_inner())
    }
}

impl trellis_pipeline::progress::Progress for Bars {
    fn start(&self, label: &str, total: usize) {
        let mut current = self.lock();
        let bar = match current.take() {
            // a part keeps its line from step to step
            Some(old) if self.prefix.is_some() => {
                old.reset();
                old.set_length(total as u64);
                old
            }
            Some(old) => {
                if !old.is_finished() {
                    old.finish();
                }
                multi().add(ProgressBar::new(total as u64))
            }
            None => multi().add(ProgressBar::new(total as u64)),
        };
        bar.set_style(style(self.prefix.is_some()));
        if let Some(p) = &self.prefix {
            bar.set_prefix(p.clone());
        }
        bar.set_message(label.to_string());
        bar.enable_steady_tick(Duration::from_millis(250));
        *current = Some(bar);
    }

    fn tick(&self, done: usize) {
        if let Some(bar) = self.lock().as_ref() {
            bar.set_position(done as u64);
            // a part's line ends with the part's finish, a step's bar with its last unit
            if self.prefix.is_none() && Some(done as u64) >= bar.length() {
                bar.finish();
            }
        }
    }

    fn finish(&self, message: &str) {
        let mut current = self.lock();
        match current.as_ref() {
            Some(bar) => bar.finish_with_message(message.to_string()),
            None if self.prefix.is_some() => {
                // a part that never started a step still shows how it ended
                let bar = multi().add(ProgressBar::new(0));
                bar.set_style(
                    ProgressStyle::with_template("{prefix:>14} {msg}")
                        .unwrap_or_else(|_| ProgressStyle::default_bar()),
                );
                bar.set_prefix(self.prefix.clone().unwrap_or_default());
                bar.finish_with_message(message.to_string());
                *current = Some(bar);
            }
            None => {}
        }
    }

    fn part(&self, name: &str) -> Box<dyn trellis_pipeline::progress::Progress + '_> {
        Box::new(Bars {
            prefix: Some(name.to_string()),
            current: Mutex::new(None),
        })
    }
}

impl Drop for Bars {
    fn drop(&mut self) {
        if let Some(bar) = self.lock().take()
            && !bar.is_finished()
        {
            bar.finish_and_clear();
        }
    }
}
