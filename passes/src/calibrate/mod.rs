//! # Calibration: the ranges every value takes on representative data
//!
//! [`calibrate`] streams calibration samples through the FP32 interpreter
//! ([`trellis_interp::run_observed`]) and folds every graph input and node output into a
//! [`ValueStats`]: extremes, a histogram of |x| (for the percentile, entropy and MSE
//! observers) and the per-batch Vitis AI fix positions (for "diffs"). Memory is one
//! record per value, whatever the number of samples. [`Calibration::range`] then turns a
//! record into the range a quantiser covers, by the chosen [`Method`].

pub mod auto;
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
    /// A percentile of |x| (`QuantizeOptions::percentile` says which).
    Percentile,
    /// TensorRT's EntropyCalibration2.
    Entropy,
    /// The MSE-optimal symmetric clip.
    Mse,
    /// Vitis AI's power-of-two search (fix positions directly).
    Diffs,
    /// Per value, whichever of the scheme's candidate observers gives that value's readers
    /// the least error on held-out calibration samples ([`auto`]).
    Auto,
}

impl Method {
    /// Every method, in the order the CLI lists them.
    pub const ALL: [Method; 6] = [
        Method::Auto,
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
            Method::Auto => "auto",
        }
    }

    /// Parses the CLI spelling.
    pub fn parse(s: &str) -> Option<Method> {
        Method::ALL.into_iter().find(|m| m.name() == s)
    }

    /// Whether the method reads the |x| histogram.
    pub fn needs_histogram(self) -> bool {
        matches!(
            self,
            Method::Percentile | Method::Entropy | Method::Mse | Method::Auto
        )
    }
}

/// What to collect.
#[derive(Clone, Debug)]
pub struct CalibrateOptions {
    /// Collect the |x| histograms.
    pub histograms: bool,
    /// Collect per-batch "diffs" fix positions.
    pub fix_positions: bool,
    /// Samples per "diffs" batch (Vitis AI chooses a position per batch, then the modal
    /// one across batches); at least 1.
    pub batch: usize,
    /// Keep every fourth sample (up to [`MAX_SELECTION`]) out of the statistics, for
    /// [`Method::Auto`] to score the observers on ([`Calibration::selection`]).
    pub hold_out: bool,
}

/// At most this many samples are kept for [`Method::Auto`]'s selection.
pub const MAX_SELECTION: usize = 8;

/// Samples per "diffs" batch unless asked otherwise: the `calib_batch_size` of Vitis AI's
/// TensorFlow 2 quantiser.
pub const DEFAULT_CALIB_BATCH: usize = 32;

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
    /// The samples of the "diffs" batch being filled.
    #[serde(skip)]
    pending: Vec<observers::DiffsPart>,
}

/// One sample's contribution to a value, computed independently of the other samples so
/// that samples can run in parallel; merged in sample order, it gives exactly the
/// statistics of a sequential pass.
struct Partial {
    min: f32,
    max: f32,
    fix: Option<observers::DiffsPart>,
    hist: Option<PartialHist>,
}

/// A sample's histogram contribution.
enum PartialHist {
    /// Counts per bin of the already known width (not yet clamped to the bin count).
    Counts { counts: Vec<u32>, amax: f64 },
    /// The values themselves, when the width is not known yet (no non-zero sample so far).
    Raw(Vec<f32>),
}

impl Partial {
    fn of(x: &[f32], width: Option<f64>, is_input: bool, opts: &CalibrateOptions) -> Partial {
        use rayon::prelude::*;
        // Fixed chunks, reduced in order: the same result whatever the thread count.
        let (min, max) = x
            .par_chunks(observers::CHUNK)
            .map(observers::extremes)
            .collect::<Vec<_>>()
            .into_iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), (c, d)| {
                (a.min(c), b.max(d))
            });
        let hist = opts.histograms.then(|| match width {
            Some(w) => {
                let amax = (-min).max(max).max(0.0) as f64;
                PartialHist::Counts {
                    counts: observers::bin_counts(x, w),
                    amax,
                }
            }
            None => PartialHist::Raw(x.to_vec()),
        });
        let fix = opts.fix_positions.then(|| {
            // one sample per batch needs only its own window
            let below = if opts.batch > 1 {
                observers::DIFFS_BELOW
            } else {
                0
            };
            observers::diffs_part(x, scope(is_input), Rounding::HalfUp, below)
        });
        Partial {
            min,
            max,
            fix,
            hist,
        }
    }
}

