//! Multi-seed aggregation of a sweep: per-`w_j` statistics of every
//! section 8 metric, the Pareto fronts of collision rate against average
//! jerk, attainment surfaces, hypervolumes and probabilities of
//! improvement. Pure: it takes the runs as read from wherever they are
//! stored and returns a [`Report`], whose JSON form is the stable output of
//! `coordinator pareto --format json` (documented in the README).

use std::collections::BTreeMap;
use std::sync::LazyLock;

use serde::{Deserialize, Serialize};
use sim_core::{Metric, RunMetrics};

use super::bootstrap::{Bootstrap, Estimator};
use super::pareto::{self, Point};
use super::stats::{self, Summary};

/// Version tag of the report's JSON layout.
pub const SCHEMA: &str = "mergesweep.pareto/1";

/// The two objectives of the front: collision rate (x) and average jerk (y).
pub const OBJECTIVES: [&str; 2] = ["collision_rate", "avg_jerk"];

/// The metrics aggregated, in report order: the [`OBJECTIVES`], then the
/// rest of [`sim_core::METRICS`] in its order.
pub static METRICS: LazyLock<Vec<&'static Metric>> = LazyLock::new(|| {
    let objectives = OBJECTIVES.iter().filter_map(|name| sim_core::metric(name));
    objectives.chain(sim_core::METRICS.iter().filter(|m| !OBJECTIVES.contains(&m.name))).collect()
});

/// The hypervolume reference point: the worst collision rate (1) and the
/// largest mean |jerk| an action sequence can reach, `(a_max - a_min) / dt
/// = (2.6 + 4.5) / 0.1 = 71 m/s³` (spec section 3). Every run lies inside.
pub const REFERENCE: Point = Point { x: 1.0, y: 71.0 };

/// Bootstrap stream of the hypervolume summary; `w_j` groups use their
/// index in the grid.
const HYPERVOLUME_STREAM: u64 = 1 << 32;

/// Where a run stands. Its names ([`RunState::as_str`]) are those of the
/// JSON outputs, the `Results` RPC and the CSV.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RunState {
    /// Finished with metrics.
    Succeeded,
    /// Training diverged: a property of the seed, counted, never averaged.
    Diverged,
    /// Failed past its attempts, or cancelled.
    Failed,
    /// Queued or running.
    Pending,
}

/// A name that is no [`RunState`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown run state `{0}`")]
pub struct UnknownRunState(pub String);

impl RunState {
    /// Every state.
    pub const ALL: [RunState; 4] = [RunState::Succeeded, RunState::Diverged, RunState::Failed, RunState::Pending];

    /// Its name, as serde writes it.
    pub fn as_str(self) -> &'static str {
        match self {
            RunState::Succeeded => "succeeded",
            RunState::Diverged => "diverged",
            RunState::Failed => "failed",
            RunState::Pending => "pending",
        }
    }
}

impl std::str::FromStr for RunState {
    type Err = UnknownRunState;
    fn from_str(s: &str) -> Result<Self, UnknownRunState> {
        RunState::ALL.into_iter().find(|r| r.as_str() == s).ok_or_else(|| UnknownRunState(s.to_owned()))
    }
}

/// One `(w_j, seed)` run.
#[derive(Debug, Clone, PartialEq)]
pub struct Run {
    /// Its `w_j`.
    pub w_j: f64,
    /// Its seed.
    pub seed: u64,
    /// Its state.
    pub state: RunState,
    /// Test metrics, for a succeeded run.
    pub metrics: Option<RunMetrics>,
}

