//! Range observers: from the values a tensor took during calibration to the range its
//! quantiser should cover.
//!
//! * **min-max** — the extremes seen;
//! * **percentile** — the `p`-th percentile of |x| read from the histogram (the left edge
//!   of the first bin whose cumulative share reaches `p`, as NVIDIA's histogram
//!   calibrator reads it);
//! * **entropy** — TensorRT's EntropyCalibration2 ([`entropy_amax`]);
//! * **mse** — the clip that minimises the histogram-weighted squared error of an int8
//!   fake quantiser ([`mse_amax`]);
//! * **diffs** — the Vitis AI search for a power-of-two position ([`diffs_fix_pos`]).
//!
//! The histogram is NVIDIA's: 2048 bins of |x| over [0, max|x|] from the first batch;
//! a later batch with a larger maximum extends it with bins of the same width, so batches
//! merge without revisiting old data.

use serde::{Deserialize, Serialize};
use trellis_ir::Rounding;

/// Elements per parallel task; results are reduced chunk by chunk in order, so they do not
/// depend on the thread count.
pub const CHUNK: usize = 1 << 15;

/// Smallest and largest value of a slice.
pub fn extremes(xs: &[f32]) -> (f32, f32) {
    xs.iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        })
}

/// Bins of the first batch's histogram.
pub const HISTOGRAM_BINS: usize = 2048;
/// First candidate bin of the entropy and MSE searches.
pub const START_BIN: usize = 128;
/// Quantised levels of the entropy search (int8: 2^7).
pub const QUANTIZED_LEVELS: usize = 128;

/// A histogram of |x| with bins of one width starting at 0.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Histogram {
    /// Bin width (0 until the first non-zero batch).
    pub width: f64,
    /// Counts per bin.
    pub counts: Vec<f64>,
}

impl Histogram {
    /// Upper edge of the last bin.
    pub fn max_edge(&self) -> f64 {
        self.width * self.counts.len() as f64
    }

    /// Adds a batch of values.
    pub fn add(&mut self, xs: &[f32]) {
        let amax = xs.iter().fold(0f32, |m, &v| m.max(v.abs())) as f64;
        if self.counts.is_empty() || self.width == 0.0 {
            if amax == 0.0 {
                // Nothing to size the bins by yet: count the zeros in a single bin.
                let zeros = self.counts.first().copied().unwrap_or(0.0);
                self.counts = vec![zeros + xs.len() as f64];
                self.width = 0.0;
                return;
            }
            let carried = self.counts.first().copied().unwrap_or(0.0);
            self.width = amax / HISTOGRAM_BINS as f64;
            self.counts = vec![0.0; HISTOGRAM_BINS];
            self.counts[0] = carried;
        } else if amax > self.max_edge() {
            let bins = (amax / self.width).ceil() as usize;
            self.counts.resize(bins, 0.0);
        }
        let n = self.counts.len();
        let width = self.width;
        let bin = |v: f32| ((v.abs() as f64 / width) as usize).min(n - 1);
        if xs.len() <= CHUNK {
            for &v in xs {
                self.counts[bin(v)] += 1.0;
            }
            return;
        }
        use rayon::prelude::*;
        let parts: Vec<Vec<u32>> = xs
            .par_chunks(CHUNK)
            .map(|c| {
                let mut h = vec![0u32; n];
                for &v in c {
                    h[bin(v)] += 1;
                }
                h
            })
            .collect();
        for p in parts {
            for (dst, c) in self.counts.iter_mut().zip(p) {
                *dst += c as f64;
            }
        }
    }

    /// Adds one batch's [`bin_counts`] (made with this histogram's width; `amax` is the
    /// batch's max |x|): the same result as [`Histogram::add`] on the batch itself.
    pub fn add_counts(&mut self, counts: &[u32], amax: f64) {
        let need = (amax / self.width).ceil() as usize;
        if need > self.counts.len() {
            self.counts.resize(need, 0.0);
        }
        let n = self.counts.len();
        for (i, &c) in counts.iter().enumerate() {
            if c > 0 {
                self.counts[i.min(n - 1)] += c as f64;
            }
        }
    }

