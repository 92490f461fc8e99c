//! Robust statistics over seeds: location and spread, the percentile
//! bootstrap, and the Mann–Whitney probability of improvement.
//!
//! Pure functions on `f64` slices. Non-finite inputs are the caller's to
//! filter: a diverged or failed run is counted, never averaged.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// The arithmetic mean; `None` for an empty sample.
pub fn mean(x: &[f64]) -> Option<f64> {
    (!x.is_empty()).then(|| x.iter().sum::<f64>() / x.len() as f64)
}

/// The sample standard deviation (divisor `n - 1`); `None` below two values.
pub fn std(x: &[f64]) -> Option<f64> {
    let m = mean(x)?;
    (x.len() >= 2).then(|| (x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (x.len() - 1) as f64).sqrt())
}

fn sorted(x: &[f64]) -> Vec<f64> {
    let mut s = x.to_vec();
    s.sort_by(f64::total_cmp);
    s
}

/// The median (the mean of the two middle values for an even count).
pub fn median(x: &[f64]) -> Option<f64> {
    quantile_sorted(&sorted(x), 0.5)
}

/// The `q`-quantile of an ascending sample by linear interpolation between
/// order statistics (Hyndman and Fan's type 7, NumPy's default).
pub fn quantile_sorted(s: &[f64], q: f64) -> Option<f64> {
    if s.is_empty() {
        return None;
    }
    let h = (s.len() - 1) as f64 * q.clamp(0.0, 1.0);
    let (lo, frac) = (h.floor() as usize, h - h.floor());
    Some(match s.get(lo + 1) {
        Some(next) if frac > 0.0 => s[lo] + frac * (next - s[lo]),
        _ => s[lo],
    })
}

/// The interquartile mean: the 25% trimmed mean, cutting `floor(n / 4)`
/// values from each end (the convention of SciPy's `trim_mean(x, 0.25)`, used
/// by rliable). For `n < 4` nothing is cut and it equals the mean.
pub fn iqm(x: &[f64]) -> Option<f64> {
    let mut s = x.to_vec();
    iqm_in_place(&mut s)
}

fn iqm_in_place(s: &mut [f64]) -> Option<f64> {
    s.sort_unstable_by(f64::total_cmp);
    let cut = s.len() / 4;
    mean(&s[cut..s.len() - cut])
}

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
    /// [`mean`].
    Mean,
    /// [`iqm`].
    Iqm,
}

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
        let mut stats = vec![Vec::with_capacity(reps); samples.len() * estimators.len()];
        // A resample is a count per seed. Each sample's seeds are sorted by
        // value once, so the resample's trimmed mean is a linear walk over
        // the counts in that order, with no sort per resample.
        let orders: Vec<Vec<usize>> = samples
            .iter()
            .map(|x| {
                let mut o: Vec<usize> = (0..n).collect();
                o.sort_by(|&a, &b| x[a].total_cmp(&x[b]));
                o
            })
            .collect();
        let mut counts = vec![0usize; n];
        for _ in 0..reps {
            counts.iter_mut().for_each(|c| *c = 0);
            (0..n).for_each(|_| counts[rng.random_range(0..n)] += 1);
            for (k, (x, order)) in samples.iter().zip(&orders).enumerate() {
                for (e, est) in estimators.iter().enumerate() {
                    let v = match est {
                        Estimator::Mean => x.iter().zip(&counts).map(|(v, &c)| v * c as f64).sum::<f64>() / n as f64,
                        Estimator::Iqm => iqm_of_counts(x, order, &counts),
                    };
                    stats[k * estimators.len() + e].push(v);
                }
            }
        }
        let tail = (1.0 - self.level.clamp(0.0, 1.0)) / 2.0;
        Some(
            stats
                .into_iter()
                .map(|mut s| Interval { lo: quantile_select(&mut s, tail), hi: quantile_select(&mut s, 1.0 - tail) })
                .collect(),
        )
    }
}

/// The IQM of the multiset holding `x[i]` `counts[i]` times, where `order`
/// sorts `x` and the counts add up to `x.len()`: a walk in value order that
/// keeps the positions `[n/4, n - n/4)`.
fn iqm_of_counts(x: &[f64], order: &[usize], counts: &[usize]) -> f64 {
    let n = x.len();
    let (cut, keep) = (n / 4, n - 2 * (n / 4));
    let (mut pos, mut sum) = (0, 0.0);
    for &i in order {
        let (from, to) = (pos.max(cut), (pos + counts[i]).min(cut + keep));
        if to > from {
            sum += x[i] * (to - from) as f64;
        }
        pos += counts[i];
    }
    sum / keep as f64
}