/// The summary of one `w_j` over its seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Group {
    /// The weight.
    pub w_j: f64,
    /// Runs in the grid at this weight.
    pub seeds: usize,
    /// Runs that finished with metrics.
    pub succeeded: usize,
    /// Runs that diverged.
    pub diverged: usize,
    /// Runs that failed.
    pub failed: usize,
    /// Runs not finished yet.
    pub pending: usize,
    /// Whether the IQM point is on the front of the IQM points.
    pub on_front: bool,
    /// Per metric of [`struct@METRICS`], over the succeeded seeds; empty when none
    /// has succeeded.
    pub metrics: BTreeMap<String, Summary>,
    /// Mann–Whitney `P(X < Y) + ½ P(X = Y)` of collision rate and average
    /// jerk, X at this weight and Y at the grid's first (baseline) weight.
    pub p_improve: Option<Improvement>,
}

/// Probabilities of improvement over the baseline weight.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Improvement {
    /// The baseline `w_j`.
    pub baseline: f64,
    /// P(collision rate here < baseline's).
    pub collision_rate: f64,
    /// P(average jerk here < baseline's).
    pub avg_jerk: f64,
}

/// A point of a front, with the weight it came from.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FrontPoint {
    /// The weight.
    pub w_j: f64,
    /// Collision rate.
    pub x: f64,
    /// Average jerk.
    pub y: f64,
}

/// One seed's front over its weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SeedFront {
    /// The seed.
    pub seed: u64,
    /// Weights of this seed that have finished.
    pub runs: usize,
    /// Its non-dominated points, by ascending collision rate.
    pub front: Vec<FrontPoint>,
    /// Hypervolume against [`REFERENCE`].
    pub hypervolume: f64,
}

/// A seed left out of the per-seed fronts: it has runs at only some of
/// the weights (an adaptive sweep adds seeds weight by weight), so its
/// front would span fewer weights than the others' and its hypervolume
/// would not compare with theirs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct PartialSeed {
    /// The seed.
    pub seed: u64,
    /// Weights it has a run at.
    pub weights: usize,
    /// Weights with runs.
    pub of: usize,
}

/// One attainment surface.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Surface {
    /// `best`, `q25`, `median`, `q75` or `worst`.
    pub name: String,
    /// Level k: attained by at least k of the seeds' fronts.
    pub k: usize,
    /// Minimal points, by ascending collision rate.
    pub points: Vec<Point>,
}

/// The aggregate of one sweep.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// [`SCHEMA`].
    pub schema: String,
    /// The sweep's id.
    pub sweep_id: String,
    /// The sweep's name.
    pub name: String,
    /// Whether every run is final.
    pub complete: bool,
    /// Bootstrap settings used.
    pub bootstrap: Bootstrap,
    /// Hypervolume reference point.
    pub reference: Point,
    /// Per weight, in grid order.
    pub groups: Vec<Group>,
    /// The front of the per-weight IQM points.
    pub iqm_front: Vec<FrontPoint>,
    /// Per seed with a run at every weight that has runs, in ascending
    /// seed order.
    pub seed_fronts: Vec<SeedFront>,
    /// The seeds left out of `seed_fronts`, in ascending seed order.
    #[serde(default)]
    pub partial_seeds: Vec<PartialSeed>,
    /// Attainment surfaces across the seeds' fronts.
    pub attainment: Vec<Surface>,
    /// Hypervolume over seeds.
    pub hypervolume: Option<Summary>,
}

/// Summaries of several equal-length samples sharing bootstrap resamples.
fn summarise(boot: &Bootstrap, stream: u64, samples: &[Vec<f64>]) -> Option<Vec<Summary>> {
    let refs: Vec<&[f64]> = samples.iter().map(Vec::as_slice).collect();
    let ci = boot.intervals(stream, &refs, &[Estimator::Mean, Estimator::Iqm])?;
    samples.iter().zip(ci.chunks(2)).map(|(s, c)| Summary::of(s, c[0], c[1])).collect()
}

fn metric(runs: &[&Run], read: fn(&RunMetrics) -> f64) -> Vec<f64> {
    runs.iter().filter_map(|r| r.metrics.as_ref()).map(read).collect()
}

fn succeeded(r: &&Run) -> bool {
    r.state == RunState::Succeeded && r.metrics.is_some()
}

