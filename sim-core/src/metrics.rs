//! Test metrics (spec section 8): per episode, then per run.
//!
//! [`EpisodeAccumulator`] is fed one step at a time by the env and closes
//! into an [`EpisodeMetrics`]; [`RunMetrics`] folds episodes into the
//! section 8 rates and averages of a whole test run.

use serde::{Deserialize, Serialize};

use crate::reward::Outcome;

/// Which side of its first follower the merging vehicle merged on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MergeSide {
    /// Ahead of the vehicle that was `f1` when the episode began.
    Ahead,
    /// Behind it.
    Behind,
}

/// Running sums of one episode.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeAccumulator {
    steps: u32,
    sum_abs_jerk: f64,
    sum_abs_accel: f64,
    sum_speed: f64,
    episode_return: f64,
    order_changes: u32,
    merge: Option<MergeSide>,
}

/// The section 8 metrics of one episode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMetrics {
    /// How it ended.
    pub outcome: Outcome,
    /// Control steps taken.
    pub steps: u32,
    /// Mean |jerk| over the steps, m/s³.
    pub mean_abs_jerk: f64,
    /// Mean |a| over the steps, m/s².
    pub mean_abs_accel: f64,
    /// Mean speed over the steps (after each step), m/s.
    pub mean_speed: f64,
    /// Side of the first follower at the merge point; `None` if the episode
    /// ended before the merge point.
    pub merge: Option<MergeSide>,
    /// Times the order relative to main-road vehicles changed.
    pub order_changes: u32,
    /// Undiscounted sum of rewards.
    pub episode_return: f64,
}

impl EpisodeAccumulator {
    /// Adds one control step: applied acceleration, jerk, speed after the
    /// step, reward, and the order changes that happened in the step.
    pub fn record(&mut self, accel: f64, jerk: f64, speed: f64, reward: f64, order_changes: u32) {
        self.steps += 1;
        self.sum_abs_accel += accel.abs();
        self.sum_abs_jerk += jerk.abs();
        self.sum_speed += speed;
        self.episode_return += reward;
        self.order_changes += order_changes;
    }

    /// Records the side of the first follower at the merge point; only the
    /// first call counts.
    pub fn merged(&mut self, side: MergeSide) {
        self.merge.get_or_insert(side);
    }

    /// Control steps recorded so far.
    pub fn steps(&self) -> u32 {
        self.steps
    }

    /// Closes the episode.
    pub fn finish(&self, outcome: Outcome) -> EpisodeMetrics {
        let n = f64::from(self.steps.max(1));
        EpisodeMetrics {
            outcome,
            steps: self.steps,
            mean_abs_jerk: self.sum_abs_jerk / n,
            mean_abs_accel: self.sum_abs_accel / n,
            mean_speed: self.sum_speed / n,
            merge: self.merge,
            order_changes: self.order_changes,
            episode_return: self.episode_return,
        }
    }
}

/// Section 8 metrics of a run, folded over its test episodes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct RunMetrics {
    /// Episodes folded in.
    pub episodes: u64,
    /// Collisions / episodes.
    pub collision_rate: f64,
    /// Successes / episodes.
    pub success_rate: f64,
    /// Stops / episodes.
    pub stop_rate: f64,
    /// Timeouts / episodes.
    pub timeout_rate: f64,
    /// Mean over episodes of each episode's mean |jerk|, m/s³.
    pub avg_jerk: f64,
    /// Mean over episodes of each episode's mean |a|, m/s².
    pub avg_accel: f64,
    /// Mean over episodes of each episode's mean speed, m/s.
    pub avg_velocity: f64,
    /// Share of episodes that merged ahead of the first follower.
    pub merge_ahead_rate: f64,
    /// Share of episodes that merged behind it.
    pub merge_behind_rate: f64,
    /// Share of episodes whose order changed more than once.
    pub multi_order_change_rate: f64,
    /// Mean undiscounted return.
    pub avg_return: f64,
}

