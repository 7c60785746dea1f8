//! # Calibration: the ranges every value takes on representative data
//!
//! [`calibrate`] streams calibration samples through the FP32 interpreter
//! ([`trellis_interp::run_observed`]) and folds every graph input and node output into a
//! [`ValueStats`]: extremes, a histogram of |x| (for the percentile, entropy and MSE
//! observers) and the per-batch Vitis AI fix positions (for "diffs"). Memory is one
//! record per value, whatever the number of samples. [`Calibration::range`] then turns a
//! record into the range a quantiser covers, by the chosen [`Method`].

pub mod observers;

use observers::Histogram;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use trellis_ir::{DType, Graph, Rounding, Tensor, ValueId};

/// How a value's range is chosen from its statistics.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// The extremes seen.
    #[serde(rename = "minmax")]
    MinMax,
    /// A percentile of |x| (see [`CalibrateOptions::percentile`]).
    Percentile,
    /// TensorRT's EntropyCalibration2.
    Entropy,
    /// The MSE-optimal symmetric clip.
    Mse,
    /// Vitis AI's power-of-two search (fix positions directly).
    Diffs,
}

impl Method {
    /// Every method, in the order the CLI lists them.
    pub const ALL: [Method; 5] = [
        Method::MinMax,
        Method::Percentile,
        Method::Entropy,
        Method::Mse,
        Method::Diffs,
    ];

    /// The CLI spelling.
    pub fn name(self) -> &'static str {
        match self {
            Method::MinMax => "minmax",
            Method::Percentile => "percentile",
            Method::Entropy => "entropy",
            Method::Mse => "mse",
            Method::Diffs => "diffs",
        }
    }

    /// Parses the CLI spelling.
    pub fn parse(s: &str) -> Option<Method> {
        Method::ALL.into_iter().find(|m| m.name() == s)
    }

    /// Whether the method reads the |x| histogram.
    pub fn needs_histogram(self) -> bool {
        matches!(self, Method::Percentile | Method::Entropy | Method::Mse)
    }
}

/// What to collect.
#[derive(Clone, Debug)]
pub struct CalibrateOptions {
    /// Collect the |x| histograms.
    pub histograms: bool,
    /// Collect per-batch "diffs" fix positions.
    pub fix_positions: bool,
}

/// Everything calibration kept about one value.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct ValueStats {
    /// Smallest value seen.
    pub min: f32,
    /// Largest value seen.
    pub max: f32,
    /// Batches folded in.
    pub batches: usize,
    /// Histogram of |x| (empty unless collected).
    #[serde(skip)]
    pub histogram: Histogram,
    /// Per-batch "diffs" positions and how often each won.
    pub fix_votes: BTreeMap<i32, usize>,
    /// Whether the value is a graph input (the diffs search uses scope 1 there).
    pub is_input: bool,
}

impl ValueStats {
    fn add(&mut self, x: &[f32], opts: &CalibrateOptions) {
        let (mn, mx) = x
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
                (a.min(v), b.max(v))
            });
        if self.batches == 0 {
            (self.min, self.max) = (mn, mx);
        } else {
            self.min = self.min.min(mn);
            self.max = self.max.max(mx);
        }
        self.batches += 1;
        if opts.histograms {
            self.histogram.add(x);
        }
        if opts.fix_positions {
            let scope = if self.is_input { 1 } else { 5 };
            let fp = observers::diffs_fix_pos(x, scope, Rounding::HalfUp);
            *self.fix_votes.entry(fp).or_default() += 1;
        }
    }
}

/// A real interval `[lo, hi]` a quantiser must represent.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Range {
    /// Lower end.
    pub lo: f32,
    /// Upper end.
    pub hi: f32,
}

impl Range {
    /// The larger magnitude of the two ends.
    pub fn amax(&self) -> f32 {
        self.lo.abs().max(self.hi.abs())
    }

    /// The smallest range containing both.
    pub fn union(self, o: Range) -> Range {
        Range {
            lo: self.lo.min(o.lo),
            hi: self.hi.max(o.hi),
        }
    }
}

/// The result of calibration: statistics per value name.
#[derive(Clone, Debug, Default)]
pub struct Calibration {
    /// Statistics per value name (graph inputs and node outputs).
    pub values: BTreeMap<String, ValueStats>,
    /// Samples seen.
    pub samples: usize,
}