/// Aggregates `runs`; `grid` gives the weights' order.
pub fn report(sweep_id: &str, name: &str, grid: &[f64], runs: &[Run], boot: Bootstrap) -> Report {
    let mut groups = groups(grid, runs, &boot);
    improvements(&mut groups, grid, runs);
    let iqm_front = mark_front(&mut groups);
    let (full, partial_seeds) = seeds_at_every_weight(grid, runs);
    let seed_fronts = seed_fronts(runs, &full);
    let attainment = attainment(&seed_fronts);
    let hv: Vec<f64> = seed_fronts.iter().map(|s| s.hypervolume).collect();
    let hypervolume = summarise(&boot, HYPERVOLUME_STREAM, &[hv]).and_then(|mut v| v.pop());
    Report {
        schema: SCHEMA.into(),
        sweep_id: sweep_id.into(),
        name: name.into(),
        complete: runs.iter().all(|r| r.state != RunState::Pending),
        bootstrap: boot,
        reference: REFERENCE,
        groups,
        iqm_front,
        seed_fronts,
        partial_seeds,
        attainment,
        hypervolume,
    }
}

/// One group per weight: counts and the summary of every metric.
fn groups(grid: &[f64], runs: &[Run], boot: &Bootstrap) -> Vec<Group> {
    let members: Vec<Vec<&Run>> = grid.iter().map(|&w| runs.iter().filter(|r| r.w_j == w).collect()).collect();
    // Each weight's bootstrap has its own RNG stream, so spreading weights
    // over threads leaves every interval unchanged.
    let summaries = par_map(&members, |i, all| {
        let ok: Vec<&Run> = all.iter().copied().filter(succeeded).collect();
        let samples: Vec<Vec<f64>> = METRICS.iter().map(|m| metric(&ok, m.read)).collect();
        summarise(boot, i as u64, &samples)
    });
    grid.iter()
        .zip(&members)
        .zip(summaries)
        .map(|((&w_j, all), summary)| {
            let count = |s| all.iter().filter(|r| r.state == s).count();
            let metrics =
                summary.map(|s| METRICS.iter().map(|m| m.name.to_string()).zip(s).collect()).unwrap_or_default();
            Group {
                w_j,
                seeds: all.len(),
                succeeded: all.iter().copied().filter(succeeded).count(),
                diverged: count(RunState::Diverged),
                failed: count(RunState::Failed),
                pending: count(RunState::Pending),
                on_front: false,
                metrics,
                p_improve: None,
            }
        })
        .collect()
}

/// Each group's probabilities of improving on the grid's first weight.
fn improvements(groups: &mut [Group], grid: &[f64], runs: &[Run]) {
    let Some(&base) = grid.first() else { return };
    let (collisions, jerk) = (METRICS[0].read, METRICS[1].read);
    let by_w = |w: f64, read: fn(&RunMetrics) -> f64| -> Vec<f64> {
        metric(&runs.iter().filter(|r| r.w_j == w).filter(succeeded).collect::<Vec<_>>(), read)
    };
    let (bc, bj) = (by_w(base, collisions), by_w(base, jerk));
    for g in groups {
        let c = stats::prob_less(&by_w(g.w_j, collisions), &bc);
        let j = stats::prob_less(&by_w(g.w_j, jerk), &bj);
        if let (Some(collision_rate), Some(avg_jerk)) = (c, j) {
            g.p_improve = Some(Improvement { baseline: base, collision_rate, avg_jerk });
        }
    }
}

