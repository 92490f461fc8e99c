//! Whether a worker's reported metrics could have come from the job's
//! spec: what a completion must pass before anything of it is stored. A
//! report that fails is refused as `invalid_argument`, so a buggy or
//! hostile client cannot put impossible numbers on the front.

use sim_core::RunMetrics;
use worker::JobSpec;

use crate::error::CoordError;

/// Slack for sums and bounds computed in floating point.
const EPS: f64 = 1e-9;

fn refuse(metric: &str, reason: String) -> CoordError {
    CoordError::Invalid { field: format!("metrics.{metric}"), reason }
}

/// Checks `m` against what `spec` allows: episode count, rates that are
/// counts over that many episodes and add up, and averages within the
/// physical bounds of the env (spec sections 3, 4 and 8).
pub fn check_metrics(m: &RunMetrics, spec: &JobSpec) -> Result<(), CoordError> {
    let env = spec.env_config();
    let max_steps = u64::from(env.episode.max_steps.max(1));
    // Every episode ends by `max_steps` steps, so a test of `test_steps`
    // steps finishes at least `test_steps / (max_steps + 1)` of them.
    let fewest = spec.test_steps / (max_steps + 1);
    if m.episodes > spec.test_steps || m.episodes < fewest {
        let reason = format!("{} episodes in {} test steps (at least {fewest})", m.episodes, spec.test_steps);
        return Err(refuse("episodes", reason));
    }
    let n = m.episodes as f64;
    let rates = [
        ("collision_rate", m.collision_rate),
        ("success_rate", m.success_rate),
        ("stop_rate", m.stop_rate),
        ("timeout_rate", m.timeout_rate),
        ("merge_ahead_rate", m.merge_ahead_rate),
        ("merge_behind_rate", m.merge_behind_rate),
        ("multi_order_change_rate", m.multi_order_change_rate),
    ];
    for (name, r) in rates {
        if !(r.is_finite() && (0.0..=1.0).contains(&r)) {
            return Err(refuse(name, format!("{r} is not a rate in [0, 1]")));
        }
        if m.episodes > 0 && ((r * n) - (r * n).round()).abs() > 1e-6 * n.max(1.0) {
            return Err(refuse(name, format!("{r} is not a count over {} episodes", m.episodes)));
        }
    }
    let outcomes = m.collision_rate + m.success_rate + m.stop_rate + m.timeout_rate;
    if m.episodes > 0 && (outcomes - 1.0).abs() > EPS {
        return Err(refuse("collision_rate", format!("the outcome rates add up to {outcomes}, not 1")));
    }
    if m.merge_ahead_rate + m.merge_behind_rate > 1.0 + EPS {
        return Err(refuse("merge_ahead_rate", "merge-ahead and merge-behind rates add up to more than 1".into()));
    }
    let (a_min, a_max) = (env.merger.a_min, env.merger.a_max);
    // |jerk| per step is at most the acceleration range over one step.
    let max_jerk = (a_max - a_min) / env.dt;
    let max_accel = a_min.abs().max(a_max.abs());
    // Faster than the fastest start, accelerating flat out all episode long, is impossible.
    let max_speed = env.merger.initial_speed_range[1] + a_max * env.dt * max_steps as f64;
    for (name, v, hi) in [
        ("avg_jerk", m.avg_jerk, max_jerk),
        ("avg_accel", m.avg_accel, max_accel),
        ("avg_velocity", m.avg_velocity, max_speed),
    ] {
        if !(v.is_finite() && v >= 0.0 && v <= hi * (1.0 + EPS)) {
            return Err(refuse(name, format!("{v} is outside [0, {hi}]")));
        }
    }
    if !m.avg_return.is_finite() {
        return Err(refuse("avg_return", format!("{} is not finite", m.avg_return)));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn good() -> RunMetrics {
        RunMetrics {
            episodes: 4,
            collision_rate: 0.25,
            success_rate: 0.5,
            stop_rate: 0.25,
            timeout_rate: 0.0,
            avg_jerk: 3.0,
            avg_accel: 1.0,
            avg_velocity: 25.0,
            merge_ahead_rate: 0.5,
            merge_behind_rate: 0.25,
            multi_order_change_rate: 0.25,
            avg_return: -0.5,
        }
    }

    fn spec() -> JobSpec {
        JobSpec { test_steps: 1000, ..JobSpec::study(0.0, 1) }
    }

    fn field(m: RunMetrics) -> String {
        match check_metrics(&m, &spec()) {
            Err(CoordError::Invalid { field, .. }) => field,
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn plausible_metrics_pass_and_each_impossible_one_is_named() {
        check_metrics(&good(), &spec()).unwrap();
        check_metrics(&RunMetrics::default(), &JobSpec { test_steps: 5, ..spec() }).unwrap();
        assert_eq!(field(RunMetrics { collision_rate: -5.0, ..good() }), "metrics.collision_rate");
        assert_eq!(field(RunMetrics { avg_jerk: 1e308, ..good() }), "metrics.avg_jerk");
        assert_eq!(field(RunMetrics { avg_jerk: f64::NAN, ..good() }), "metrics.avg_jerk");
        // The largest mean |jerk| is (2.6 + 4.5) / 0.1 = 71 m/s³.
        check_metrics(&RunMetrics { avg_jerk: 71.0, ..good() }, &spec()).unwrap();
        assert_eq!(field(RunMetrics { avg_jerk: 71.1, ..good() }), "metrics.avg_jerk");
        assert_eq!(field(RunMetrics { avg_accel: 4.6, ..good() }), "metrics.avg_accel");
        assert_eq!(field(RunMetrics { avg_velocity: -1.0, ..good() }), "metrics.avg_velocity");
        assert_eq!(field(RunMetrics { episodes: 1001, ..good() }), "metrics.episodes");
        let long = JobSpec { test_steps: 5000, ..spec() };
        let e = check_metrics(&RunMetrics { episodes: 3, ..good() }, &long).unwrap_err();
        assert!(e.to_string().contains("at least 4"), "episodes end within 1000 steps: {e}");
        assert_eq!(field(RunMetrics { success_rate: 0.4, stop_rate: 0.35, ..good() }), "metrics.success_rate");
        assert_eq!(field(RunMetrics { success_rate: 0.25, ..good() }), "metrics.collision_rate");
        assert_eq!(field(RunMetrics { merge_behind_rate: 0.75, ..good() }), "metrics.merge_ahead_rate");
        assert_eq!(field(RunMetrics { avg_return: f64::INFINITY, ..good() }), "metrics.avg_return");
    }
}