/// [`quantile_sorted`] of an unsorted sample in linear time: selects the two
/// order statistics it interpolates between (reordering `v`).
pub fn quantile_select(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let h = (v.len() - 1) as f64 * q.clamp(0.0, 1.0);
    let (lo, frac) = (h.floor() as usize, h - h.floor());
    let (_, &mut at, above) = v.select_nth_unstable_by(lo, f64::total_cmp);
    match above.iter().copied().min_by(f64::total_cmp) {
        Some(next) if frac > 0.0 => at + frac * (next - at),
        _ => at,
    }
}

/// The Mann–Whitney probability of improvement `P(X < Y) + ½ P(X = Y)` over
/// all pairs of `x` and `y`; `None` if either is empty. Below 0.5 means `X`
/// tends to be larger.
pub fn prob_less(x: &[f64], y: &[f64]) -> Option<f64> {
    if x.is_empty() || y.is_empty() {
        return None;
    }
    let score: f64 = x
        .iter()
        .flat_map(|a| {
            y.iter().map(move |b| match a.total_cmp(b) {
                std::cmp::Ordering::Less => 1.0,
                std::cmp::Ordering::Equal => 0.5,
                std::cmp::Ordering::Greater => 0.0,
            })
        })
        .sum();
    Some(score / (x.len() * y.len()) as f64)
}

/// Location and spread of one metric over seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Seeds in the sample.
    pub n: usize,
    /// Mean.
    pub mean: f64,
    /// Median.
    pub median: f64,
    /// Interquartile mean.
    pub iqm: f64,
    /// Sample standard deviation; `None` for one seed.
    pub std: Option<f64>,
    /// Smallest value.
    pub min: f64,
    /// Largest value.
    pub max: f64,
    /// Bootstrap interval of the mean.
    pub mean_ci: Interval,
    /// Bootstrap interval of the IQM.
    pub iqm_ci: Interval,
}