/// Why calibration failed.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    /// A sample could not be produced.
    #[error("calibration sample {index}: {message}")]
    Sample {
        /// Zero-based sample index.
        index: usize,
        /// What went wrong.
        message: String,
    },
    /// The interpreter failed on a sample.
    #[error("calibration sample {index}: {source}")]
    Run {
        /// Zero-based sample index.
        index: usize,
        /// The interpreter's error.
        source: trellis_interp::InterpError,
    },
    /// No samples were given.
    #[error("no calibration samples")]
    Empty,
}

/// Streams `samples` (each one set of graph inputs) through the FP32 interpreter and
/// collects statistics; `progress` is called after each sample.
pub fn calibrate(
    g: &Graph,
    samples: &mut dyn Iterator<Item = Result<Vec<Tensor>, String>>,
    opts: &CalibrateOptions,
    progress: &mut dyn FnMut(usize),
) -> Result<Calibration, CalibrationError> {
    let mut stats: HashMap<ValueId, ValueStats> = HashMap::new();
    for &i in g.inputs() {
        stats.insert(
            i,
            ValueStats {
                is_input: true,
                ..Default::default()
            },
        );
    }
    let mut count = 0;
    for (index, sample) in samples.enumerate() {
        let inputs = sample.map_err(|message| CalibrationError::Sample { index, message })?;
        trellis_interp::run_observed(g, &inputs, &mut |v, t| {
            if t.dtype != DType::F32 {
                return;
            }
            if let Some(x) = t.as_f32() {
                stats.entry(v).or_default().add(x, opts);
            }
        })
        .map_err(|source| CalibrationError::Run { index, source })?;
        count += 1;
        progress(count);
    }
    if count == 0 {
        return Err(CalibrationError::Empty);
    }
    Ok(Calibration {
        values: stats
            .into_iter()
            .map(|(v, s)| (g.value(v).name.clone(), s))
            .collect(),
        samples: count,
    })
}

impl Calibration {
    /// The range of value `name` by `method` (`percentile` for [`Method::Percentile`]).
    /// The histogram methods choose a symmetric clip `amax` and intersect it with the
    /// observed extremes; "diffs" gives the range its fix position represents.
    pub fn range(&self, name: &str, method: Method, percentile: f64) -> Option<Range> {
        let s = self.values.get(name)?;
        let seen = Range {
            lo: s.min.min(0.0),
            hi: s.max.max(0.0),
        };
        let amax = match method {
            Method::MinMax => return Some(seen),
            Method::Diffs => {
                let fp = self.fix_pos(name)?;
                let step = (-fp as f32).exp2();
                return Some(Range {
                    lo: -128.0 * step,
                    hi: 127.0 * step,
                });
            }
            Method::Percentile => observers::percentile_amax(&s.histogram, percentile),
            Method::Entropy => observers::entropy_amax(&s.histogram),
            Method::Mse => observers::mse_amax(&s.histogram),
        } as f32;
        if s.histogram.counts.is_empty() {
            return Some(seen);
        }
        Some(Range {
            lo: seen.lo.max(-amax),
            hi: seen.hi.min(amax),
        })
    }

    /// The modal "diffs" fix position of value `name`, if collected.
    pub fn fix_pos(&self, name: &str) -> Option<i32> {
        observers::modal(&self.values.get(name)?.fix_votes)
    }

    /// A serialisable table: every value's extremes, and its range and fix position by
    /// `method`.
    pub fn table(&self, method: Method, percentile: f64) -> CalibrationTable {
        CalibrationTable {
            method,
            percentile: (method == Method::Percentile).then_some(percentile),
            samples: self.samples,
            values: self
                .values
                .iter()
                .map(|(name, s)| {
                    let r = self.range(name, method, percentile);
                    (
                        name.clone(),
                        TableEntry {
                            min: s.min,
                            max: s.max,
                            range: r,
                            fix_pos: self.fix_pos(name),
                        },
                    )
                })
                .collect(),
        }
    }
}

/// The calibration table written next to a quantised model.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CalibrationTable {
    /// Observer used.
    pub method: Method,
    /// Percentile, for the percentile observer.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub percentile: Option<f64>,
    /// Samples seen.
    pub samples: usize,
    /// One entry per value name.
    pub values: BTreeMap<String, TableEntry>,
}

/// One value's calibration.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TableEntry {
    /// Smallest value seen.
    pub min: f32,
    /// Largest value seen.
    pub max: f32,
    /// The range chosen by the method.
    pub range: Option<Range>,
    /// The "diffs" fix position, when collected.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub fix_pos: Option<i32>,
}