    /// Total count.
    pub fn total(&self) -> f64 {
        self.counts.iter().sum()
    }
}

/// Counts of `xs` in bins `⌊|x| / width⌋` (as many bins as the largest index needs).
pub fn bin_counts(xs: &[f32], width: f64) -> Vec<u32> {
    use rayon::prelude::*;
    let bin = |v: f32| (v.abs() as f64 / width) as usize;
    let parts: Vec<Vec<u32>> = xs
        .par_chunks(CHUNK)
        .map(|c| {
            let mut h: Vec<u32> = Vec::new();
            for &v in c {
                let i = bin(v);
                if i >= h.len() {
                    h.resize(i + 1, 0);
                }
                h[i] += 1;
            }
            h
        })
        .collect();
    let n = parts.iter().map(Vec::len).max().unwrap_or(0);
    let mut out = vec![0u32; n];
    for p in parts {
        for (o, c) in out.iter_mut().zip(p) {
            *o += c;
        }
    }
    out
}

/// Left edge of the first bin whose cumulative share reaches `percentile` %.
pub fn percentile_amax(h: &Histogram, percentile: f64) -> f64 {
    let total = h.total();
    if total == 0.0 || h.width == 0.0 {
        return 0.0;
    }
    let target = percentile / 100.0;
    let mut cdf = 0.0;
    for (i, &c) in h.counts.iter().enumerate() {
        cdf += c / total;
        if cdf >= target {
            return i as f64 * h.width;
        }
    }
    h.max_edge()
}

/// TensorRT's EntropyCalibration2 threshold on a histogram of |x|.
///
/// With `bins[0]` replaced by `bins[1]`, for every candidate `i` from 128 to the number
/// of bins: P is the first `i` bins with the mass beyond them folded into bin `i − 1`; Q
/// merges the first `i` bins into 128 levels (bin `j` goes to level `⌊128 j / i⌋`), each
/// level's mass spread evenly over its non-empty bins, empty bins staying empty. The
/// divergence is KL(P‖Q) of the normalised distributions (∞ where Q is empty and P not).
/// The last minimum wins and the threshold is the upper edge of bin `i − 1`, `i · width`.
pub fn entropy_amax(h: &Histogram) -> f64 {
    let n = h.counts.len();
    if n < START_BIN || h.width == 0.0 {
        return h.max_edge();
    }
    let mut bins = h.counts.clone();
    bins[0] = bins[1];
    let total: f64 = bins.iter().sum();
    // Suffix sums: mass at and beyond each bin.
    let mut beyond = vec![0f64; n + 1];
    for j in (0..n).rev() {
        beyond[j] = beyond[j + 1] + bins[j];
    }
    // Prefix sums (exact: counts are integers) give each level's mass and number of
    // non-empty bins in O(1); logarithms of the bins are taken once.
    let mut mass = vec![0f64; n + 1];
    let mut nonempty = vec![0usize; n + 1];
    for j in 0..n {
        mass[j + 1] = mass[j] + bins[j];
        nonempty[j + 1] = nonempty[j] + usize::from(bins[j] != 0.0);
    }
    // KL(P‖Q) = Σ p (ln p − ln q). With p_j = b_j / total for the bins before the last,
    // Σ p_j ln p_j is a prefix sum and Σ p_j ln q_j groups by level (q is constant on a
    // level), so each candidate costs O(levels) instead of O(bins).
    let ln_total = libm::log(total);
    let mut c_prefix = vec![0f64; n + 1];
    let mut p_prefix = vec![0f64; n + 1];
    for j in 0..n {
        let pn = bins[j] / total;
        let c = if bins[j] > 0.0 {
            pn * (libm::log(bins[j]) - ln_total)
        } else {
            0.0
        };
        c_prefix[j + 1] = c_prefix[j] + c;
        p_prefix[j + 1] = p_prefix[j] + pn;
    }
    let mut best = (f64::INFINITY, n);
    let mut ln_q = vec![0f64; QUANTIZED_LEVELS];
    for i in START_BIN..=n {
        // Level k holds bins j with ⌊128 j / i⌋ = k: j from ⌈k i / 128⌉.
        let start = |k: usize| (k * i).div_ceil(QUANTIZED_LEVELS);
        // Q's total is the mass of the first i bins; P's total is everything.
        let ln_q_total = libm::log(mass[i]);
        let last = i - 1;
        let mut kl = c_prefix[last];
        for k in 0..QUANTIZED_LEVELS {
            let (a, b) = (start(k), start(k + 1).min(i));
            let cnt = nonempty[b] - nonempty[a];
            if cnt == 0 {
                ln_q[k] = f64::NEG_INFINITY;
                continue;
            }
            ln_q[k] = libm::log((mass[b] - mass[a]) / cnt as f64) - ln_q_total;
            // p mass of the level's bins before the last one.
            let pm = p_prefix[b.min(last)] - p_prefix[a.min(last)];
            if pm > 0.0 {
                kl -= pm * ln_q[k];
            }
        }
        let outliers = beyond[i];
        // The last bin carries the clipped mass too.
        let last = i - 1;
        let p = bins[last] + outliers;
        if p > 0.0 {
            if bins[last] == 0.0 {
                kl = f64::INFINITY;
            } else {
                let pn = p / total;
                kl += pn * (libm::log(p) - ln_total - ln_q[last * QUANTIZED_LEVELS / i]);
            }
        }
        // `<=` so that the last minimum wins.
        if kl <= best.0 {
            best = (kl, i);
        }
    }
    best.1 as f64 * h.width
}