/// The "diffs" scope: graph inputs search one position, everything else five.
fn scope(is_input: bool) -> i32 {
    if is_input { 1 } else { 5 }
}

impl ValueStats {
    /// The histogram's bin width once known.
    fn width(&self) -> Option<f64> {
        (self.histogram.width > 0.0).then_some(self.histogram.width)
    }

    /// Votes for the position of the batch filled so far.
    fn close_batch(&mut self) {
        if !self.pending.is_empty() {
            let fp = observers::diffs_batch(&self.pending, scope(self.is_input));
            *self.fix_votes.entry(fp).or_default() += 1;
            self.pending.clear();
        }
    }

    fn merge(&mut self, p: Partial, batch: usize) {
        if self.batches == 0 {
            (self.min, self.max) = (p.min, p.max);
        } else {
            self.min = self.min.min(p.min);
            self.max = self.max.max(p.max);
        }
        self.batches += 1;
        match p.hist {
            Some(PartialHist::Counts { counts, amax }) => self.histogram.add_counts(&counts, amax),
            Some(PartialHist::Raw(x)) => self.histogram.add(&x),
            None => {}
        }
        if let Some(part) = p.fix {
            self.pending.push(part);
            if self.pending.len() >= batch.max(1) {
                self.close_batch();
            }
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
    /// Ranges already computed by [`Calibration::precompute`], for one method.
    cache: Option<(Method, u64, BTreeMap<String, Option<Range>>)>,
    /// The samples [`Method::Auto`] scores observers on (kept when
    /// [`CalibrateOptions::hold_out`]): the held-out ones, or, with fewer than four
    /// samples, the first calibration samples themselves.
    pub selection: Vec<Vec<Tensor>>,
    /// How many of `selection` were held out of the statistics (0: it repeats them).
    pub held_out: usize,
    /// The observer [`Method::Auto`] chose per value ([`auto::choose`]).
    pub choices: BTreeMap<String, Method>,
}

/// Why a calibration sample could not be produced (the data source's own error).
pub type SampleError = Box<dyn std::error::Error + Send + Sync>;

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
    samples: &mut dyn Iterator<Item = Result<Vec<Tensor>, SampleError>>,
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
    // The first sample alone fixes the histograms' bin widths; then samples run in rounds,
    // one per worker thread, each into its own partial records, merged in sample order.
    let round = rayon::current_num_threads().max(1);
    let mut count = 0;
    // Every fourth sample is held out for the observer selection; the first few are kept
    // in case there are too few samples to hold any out.
    let (mut held, mut first): (Vec<Vec<Tensor>>, Vec<Vec<Tensor>>) = (vec![], vec![]);
    let mut seen = 0;
    let mut next = std::iter::from_fn(|| {
        loop {
            let s = samples.next()?;
            let i = seen;
            seen += 1;
            if let (true, Ok(t)) = (opts.hold_out, &s) {
                if i % 4 == 3 && held.len() < MAX_SELECTION {
                    held.push(t.clone());
                    continue;
                }
                if first.len() < 3 {
                    first.push(t.clone());
                }
            }
            return Some((i, s));
        }
    });
    loop {
        let take = if count == 0 { 1 } else { round };
        let mut batch = Vec::with_capacity(take);
        for (i, s) in (&mut next).take(take) {
            let s = s.map_err(|e| CalibrationError::Sample {
                index: i,
                message: e.to_string(),
            })?;
            batch.push((i, s));
        }
        if batch.is_empty() {
            break;
        }
        let widths: HashMap<ValueId, (Option<f64>, bool)> = stats
            .iter()
            .map(|(&v, s)| (v, (s.width(), s.is_input)))
            .collect();
        let inputs_set: std::collections::HashSet<ValueId> = g.inputs().iter().copied().collect();
        let run =
            |(_, inputs): &(usize, Vec<Tensor>)| -> Result<Vec<(ValueId, Partial)>, trellis_interp::InterpError> {
                let mut parts = Vec::new();
                trellis_interp::run_observed(g, inputs, &mut |v, t| {
                    if t.dtype != DType::F32 {
                        return;
                    }
                    if let Some(x) = t.as_f32() {
                        let (w, is_input) = widths
                            .get(&v)
                            .copied()
                            .unwrap_or((None, inputs_set.contains(&v)));
                        parts.push((v, Partial::of(x, w, is_input, opts)));
                    }
                })?;
                Ok(parts)
            };
        use rayon::prelude::*;
        let results: Vec<_> = batch.par_iter().map(run).collect();
        for ((i, _), r) in batch.iter().zip(results) {
            let parts = r.map_err(|source| CalibrationError::Run { index: *i, source })?;
            for (v, p) in parts {
                stats.entry(v).or_default().merge(p, opts.batch);
            }
            count += 1;
            progress(count);
        }
    }
    if count == 0 {
        return Err(CalibrationError::Empty);
    }
    // the last, partial batch votes too
    for st in stats.values_mut() {
        st.close_batch();
    }
    let held_out = held.len();
    Ok(Calibration {
        values: stats
            .into_iter()
            .map(|(v, s)| (g.value(v).name.clone(), s))
            .collect(),
        samples: count,
        cache: None,
        selection: if held_out > 0 { held } else { first },
        held_out,
        choices: BTreeMap::new(),
    })
}

impl Calibration {
    /// Statistics that say only each value's extremes, as if one batch had shown them:
    /// `(name, min, max, is_graph_input)`. The "diffs" fix position of each value is the
    /// one whose int8 grid just holds its larger magnitude. For tools that need a
    /// quantised graph's structure and not its accuracy (the performance models' checks
    /// against published frame rates).
    pub fn from_extremes(values: impl IntoIterator<Item = (String, f32, f32, bool)>) -> Self {
        let values = values
            .into_iter()
            .map(|(name, min, max, is_input)| {
                let amax = min.abs().max(max.abs()).max(f32::MIN_POSITIVE) as f64;
                let pos = 7 - amax.log2().ceil() as i32;
                let stats = ValueStats {
                    min,
                    max,
                    batches: 1,
                    fix_votes: [(pos, 1)].into(),
                    is_input,
                    ..Default::default()
                };
                (name, stats)
            })
            .collect();
        Calibration {
            values,
            samples: 1,
            ..Default::default()
        }
    }

