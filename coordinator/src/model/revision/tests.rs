use worker::DdpgConfig;

use super::*;
use crate::model::sweep_file::SweepFile;

const TWO_SEEDS: &str = r#"
name = "grow"
w_j = [0.0, 0.00075]
seeds = 2
train_steps = 1000
test_steps = 500
checkpoint_every = 250
"#;

/// No other sweep stores a run.
fn none() -> HashMap<RunKey, JobId> {
    HashMap::new()
}

/// The ids of `s`'s runs that its current revision lacks.
fn dropped(s: &Sweep) -> Vec<JobId> {
    let held: Vec<usize> = s.members();
    (0..s.jobs.len()).filter(|i| !held.contains(i)).map(|i| s.run_id(i)).collect()
}

fn sweep(text: &str) -> Sweep {
    SweepFile::parse(text).and_then(SweepFile::into_sweep).unwrap()
}

fn pairs(s: &Sweep) -> Vec<(f64, u64)> {
    s.current().map(|(_, j)| (j.w_j, j.seed)).collect()
}

#[test]
fn a_key_is_what_decides_the_result_and_nothing_else() {
    let base = JobSpec { checkpoint_every: 250, ..JobSpec::study(0.0, 1) };
    let k = run_key(&base, 1);
    assert_eq!(k.0.len(), 16);
    assert!(k.0.bytes().all(|b| b.is_ascii_hexdigit()));
    assert_eq!(run_key(&JobSpec { checkpoint_every: 7, ..base.clone() }, 1), k, "resume is bit-identical");
    assert_eq!(run_key(&JobSpec { w_j: -0.0, ..base.clone() }, 1), k, "-0 is 0");
    for other in [
        JobSpec { seed: 2, ..base.clone() },
        JobSpec { w_j: 0.00075, ..base.clone() },
        JobSpec { train_steps: 1, ..base.clone() },
        JobSpec { test_steps: 1, ..base.clone() },
        JobSpec { ddpg: DdpgConfig { tau: 0.5, ..base.ddpg.clone() }, ..base.clone() },
    ] {
        assert_ne!(run_key(&other, 1), k, "{other:?}");
    }
    assert_ne!(run_key(&base, 2), k, "a new result version is a new run");
    // TD3's keys do nothing to a DDPG run; TD3 itself is another run, and
    // so is each of its settings.
    let ddpg = |d: DdpgConfig| JobSpec { ddpg: d, ..base.clone() };
    assert_eq!(run_key(&ddpg(DdpgConfig { target_noise: 0.9, policy_delay: 7, ..base.ddpg.clone() }), 1), k);
    let td3 = DdpgConfig { algorithm: worker::Algorithm::Td3, ..base.ddpg.clone() };
    let t = run_key(&ddpg(td3.clone()), 1);
    assert_ne!(t, k);
    assert_ne!(run_key(&ddpg(DdpgConfig { policy_delay: 3, ..td3 }), 1), t);
}

#[test]
fn a_sweep_stored_before_keys_has_the_keys_of_version_1() {
    let mut s = sweep(TWO_SEEDS);
    let keys = s.keys.clone();
    assert_eq!(keys[1], run_key(&s.jobs[1], worker::RESULT_VERSION));
    s.keys.clear();
    assert_eq!((0..4).map(|i| s.key(i)).collect::<Vec<_>>(), keys, "RESULT_VERSION is 1 today");
    assert_eq!((s.revision(), s.current_id(), s.members()), (1, &s.id, vec![0, 1, 2, 3]));
}

