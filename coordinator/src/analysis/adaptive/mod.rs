//! Adaptive seeds and front refinement: which runs an adaptive sweep adds
//! next, decided from finished runs alone, so that the same sweep ends with
//! the same runs whatever the number of workers and the order in which its
//! runs finish.
//!
//! The rule, per weight ("group", in the sweep's weight order: the grid,
//! then refined weights as they were added):
//! - a group whose runs have all finished compares the width of each
//!   target metric's IQM 95% CI (the bootstrap of `pareto`, over its
//!   succeeded seeds) with its target; one wider than its target (or no
//!   seed with metrics at all) asks for the next unused seed, up to
//!   `max_seeds`;
//! - `max_runs` caps the sweep. A group's ask is granted at once when the
//!   cap would hold even if every group still open reached that group's
//!   new seed count. Otherwise it waits until every group has decided at
//!   its seed count, and the runs left go to the asks there, widest
//!   relative to its target first (then weight order); the rest are
//!   capped. So a grant never depends on how fast other groups ran;
//! - once every group has met its targets or hit a cap, the front is
//!   refined: one new weight, with `min_seeds` seeds, between the adjacent
//!   pair of IQM front points farthest apart in objective space
//!   normalised by the front's range, at their geometric midpoint (or half
//!   the other weight where one is 0), up to `refine_front` new weights;
//! - the sweep is done when no group can ask for more and no weight is
//!   left to add.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::aggregate::{self, Run, RunState, METRICS};
use super::bootstrap::Bootstrap;

pub mod outlook;

/// The fewest seeds a group starts with: one seed's CI is a point.
pub const MIN_SEEDS: u32 = 2;
/// The most seeds a group may get.
pub const MAX_SEEDS: u32 = 10_000;
/// The most weights refinement may add.
pub const MAX_REFINE: u32 = 64;
/// Where one of two neighbours is `w_j = 0`, the new weight is this
/// fraction of the other (a geometric midpoint with 0 is 0). Our choice.
pub const ZERO_MIDPOINT: f64 = 0.5;

/// A sweep file's `[adaptive]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Adaptive {
    /// Seeds every weight starts with.
    pub min_seeds: u32,
    /// Seeds a weight may reach.
    pub max_seeds: u32,
    /// Target width of each named metric's IQM 95% CI, per weight.
    pub ci_width: BTreeMap<String, f64>,
    /// New weights refinement may add.
    #[serde(default)]
    pub refine_front: u32,
    /// Runs the sweep may reach.
    pub max_runs: u32,
}

/// Why an `[adaptive]` table was refused: the field and what is wrong.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("`adaptive.{field}`: {reason}")]
pub struct AdaptiveError {
    /// The field, under `adaptive.`.
    pub field: String,
    /// What is wrong.
    pub reason: String,
}

fn refuse(field: impl Into<String>, reason: impl Into<String>) -> AdaptiveError {
    AdaptiveError { field: field.into(), reason: reason.into() }
}

impl Adaptive {
    /// Checks the table for a grid of `weights` weights in a sweep of at
    /// most `limit` runs.
    pub fn validate(&self, weights: usize, limit: usize) -> Result<(), AdaptiveError> {
        if !(MIN_SEEDS..=MAX_SEEDS).contains(&self.min_seeds) {
            return Err(refuse("min_seeds", format!("{} is not in {MIN_SEEDS}..={MAX_SEEDS}", self.min_seeds)));
        }
        if self.max_seeds < self.min_seeds || self.max_seeds > MAX_SEEDS {
            let reason = format!("{} is not in min_seeds ({})..={MAX_SEEDS}", self.max_seeds, self.min_seeds);
            return Err(refuse("max_seeds", reason));
        }
        if self.ci_width.is_empty() {
            return Err(refuse("ci_width", "names no metric: give at least one target"));
        }
        for (name, &w) in &self.ci_width {
            if !METRICS.iter().any(|m| m.name == name.as_str()) {
                let known: Vec<&str> = METRICS.iter().map(|m| m.name).collect();
                let shown: String = name.chars().take(64).collect();
                return Err(refuse("ci_width", format!("unknown metric {shown:?}; known: {}", known.join(", "))));
            }
            if !(w.is_finite() && w > 0.0) {
                return Err(refuse(format!("ci_width.{name}"), format!("{w} is not a finite width > 0")));
            }
        }
        if self.refine_front > MAX_REFINE {
            return Err(refuse("refine_front", format!("{} is over the limit of {MAX_REFINE}", self.refine_front)));
        }
        let first = weights.saturating_mul(self.min_seeds as usize);
        if (self.max_runs as usize) < first || self.max_runs as usize > limit {
            let reason = format!(
                "{} is not in {first}..={limit} (the grid's {weights} weights x min_seeds {} come first)",
                self.max_runs, self.min_seeds
            );
            return Err(refuse("max_runs", reason));
        }
        Ok(())
    }
}