/// The clip among the bin centres (from bin 128 on) that minimises the count-weighted
/// squared error of symmetric int8 fake quantisation (scale 127/amax, ties to even,
/// clamp to [-128, 127]) of the bin centres; the first minimum wins.
///
/// The bins one level takes form a run (rounding is monotone), so each candidate's error
/// is a sum over its 128 levels of moments of those runs, read from prefix sums of the
/// counts: `Σ m (c − q)²` with `c = (i + ½)·w` and `q` the level's value is
/// `w² Σ m (i − t)²`, `t = q/w − ½`, expanded about the run's first bin so that the terms
/// stay small. With integer counts (every histogram calibration builds) the index moments
/// are exact integers, so a candidate costs 128 levels instead of every occupied bin
/// (a grown histogram has tens of thousands); otherwise the bins are summed one by one.
pub fn mse_amax(h: &Histogram) -> f64 {
    let n = h.counts.len();
    if n <= START_BIN || h.width == 0.0 {
        return h.max_edge();
    }
    let integral = h
        .counts
        .iter()
        .all(|&m| m >= 0.0 && m.fract() == 0.0 && m < (1u64 << 53) as f64);
    let errors = mse_errors(h, integral);
    let centre = |i: usize| (i as f64 + 0.5) * h.width;
    let mut best = (f64::INFINITY, centre(n - 1));
    for (k, &mse) in errors.iter().enumerate() {
        if mse < best.0 {
            best = (mse, centre(START_BIN + k));
        }
    }
    best.1
}

