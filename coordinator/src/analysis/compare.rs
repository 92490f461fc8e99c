//! Two setting groups' fronts compared with confidence: does group A's
//! front beat group B's, across seeds?
//!
//! - The difference of their IQM per-seed hypervolumes, with a percentile
//!   bootstrap CI. Where both groups ran the same seeds the resample is
//!   paired (one draw of seeds for both), since a seed fixes the traffic
//!   both saw; otherwise each group's seeds are drawn on their own.
//! - `P(HV_A > HV_B) + ½ P(HV_A = HV_B)` over all pairs of a seed of A and
//!   a seed of B (Mann–Whitney, as `stats::prob_less`).
//! - Per weight both hold, `P(A's metric < B's)` for each objective (lower
//!   is better for both).
//! - Where on the plane A's seeds attain more often than B's: the EAF
//!   difference of their seeds' fronts ([`super::eaf`]), and the shares of
//!   the hypervolume's reference box where each side attains more.
//!
//! Pure: it reads two [`Report`]s and the runs they came from.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::aggregate::{Report, Run, RunState, OBJECTIVES, REFERENCE};
use super::bootstrap::{Bootstrap, Interval};
use super::eaf::{self, DiffRect};
use super::pareto::Point;
use super::stats;

/// The bootstrap stream of comparisons, apart from the report's.
const STREAM: u64 = 1 << 33;

/// One weight's probabilities that A is better than B.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WeightComparison {
    /// The weight.
    pub w_j: f64,
    /// `P(collision rate of A < of B) + ½ P(=)`, over their seeds.
    pub collision_rate: Option<f64>,
    /// The same for average jerk.
    pub avg_jerk: Option<f64>,
}

/// Group A against group B.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Comparison {
    /// A's group index.
    pub a: usize,
    /// B's group index.
    pub b: usize,
    /// A's settings, as one line.
    pub a_label: String,
    /// B's settings, as one line.
    pub b_label: String,
    /// Whether A and B ran the same seeds (the resample is then paired).
    pub paired: bool,
    /// Seeds with a front in A and in B.
    pub seeds: (usize, usize),
    /// IQM of A's per-seed hypervolumes.
    pub hv_iqm_a: f64,
    /// IQM of B's.
    pub hv_iqm_b: f64,
    /// `hv_iqm_a - hv_iqm_b`.
    pub difference: f64,
    /// Its bootstrap CI.
    pub ci: Interval,
    /// `P(HV_A > HV_B) + ½ P(=)` over seed pairs.
    pub p_a_greater: f64,
    /// Per weight both groups hold, in A's order.
    pub per_weight: Vec<WeightComparison>,
    /// `EAF_A - EAF_B` of the seeds' fronts, where it is not 0.
    pub attainment_difference: Vec<DiffRect>,
    /// The share of the reference box where A attains more often than B.
    pub area_a_more: f64,
    /// The share where B attains more often than A.
    pub area_b_more: f64,
}