/// A run the rule adds, and why.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Added {
    /// Its weight.
    pub w_j: f64,
    /// Its seed.
    pub seed: u64,
    /// The decision, in words, e.g. `w_j 0.015: collision_rate IQM CI
    /// width 0.062 > 0.01 → seed 4`.
    pub reason: String,
    /// Its setting group, in a sweep with a `[grid]` (0 otherwise).
    #[serde(default)]
    pub group: u32,
}

/// Where a weight stands.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Standing {
    /// Some of its runs have not finished.
    Running,
    /// Every target's CI is within its width.
    Met,
    /// It asks for another seed; waits for the other groups' decisions at
    /// its seed count before the cap lets it have one.
    Waiting,
    /// A target is still wider than asked, at `max_seeds`.
    MaxSeeds,
    /// A target is still wider than asked, and `max_runs` is spent.
    MaxRuns,
}

/// One weight's state after a decision.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Group {
    /// The weight.
    pub w_j: f64,
    /// Its runs (seeds), those just added included.
    pub seeds: usize,
    /// Its runs that finished with metrics: those its widths are of.
    #[serde(default)]
    pub succeeded: usize,
    /// Where it stands.
    pub standing: Standing,
    /// Each target's IQM CI width now; `None` while no seed has metrics.
    pub widths: BTreeMap<String, Option<f64>>,
}

/// What the rule decided from the runs so far.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    /// Runs to add now, in order.
    pub add: Vec<Added>,
    /// The sweep's weights after the decision: the ones given, then any
    /// weight refinement added.
    pub weights: Vec<f64>,
    /// Each weight's state, in that order.
    pub groups: Vec<Group>,
    /// True when nothing will ever be added: every target met or capped,
    /// and no weight left to add.
    pub done: bool,
}

impl Standing {
    /// In words.
    pub fn as_str(&self) -> &'static str {
        match self {
            Standing::Running => "running",
            Standing::Met => "targets met",
            Standing::Waiting => "waiting for the other weights' decisions",
            Standing::MaxSeeds => "at max_seeds",
            Standing::MaxRuns => "capped by max_runs",
        }
    }
}

impl Plan {
    /// Where the sweep stands, in one line for `status`: its runs against
    /// `max_runs`, then each weight's standing and seeds.
    pub fn summary(&self, cfg: &Adaptive) -> String {
        let runs: usize = self.groups.iter().map(|g| g.seeds).sum();
        let head = if self.done { "adaptive, done" } else { "adaptive" };
        let groups: Vec<String> =
            self.groups.iter().map(|g| format!("w_j {}: {} ({} seeds)", g.w_j, g.standing.as_str(), g.seeds)).collect();
        format!("{head}, {runs} of at most {} runs; {}", cfg.max_runs, groups.join("; "))
    }
}

/// One CI-width target of an adaptive sweep at one weight, as `pareto`
/// notes it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Target {
    /// The weight.
    pub w_j: f64,
    /// The metric.
    pub metric: String,
    /// Its IQM 95% CI width now; `None` while no seed has metrics.
    pub width: Option<f64>,
    /// The width asked for.
    pub target: f64,
    /// Whether the width is within the target.
    pub met: bool,
}