/// The mean squared error of each candidate clip (bin centres from [`START_BIN`] on), by
/// the runs' moments (`by_runs`, integer counts only) or bin by bin.
fn mse_errors(h: &Histogram, by_runs: bool) -> Vec<f64> {
    let n = h.counts.len();
    let w = h.width;
    let centre = |i: usize| (i as f64 + 0.5) * w;
    // Ties-to-even rounding by the 1.5·2^52 trick: exact for |v| < 2^51 (here
    // |v| ≤ 127 · bins / 128), and it vectorises where `round_ties_even` is a call.
    const MAGIC: f64 = 6_755_399_441_055_744.0;
    let level = |c: f64, scale: f64| ((c * scale + MAGIC) - MAGIC).clamp(-128.0, 127.0);
    // Candidates in parallel (a grown histogram has many); each error is summed in a fixed
    // order and the first minimum is taken in candidate order, so the result does not
    // depend on the thread count.
    use rayon::prelude::*;
    if by_runs {
        // prefix sums of m, m·i and m·i² (exact in i128)
        let mut p = vec![[0i128; 3]; n + 1];
        for (i, &m) in h.counts.iter().enumerate() {
            let (m, i2) = (m as i128, i as i128);
            p[i + 1] = [p[i][0] + m, p[i][1] + m * i2, p[i][2] + m * i2 * i2];
        }
        (START_BIN..n)
            .into_par_iter()
            .map(|j| {
                let scale = 127.0 / centre(j);
                let mut err = 0.0;
                let mut a = 0usize;
                for k in 0..=127usize {
                    // the run of level k: bins a..b (the last level takes the rest)
                    let b = if k == 127 {
                        n
                    } else {
                        let next = (k + 1) as f64;
                        let guess = ((next - 0.5) / (scale * w) - 0.5).floor();
                        let mut b = (guess.max(a as f64) as usize).min(n);
                        while b > a && level(centre(b - 1), scale) >= next {
                            b -= 1;
                        }
                        while b < n && level(centre(b), scale) < next {
                            b += 1;
                        }
                        b
                    };
                    if b > a {
                        let (s, e) = (&p[a], &p[b]);
                        let m0 = e[0] - s[0];
                        if m0 > 0 {
                            let a2 = a as i128;
                            // moments about bin a: Σ m (i−a), Σ m (i−a)²
                            let m1 = (e[1] - s[1]) - a2 * m0;
                            let m2 = (e[2] - s[2]) - 2 * a2 * (e[1] - s[1]) + a2 * a2 * m0;
                            let q = k as f64 / scale;
                            let t = q / w - 0.5 - a as f64;
                            let (m0, m1, m2) = (m0 as f64, m1 as f64, m2 as f64);
                            err += w * w * (m2 - 2.0 * t * m1 + t * t * m0);
                        }
                    }
                    a = b;
                    if a == n {
                        break;
                    }
                }
                err / n as f64
            })
            .collect()
    } else {
        // Empty bins add nothing to the error; skip them (most bins of a ReLU output).
        let occupied: Vec<(f64, f64)> = (0..n)
            .filter(|&i| h.counts[i] != 0.0)
            .map(|i| (centre(i), h.counts[i]))
            .collect();
        (START_BIN..n)
            .into_par_iter()
            .map(|j| {
                let scale = 127.0 / centre(j);
                occupied
                    .iter()
                    .map(|&(c, m)| {
                        let q = level(c, scale) / scale;
                        (q - c) * (q - c) * m
                    })
                    .sum::<f64>()
                    / n as f64
            })
            .collect()
    }
}

/// Largest fix position the DPU flow accepts for 8-bit tensors.
pub const MAX_FIX_POS: i32 = 12;

/// The Vitis AI "diffs" search on one batch: with `step = max(min / −128.5, max / 127.5)`
/// the first position that cannot overflow is `fp0 = ⌊log2(1/step)⌋` (18 for an all-zero
/// batch); positions `fp0 .. fp0 + scope` are tried and the one with the least squared
/// error of `clamp(round(x · 2^fp), −128, 127) · 2^−fp` wins (the first on ties). Graph
/// inputs search with `scope` 1, everything else with 5. The result is capped at
/// [`MAX_FIX_POS`].
pub fn diffs_fix_pos(xs: &[f32], scope: i32, rounding: Rounding) -> i32 {
    diffs_batch(&[diffs_part(xs, scope, rounding, 0)], scope)
}

/// How far below its own first position a sample's squared errors are kept, so that a
/// batch whose range is larger finds them: at `fp0 − 8` and below every value of the
/// sample rounds to 0 (`|x · 2^fp| ≤ 127.5 / 256 < 0.5`) and the error is `Σ x²`.
pub const DIFFS_BELOW: i32 = 7;

/// One sample's share of a batch's "diffs" search: its extremes, its squared errors at
/// positions `lo .. lo + errs.len()` (its first position minus the margin asked for,
/// through the last the scope can reach) and `Σ x²`, the error at every coarser position.
#[derive(Clone, Debug, Default)]
pub struct DiffsPart {
    /// Smallest value.
    pub min: f32,
    /// Largest value.
    pub max: f32,
    /// First position of `errs`.
    pub lo: i32,
    /// Squared error at `lo`, `lo + 1`, ….
    pub errs: Vec<f64>,
    /// Σ x² (the error where everything rounds to 0).
    pub sumsq: f64,
}

