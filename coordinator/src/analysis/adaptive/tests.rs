//! The adaptive rule on hand-made results, and its determinism over
//! completion orders.

use std::collections::BTreeSet;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sim_core::RunMetrics;

use super::*;

/// Fewer resamples than `pareto`'s, for speed; the rule is the same.
const BOOT: Bootstrap = Bootstrap { reps: 2_000, level: 0.95, seed: 0 };

fn cfg(min: u32, max: u32, max_runs: u32, refine: u32) -> Adaptive {
    let ci_width = [("collision_rate".to_owned(), 0.01)].into();
    Adaptive { min_seeds: min, max_seeds: max, ci_width, refine_front: refine, max_runs }
}

fn done(w_j: f64, seed: u64, collision_rate: f64, avg_jerk: f64) -> Run {
    let metrics = RunMetrics { episodes: 100, collision_rate, avg_jerk, ..Default::default() };
    Run { w_j, seed, state: RunState::Succeeded, metrics: Some(metrics) }
}

fn pending(w_j: f64, seed: u64) -> Run {
    Run { w_j, seed, state: RunState::Pending, metrics: None }
}

#[test]
fn every_bad_table_is_refused_with_its_field() {
    let err = |c: Adaptive| c.validate(3, 100_000).unwrap_err().to_string();
    assert!(cfg(3, 20, 200, 4).validate(3, 100_000).is_ok());
    assert!(err(cfg(3, 2, 200, 0)).starts_with("`adaptive.max_seeds`: 2 is not in min_seeds (3)"));
    assert!(err(cfg(1, 20, 200, 0)).starts_with("`adaptive.min_seeds`"));
    let e = err(cfg(3, 20, 8, 0));
    assert!(e.starts_with("`adaptive.max_runs`: 8 is not in 9..=100000"), "{e}");
    assert!(err(cfg(3, 20, 200_000, 0)).contains("max_runs"));
    assert!(err(cfg(3, 20, 200, 65)).starts_with("`adaptive.refine_front`"));
    for bad in [-0.01, 0.0, f64::NAN, f64::INFINITY] {
        let mut c = cfg(3, 20, 200, 0);
        c.ci_width.insert("avg_jerk".into(), bad);
        assert!(err(c).starts_with("`adaptive.ci_width.avg_jerk`"), "{bad}");
    }
    let mut c = cfg(3, 20, 200, 0);
    c.ci_width.insert("jerkiness".into(), 1.0);
    let e = err(c);
    assert!(e.contains("unknown metric \"jerkiness\"") && e.contains("avg_jerk"), "{e}");
    let mut c = cfg(3, 20, 200, 0);
    c.ci_width.clear();
    assert!(err(c).starts_with("`adaptive.ci_width`"));
}

#[test]
fn a_wide_interval_asks_for_the_next_seed_and_a_tight_one_is_met() {
    // w_j 0: collision rates 0 and 0 (width 0, met). w_j 0.015: 0 and 0.1;
    // the IQM of two seeds is their mean, so the resamples' IQMs are 0,
    // 0.05 and 0.1 (a quarter, a half and a quarter of them) and the 95% CI
    // is [0, 0.1]: width 0.1 > 0.01.
    let runs = [done(0.0, 1, 0.0, 9.0), done(0.0, 2, 0.0, 11.0), done(0.015, 1, 0.0, 2.0), done(0.015, 2, 0.1, 2.5)];
    let plan = decide(&cfg(2, 20, 200, 0), 2, &[0.0, 0.015], &runs, BOOT);
    assert_eq!(plan.groups[0].standing, Standing::Met);
    assert_eq!(plan.groups[0].widths["collision_rate"], Some(0.0));
    assert_eq!(plan.groups[1].widths["collision_rate"], Some(0.1));
    let want = Added {
        w_j: 0.015,
        seed: 3,
        reason: "w_j 0.015: collision_rate IQM CI width 0.1000 > 0.01 → seed 3".into(),
        group: 0,
    };
    assert_eq!(plan.add, vec![want]);
    assert_eq!((plan.groups[1].seeds, &plan.groups[1].standing), (3, &Standing::Running));
    assert!(!plan.done);

    // While a group's run is open it waits; at max_seeds it stops.
    let mut open = runs.to_vec();
    open[3] = pending(0.015, 2);
    let plan = decide(&cfg(2, 20, 200, 0), 2, &[0.0, 0.015], &open, BOOT);
    assert!(plan.add.is_empty() && !plan.done);
    assert_eq!(plan.groups[1].standing, Standing::Running);
    let plan = decide(&cfg(2, 2, 200, 0), 2, &[0.0, 0.015], &runs, BOOT);
    assert!(plan.add.is_empty() && plan.done);
    assert_eq!(plan.groups[1].standing, Standing::MaxSeeds);
}