/// Sums behind [`RunMetrics`]; serialisable so a test run can be resumed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct RunAccumulator {
    episodes: u64,
    collisions: u64,
    successes: u64,
    stops: u64,
    timeouts: u64,
    ahead: u64,
    behind: u64,
    multi_order_changes: u64,
    sum_jerk: f64,
    sum_accel: f64,
    sum_speed: f64,
    sum_return: f64,
}

impl RunAccumulator {
    /// Folds in one episode.
    pub fn add(&mut self, e: &EpisodeMetrics) {
        self.episodes += 1;
        match e.outcome {
            Outcome::Collision => self.collisions += 1,
            Outcome::Success => self.successes += 1,
            Outcome::Stop => self.stops += 1,
            Outcome::Timeout => self.timeouts += 1,
        }
        match e.merge {
            Some(MergeSide::Ahead) => self.ahead += 1,
            Some(MergeSide::Behind) => self.behind += 1,
            None => {}
        }
        if e.order_changes > 1 {
            self.multi_order_changes += 1;
        }
        self.sum_jerk += e.mean_abs_jerk;
        self.sum_accel += e.mean_abs_accel;
        self.sum_speed += e.mean_speed;
        self.sum_return += e.episode_return;
    }

    /// The rates and averages so far (all zero before the first episode).
    pub fn metrics(&self) -> RunMetrics {
        let n = self.episodes.max(1) as f64;
        let rate = |k: u64| k as f64 / n;
        RunMetrics {
            episodes: self.episodes,
            collision_rate: rate(self.collisions),
            success_rate: rate(self.successes),
            stop_rate: rate(self.stops),
            timeout_rate: rate(self.timeouts),
            avg_jerk: self.sum_jerk / n,
            avg_accel: self.sum_accel / n,
            avg_velocity: self.sum_speed / n,
            merge_ahead_rate: rate(self.ahead),
            merge_behind_rate: rate(self.behind),
            multi_order_change_rate: rate(self.multi_order_changes),
            avg_return: self.sum_return / n,
        }
    }
}

/// One section 8 metric of a run: its name (as in JSON, CSV and on the
/// command line), how people read it, its unit, and how to read it from
/// [`RunMetrics`]. [`METRICS`] is the one list every output uses.
#[derive(Debug, Clone, Copy)]
pub struct Metric {
    /// Field name in [`RunMetrics`] and in every output.
    pub name: &'static str,
    /// Words for axis labels.
    pub label: &'static str,
    /// Unit, empty for rates.
    pub unit: &'static str,
    /// Reads it from a run.
    pub read: fn(&RunMetrics) -> f64,
}

impl Metric {
    /// `label (unit)`, or the label alone when there is no unit.
    pub fn axis_label(&self) -> String {
        if self.unit.is_empty() {
            self.label.to_owned()
        } else {
            format!("{} ({})", self.label, self.unit)
        }
    }
}

/// Every per-run metric, in [`RunMetrics`] field order (`episodes` is a
/// count, not a metric, and is not listed).
pub const METRICS: [Metric; 11] = [
    Metric { name: "collision_rate", label: "collision rate", unit: "", read: |m| m.collision_rate },
    Metric { name: "success_rate", label: "success rate", unit: "", read: |m| m.success_rate },
    Metric { name: "stop_rate", label: "stop rate", unit: "", read: |m| m.stop_rate },
    Metric { name: "timeout_rate", label: "timeout rate", unit: "", read: |m| m.timeout_rate },
    Metric { name: "avg_jerk", label: "average |jerk|", unit: "m/s³", read: |m| m.avg_jerk },
    Metric { name: "avg_accel", label: "average |a|", unit: "m/s²", read: |m| m.avg_accel },
    Metric { name: "avg_velocity", label: "average speed", unit: "m/s", read: |m| m.avg_velocity },
    Metric { name: "merge_ahead_rate", label: "merge-ahead rate", unit: "", read: |m| m.merge_ahead_rate },
    Metric { name: "merge_behind_rate", label: "merge-behind rate", unit: "", read: |m| m.merge_behind_rate },
    Metric {
        name: "multi_order_change_rate",
        label: "order changed more than once",
        unit: "",
        read: |m| m.multi_order_change_rate,
    },
    Metric { name: "avg_return", label: "average return", unit: "", read: |m| m.avg_return },
];