/// The first position that cannot overflow a range: `⌊log2(1/step)⌋` with `step =
/// max(min / −128.5, max / 127.5)`, 18 for an all-zero range.
fn diffs_fp0(mn: f32, mx: f32) -> i32 {
    let step = (mn as f64 / -128.5).max(mx as f64 / 127.5);
    if step > f32::MIN_POSITIVE as f64 {
        trellis_ir::floor_log2(1.0 / step).unwrap_or(18)
    } else {
        18
    }
}

/// The squared errors of one sample for a batch search with `scope`, kept `below`
/// positions under the sample's own first position.
pub fn diffs_part(xs: &[f32], scope: i32, rounding: Rounding, below: i32) -> DiffsPart {
    use rayon::prelude::*;
    let (mn, mx) = extremes(xs);
    let fp0 = diffs_fp0(mn, mx);
    let lo = fp0 - below.max(0);
    let errs = (lo..fp0 + scope.max(1))
        .map(|fp| {
            let s = trellis_ir::pow2(fp);
            xs.par_chunks(CHUNK)
                .map(|c| {
                    c.iter()
                        .map(|&v| {
                            let v = v as f64;
                            let q = rounding.round(v * s).clamp(-128.0, 127.0) / s;
                            (v - q) * (v - q)
                        })
                        .sum::<f64>()
                })
                .collect::<Vec<f64>>()
                .into_iter()
                .sum()
        })
        .collect();
    let sumsq = if below > 0 {
        xs.par_chunks(CHUNK)
            .map(|c| c.iter().map(|&v| (v as f64) * (v as f64)).sum::<f64>())
            .collect::<Vec<f64>>()
            .into_iter()
            .sum()
    } else {
        0.0
    };
    DiffsPart {
        min: mn,
        max: mx,
        lo,
        errs,
        sumsq,
    }
}

/// A batch's "diffs" position from its samples' parts, as the search over the batch's
/// values at once finds it: the first position from the batch's extremes, the least summed
/// error over the scope (the first on ties), capped at [`MAX_FIX_POS`].
pub fn diffs_batch(parts: &[DiffsPart], scope: i32) -> i32 {
    let mn = parts.iter().map(|p| p.min).fold(f32::INFINITY, f32::min);
    let mx = parts
        .iter()
        .map(|p| p.max)
        .fold(f32::NEG_INFINITY, f32::max);
    let fp0 = diffs_fp0(mn, mx);
    let mut best = (f64::INFINITY, fp0);
    for fp in fp0..fp0 + scope.max(1) {
        let err: f64 = parts
            .iter()
            .map(|p| {
                let k = fp - p.lo;
                if k < 0 {
                    // coarser than the sample's window: all of it rounds to 0
                    p.sumsq
                } else {
                    p.errs.get(k as usize).copied().unwrap_or(f64::INFINITY)
                }
            })
            .sum();
        if err < best.0 {
            best = (err, fp);
        }
    }
    best.1.min(MAX_FIX_POS)
}

