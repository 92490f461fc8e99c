//! Exact resume and seeding, in process: a job resumed from any of its
//! checkpoints ends bit-identical to the uninterrupted run.

use std::fs;
use std::path::Path;

use worker::{run_job, JobOutput, JobSpec};

fn spec(w_j: f64, seed: u64) -> JobSpec {
    JobSpec { train_steps: 2000, test_steps: 3000, checkpoint_every: 500, ..JobSpec::study(w_j, seed) }
}

/// A fresh temporary directory, removed when the guard drops.
fn tmp(name: &str) -> tempfile::TempDir {
    tempfile::Builder::new().prefix(&format!("worker-resume-{name}-")).tempdir().unwrap()
}

fn copy_dir(from: &Path, to: &Path) {
    fs::create_dir_all(to).unwrap();
    for e in fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            fs::copy(e.path(), target).unwrap();
        }
    }
}

fn run(spec: &JobSpec, dir: Option<&Path>, resume: bool) -> JobOutput {
    run_job(spec, dir, resume, &mut |_| {}).expect("job runs")
}

#[test]
fn resuming_from_any_checkpoint_is_bit_identical() {
    let s = spec(0.005, 4);
    let full_dir_tmp = tmp("full");
    let full_dir = full_dir_tmp.path();
    let full = run(&s, Some(full_dir), false);
    assert!(full.metrics.episodes > 10 && !full.records.is_empty());
    // Checkpointing itself changes nothing.
    assert_eq!(run(&s, None, false), full);

    for k in [500u64, 1000, 1500, 2000] {
        let dir_tmp = tmp(&format!("from-{k}"));
        let dir = dir_tmp.path();
        copy_dir(full_dir, dir);
        fs::write(dir.join("LATEST"), format!("ckpt-{k:012}")).unwrap();
        let resumed = run(&s, Some(dir), true);
        assert_eq!(resumed, full, "resumed from step {k}");
    }
}

#[test]
fn a_checkpoint_of_another_job_is_refused() {
    let dir_tmp = tmp("other");
    let dir = dir_tmp.path();
    run(&spec(0.0, 1), Some(dir), false);
    let err = run_job(&spec(0.0, 2), Some(dir), true, &mut |_| {}).unwrap_err();
    assert!(err.to_string().contains("another job"), "{err}");
    let missing = run_job(&spec(0.0, 1), Some(tmp("none").path()), true, &mut |_| {}).unwrap_err();
    assert!(missing.to_string().contains("no checkpoint"), "{missing}");
}

#[test]
fn same_seed_same_metrics_different_seed_different() {
    let a = run(&spec(0.0, 7), None, false);
    let b = run(&spec(0.0, 7), None, false);
    let c = run(&spec(0.0, 8), None, false);
    assert_eq!(a, b);
    assert_ne!(a.metrics, c.metrics);
}

#[test]
fn divergence_is_an_error_naming_the_step_not_a_panic() {
    let mut s = spec(0.0, 1);
    s.ddpg.critic_lr = 1e30;
    s.ddpg.actor_lr = 1e30;
    match run_job(&s, None, false, &mut |_| {}) {
        Err(worker::JobError::Diverged { step, .. }) => assert!((128..=2000).contains(&step), "step {step}"),
        other => panic!("expected divergence, got {other:?}"),
    }
}