impl Summary {
    /// The summary of a non-empty sample, with intervals computed elsewhere.
    pub fn of(x: &[f64], mean_ci: Interval, iqm_ci: Interval) -> Option<Self> {
        let s = sorted(x);
        Some(Self {
            n: x.len(),
            mean: mean(x)?,
            median: quantile_sorted(&s, 0.5)?,
            iqm: iqm(x)?,
            std: std(x),
            min: *s.first()?,
            max: *s.last()?,
            mean_ci,
            iqm_ci,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn location_and_spread_by_hand() {
        let x = [4.0, 1.0, 3.0, 2.0];
        assert_eq!(mean(&x), Some(2.5));
        assert_eq!(median(&x), Some(2.5));
        assert_eq!(median(&[5.0, 1.0, 3.0]), Some(3.0));
        // Deviations ±1.5, ±0.5: (2.25 + 0.25) * 2 / 3.
        assert!((std(&x).unwrap() - (5.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!(std(&[1.0]), None);
        assert_eq!(mean(&[]), None);
        // Type 7: h = 3 * 0.25 = 0.75 between 1 and 2.
        assert_eq!(quantile_sorted(&[1.0, 2.0, 3.0, 4.0], 0.25), Some(1.75));
        for q in [0.0, 0.025, 0.25, 0.5, 0.9, 0.975, 1.0] {
            let mut v = vec![4.0, 1.0, 9.0, 3.0, 3.0, 7.0, 0.5];
            let want = quantile_sorted(&sorted(&v), q).unwrap();
            assert_eq!(quantile_select(&mut v, q), want, "q = {q}");
        }
    }

    #[test]
    fn iqm_cuts_a_quarter_from_each_end() {
        // n = 8: cut 2 each side, mean of 3, 4, 5, 6.
        assert_eq!(iqm(&[100.0, 1.0, 7.0, 2.0, 3.0, 4.0, 5.0, 6.0]), Some(4.5));
        // n = 10: sorted -50, 1, 2, ..., 8, 99; cut -50, 1 and 8, 99; the
        // middle six 2..=7 average 4.5.
        assert_eq!(iqm(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, -50.0, 99.0]), Some(4.5));
        // n = 3: nothing cut.
        assert_eq!(iqm(&[0.0, 0.0, 9.0]), Some(3.0));
        // n = 5: cut 1 each side.
        assert_eq!(iqm(&[10.0, 0.0, 1.0, 2.0, 3.0]), Some(2.0));
    }

    #[test]
    fn percentile_bootstrap_on_a_tiny_sample() {
        // Resampling {0, 1} twice gives means 0, 0.5, 1 with probabilities
        // 1/4, 1/2, 1/4. With 10,000 resamples the 2.5% and 97.5% quantiles
        // fall inside the blocks of zeros and ones, so the interval is [0, 1];
        // at the 40% level the quantiles 30% and 70% fall in the 0.5 block.
        let b = Bootstrap { reps: 10_000, level: 0.95, seed: 7 };
        let x = [0.0, 1.0];
        let ci = b.intervals(0, &[&x], &[Estimator::Mean]).unwrap();
        assert_eq!(ci, vec![Interval { lo: 0.0, hi: 1.0 }]);
        let narrow = Bootstrap { level: 0.4, ..b }.intervals(0, &[&x], &[Estimator::Mean]).unwrap();
        assert_eq!(narrow, vec![Interval { lo: 0.5, hi: 0.5 }]);
        // A constant sample has a degenerate interval.
        let c = b.intervals(1, &[&[3.0, 3.0, 3.0]], &[Estimator::Mean, Estimator::Iqm]).unwrap();
        assert_eq!(c, vec![Interval { lo: 3.0, hi: 3.0 }; 2]);
    }

    #[test]
    fn bootstrap_is_seeded_and_shares_resamples() {
        let b = Bootstrap { reps: 2_000, level: 0.95, seed: 3 };
        let x = [0.1, 0.5, 0.2, 0.9, 0.4];
        let y: Vec<f64> = x.iter().map(|v| 2.0 * v + 1.0).collect();
        let a = b.intervals(5, &[&x, &y], &[Estimator::Mean, Estimator::Iqm]).unwrap();
        assert_eq!(a, b.intervals(5, &[&x, &y], &[Estimator::Mean, Estimator::Iqm]).unwrap());
        // The same resamples: y's interval is x's mapped through 2v + 1.
        assert!((a[2].lo - (2.0 * a[0].lo + 1.0)).abs() < 1e-12);
        assert!((a[3].hi - (2.0 * a[1].hi + 1.0)).abs() < 1e-12);
        assert!(a[0].lo <= mean(&x).unwrap() && mean(&x).unwrap() <= a[0].hi);
        assert_ne!(a, b.intervals(6, &[&x, &y], &[Estimator::Mean, Estimator::Iqm]).unwrap());
        assert_eq!(b.intervals(0, &[&x, &[1.0]], &[Estimator::Mean]), None);
    }

    #[test]
    fn iqm_of_counts_equals_the_iqm_of_the_resample() {
        let x: [f64; 9] = [5.0, -1.0, 3.0, 3.0, 8.0, 0.5, 2.0, 9.0, 4.0];
        let mut order: Vec<usize> = (0..x.len()).collect();
        order.sort_by(|&a, &b| x[a].total_cmp(&x[b]));
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for _ in 0..200 {
            let mut counts = vec![0; x.len()];
            (0..x.len()).for_each(|_| counts[rng.random_range(0..x.len())] += 1);
            let resample: Vec<f64> =
                counts.iter().enumerate().flat_map(|(i, &c)| std::iter::repeat_n(x[i], c)).collect();
            let (a, b) = (iqm_of_counts(&x, &order, &counts), iqm(&resample).unwrap());
            assert!((a - b).abs() < 1e-12, "{counts:?}: {a} vs {b}");
        }
    }

    #[test]
    fn mann_whitney_by_hand() {
        // Pairs (x, y): 1<2, 1<4, 3>2, 3<4 → 3 of 4.
        assert_eq!(prob_less(&[1.0, 3.0], &[2.0, 4.0]), Some(0.75));
        // Ties count half: (2,2) ½, (2,3) 1 → 1.5 / 2.
        assert_eq!(prob_less(&[2.0], &[2.0, 3.0]), Some(0.75));
        assert_eq!(prob_less(&[5.0, 6.0], &[1.0]), Some(0.0));
        assert_eq!(prob_less(&[], &[1.0]), None);
    }
}
