//! How many runs an adaptive sweep may still add, from the rule's last
//! decision: at most (what its caps allow) and likely (what its CIs
//! suggest). The ETA counts them as work to come, so that it says how
//! long the sweep may still run instead of jumping each time the rule
//! adds a seed.

use serde::{Deserialize, Serialize};

use super::{Adaptive, Group, Plan, Standing};

/// Runs one weight may still add. The rule adds a weight's seeds one
/// decision at a time, each after the weight's runs so far have finished,
/// so they run one after another: a chain that more workers do not
/// shorten, which the ETA counts as such.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WeightOutlook {
    /// The weight.
    pub w_j: f64,
    /// Its setting group (0 without a `[grid]`).
    pub group: u32,
    /// The seeds it likely adds.
    pub likely: u64,
    /// The seeds it may add at most.
    pub most: u64,
    /// Whether its next seed waits for the decisions of the weights still
    /// running ([`Standing::Waiting`]).
    #[serde(default)]
    pub waiting: bool,
}

/// Runs an adaptive sweep may still add.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Outlook {
    /// The runs it likely adds: each open weight's CI shrinks as
    /// `1/sqrt(seeds)` until its widest target is met (up to `max_seeds`);
    /// a weight whose CI says nothing yet (fewer than [`EVIDENCE_SEEDS`]
    /// finished) needs as many seeds as the weights whose CIs do, on
    /// average, or with none such is taken halfway to `max_seeds`; each
    /// refinement weight left gets `min_seeds`.
    pub likely: u64,
    /// The runs it may add at most: each open weight to `max_seeds`, each
    /// refinement weight left to `max_seeds`, all within `max_runs`.
    pub most: u64,
}

impl std::ops::Add for Outlook {
    type Output = Outlook;
    fn add(self, o: Outlook) -> Outlook {
        Outlook { likely: self.likely + o.likely, most: self.most + o.most }
    }
}

/// The fewest finished seeds whose CI says how many seeds a weight needs
/// (our choice): one seed's CI has width 0 whatever the spread of seeds.
pub const EVIDENCE_SEEDS: usize = 2;

/// The seeds `seeds` would need for a CI of width `width` to shrink to
/// `target`, if it shrinks as `1/sqrt(seeds)`, within `seeds..=max`.
fn needed(seeds: u64, width: f64, target: f64, max: u64) -> u64 {
    if width <= target || target <= 0.0 {
        return seeds;
    }
    let n = (seeds as f64 * (width / target).powi(2)).ceil();
    if n.is_finite() {
        (n as u64).clamp(seeds, max)
    } else {
        max
    }
}

/// The seeds `g` needs for its widest target, from its finished seeds'
/// CIs (at least the seeds it has); `None` while they say nothing.
fn evidence(g: &Group, cfg: &Adaptive) -> Option<u64> {
    if g.succeeded < EVIDENCE_SEEDS {
        return None;
    }
    let (max, done) = (u64::from(cfg.max_seeds), g.succeeded as u64);
    let mut widest = g.seeds as u64;
    for (metric, &target) in &cfg.ci_width {
        let width = g.widths.get(metric).copied().flatten()?;
        widest = widest.max(needed(done, width, target, max));
    }
    Some(widest.min(max.max(g.seeds as u64)))
}

/// The runs the sweep decided by `plan` under `cfg` may still add;
/// `given` is the number of its file's weights (the rest were refined).
pub fn outlook(plan: &Plan, cfg: &Adaptive, given: usize) -> Outlook {
    outlook_by_weight(plan, cfg, given, 0).0
}

