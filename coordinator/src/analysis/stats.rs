//! Robust statistics over seeds: location and spread, and the Mann–Whitney
//! probability of improvement. Their bootstrap intervals are in
//! `bootstrap`.
//!
//! Pure functions on `f64` slices. Non-finite inputs are the caller's to
//! filter: a diverged or failed run is counted, never averaged.

use serde::{Deserialize, Serialize};

use super::bootstrap::Interval;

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
    fn mann_whitney_by_hand() {
        // Pairs (x, y): 1<2, 1<4, 3>2, 3<4 → 3 of 4.
        assert_eq!(prob_less(&[1.0, 3.0], &[2.0, 4.0]), Some(0.75));
        // Ties count half: (2,2) ½, (2,3) 1 → 1.5 / 2.
        assert_eq!(prob_less(&[2.0], &[2.0, 3.0]), Some(0.75));
        assert_eq!(prob_less(&[5.0, 6.0], &[1.0]), Some(0.0));
        assert_eq!(prob_less(&[], &[1.0]), None);
    }
}
