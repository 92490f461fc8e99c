//! An adaptive sweep on a real sled directory: the runs its decisions add,
//! their events, its standing in `status`, and a restart that adds nothing
//! twice.

use super::super::tests::{by, dir, open, result};
use super::*;
use crate::analysis::bootstrap::Bootstrap;
use crate::model::ids::WorkerId;
use crate::query::runs::Detail;
use crate::sched::requests::LeaseReply;
use crate::store::JobResult;

const ADAPTIVE: &str = "name = \"a\"\nw_j = [0.0, 0.01]\ntrain_steps = 100\ntest_steps = 10\ncheckpoint_every = 50\n\
    [adaptive]\nmin_seeds = 2\nmax_seeds = 3\nci_width = { collision_rate = 0.01 }\nmax_runs = 10\n";

/// Leases and completes every queued job with the result `of(w_j, seed)`;
/// returns the (w_j, seed) pairs in order.
fn finish_with(c: &Scheduler, w: &WorkerId, of: impl Fn(f64, u64) -> JobResult) -> Vec<(f64, u64)> {
    let mut done = vec![];
    while let LeaseReply::Job { job, spec, .. } = c.lease(w, 1).unwrap() {
        c.complete(&by(w, &job), &of(spec.w_j, spec.seed), 2).unwrap();
        done.push((spec.w_j, spec.seed));
    }
    done
}

/// `pairs` in grid order (w_j, then seed), for the runs of one decision
/// round, whose lease order the assertions do not depend on.
fn sorted(pairs: &[(f64, u64)]) -> Vec<(f64, u64)> {
    let mut v = pairs.to_vec();
    v.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    v
}

/// [`finish_with`], the collision rate of each run from `rate(w_j, seed)`.
fn finish(c: &Scheduler, w: &WorkerId, rate: impl Fn(f64, u64) -> f64) -> Vec<(f64, u64)> {
    finish_with(c, w, |w_j, seed| result(rate(w_j, seed)))
}

#[test]
fn a_weight_whose_ci_is_too_wide_gets_the_next_seed_until_max_seeds() {
    let d = dir();
    let c = open(d.path(), 0);
    let s = c.submit(ADAPTIVE).unwrap().sweep;
    let w = c.register("h", 1, 0).unwrap().0;
    // w_j 0: no collision in either seed, a CI of width 0 (met). w_j 0.01:
    // 0 and 0.25, whose IQM CI is [0, 0.25] (by hand: every resample's IQM
    // lies between the two values, and both extremes are drawn), so it
    // asks for seed 3.
    let rate = |w_j: f64, seed: u64| if w_j == 0.01 && seed == 2 { 0.25 } else { 0.0 };
    let done = finish(&c, &w, rate);
    assert_eq!(sorted(&done[..4]), [(0.0, 1), (0.0, 2), (0.01, 1), (0.01, 2)]);
    assert_eq!(done[4..], [(0.01, 3)], "decided once all four were in");
    let events = c.store().events().unwrap();
    let decided: Vec<&String> = events.iter().filter(|e| e.contains("adaptive:")).collect();
    assert_eq!(decided.len(), 1, "{decided:?}");
    assert!(decided[0].ends_with("w_j 0.01: collision_rate IQM CI width 0.2500 > 0.01 → seed 3"), "{}", decided[0]);
    // Seed 3 had none: the CI is still wider than 0.01, at max_seeds.
    let note = c.snapshot(Some(&s), 3).unwrap().sweeps[0].note.clone();
    assert_eq!(
        note,
        "adaptive, done, 5 of at most 10 runs; w_j 0: targets met (2 seeds); w_j 0.01: at max_seeds (3 seeds)"
    );
    let data = c.results(Some(&s), Detail::Metrics).unwrap();
    assert_eq!(data.runs.len(), 5);
    let (_, targets) = data.report(Bootstrap::default());
    let t = targets.unwrap();
    assert_eq!(t.targets.iter().map(|x| (x.w_j, x.met)).collect::<Vec<_>>(), [(0.0, true), (0.01, false)]);
    assert!(!t.all_met);
    // A restart decides again from what is stored, and adds nothing twice.
    drop(c);
    let c = open(d.path(), 10);
    assert!(matches!(c.lease(&w, 11).unwrap(), LeaseReply::Done));
    assert_eq!(c.store().sweep(&s).unwrap().unwrap().jobs.len(), 5);
    assert_eq!(c.snapshot(Some(&s), 11).unwrap().sweeps[0].note, note);
    // A store no coordinator serves (`status --data`) says the same.
    drop(c);
    let store = crate::store::once_released(|| crate::store::Store::open_existing(d.path())).unwrap();
    assert_eq!(crate::query::snapshot::from_store(&store, Some(&s)).unwrap().sweeps[0].note, note);
}