/// An adaptive sweep's targets against a report of its runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Targets {
    /// The sweep's `[adaptive]` table.
    pub config: Adaptive,
    /// Every target at every weight, in the report's weight order.
    pub targets: Vec<Target>,
    /// Whether every target is met.
    pub all_met: bool,
}

/// Each target of `cfg` at each weight of `report`, with the report's
/// IQM CIs (those the rule decides from, at the default bootstrap).
pub fn targets(cfg: &Adaptive, report: &aggregate::Report) -> Targets {
    let mut targets = Vec::with_capacity(report.groups.len() * cfg.ci_width.len());
    for g in &report.groups {
        for (name, &target) in &cfg.ci_width {
            let width = g.metric(name).map(|s| s.iqm_ci.hi - s.iqm_ci.lo);
            let met = width.is_some_and(|w| w <= target);
            targets.push(Target { w_j: g.w_j, metric: name.clone(), width, target, met });
        }
    }
    let all_met = targets.iter().all(|t| t.met);
    Targets { config: cfg.clone(), targets, all_met }
}

/// A group's ask: the metric furthest over its target.
struct Ask {
    ratio: f64,
    reason: String,
}

fn ask(cfg: &Adaptive, w_j: f64, widths: &BTreeMap<String, Option<f64>>) -> Option<Ask> {
    let mut worst: Option<Ask> = None;
    for (name, width) in widths {
        let target = cfg.ci_width[name];
        let (ratio, reason) = match width {
            None => (f64::INFINITY, format!("w_j {w_j}: no seed has {name} yet")),
            Some(w) if *w > target => (w / target, format!("w_j {w_j}: {name} IQM CI width {w:.4} > {target}")),
            Some(_) => continue,
        };
        if worst.as_ref().is_none_or(|a| ratio > a.ratio) {
            worst = Some(Ask { ratio, reason });
        }
    }
    worst
}

/// Decides what to add to a sweep of `weights` (the first `grid` of them
/// from its file) whose runs so far are `runs` (`Pending` for those not
/// finished), with the bootstrap `boot` of its reports.
pub fn decide(cfg: &Adaptive, grid: usize, weights: &[f64], runs: &[Run], boot: Bootstrap) -> Plan {
    let report = aggregate::report("", "", weights, runs, boot);
    let members = |w: f64| runs.iter().filter(move |r| r.w_j == w);
    let mut add = Vec::new();
    let mut total = runs.len();
    let mut groups: Vec<Group> = Vec::with_capacity(weights.len());
    let mut asks: Vec<Option<Ask>> = Vec::with_capacity(weights.len());
    for (g, &w_j) in report.groups.iter().zip(weights) {
        let widths =
            cfg.ci_width.keys().map(|name| (name.clone(), g.metric(name).map(|s| s.iqm_ci.hi - s.iqm_ci.lo))).collect();
        let seeds = members(w_j).count();
        let (standing, a) = if members(w_j).any(|r| r.state == RunState::Pending) {
            (Standing::Running, None)
        } else {
            match ask(cfg, w_j, &widths) {
                None => (Standing::Met, None),
                Some(_) if seeds >= cfg.max_seeds as usize => (Standing::MaxSeeds, None),
                Some(a) => (Standing::Waiting, Some(a)),
            }
        };
        groups.push(Group { w_j, seeds, succeeded: g.succeeded, standing, widths });
        asks.push(a);
    }
    let open = |g: &Group| matches!(g.standing, Standing::Running | Standing::Waiting);
    // Asks in order of seed count, then weight order.
    let mut order: Vec<usize> = (0..groups.len()).filter(|&i| asks[i].is_some()).collect();
    order.sort_by_key(|&i| (groups[i].seeds, i));
    let mut barrier: Vec<usize> = Vec::new();
    for &i in &order {
        // Spent: no ask can ever be granted again (a denial at a barrier
        // below leaves it so, and so the next decision finds it).
        if total >= cfg.max_runs as usize {
            groups[i].standing = Standing::MaxRuns;
            continue;
        }
        let level = groups[i].seeds + 1;
        let worst: usize = groups.iter().map(|h| if open(h) { h.seeds.max(level) } else { h.seeds }).sum::<usize>();
        if worst <= cfg.max_runs as usize {
            grant(&mut groups[i], asks[i].take(), members(weights[i]), &mut add, &mut total);
            continue;
        }
        // Every group's decision at this seed count must be known first.
        let decided = groups.iter().all(|h| !(h.standing == Standing::Running && h.seeds < level));
        if decided && barrier.first().is_none_or(|&b| groups[b].seeds == groups[i].seeds) {
            barrier.push(i);
        }
    }
    barrier.sort_by(|&a, &b| {
        let (ra, rb) = (asks[a].as_ref().map_or(0.0, |x| x.ratio), asks[b].as_ref().map_or(0.0, |x| x.ratio));
        rb.total_cmp(&ra).then(a.cmp(&b))
    });
    for i in barrier {
        if total < cfg.max_runs as usize {
            grant(&mut groups[i], asks[i].take(), members(weights[i]), &mut add, &mut total);
        } else {
            groups[i].standing = Standing::MaxRuns;
        }
    }
    let mut weights = weights.to_vec();
    let settled = groups.iter().all(|g| !open(g));
    let mut done = settled;
    if settled
        && weights.len() - grid < cfg.refine_front as usize
        && total + cfg.min_seeds as usize <= cfg.max_runs as usize
    {
        if let Some((w_j, why)) = refinement(&report.iqm_front, &weights) {
            for seed in 1..=u64::from(cfg.min_seeds) {
                add.push(Added { w_j, seed, reason: format!("{why} → w_j {w_j}, seed {seed}"), group: 0 });
            }
            weights.push(w_j);
            groups.push(Group {
                w_j,
                seeds: cfg.min_seeds as usize,
                succeeded: 0,
                standing: Standing::Running,
                widths: cfg.ci_width.keys().map(|k| (k.clone(), None)).collect(),
            });
            done = false;
        }
    }
    Plan { add, weights, groups, done }
}

