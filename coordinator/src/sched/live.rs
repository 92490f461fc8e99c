//! Each running job's live training curve, from the episodes its heartbeats
//! deliver: kept in memory only and bounded, whatever the run's length, by
//! averaging neighbouring points in pairs whenever it grows past
//! [`MAX_POINTS`]. The records stored with the result replace it once the
//! run has succeeded; a coordinator restart starts it afresh.

use std::collections::VecDeque;

use crate::error::CoordError;

/// Most points a live curve keeps.
pub const MAX_POINTS: usize = 1024;

/// Episodes in the recent return: the moving average of the figures
/// (`output::plot::SMOOTHING`).
pub const RECENT: usize = 50;

/// One training episode as a heartbeat delivers it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeEnd {
    /// The training step at which it ended.
    pub end_step: u64,
    /// Its return.
    pub episode_return: f64,
}

/// One point of a live curve: the mean of `episodes` episodes from `first`
/// on (consecutive, unless a gap fell inside it).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Point {
    /// The number (1-based) of its first episode.
    pub first: u64,
    /// How many episodes it averages.
    pub episodes: u64,
    /// The training step at which its last episode ended.
    pub end_step: u64,
    /// Their mean return.
    pub mean_return: f64,
}

/// A job's live curve.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LiveCurve {
    points: Vec<Point>,
    /// Episodes per point (a power of two).
    width: u64,
    /// The last episode taken in (0 before any).
    last: u64,
    /// The newest returns, for [`LiveCurve::recent_return`].
    recent: VecDeque<f64>,
}

impl LiveCurve {
    /// Takes in `episodes`, the first of which is episode number `first`
    /// (1-based). Episodes it has already are skipped: a resumed attempt
    /// replays them bit for bit. A gap (episodes no heartbeat delivered, as
    /// from workers that sent only the newest) starts a new point.
    pub fn add(&mut self, first: u64, episodes: &[EpisodeEnd]) {
        for (n, e) in (first..).zip(episodes) {
            if n <= self.last {
                continue;
            }
            self.take(n, e);
        }
    }

    fn take(&mut self, n: u64, e: &EpisodeEnd) {
        self.width = self.width.max(1);
        let contiguous = n == self.last + 1;
        match self.points.last_mut() {
            Some(p) if contiguous && p.episodes < self.width => {
                let k = p.episodes as f64;
                p.mean_return = (p.mean_return * k + e.episode_return) / (k + 1.0);
                p.episodes += 1;
                p.end_step = e.end_step;
            }
            _ => self.points.push(Point { first: n, episodes: 1, end_step: e.end_step, mean_return: e.episode_return }),
        }
        self.last = n;
        if !contiguous {
            self.recent.clear();
        }
        self.recent.push_back(e.episode_return);
        if self.recent.len() > RECENT {
            self.recent.pop_front();
        }
        if self.points.len() > MAX_POINTS {
            self.halve();
        }
    }

    /// Averages neighbours in pairs, doubling the width: the curve halves
    /// even where gaps separate its points.
    fn halve(&mut self) {
        self.width = self.width.saturating_mul(2);
        self.points = self
            .points
            .chunks(2)
            .map(|pair| {
                let (q, Some(p)) = (pair[0], pair.get(1)) else { return pair[0] };
                let (a, b) = (q.episodes as f64, p.episodes as f64);
                Point {
                    first: q.first,
                    episodes: q.episodes + p.episodes,
                    end_step: p.end_step,
                    mean_return: (q.mean_return * a + p.mean_return * b) / (a + b),
                }
            })
            .collect();
    }

    /// Its points, oldest first.
    pub fn points(&self) -> &[Point] {
        &self.points
    }

    /// The number of the last episode taken in (0 before any): the
    /// heartbeat's answer, from which the worker sends on.
    pub fn episodes(&self) -> u64 {
        self.last
    }

    /// The curve that heartbeats delivering every one of `episodes` draw:
    /// that of a run's stored records, which a live curve equals when no
    /// episode was left out.
    pub fn of(episodes: impl IntoIterator<Item = EpisodeEnd>) -> Self {
        let mut c = Self::default();
        for (n, e) in (1..).zip(episodes) {
            c.take(n, &e);
        }
        c
    }

    /// The mean return of the newest [`RECENT`] contiguous episodes.
    pub fn recent_return(&self) -> Option<f64> {
        (!self.recent.is_empty()).then(|| self.recent.iter().sum::<f64>() / self.recent.len() as f64)
    }
}