/// The metric called `name`.
pub fn metric(name: &str) -> Option<&'static Metric> {
    METRICS.iter().find(|m| m.name == name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episode_means_by_hand() {
        let mut acc = EpisodeAccumulator::default();
        // a: 1, -1, 0.5; jerk from a_0 = 0: 10, -20, 15; v: 20, 19.9, 19.95.
        acc.record(1.0, 10.0, 20.0, -0.1, 0);
        acc.record(-1.0, -20.0, 19.9, -0.2, 1);
        acc.merged(MergeSide::Behind);
        acc.merged(MergeSide::Ahead);
        acc.record(0.5, 15.0, 19.95, 1.0, 1);
        let e = acc.finish(Outcome::Success);
        assert_eq!(e.steps, 3);
        assert!((e.mean_abs_jerk - 15.0).abs() < 1e-12);
        assert!((e.mean_abs_accel - 2.5 / 3.0).abs() < 1e-12);
        assert!((e.mean_speed - 59.85 / 3.0).abs() < 1e-12);
        assert!((e.episode_return - 0.7).abs() < 1e-12);
        assert_eq!((e.merge, e.order_changes), (Some(MergeSide::Behind), 2));
    }

    #[test]
    fn run_rates_by_hand() {
        let ep = |outcome, merge, order_changes, jerk| EpisodeMetrics {
            outcome,
            steps: 80,
            mean_abs_jerk: jerk,
            mean_abs_accel: 1.0,
            mean_speed: 25.0,
            merge,
            order_changes,
            episode_return: 0.5,
        };
        let mut run = RunAccumulator::default();
        run.add(&ep(Outcome::Success, Some(MergeSide::Ahead), 0, 1.0));
        run.add(&ep(Outcome::Collision, Some(MergeSide::Behind), 2, 2.0));
        run.add(&ep(Outcome::Stop, None, 0, 3.0));
        run.add(&ep(Outcome::Success, Some(MergeSide::Ahead), 1, 6.0));
        let m = run.metrics();
        assert_eq!(m.episodes, 4);
        assert_eq!((m.collision_rate, m.success_rate, m.stop_rate, m.timeout_rate), (0.25, 0.5, 0.25, 0.0));
        assert_eq!((m.merge_ahead_rate, m.merge_behind_rate, m.multi_order_change_rate), (0.5, 0.25, 0.25));
        assert_eq!((m.avg_jerk, m.avg_accel, m.avg_velocity, m.avg_return), (3.0, 1.0, 25.0, 0.5));
    }

    #[test]
    fn the_metric_table_lists_every_field_in_order_and_reads_it() {
        // Distinct values, so a reader of the wrong field is caught.
        let m = RunMetrics {
            episodes: 7,
            collision_rate: 1.0,
            success_rate: 2.0,
            stop_rate: 3.0,
            timeout_rate: 4.0,
            avg_jerk: 5.0,
            avg_accel: 6.0,
            avg_velocity: 7.0,
            merge_ahead_rate: 8.0,
            merge_behind_rate: 9.0,
            multi_order_change_rate: 10.0,
            avg_return: 11.0,
        };
        let json = serde_json::to_value(m).unwrap();
        let fields: Vec<&str> =
            json.as_object().unwrap().keys().map(String::as_str).filter(|k| *k != "episodes").collect();
        let mut names: Vec<&str> = METRICS.iter().map(|m| m.name).collect();
        names.sort_unstable();
        assert_eq!(fields, names, "serde_json sorts keys; every field is in the table");
        for (i, metric) in METRICS.iter().enumerate() {
            assert_eq!((metric.read)(&m), (i + 1) as f64, "{}", metric.name);
            assert_eq!(json[metric.name], (i + 1) as f64, "{} is the field of that name", metric.name);
        }
        assert_eq!(metric("avg_jerk").unwrap().axis_label(), "average |jerk| (m/s³)");
        assert_eq!(metric("collision_rate").unwrap().axis_label(), "collision rate");
        assert!(metric("episodes").is_none());
    }
}