    /// The range of value `name` by `method` (`percentile` for [`Method::Percentile`]).
    /// The histogram methods choose a symmetric clip `amax` and intersect it with the
    /// observed extremes; "diffs" gives the range its fix position represents.
    pub fn range(&self, name: &str, method: Method, percentile: f64) -> Option<Range> {
        if let Some((m, p, cache)) = &self.cache
            && *m == method
            && *p == percentile.to_bits()
            && let Some(r) = cache.get(name)
        {
            return *r;
        }
        self.compute_range(name, method, percentile)
    }

    /// Computes every value's range by `method` once, in parallel over values (the
    /// histogram searches are the expensive part of calibration); later
    /// [`Calibration::range`] calls read the result.
    pub fn precompute(&mut self, method: Method, percentile: f64) {
        use rayon::prelude::*;
        let names: Vec<&String> = self.values.keys().collect();
        let ranges: BTreeMap<String, Option<Range>> = names
            .par_iter()
            .map(|n| ((*n).clone(), self.compute_range(n, method, percentile)))
            .collect();
        self.cache = Some((method, percentile.to_bits(), ranges));
    }

    fn compute_range(&self, name: &str, method: Method, percentile: f64) -> Option<Range> {
        if method == Method::Auto {
            // a value the selection did not score (it reads nothing): its extremes
            let chosen = self.choices.get(name).copied().unwrap_or(Method::MinMax);
            return self.compute_range(name, chosen, percentile);
        }
        let s = self.values.get(name)?;
        let seen = Range {
            lo: s.min.min(0.0),
            hi: s.max.max(0.0),
        };
        let amax = match method {
            Method::MinMax => return Some(seen),
            Method::Diffs => {
                let fp = self.fix_pos(name)?;
                let step = trellis_ir::pow2(-fp) as f32;
                return Some(Range {
                    lo: -128.0 * step,
                    hi: 127.0 * step,
                });
            }
            Method::Percentile => observers::percentile_amax(&s.histogram, percentile),
            Method::Entropy => observers::entropy_amax(&s.histogram),
            Method::Mse => observers::mse_amax(&s.histogram),
            Method::Auto => unreachable!("resolved above"),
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
                            method: (method == Method::Auto)
                                .then(|| self.choices.get(name).copied())
                                .flatten(),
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
    /// The observer `auto` chose for this value.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub method: Option<Method>,
}