/// Marks the groups whose IQM point is on the front of the IQM points, and
/// returns that front.
fn mark_front(groups: &mut [Group]) -> Vec<FrontPoint> {
    let iqm_point =
        |g: &Group| Some(FrontPoint { w_j: g.w_j, x: g.metric(OBJECTIVES[0])?.iqm, y: g.metric(OBJECTIVES[1])?.iqm });
    let iqm_points: Vec<FrontPoint> = groups.iter().filter_map(iqm_point).collect();
    let flags = pareto::nondominated(&iqm_points.iter().map(|p| Point { x: p.x, y: p.y }).collect::<Vec<_>>());
    for (p, on) in iqm_points.iter().zip(&flags) {
        if let Some(g) = groups.iter_mut().find(|g| g.w_j == p.w_j) {
            g.on_front = *on;
        }
    }
    tagged_front(&iqm_points)
}

/// The seeds with a run, in any state, at every weight of `grid` that has
/// runs (a run still pending counts: its seed's front is provisional, as
/// every front of a running sweep is), and the others.
fn seeds_at_every_weight(grid: &[f64], runs: &[Run]) -> (Vec<u64>, Vec<PartialSeed>) {
    let mut at: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
    for r in runs.iter().filter(|r| grid.contains(&r.w_j)) {
        at.entry(r.seed).or_default().push(r.w_j);
    }
    let mut weights: Vec<f64> = runs.iter().map(|r| r.w_j).filter(|w| grid.contains(w)).collect();
    weights.sort_by(f64::total_cmp);
    weights.dedup();
    let (mut full, mut partial) = (vec![], vec![]);
    for (seed, mut ws) in at {
        ws.sort_by(f64::total_cmp);
        ws.dedup();
        if ws.len() == weights.len() {
            full.push(seed);
        } else {
            partial.push(PartialSeed { seed, weights: ws.len(), of: weights.len() });
        }
    }
    (full, partial)
}

/// The front of each seed of `seeds` (ascending) that has succeeded at
/// some weight, over its finished weights.
fn seed_fronts(runs: &[Run], seeds: &[u64]) -> Vec<SeedFront> {
    let done = |&&seed: &&u64| runs.iter().any(|r| r.seed == seed && succeeded(&r));
    seeds
        .iter()
        .filter(done)
        .map(|&seed| {
            let points: Vec<FrontPoint> = runs
                .iter()
                .filter(|r| r.seed == seed)
                .filter(succeeded)
                .filter_map(|r| {
                    r.metrics.as_ref().map(|m| FrontPoint { w_j: r.w_j, x: m.collision_rate, y: m.avg_jerk })
                })
                .collect();
            let front = tagged_front(&points);
            let plain: Vec<Point> = front.iter().map(|p| Point { x: p.x, y: p.y }).collect();
            SeedFront { seed, runs: points.len(), hypervolume: pareto::hypervolume(&plain, REFERENCE), front }
        })
        .collect()
}

/// The best, quartile, median and worst attainment surfaces of the seeds'
/// fronts (none without a front).
fn attainment(seed_fronts: &[SeedFront]) -> Vec<Surface> {
    let fronts: Vec<Vec<Point>> =
        seed_fronts.iter().map(|s| s.front.iter().map(|p| Point { x: p.x, y: p.y }).collect()).collect();
    [("best", 0.0), ("q25", 0.25), ("median", 0.5), ("q75", 0.75), ("worst", 1.0)]
        .iter()
        .filter(|_| !fronts.is_empty())
        .map(|&(name, p)| {
            let k = pareto::level(p, fronts.len());
            Surface { name: name.into(), k, points: pareto::attainment(&fronts, k) }
        })
        .collect()
}

/// `f` over `items` on up to as many threads as there are cores, in order.
fn par_map<T: Sync, R: Send>(items: &[T], f: impl Fn(usize, &T) -> R + Sync) -> Vec<R> {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).min(items.len()).max(1);
    let per = items.len().div_ceil(threads).max(1);
    std::thread::scope(|s| {
        let handles: Vec<_> = items
            .chunks(per)
            .enumerate()
            .map(|(c, chunk)| {
                let f = &f;
                s.spawn(move || chunk.iter().enumerate().map(|(k, t)| f(c * per + k, t)).collect::<Vec<R>>())
            })
            .collect();
        handles.into_iter().flat_map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p))).collect()
    })
}

