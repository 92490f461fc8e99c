//! The percentile bootstrap over seeds: resample the seeds with
//! replacement, recompute each statistic, and read the interval off the
//! resampled statistics' quantiles.
//!
//! A study aggregates 10,000 resamples of 11 metrics and 2 statistics for
//! each weight; this is most of the time a dashboard's first view of a
//! sweep takes. So resamples are computed in blocks, the resamples
//! innermost: the compiler then does several at once per instruction
//! (with AVX2 where the CPU has it). Every resample still adds its terms in
//! the order of the one-at-a-time definition, with no fused multiply-add,
//! so the intervals are bit for bit those of that definition on every CPU;
//! `tests::blocks_give_the_bits_of_one_resample_at_a_time` pins it.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// A two-sided confidence interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Interval {
    /// Lower bound.
    pub lo: f64,
    /// Upper bound.
    pub hi: f64,
}

/// Settings of the percentile bootstrap.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Bootstrap {
    /// Resamples drawn.
    pub reps: usize,
    /// Coverage of the interval, e.g. 0.95.
    pub level: f64,
    /// Seed of the resampling RNG.
    pub seed: u64,
}

impl Default for Bootstrap {
    fn default() -> Self {
        Self { reps: 10_000, level: 0.95, seed: 0 }
    }
}

/// Which statistic a bootstrap estimates.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Estimator {
    /// The mean, as `stats::mean`.
    Mean,
    /// The interquartile mean, as `stats::iqm`.
    Iqm,
}

/// Resamples computed together.
const BLOCK: usize = 256;

impl Bootstrap {
    /// Percentile-bootstrap intervals for several statistics of several
    /// samples that share their units (seeds): each resample draws one set
    /// of seed indices and applies it to every sample, so the intervals of
    /// one `w_j` are computed from the same resampled seeds.
    ///
    /// `samples` must all have the same length `n`; the result has one
    /// interval per `(sample, estimator)`, samples outer. `None` when `n` is 0.
    pub fn intervals(&self, stream: u64, samples: &[&[f64]], estimators: &[Estimator]) -> Option<Vec<Interval>> {
        let n = samples.first()?.len();
        if n == 0 || samples.iter().any(|s| s.len() != n) {
            return None;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        rng.set_stream(stream);
        let reps = self.reps.max(1);
        let mut stats: Vec<Vec<f64>> =
            (0..samples.len() * estimators.len()).map(|_| Vec::with_capacity(reps)).collect();
        // A resample is a count per seed. Each sample's seeds are sorted by
        // value once, so the resample's trimmed mean is a walk over the
        // counts in that order, with no sort per resample.
        let orders = value_orders(samples);
        let mut block = Block { counts: vec![0.0; n * BLOCK], sums: vec![0.0; BLOCK], pos: vec![0.0; BLOCK], len: 0 };
        let mut done = 0;
        while done < reps {
            block.len = BLOCK.min(reps - done);
            // Counts as floats (small integers, exact), so that all the
            // arithmetic of a block is on f64 lanes. They are drawn in the
            // order one resample at a time draws them.
            block.counts.fill(0.0);
            for r in 0..block.len {
                (0..n).for_each(|_| block.counts[rng.random_range(0..n) * BLOCK + r] += 1.0);
            }
            block.statistics(samples, &orders, estimators, &mut stats);
            done += block.len;
        }
        let tail = (1.0 - self.level.clamp(0.0, 1.0)) / 2.0;
        Some(stats.into_iter().map(|s| two_sided(s, tail)).collect())
    }
}

/// Per sample, its indices in ascending order of value.
fn value_orders(samples: &[&[f64]]) -> Vec<Vec<usize>> {
    samples
        .iter()
        .map(|x| {
            let mut o: Vec<usize> = (0..x.len()).collect();
            o.sort_by(|&a, &b| x[a].total_cmp(&x[b]));
            o
        })
        .collect()
}

/// One block of resamples: `counts[i * BLOCK + r]` is how often resample
/// `r` drew seed `i`; `sums` and `pos` are the per-resample working space.
struct Block {
    counts: Vec<f64>,
    sums: Vec<f64>,
    pos: Vec<f64>,
    len: usize,
}

impl Block {
    /// Appends each statistic of the block's resamples to `stats`.
    fn statistics(&mut self, samples: &[&[f64]], orders: &[Vec<usize>], est: &[Estimator], stats: &mut [Vec<f64>]) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, as just checked.
            return unsafe { self.statistics_avx2(samples, orders, est, stats) };
        }
        self.statistics_any(samples, orders, est, stats)
    }

    /// The same code compiled for AVX2: four lanes instead of two. It uses
    /// no FMA, so each lane rounds exactly as the scalar code does.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn statistics_avx2(
        &mut self,
        samples: &[&[f64]],
        orders: &[Vec<usize>],
        est: &[Estimator],
        stats: &mut [Vec<f64>],
    ) {
        self.statistics_any(samples, orders, est, stats)
    }

    #[inline(always)]
    fn statistics_any(&mut self, samples: &[&[f64]], orders: &[Vec<usize>], est: &[Estimator], stats: &mut [Vec<f64>]) {
        let b = self.len;
        for (k, (x, order)) in samples.iter().zip(orders).enumerate() {
            let n = x.len();
            for (e, estimator) in est.iter().enumerate() {
                let (counts, sums, pos) = (&self.counts, &mut self.sums[..b], &mut self.pos[..b]);
                let of = |i: usize| &counts[i * BLOCK..i * BLOCK + b];
                let divisor = match estimator {
                    Estimator::Mean => {
                        mean_sums(x, of, sums);
                        n
                    }
                    Estimator::Iqm => {
                        trimmed_sums(x, order, of, sums, pos);
                        n - 2 * (n / 4)
                    }
                };
                stats[k * est.len() + e].extend(sums.iter().map(|s| s / divisor as f64));
            }
        }
    }
}