#[test]
fn the_cap_waits_for_every_decision_at_a_seed_count_and_gives_the_widest_first() {
    // Three weights at 2 seeds, 7 runs allowed. w_j 0.01 and 0.015 ask
    // (widths 0.1 and 0.2), w_j 0 is still running: granting one would be
    // within the cap only if w_j 0 stayed at 2, so both wait.
    let mut runs = vec![pending(0.0, 1), done(0.0, 2, 0.0, 9.0)];
    runs.extend([done(0.01, 1, 0.0, 3.0), done(0.01, 2, 0.1, 3.0), done(0.015, 1, 0.0, 2.0), done(0.015, 2, 0.2, 2.0)]);
    let weights = [0.0, 0.01, 0.015];
    let plan = decide(&cfg(2, 20, 7, 0), 3, &weights, &runs, BOOT);
    assert!(plan.add.is_empty(), "{:?}", plan.add);
    assert_eq!(plan.groups[1].standing, Standing::Waiting);
    // Once w_j 0 has decided (met), the one run left goes to the widest.
    runs[0] = done(0.0, 1, 0.0, 10.0);
    let plan = decide(&cfg(2, 20, 7, 0), 3, &weights, &runs, BOOT);
    assert_eq!(plan.add.len(), 1);
    assert_eq!((plan.add[0].w_j, plan.add[0].seed), (0.015, 3));
    assert_eq!(plan.groups[1].standing, Standing::MaxRuns);
    // With room for every open group at 3 seeds, both go at once.
    runs[0] = pending(0.0, 1);
    let plan = decide(&cfg(2, 20, 9, 0), 3, &weights, &runs, BOOT);
    assert_eq!(plan.add.iter().map(|a| (a.w_j, a.seed)).collect::<Vec<_>>(), [(0.01, 3), (0.015, 3)]);
}

#[test]
fn refinement_puts_a_weight_at_the_geometric_midpoint_of_the_widest_front_gap() {
    // IQM front points (collision, jerk): w_j 0 (0.0, 10), 0.001 (0.01, 4),
    // 0.01 (0.04, 3.5). Normalised by the ranges 0.04 and 6.5, the first
    // gap is sqrt(0.25^2 + (6/6.5)^2) = 0.956, the second sqrt(0.75^2 +
    // (0.5/6.5)^2) = 0.754: the new weight goes between 0 and 0.001, at
    // half of 0.001.
    let mut runs = Vec::new();
    for (w, c, j) in [(0.0, 0.0, 10.0), (0.001, 0.01, 4.0), (0.01, 0.04, 3.5)] {
        runs.extend([done(w, 1, c, j), done(w, 2, c, j)]);
    }
    let weights = [0.0, 0.001, 0.01];
    let plan = decide(&cfg(2, 20, 100, 2), 3, &weights, &runs, BOOT);
    assert_eq!(plan.weights, [0.0, 0.001, 0.01, 0.0005]);
    assert_eq!(plan.add.len(), 2);
    assert_eq!(
        plan.add[0].reason,
        "front gap between w_j 0 and 0.001 (normalised distance 0.956) → w_j 0.0005, seed 1"
    );
    assert!(!plan.done);

    // With that weight there at (0.005, 7), the gaps are 0.478, 0.478 and
    // 0.754: the next goes at the geometric midpoint of 0.001 and 0.01.
    runs.extend([done(0.0005, 1, 0.005, 7.0), done(0.0005, 2, 0.005, 7.0)]);
    let plan = decide(&cfg(2, 20, 100, 2), 3, &plan.weights, &runs, BOOT);
    let mid = (0.001f64 * 0.01).sqrt();
    assert_eq!(plan.weights.last(), Some(&mid));
    // And then refine_front is spent.
    runs.extend([done(mid, 1, 0.02, 3.8), done(mid, 2, 0.02, 3.8)]);
    let plan = decide(&cfg(2, 20, 100, 2), 3, &plan.weights, &runs, BOOT);
    assert!(plan.add.is_empty() && plan.done);
}