/// The non-dominated subset of `points`, by ascending `x`, keeping weights.
fn tagged_front(points: &[FrontPoint]) -> Vec<FrontPoint> {
    let plain: Vec<Point> = points.iter().map(|p| Point { x: p.x, y: p.y }).collect();
    pareto::front(&plain)
        .into_iter()
        .filter_map(|f| points.iter().find(|p| p.x == f.x && p.y == f.y).copied())
        .collect()
}

impl Group {
    /// The summary of a metric by name.
    pub fn metric(&self, name: &str) -> Option<&Summary> {
        self.metrics.get(name)
    }

    /// The summaries of the two [`OBJECTIVES`], once a seed has succeeded:
    /// its IQM point and CIs in the Pareto plane.
    pub fn objectives(&self) -> Option<(&Summary, &Summary)> {
        Some((self.metric(OBJECTIVES[0])?, self.metric(OBJECTIVES[1])?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(w_j: f64, seed: u64, state: RunState, xy: Option<(f64, f64)>) -> Run {
        let metrics = xy.map(|(x, y)| RunMetrics { collision_rate: x, avg_jerk: y, ..RunMetrics::default() });
        Run { w_j, seed, state, metrics }
    }

    /// Three weights, three seeds; one diverged, one failed, one pending.
    fn sweep() -> Report {
        use RunState::*;
        let runs = vec![
            run(0.0, 1, Succeeded, Some((0.1, 5.0))),
            run(0.0, 2, Succeeded, Some((0.2, 6.0))),
            run(0.0, 3, Succeeded, Some((0.3, 7.0))),
            run(0.01, 1, Succeeded, Some((0.3, 2.0))),
            run(0.01, 2, Succeeded, Some((0.4, 3.0))),
            run(0.01, 3, Diverged, None),
            run(0.02, 1, Pending, None),
            run(0.02, 2, Failed, None),
            run(0.02, 3, Succeeded, Some((0.5, 4.0))),
        ];
        report("s", "t", &[0.0, 0.01, 0.02], &runs, Bootstrap { reps: 500, level: 0.95, seed: 1 })
    }

    #[test]
    fn groups_count_and_summarise_by_hand() {
        let r = sweep();
        assert!(!r.complete);
        let g: Vec<(usize, usize, usize, usize, bool)> =
            r.groups.iter().map(|g| (g.succeeded, g.diverged, g.failed, g.pending, g.on_front)).collect();
        // IQM points (0.2, 6), (0.35, 2.5), (0.5, 4): the last is dominated.
        assert_eq!(g, vec![(3, 0, 0, 0, true), (2, 1, 0, 0, true), (1, 0, 1, 1, false)]);
        let c = r.groups[1].metric("collision_rate").unwrap();
        assert!((c.iqm - 0.35).abs() < 1e-12 && (c.median - 0.35).abs() < 1e-12);
        assert_eq!((c.min, c.max, c.n), (0.3, 0.4, 2));
        assert_eq!(r.groups[0].metric("avg_jerk").unwrap().iqm, 6.0);
        assert_eq!(r.groups[2].metric("avg_jerk").unwrap().std, None);
        assert_eq!(r.iqm_front.iter().map(|p| p.w_j).collect::<Vec<_>>(), vec![0.0, 0.01]);
    }

    #[test]
    fn improvement_over_the_baseline_by_hand() {
        let r = sweep();
        let p = r.groups[1].p_improve.unwrap();
        // Collisions (0.3, 0.4) against (0.1, 0.2, 0.3): one tie of six pairs.
        assert!((p.collision_rate - 1.0 / 12.0).abs() < 1e-12);
        assert_eq!(p.avg_jerk, 1.0);
        assert_eq!(r.groups[0].p_improve.unwrap().avg_jerk, 0.5);
    }

    #[test]
    fn seed_fronts_hypervolumes_and_surfaces_by_hand() {
        let r = sweep();
        let hv: Vec<f64> = r.seed_fronts.iter().map(|s| s.hypervolume).collect();
        // Seed 1: 0.2 * (71 - 5) + 0.7 * (71 - 2); seed 2: 0.2 * 65 + 0.6 * 68;
        // seed 3: 0.2 * 64 + 0.5 * 67.
        for (got, want) in hv.iter().zip([61.5, 53.8, 46.3]) {
            assert!((got - want).abs() < 1e-9, "{hv:?}");
        }
        let h = r.hypervolume.as_ref().unwrap();
        assert!((h.iqm - 161.6 / 3.0).abs() < 1e-9 && h.iqm_ci.lo <= h.iqm && h.iqm <= h.iqm_ci.hi);
        let levels: Vec<(&str, usize)> = r.attainment.iter().map(|s| (s.name.as_str(), s.k)).collect();
        assert_eq!(levels, vec![("best", 1), ("q25", 1), ("median", 2), ("q75", 3), ("worst", 3)]);
        let median: Vec<(f64, f64)> = r.attainment[2].points.iter().map(|p| (p.x, p.y)).collect();
        assert_eq!(median, vec![(0.2, 6.0), (0.4, 3.0)]);
    }

    #[test]
    fn a_seed_at_only_some_weights_is_named_and_left_out_of_the_fronts() {
        let mut runs = vec![];
        for (w, xy) in [(0.0, [(0.1, 5.0), (0.2, 6.0)]), (0.01, [(0.3, 2.0), (0.4, 3.0)])] {
            runs.extend((1..=2).map(|seed| run(w, seed, RunState::Succeeded, Some(xy[seed as usize - 1]))));
        }
        // Seed 3, added at w_j 0 alone, as an adaptive rule would: its one
        // point would give a front of one weight, far better than the rest.
        runs.push(run(0.0, 3, RunState::Succeeded, Some((0.0, 1.0))));
        // Seed 4 everywhere, one run pending and one diverged: it counts.
        runs.push(run(0.0, 4, RunState::Pending, None));
        runs.push(run(0.01, 4, RunState::Diverged, None));
        let r = report("s", "t", &[0.0, 0.01], &runs, Bootstrap { reps: 200, level: 0.95, seed: 1 });
        let seeds: Vec<u64> = r.seed_fronts.iter().map(|s| s.seed).collect();
        assert_eq!(seeds, [1, 2], "seed 4 has no result yet, seed 3 only one weight");
        assert_eq!(r.partial_seeds, [PartialSeed { seed: 3, weights: 1, of: 2 }]);
        // Seed 1: 0.2 * (71 - 5) + 0.7 * (71 - 2); seed 2: 0.2 * 65 + 0.6 * 68.
        let hv: Vec<f64> = r.seed_fronts.iter().map(|s| s.hypervolume).collect();
        assert!((hv[0] - 61.5).abs() < 1e-9 && (hv[1] - 53.8).abs() < 1e-9, "{hv:?}");
        let best: Vec<(f64, f64)> = r.attainment[0].points.iter().map(|p| (p.x, p.y)).collect();
        assert_eq!(best, [(0.1, 5.0), (0.3, 2.0)], "seed 3's point is in no surface");
        // Its run still counts at its weight.
        assert_eq!(r.groups[0].succeeded, 3);
    }

    #[test]
    fn an_empty_sweep_reports_nothing_but_its_shape() {
        let runs = vec![run(0.0, 1, RunState::Pending, None)];
        let r = report("s", "t", &[0.0], &runs, Bootstrap::default());
        assert!(r.groups[0].metrics.is_empty() && r.seed_fronts.is_empty() && r.attainment.is_empty());
        assert_eq!(r.hypervolume, None);
        assert_eq!(r.groups[0].pending, 1);
    }
}