/// Checks a heartbeat's episodes, numbered from `first` on, before
/// anything of them is kept: none past the `episodes` finished, in step
/// order within the run's training budget, with finite returns.
pub fn check(episodes: u64, first: u64, recent: &[EpisodeEnd], train_steps: u64) -> Result<(), CoordError> {
    let refuse = |reason: String| CoordError::Invalid { field: "leases.recent_episodes".into(), reason };
    let last = first.saturating_add(recent.len() as u64).saturating_sub(1);
    if !recent.is_empty() && (first == 0 || last > episodes) {
        return Err(refuse(format!("{} episodes from number {first}, but only {episodes} finished", recent.len())));
    }
    let mut before = 0;
    for e in recent {
        if !e.episode_return.is_finite() {
            return Err(refuse(format!("return {} is not finite", e.episode_return)));
        }
        if e.end_step <= before || e.end_step > train_steps {
            return Err(refuse(format!("end step {} out of order or past {train_steps} training steps", e.end_step)));
        }
        before = e.end_step;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn eps(range: std::ops::RangeInclusive<u64>) -> Vec<EpisodeEnd> {
        range.map(|n| EpisodeEnd { end_step: 10 * n, episode_return: n as f64 }).collect()
    }

    #[test]
    fn duplicates_are_skipped_and_a_gap_starts_a_new_point() {
        let mut c = LiveCurve::default();
        c.add(1, &eps(1..=3));
        c.add(2, &eps(2..=4)); // 2 and 3 again: a resumed attempt's replay
        c.add(7, &eps(7..=8)); // 5 and 6 were never delivered
        let got: Vec<(u64, u64, u64, f64)> =
            c.points().iter().map(|p| (p.first, p.episodes, p.end_step, p.mean_return)).collect();
        assert_eq!(
            got,
            [(1, 1, 10, 1.0), (2, 1, 20, 2.0), (3, 1, 30, 3.0), (4, 1, 40, 4.0), (7, 1, 70, 7.0), (8, 1, 80, 8.0)]
        );
        // After the gap, only the contiguous newest count: (7 + 8) / 2.
        assert_eq!(c.recent_return(), Some(7.5));
    }

    #[test]
    fn a_long_run_stays_bounded_and_keeps_its_mean() {
        let mut c = LiveCurve::default();
        let n = 10 * MAX_POINTS as u64 + 7;
        for chunk in eps(1..=n).chunks(200) {
            c.add(chunk[0].end_step / 10, chunk);
        }
        let pts = c.points();
        assert!(pts.len() <= MAX_POINTS && pts.len() > MAX_POINTS / 2, "{} points", pts.len());
        // Every episode is in exactly one point, in order.
        assert_eq!(pts.iter().map(|p| p.episodes).sum::<u64>(), n);
        assert!(pts.windows(2).all(|w| w[0].first + w[0].episodes == w[1].first));
        // Return n at episode n: the mean of a point is its middle episode.
        let p = pts[3];
        assert_eq!(p.mean_return, (2 * p.first + p.episodes - 1) as f64 / 2.0);
        assert_eq!(pts.last().unwrap().end_step, 10 * n);
        // The newest 50 returns are n-49 ..= n: their mean is n - 24.5.
        assert_eq!(c.recent_return(), Some(n as f64 - 24.5));
        // Delivered in other pieces (and some twice), the same curve as the
        // stored records draw, point for point.
        let mut d = LiveCurve::default();
        let all = eps(1..=n);
        let mut at = 0;
        for len in [1usize, 4096, 3, 700].iter().cycle() {
            if at >= all.len() {
                break;
            }
            let to = (at + len).min(all.len());
            d.add(at as u64 + 1, &all[at..to]);
            let back = at.saturating_sub(2);
            d.add(back as u64 + 1, &all[back..to]);
            at = to;
        }
        assert_eq!(d, LiveCurve::of(all.iter().copied()));
        assert_eq!((d.episodes(), d.points()), (n, c.points()));
    }

    #[test]
    fn implausible_episodes_are_refused() {
        assert!(check(3, 1, &eps(1..=3), 30).is_ok());
        assert!(check(5, 2, &eps(2..=4), 40).is_ok(), "the oldest undelivered, more finished since");
        assert!(check(2, 1, &eps(1..=3), 30).unwrap_err().to_string().contains("only 2 finished"));
        assert!(check(3, 2, &eps(2..=4), 40).unwrap_err().to_string().contains("from number 2"));
        assert!(check(3, 0, &eps(1..=3), 30).is_err(), "numbers start at 1");
        assert!(check(3, 1, &eps(1..=3), 29).is_err(), "past the budget");
        let mut back = eps(1..=3);
        back.swap(0, 2);
        assert!(check(3, 1, &back, 30).is_err(), "out of order");
        let nan = [EpisodeEnd { end_step: 1, episode_return: f64::NAN }];
        assert!(check(1, 1, &nan, 30).unwrap_err().to_string().contains("not finite"));
    }
}
