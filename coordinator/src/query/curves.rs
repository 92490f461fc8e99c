//! Training curves to overlay (a sweep page's "Training curves"): each
//! run's episode returns binned by training step into [`BINS`] equal
//! spans of its budget, so that runs of one sweep line up bin for bin and
//! a curve costs the same however many episodes it had; and the smoothing
//! TensorBoard applies to them ([`smooth`]).

/// Bins per run (our choice): finer than a page's panel shows.
pub const BINS: usize = 100;

/// One run's curve, binned.
#[derive(Debug, Clone, PartialEq)]
pub struct Binned {
    /// Its training budget, in steps.
    pub total: u64,
    /// Per bin that holds an episode, in order: its index, and the mean
    /// return of the episodes that ended in it.
    pub bins: Vec<(usize, f64)>,
}

impl Binned {
    /// The last step of bin `i`.
    pub fn end_step(&self, i: usize) -> u64 {
        (self.total as u128 * (i as u128 + 1) / BINS as u128) as u64
    }
}

/// Bins `episodes` (each its end step, its mean return and how many
/// episodes that mean is of: 1 for a stored record, more for a live
/// curve's point) over a budget of `total` steps. Non-finite returns and
/// empty weights are skipped.
pub fn bin(episodes: impl IntoIterator<Item = (u64, f64, u64)>, total: u64) -> Binned {
    let mut sums = vec![(0.0f64, 0u64); BINS];
    for (step, value, n) in episodes {
        if !value.is_finite() || n == 0 {
            continue;
        }
        // Step s lies in bin ceil(s * BINS / total) - 1: bin i ends at
        // total (i + 1) / BINS.
        let i = (step.max(1) as u128 * BINS as u128).div_ceil(total.max(1) as u128) as usize;
        let i = i.saturating_sub(1).min(BINS - 1);
        sums[i].0 += value * n as f64;
        sums[i].1 += n;
    }
    let bins = sums.iter().enumerate().filter(|(_, (_, n))| *n > 0).map(|(i, (s, n))| (i, s / *n as f64)).collect();
    Binned { total, bins }
}

/// TensorBoard's smoothing of `values` with weight `w` in [0, 1): an
/// exponential moving average, debiased so that its first values are not
/// pulled towards 0 (TensorBoard's `smoothing` slider, 0.6 by default).
pub fn smooth(values: &[f64], w: f64) -> Vec<f64> {
    let (mut last, mut seen) = (0.0, 0i32);
    values
        .iter()
        .map(|&v| {
            last = last * w + (1.0 - w) * v;
            seen = seen.saturating_add(1);
            let debias = 1.0 - w.powi(seen);
            if debias > 0.0 {
                last / debias
            } else {
                v
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episodes_fall_in_the_bin_of_their_end_step_by_hand() {
        // A 1,000-step budget: bins of 10 steps, bin 0 ends at step 10.
        let b = bin([(5, 1.0, 1), (10, 3.0, 1), (11, -1.0, 1), (995, 2.0, 3), (1000, 6.0, 1), (50, f64::NAN, 1)], 1000);
        assert_eq!(b.bins, [(0, 2.0), (1, -1.0), (99, 3.0)], "bin 99: (3 * 2 + 6) / 4");
        assert_eq!((b.end_step(0), b.end_step(99)), (10, 1000));
        // Past the budget (a run's last episode) stays in the last bin.
        assert_eq!(bin([(1200, 1.0, 1)], 1000).bins, [(99, 1.0)]);
        assert_eq!(bin([(0, 1.0, 1)], 0).bins, [(99, 1.0)], "a budget of 0 refuses nothing");
    }

    #[test]
    fn smoothing_is_tensorboards_debiased_moving_average_by_hand() {
        // w 0.5: 2; (0.5 * 1 + 0.5 * 4) / 0.75 = 10/3; (0.5 * 2.5 + 0) / 0.875.
        let s = smooth(&[2.0, 4.0, 0.0], 0.5);
        let want = [2.0, 2.5 / 0.75, 1.25 / 0.875];
        assert!(s.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-12), "{s:?}");
        assert_eq!(smooth(&[1.0, -1.0], 0.0), [1.0, -1.0], "weight 0 leaves them");
    }
}