/// Per resample `r`, the sum of the multiset holding `x[i]` `counts(i)[r]`
/// times, added in index order from -0.0, as `Iterator::sum` adds.
#[inline(always)]
fn mean_sums<'a>(x: &[f64], counts: impl Fn(usize) -> &'a [f64], sums: &mut [f64]) {
    sums.fill(-0.0);
    for (i, &v) in x.iter().enumerate() {
        sums.iter_mut().zip(counts(i)).for_each(|(s, &c)| *s += v * c);
    }
}

/// Per resample `r`, the sum of the kept positions `[n/4, n - n/4)` of the
/// multiset holding `x[i]` `counts(i)[r]` times, where `order` sorts `x`
/// and each resample's counts add up to `n`: a walk in value order. A value
/// outside the kept positions adds +0.0, which leaves unchanged a sum that
/// starts at +0.0 (such a sum can never become -0.0).
#[inline(always)]
fn trimmed_sums<'a>(
    x: &[f64],
    order: &[usize],
    counts: impl Fn(usize) -> &'a [f64],
    sums: &mut [f64],
    pos: &mut [f64],
) {
    let n = x.len();
    let (cut, end) = ((n / 4) as f64, (n - n / 4) as f64);
    sums.fill(0.0);
    pos.fill(0.0);
    for &i in order {
        let v = x[i];
        for ((s, p), &c) in sums.iter_mut().zip(pos.iter_mut()).zip(counts(i)) {
            let (from, to) = (p.max(cut), (*p + c).min(end));
            *s += if to > from { v * (to - from) } else { 0.0 };
            *p += c;
        }
    }
}

/// The bits of `v` as an integer that orders as [`f64::total_cmp`] orders
/// floats (the same transform), so that selection compares integers.
fn total_key(v: f64) -> i64 {
    let bits = v.to_bits() as i64;
    bits ^ ((((bits >> 63) as u64) >> 1) as i64)
}

fn from_total_key(k: i64) -> f64 {
    f64::from_bits((k ^ ((((k >> 63) as u64) >> 1) as i64)) as u64)
}

/// The `tail` and `1 - tail` quantiles of `v` (type 7, as
/// `stats::quantile_sorted` defines them), the upper one selected within the
/// part that selecting the lower one left above it.
fn two_sided(v: Vec<f64>, tail: f64) -> Interval {
    let mut keys: Vec<i64> = v.into_iter().map(total_key).collect();
    let n = keys.len();
    let index = |q: f64| {
        let h = (n - 1) as f64 * q.clamp(0.0, 1.0);
        (h.floor() as usize, h - h.floor())
    };
    let ((lo, lo_frac), (hi, hi_frac)) = (index(tail), index(1.0 - tail));
    let interpolate = |at: i64, above: &[i64], frac: f64| {
        let at = from_total_key(at);
        match above.iter().min() {
            Some(&next) if frac > 0.0 => at + frac * (from_total_key(next) - at),
            _ => at,
        }
    };
    let (_, &mut at, above) = keys.select_nth_unstable(lo);
    let low = interpolate(at, above, lo_frac);
    let high = if hi > lo {
        let (_, &mut at, above) = above.select_nth_unstable(hi - lo - 1);
        interpolate(at, above, hi_frac)
    } else {
        interpolate(at, above, hi_frac)
    };
    Interval { lo: low, hi: high }
}

#[cfg(test)]
mod tests;