/// [`outlook`], and each open weight's own (of setting group `group`),
/// each within what the sweep's caps leave.
pub fn outlook_by_weight(plan: &Plan, cfg: &Adaptive, given: usize, group: u32) -> (Outlook, Vec<WeightOutlook>) {
    if plan.done {
        return (Outlook::default(), vec![]);
    }
    let mut weights = vec![];
    let (max, min) = (u64::from(cfg.max_seeds), u64::from(cfg.min_seeds));
    let runs: u64 = plan.groups.iter().map(|g| g.seeds as u64).sum();
    // What the weights whose CIs say something need, on average: the
    // best guess for those whose CIs do not yet, as the weights of one
    // sweep spread alike more often than not.
    let known: Vec<u64> = plan.groups.iter().filter_map(|g| evidence(g, cfg)).collect();
    let borrowed = (!known.is_empty()).then(|| known.iter().sum::<u64>().div_ceil(known.len() as u64));
    let (mut likely, mut most) = (0u64, 0u64);
    for g in plan.groups.iter().filter(|g| matches!(g.standing, Standing::Running | Standing::Waiting)) {
        let seeds = g.seeds as u64;
        let halfway = seeds + max.saturating_sub(seeds).div_ceil(2);
        let widest = evidence(g, cfg).or(borrowed).unwrap_or(halfway).clamp(seeds, max.max(seeds));
        likely += widest - seeds;
        most += max.saturating_sub(seeds);
        weights.push(WeightOutlook {
            w_j: g.w_j,
            group,
            likely: widest - seeds,
            most: max.saturating_sub(seeds),
            waiting: g.standing == Standing::Waiting,
        });
    }
    let refined = plan.weights.len().saturating_sub(given) as u64;
    let weights_left = u64::from(cfg.refine_front).saturating_sub(refined);
    likely += weights_left * min;
    most += weights_left * max;
    let most = most.min(u64::from(cfg.max_runs).saturating_sub(runs));
    for w in &mut weights {
        w.most = w.most.min(most);
        w.likely = w.likely.min(w.most);
    }
    (Outlook { likely: likely.min(most), most }, weights)
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use super::*;

    /// A weight of `seeds` runs, `succeeded` of them finished, whose
    /// collision-rate CI is `width`.
    fn group(w_j: f64, seeds: usize, succeeded: usize, standing: Standing, width: Option<f64>) -> Group {
        Group { w_j, seeds, succeeded, standing, widths: BTreeMap::from([("collision_rate".to_owned(), width)]) }
    }

    fn cfg(max_runs: u32, refine_front: u32) -> Adaptive {
        Adaptive {
            min_seeds: 3,
            max_seeds: 10,
            ci_width: BTreeMap::from([("collision_rate".to_owned(), 0.02)]),
            refine_front,
            max_runs,
        }
    }

    #[test]
    fn open_weights_grow_as_their_widths_say_within_the_caps() {
        let plan = Plan {
            add: vec![],
            weights: vec![0.0, 0.5, 1.0],
            groups: vec![
                // 4 seeds at width 0.04: 4 x (0.04 / 0.02)^2 = 16, capped at 10.
                group(0.0, 4, 4, Standing::Running, Some(0.04)),
                group(0.5, 3, 3, Standing::Met, Some(0.01)),
                // No finished seed: as many seeds as the others need on
                // average, (10 + 3) / 2 rounded up = 7.
                group(1.0, 3, 0, Standing::Running, None),
            ],
            done: false,
        };
        assert_eq!(outlook(&plan, &cfg(30, 0), 3), Outlook { likely: 6 + 4, most: 6 + 7 });
        // max_runs 20 leaves 10 of them; likely is within most.
        assert_eq!(outlook(&plan, &cfg(20, 0), 3), Outlook { likely: 10, most: 10 });
        // Width 0.03 at 4 seeds: 4 x 2.25 = 9 seeds, 5 more; the weight
        // with none then needs (9 + 3) / 2 = 6, 3 more.
        let mut near = plan.clone();
        near.groups[0].widths.insert("collision_rate".into(), Some(0.03));
        assert_eq!(outlook(&near, &cfg(30, 0), 3).likely, 5 + 3);
        // Two refinement weights to come: min_seeds likely, max_seeds most.
        assert_eq!(outlook(&plan, &cfg(100, 2), 3), Outlook { likely: 10 + 6, most: 13 + 20 });
        let done = Plan { done: true, ..plan };
        assert_eq!(outlook(&done, &cfg(30, 2), 3), Outlook::default());
    }

    #[test]
    fn a_ci_of_one_finished_seed_says_nothing_and_with_no_ci_that_says_something_a_weight_is_taken_halfway() {
        // Width 0.04 from 2 finished seeds of 3: 2 x 4 = 8 seeds, 5 more;
        // the weight whose one finished seed has a CI of width 0 needs as
        // many: 8, 5 more.
        let plan = Plan {
            add: vec![],
            weights: vec![0.0, 0.5],
            groups: vec![
                group(0.0, 3, 2, Standing::Running, Some(0.04)),
                group(0.5, 3, 1, Standing::Running, Some(0.0)),
            ],
            done: false,
        };
        assert_eq!(outlook(&plan, &cfg(30, 0), 2), Outlook { likely: 5 + 5, most: 7 + 7 });
        // Neither with two finished: each halfway from 3 to 10, 3.5 up.
        let mut none = plan.clone();
        none.groups[0].succeeded = 1;
        assert_eq!(outlook(&none, &cfg(30, 0), 2), Outlook { likely: 4 + 4, most: 7 + 7 });
    }
}