/// A against B, or `None` until both have a seed with a front.
pub fn compare(
    (a, a_label, ra, runs_a): (usize, &str, &Report, &[Run]),
    (b, b_label, rb, runs_b): (usize, &str, &Report, &[Run]),
    boot: &Bootstrap,
) -> Option<Comparison> {
    let hv = |r: &Report| -> Vec<(u64, f64)> { r.seed_fronts.iter().map(|s| (s.seed, s.hypervolume)).collect() };
    let (ha, hb) = (hv(ra), hv(rb));
    let (xa, xb): (Vec<f64>, Vec<f64>) = (ha.iter().map(|p| p.1).collect(), hb.iter().map(|p| p.1).collect());
    let (hv_iqm_a, hv_iqm_b) = (stats::iqm(&xa)?, stats::iqm(&xb)?);
    // Seed fronts are in ascending seed order in both: the same list of
    // seeds pairs them index for index.
    let paired = ha.iter().map(|p| p.0).eq(hb.iter().map(|p| p.0));
    let ci = difference_ci(&xa, &xb, paired, boot.seed ^ ((a as u64) << 16 | b as u64), boot);
    let per_weight = ra
        .groups
        .iter()
        .filter(|g| rb.groups.iter().any(|h| h.w_j == g.w_j))
        .map(|g| {
            let p = |read: fn(&sim_core::RunMetrics) -> f64| {
                stats::prob_less(&values(runs_a, g.w_j, read), &values(runs_b, g.w_j, read))
            };
            let read = |name: &str| sim_core::metric(name).map(|m| m.read);
            WeightComparison {
                w_j: g.w_j,
                collision_rate: read(OBJECTIVES[0]).and_then(p),
                avg_jerk: read(OBJECTIVES[1]).and_then(p),
            }
        })
        .collect();
    let fronts = |r: &Report| -> Vec<Vec<Point>> {
        r.seed_fronts.iter().map(|s| s.front.iter().map(|p| Point { x: p.x, y: p.y }).collect()).collect()
    };
    let attainment_difference = eaf::difference(&fronts(ra), &fronts(rb));
    let (area_a_more, area_b_more) = eaf::areas(&attainment_difference, REFERENCE);
    Some(Comparison {
        attainment_difference,
        area_a_more,
        area_b_more,
        a,
        b,
        a_label: a_label.to_owned(),
        b_label: b_label.to_owned(),
        paired,
        seeds: (xa.len(), xb.len()),
        hv_iqm_a,
        hv_iqm_b,
        difference: hv_iqm_a - hv_iqm_b,
        ci,
        p_a_greater: stats::prob_less(&xb, &xa)?,
        per_weight,
    })
}

/// A metric of the succeeded runs at `w_j`.
fn values(runs: &[Run], w_j: f64, read: fn(&sim_core::RunMetrics) -> f64) -> Vec<f64> {
    runs.iter()
        .filter(|r| r.w_j == w_j && r.state == RunState::Succeeded)
        .filter_map(|r| r.metrics.as_ref().map(read))
        .collect()
}