/// The most frequent position over batches (Vitis AI's "modal" statistic); ties go to the
/// smaller position, which overflows less.
pub fn modal(votes: &std::collections::BTreeMap<i32, usize>) -> Option<i32> {
    let best = votes.values().copied().max()?;
    votes.iter().find(|(_, c)| **c == best).map(|(fp, _)| *fp)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The run-moment errors equal the bin-by-bin sums (to 1e-9 of the error) and pick
    /// the same clip, on histograms of every shape a calibration grows: sparse, dense,
    /// heavy-tailed, a ReLU's spike at zero, a few occupied bins, grown to 4096 bins.
    #[test]
    fn mse_by_runs_equals_the_bin_by_bin_sum() {
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        for case in 0..60 {
            let n = [2048usize, 2300, 4096][case % 3];
            let mut counts = vec![0.0; n];
            for (i, c) in counts.iter_mut().enumerate() {
                let r = next();
                *c = match case % 5 {
                    // sparse
                    0 => (r % 50 == 0) as u64 as f64 * (r % 1000) as f64,
                    // dense, decaying
                    1 => ((r % 100_000) as f64 * (-(i as f64) / 300.0).exp()).floor(),
                    // heavy tail
                    2 => (1e6 / (1.0 + i as f64).powi(2)).floor() + (r % 3) as f64,
                    // a spike at zero and noise
                    3 => {
                        if i == 0 {
                            1e7
                        } else {
                            (r % 7) as f64
                        }
                    }
                    // a handful of bins
                    _ => (i % (n / 5) == 17) as u64 as f64 * (1 + r % 9) as f64,
                };
            }
            let h = Histogram {
                width: 0.01 + (case as f64) * 0.003,
                counts,
            };
            let (runs, bins) = (mse_errors(&h, true), mse_errors(&h, false));
            for (j, (a, b)) in runs.iter().zip(&bins).enumerate() {
                assert!(
                    (a - b).abs() <= 1e-9 * b.abs().max(1e-300),
                    "case {case}, candidate {j}: {a} vs {b}"
                );
            }
            let argmin = |e: &[f64]| {
                e.iter()
                    .enumerate()
                    .fold(
                        (0, f64::INFINITY),
                        |b, (k, &v)| if v < b.1 { (k, v) } else { b },
                    )
                    .0
            };
            assert_eq!(argmin(&runs), argmin(&bins), "case {case}");
        }
    }

    #[test]
    fn histogram_grows_with_the_same_width() {
        let mut h = Histogram::default();
        h.add(&[0.0, 1.0, -2.0]);
        assert_eq!(h.counts.len(), 2048);
        assert_eq!(h.width, 2.0 / 2048.0);
        assert_eq!(h.counts[0], 1.0);
        assert_eq!(h.counts[1024], 1.0);
        assert_eq!(h.counts[2047], 1.0);
        h.add(&[3.0]);
        assert_eq!(h.counts.len(), 3072);
        assert_eq!(h.counts[3071], 1.0);
        assert_eq!(h.total(), 4.0);
        // Adding precomputed counts gives the same histogram as adding the values.
        let mut a = h.clone();
        let mut b = h.clone();
        let batch = [0.5f32, -3.5, 3.0, 0.0, 2.99];
        a.add(&batch);
        b.add_counts(&bin_counts(&batch, b.width), 3.5);
        assert_eq!(a, b);
    }

    #[test]
    fn percentile_reads_the_left_edge() {
        let mut h = Histogram::default();
        let xs: Vec<f32> = (1..=2048).map(|i| i as f32).collect();
        h.add(&xs);
        // Width 1: value i lands in bin i, the maximum shares the last bin with 2047.
        assert_eq!(percentile_amax(&h, 50.0), 1024.0);
        assert_eq!(percentile_amax(&h, 100.0), 2047.0);
    }

    #[test]
    fn diffs_prefers_saturating_a_lone_outlier() {
        // 10000 values of 0.1 and one of 1.3: the no-overflow position is 6
        // (1/step = 127.5/1.3 = 98 → ⌊log2⌋ = 6). At 6 each 0.1 rounds to 6/64 (error
        // 3.9e-5 each, 0.39 in all); at 7 to 13/128 (2.4e-6 each, 0.024) while the outlier
        // clips to 127/128 (0.095): 7 wins. At 8 the outlier costs 0.65.
        let mut xs = vec![0.1f32; 10_000];
        xs.push(1.3);
        assert_eq!(diffs_fix_pos(&xs, 5, Rounding::HalfUp), 7);
        assert_eq!(diffs_fix_pos(&xs, 1, Rounding::HalfUp), 6);
        assert_eq!(diffs_fix_pos(&[0.0; 4], 5, Rounding::HalfUp), 12);
        let mut votes = std::collections::BTreeMap::new();
        votes.insert(5, 2);
        votes.insert(4, 2);
        votes.insert(6, 1);
        assert_eq!(modal(&votes), Some(4));
    }
}