#[test]
fn a_cancelled_adaptive_sweep_waits_for_its_retry_and_then_grows() {
    let d = dir();
    let c = open(d.path(), 0);
    let s = c.submit(ADAPTIVE).unwrap().sweep;
    let w = c.register("h", 1, 0).unwrap().0;
    let rate = |w_j: f64, seed: u64| if w_j == 0.0 && seed == 2 { 0.25 } else { 0.0 };
    let LeaseReply::Job { job, spec, .. } = c.lease(&w, 1).unwrap() else { panic!("no job") };
    c.complete(&by(&w, &job), &result(rate(spec.w_j, spec.seed)), 2).unwrap();
    assert_eq!(c.cancel(&s, 3).unwrap(), 3);
    assert!(c.snapshot(Some(&s), 3).unwrap().sweeps[0].note.contains("paused"));
    assert_eq!(c.retry(&s, false, 4).unwrap().cancelled, 3);
    let mut done = finish(&c, &w, rate);
    done.push((spec.w_j, spec.seed));
    assert_eq!(sorted(&done), [(0.0, 1), (0.0, 2), (0.0, 3), (0.01, 1), (0.01, 2)], "seed 3 once resumed");
}

#[test]
fn a_front_gap_gets_a_new_weight_whose_runs_the_views_show() {
    let d = dir();
    let c = open(d.path(), 0);
    let file = ADAPTIVE.replace("max_seeds = 3", "max_seeds = 2").replace("max_runs", "refine_front = 1\nmax_runs");
    let s = c.submit(&file).unwrap().sweep;
    let w = c.register("h", 1, 0).unwrap().0;
    // Two front points, (0, 2) at w_j 0 and (0.5, 1) at 0.01: the gap
    // between them takes w_j 0.005 (half of 0.01, as one side is 0).
    let done = finish_with(&c, &w, |w_j, _| {
        let mut r = result(if w_j == 0.0 { 0.0 } else { 0.5 });
        r.metrics.avg_jerk = if w_j == 0.0 { 2.0 } else { 1.0 };
        r
    });
    assert_eq!(sorted(&done[..4]), [(0.0, 1), (0.0, 2), (0.01, 1), (0.01, 2)]);
    assert_eq!(sorted(&done[4..]), [(0.005, 1), (0.005, 2)]);
    let events = c.store().events().unwrap();
    let refined: Vec<&String> = events.iter().filter(|e| e.contains("front gap")).collect();
    assert_eq!(refined.len(), 2, "one event per run: {refined:?}");
    assert!(refined[0].contains("front gap between w_j 0 and 0.01") && refined[0].ends_with("w_j 0.005, seed 1"));
    let data = c.results(Some(&s), Detail::Metrics).unwrap();
    assert_eq!(data.grid, [0.0, 0.01, 0.005], "the file's weights, then the refined one");
    assert_eq!(data.runs.len(), 6);
    assert!(c.snapshot(Some(&s), 3).unwrap().sweeps[0].note.starts_with("adaptive, done, 6 of at most 10 runs"));
}

#[test]
fn the_runs_the_rule_may_add_are_in_the_outlook_and_widen_the_eta_into_a_range() {
    use crate::analysis::adaptive::outlook::Outlook;
    let d = dir();
    let c = open(d.path(), 0);
    let s = c.submit(&ADAPTIVE.replace("max_seeds = 3", "max_seeds = 6")).unwrap().sweep;
    let w = c.register("h", 1, 0).unwrap().0;
    // The first four runs, each leased at 1 ms and done at 2 ms: 110 steps
    // a millisecond. w_j 0.01's CI (width 0.25 against 0.01) asks for seed 3.
    for _ in 0..4 {
        let LeaseReply::Job { job, spec, .. } = c.lease(&w, 1).unwrap() else { panic!("no job") };
        c.complete(&by(&w, &job), &result(if spec.w_j == 0.01 && spec.seed == 2 { 0.25 } else { 0.0 }), 2).unwrap();
    }
    let snap = c.snapshot(Some(&s), 3).unwrap();
    let sw = &snap.sweeps[0];
    // At 3 seeds, 3 x (0.25 / 0.01)^2 is past max_seeds: 3 more likely, 3
    // at most (max_runs 10 would allow 5).
    assert_eq!(sw.outlook, Some(Outlook { likely: 3, most: 3 }));
    assert_eq!((sw.started, sw.ended), (Some(1), None));
    // Seed 3 queued (1 ms of work), then 3 more: 1 ms to 4 ms.
    let (lo, hi) = snap.eta_range.expect("a range");
    let eta = snap.eta_seconds.unwrap();
    assert!((lo - 0.001).abs() < 1e-9 && (hi - 0.004).abs() < 1e-9 && (eta - hi).abs() < 1e-9, "{lo} {eta} {hi}");
    // Once it is done: no range, and its span closes.
    finish(&c, &w, |_, _| 0.0);
    let snap = c.snapshot(Some(&s), 9).unwrap();
    assert_eq!(snap.eta_range, None);
    assert_eq!((snap.sweeps[0].started, snap.sweeps[0].ended), (Some(1), Some(2)));
}