/// The percentile-bootstrap CI of `iqm(a) - iqm(b)`: paired draws one
/// set of indices for both (`a` and `b` of equal length, index `i` the same
/// seed in both), unpaired draws each on its own.
pub fn difference_ci(a: &[f64], b: &[f64], paired: bool, seed: u64, boot: &Bootstrap) -> Interval {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(STREAM);
    let reps = boot.reps.max(1);
    let paired = paired && a.len() == b.len();
    let (mut ra, mut rb) = (vec![0.0; a.len()], vec![0.0; b.len()]);
    let mut diffs = Vec::with_capacity(reps);
    for _ in 0..reps {
        for k in 0..a.len() {
            let i = rng.random_range(0..a.len());
            ra[k] = a[i];
            if paired {
                rb[k] = b[i];
            }
        }
        if !paired {
            for v in rb.iter_mut() {
                *v = b[rng.random_range(0..b.len())];
            }
        }
        if let (Some(x), Some(y)) = (stats::iqm(&ra), stats::iqm(&rb)) {
            diffs.push(x - y);
        }
    }
    diffs.sort_by(f64::total_cmp);
    let tail = (1.0 - boot.level.clamp(0.0, 1.0)) / 2.0;
    let q = |p| stats::quantile_sorted(&diffs, p).unwrap_or(f64::NAN);
    Interval { lo: q(tail), hi: q(1.0 - tail) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::analysis::aggregate::report;
    use sim_core::RunMetrics;

    fn run(w_j: f64, seed: u64, x: f64, y: f64) -> Run {
        let metrics = Some(RunMetrics { collision_rate: x, avg_jerk: y, ..RunMetrics::default() });
        Run { w_j, seed, state: RunState::Succeeded, metrics }
    }

    const BOOT: Bootstrap = Bootstrap { reps: 2000, level: 0.95, seed: 3 };

    /// Two groups of one weight and four seeds: A's points are B's with
    /// jerk 1 lower, so each of A's hypervolumes is B's plus (1 - x).
    fn groups() -> (Vec<Run>, Vec<Run>) {
        let xs = [(0.1, 5.0), (0.2, 6.0), (0.3, 4.0), (0.4, 8.0)];
        let b: Vec<Run> = xs.iter().enumerate().map(|(s, &(x, y))| run(0.0, s as u64 + 1, x, y)).collect();
        let a: Vec<Run> = xs.iter().enumerate().map(|(s, &(x, y))| run(0.0, s as u64 + 1, x, y - 1.0)).collect();
        (a, b)
    }

    #[test]
    fn hypervolume_difference_and_probabilities_by_hand() {
        let (a, b) = groups();
        let (ra, rb) = (report("s", "a", &[0.0], &a, BOOT), report("s", "b", &[0.0], &b, BOOT));
        let c = compare((1, "A", &ra, &a), (0, "B", &rb, &b), &BOOT).unwrap();
        // One point per seed: HV = (1 - x)(71 - y). B: 59.4, 52, 46.9, 37.8;
        // IQM of 4 keeps the middle 2: (52 + 46.9) / 2 = 49.45. A adds 1 - x:
        // 60.3, 52.8, 47.6, 38.4, IQM (52.8 + 47.6) / 2 = 50.2.
        assert!((c.hv_iqm_b - 49.45).abs() < 1e-9 && (c.hv_iqm_a - 50.2).abs() < 1e-9, "{c:?}");
        assert!((c.difference - 0.75).abs() < 1e-9);
        assert!(c.paired && c.seeds == (4, 4));
        // Paired, every resample's difference lies between the smallest and
        // largest per-seed gain (0.6 and 0.9): the CI excludes 0.
        assert!(c.ci.lo >= 0.6 - 1e-9 && c.ci.hi <= 0.9 + 1e-9 && c.ci.lo <= c.difference, "{:?}", c.ci);
        // Of the 16 seed pairs, A's HV beats B's in: 60.3 > all 4; 52.8 > 3;
        // 47.6 > 2; 38.4 > 1: 10 of 16.
        assert!((c.p_a_greater - 10.0 / 16.0).abs() < 1e-12);
        // Jerk: A's (4, 5, 3, 7) against B's (5, 6, 4, 8): A lower in
        // 3 + 2 + 4 + 1 = 10 pairs, tied in 2 (4 = 4, 5 = 5): (10 + 1) / 16.
        let w = c.per_weight[0];
        assert_eq!(w.w_j, 0.0);
        assert!((w.avg_jerk.unwrap() - 11.0 / 16.0).abs() < 1e-12, "{w:?}");
        assert!((w.collision_rate.unwrap() - 0.5).abs() < 1e-12, "equal collisions: a coin");
    }

    #[test]
    fn unpaired_seeds_draw_each_group_alone_and_the_interval_is_wider() {
        let (a, mut b) = groups();
        for r in &mut b {
            r.seed += 10;
        }
        let (ra, rb) = (report("s", "a", &[0.0], &a, BOOT), report("s", "b", &[0.0], &b, BOOT));
        let c = compare((1, "A", &ra, &a), (0, "B", &rb, &b), &BOOT).unwrap();
        assert!(!c.paired);
        assert!((c.difference - 0.75).abs() < 1e-9);
        assert!(c.ci.lo < 0.0 && c.ci.hi > 1.0, "seed-to-seed spread dominates: {:?}", c.ci);
        // Deterministic: the same inputs give the same bits.
        assert_eq!(compare((1, "A", &ra, &a), (0, "B", &rb, &b), &BOOT), Some(c));
        // Nothing to compare until both have a front.
        let empty = report("s", "e", &[0.0], &[], BOOT);
        assert!(compare((1, "A", &ra, &a), (0, "E", &empty, &[]), &BOOT).is_none());
    }
}