#[test]
fn a_third_seed_adds_two_runs_and_keeps_the_four() {
    let stored = sweep(TWO_SEEDS);
    let next = sweep(&TWO_SEEDS.replace("seeds = 2", "seeds = 3"));
    let next_id = next.id.clone();
    let (s, r) = revise(&stored, next, false, &none()).unwrap();
    assert_eq!((r.number, &r.id), (2, &next_id));
    assert_eq!((r.added, r.kept, r.dropped), (vec![4, 5], vec![0, 1, 2, 3], vec![]));
    // Grid order, w_j major; runs 0-3 are the stored ones, unchanged.
    assert_eq!(s.members, Some(vec![0, 1, 4, 2, 3, 5]));
    assert_eq!(pairs(&s), [(0.0, 1), (0.0, 2), (0.0, 3), (0.00075, 1), (0.00075, 2), (0.00075, 3)]);
    assert_eq!(&s.jobs[..4], &stored.jobs[..]);
    assert_eq!((s.id.clone(), s.current_id(), s.revision()), (stored.id.clone(), &next_id, 2));
    assert!(s.answers_to(&stored.id) && s.answers_to(&next_id));
    assert_eq!(s.run_id(5), JobId::of_key(&s.keys[5]), "a run's id is its key");
    assert_eq!(s.run_id(5).0.len(), 16);
}

#[test]
fn a_dropped_weight_leaves_the_views_and_comes_back_as_it_was() {
    let stored = sweep(TWO_SEEDS);
    let (one, r) = revise(&stored, sweep(&TWO_SEEDS.replace("[0.0, 0.00075]", "[0.0]")), false, &none()).unwrap();
    assert_eq!((r.added, r.kept, r.dropped), (vec![], vec![0, 1], vec![2, 3]));
    assert_eq!(dropped(&one), [stored.run_id(2), stored.run_id(3)]);
    let (back, r) = revise(&one, sweep(TWO_SEEDS), false, &none()).unwrap();
    assert_eq!((r.number, r.added, r.kept, r.dropped), (3, vec![2, 3], vec![0, 1], vec![]));
    assert_eq!(back.jobs.len(), 4, "no run is stored twice");
    assert_eq!(back.members, Some(vec![0, 1, 2, 3]));
    assert!(dropped(&back).is_empty());
}

#[test]
fn checkpoint_every_and_max_attempts_change_no_run() {
    let stored = sweep(TWO_SEEDS);
    let text = TWO_SEEDS.replace("checkpoint_every = 250", "checkpoint_every = 100\nmax_attempts = 9");
    let (s, r) = revise(&stored, sweep(&text), false, &none()).unwrap();
    assert_eq!((r.added.len(), r.kept.len(), r.dropped.len()), (0, 4, 0));
    assert_eq!(s.file.max_attempts, 9);
    assert_eq!(s.jobs[0].checkpoint_every, 250, "a kept run keeps its spec");
}

#[test]
fn a_revision_that_changes_what_a_run_is_needs_new_revision() {
    let stored = sweep(TWO_SEEDS);
    for (text, field) in [
        (TWO_SEEDS.replace("train_steps = 1000", "train_steps = 2000"), "`train_steps`"),
        (TWO_SEEDS.replace("test_steps = 500", "test_steps = 50"), "`test_steps`"),
        (format!("{TWO_SEEDS}\n[ddpg]\ntau = 0.5"), "`ddpg`"),
        (format!("{TWO_SEEDS}\n[env]\ndt = 0.2"), "`env`"),
    ] {
        let e = revise(&stored, sweep(&text), false, &none()).unwrap_err().to_string();
        assert!(e.contains(field) && e.contains("--new-revision") && e.contains("`grow`"), "{e}");
    }
    let text = TWO_SEEDS.replace("train_steps = 1000", "train_steps = 2000");
    let (s, r) = revise(&stored, sweep(&text), true, &none()).unwrap();
    assert_eq!((r.added, r.kept, r.dropped), (vec![4, 5, 6, 7], vec![], vec![0, 1, 2, 3]));
    assert_eq!(dropped(&s).len(), 4);
    assert!(s.current().all(|(_, j)| j.train_steps == 2000));
}

#[test]
fn revisions_past_the_run_limit_are_refused() {
    let big = TWO_SEEDS.replace("seeds = 2", &format!("seeds = {}", MAX_RUNS / 2));
    let stored = sweep(&big);
    let e = revise(&stored, sweep(&big.replace("train_steps = 1000", "train_steps = 999")), true, &none()).unwrap_err();
    assert!(e.to_string().contains("limit is 100000"), "{e}");
}