/// Metrics a run "trains to", as a function of its weight and seed alone:
/// most seeds good, every fourth erratic where `w_j > 0`.
fn outcome(w_j: f64, seed: u64) -> RunMetrics {
    let h = (seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ w_j.to_bits()).wrapping_mul(0xff51_afd7_ed55_8ccd) >> 40;
    let erratic = seed.is_multiple_of(4) && w_j > 0.0;
    let c = if erratic { 0.2 + (h % 100) as f64 / 1000.0 } else { 0.004 * (h % 7) as f64 };
    RunMetrics {
        episodes: 100,
        collision_rate: c,
        avg_jerk: 8.0 - 300.0 * w_j + (h % 13) as f64 * 0.01,
        ..Default::default()
    }
}

/// Runs an adaptive sweep to its end with `workers` at once, finishing a
/// random one of the running runs each time (the order from `order`).
fn run_to_end(c: &Adaptive, grid: &[f64], workers: usize, order: u64) -> (BTreeSet<(u64, u64)>, Vec<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(order);
    let mut weights = grid.to_vec();
    let mut runs: Vec<Run> =
        grid.iter().flat_map(|&w| (1..=u64::from(c.min_seeds)).map(move |s| pending(w, s))).collect();
    let mut running: Vec<usize> = Vec::new();
    let mut leased = 0;
    loop {
        while running.len() < workers && leased < runs.len() {
            running.push(leased);
            leased += 1;
        }
        if running.is_empty() {
            let plan = decide(c, grid.len(), &weights, &runs, BOOT);
            assert!(plan.add.is_empty() && plan.done, "idle with nothing added, yet not done: {:?}", plan.groups);
            break;
        }
        let i = running.remove(rng.random_range(0..running.len()));
        let (w, s) = (runs[i].w_j, runs[i].seed);
        runs[i] = Run { w_j: w, seed: s, state: RunState::Succeeded, metrics: Some(outcome(w, s)) };
        let plan = decide(c, grid.len(), &weights, &runs, BOOT);
        weights = plan.weights;
        runs.extend(plan.add.iter().map(|a| pending(a.w_j, a.seed)));
    }
    (runs.iter().map(|r| (r.w_j.to_bits(), r.seed)).collect(), weights)
}

#[test]
fn the_same_sweep_ends_with_the_same_runs_whatever_the_workers_and_the_order() {
    let grid = [0.0, 0.00075, 0.005, 0.015];
    let mut both = cfg(3, 10, 120, 2);
    both.ci_width.insert("avg_jerk".into(), 0.08);
    let mut tight = cfg(2, 8, 17, 0);
    tight.ci_width.insert("collision_rate".into(), 0.003);
    for c in [cfg(3, 12, 200, 2), cfg(3, 12, 30, 2), tight, both] {
        let (want, weights) = run_to_end(&c, &grid, 1, 0);
        assert!(want.len() > grid.len() * c.min_seeds as usize, "the rule added runs");
        assert!(want.len() <= c.max_runs as usize);
        for (workers, order) in [(3, 1), (3, 2), (3, 3), (7, 4), (100, 5)] {
            assert_eq!(run_to_end(&c, &grid, workers, order), (want.clone(), weights.clone()), "{workers} workers");
        }
    }
}