/// Grants `group` its next unused seed.
fn grant<'a>(
    group: &mut Group,
    ask: Option<Ask>,
    members: impl Iterator<Item = &'a Run>,
    add: &mut Vec<Added>,
    total: &mut usize,
) {
    let seed = members.map(|r| r.seed).max().unwrap_or(0) + 1;
    let why = ask.map_or_else(String::new, |a| a.reason);
    add.push(Added { w_j: group.w_j, seed, reason: format!("{why} → seed {seed}"), group: 0 });
    group.seeds += 1;
    group.standing = Standing::Running;
    *total += 1;
}

/// The new weight between the adjacent IQM front points farthest apart,
/// with the decision in words; `None` when no gap takes a new weight.
fn refinement(front: &[aggregate::FrontPoint], weights: &[f64]) -> Option<(f64, String)> {
    let range = |f: fn(&aggregate::FrontPoint) -> f64| {
        let (lo, hi) = front.iter().map(f).fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
        if hi > lo {
            hi - lo
        } else {
            1.0
        }
    };
    let (rx, ry) = (range(|p| p.x), range(|p| p.y));
    let mut gaps: Vec<(f64, f64, f64)> = front
        .windows(2)
        .map(|p| (((p[1].x - p[0].x) / rx).hypot((p[1].y - p[0].y) / ry), p[0].w_j, p[1].w_j))
        .collect();
    // Widest first; ties in front order (the sort is stable).
    gaps.sort_by(|a, b| b.0.total_cmp(&a.0));
    gaps.into_iter().find_map(|(d, a, b)| {
        let (lo, hi) = (a.min(b), a.max(b));
        let mid = if lo == 0.0 { hi * ZERO_MIDPOINT } else { (lo * hi).sqrt() };
        let fresh = mid > lo && mid < hi && weights.iter().all(|&w| w != mid);
        fresh.then(|| (mid, format!("front gap between w_j {lo} and {hi} (normalised distance {d:.3})")))
    })
}

#[cfg(test)]
mod tests;
