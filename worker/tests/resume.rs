//! Exact resume and seeding, in process: a job resumed from any of its
//! checkpoints ends bit-identical to the uninterrupted run.

use std::fs;
use std::path::Path;

use std::sync::atomic::AtomicBool;

use worker::{run_job, run_job_with, JobOutput, JobSpec, Threads};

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

/// Rewrites every replay chunk in `dir` as releases before sparse next
/// states wrote them (every row's next state stored); returns the bytes
/// (sparse, dense).
fn densify_replay_chunks(dir: &Path) -> (u64, u64) {
    use candle_core::{Device, Tensor};
    let (mut sparse, mut dense) = (0, 0);
    for e in fs::read_dir(dir).unwrap().flatten() {
        let path = e.path();
        if !path.file_name().unwrap().to_string_lossy().starts_with("replay-") {
            continue;
        }
        sparse += fs::metadata(&path).unwrap().len();
        let mut map = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
        let v = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let rows = map.remove("s_next_rows").expect("written sparse").to_vec1::<u32>().unwrap();
        let s = v(&map["s"]);
        let next = worker::replay::ReplayChunk::dense_next(&s, &rows, &v(&map["s_next"])).unwrap();
        map.insert("s_next".into(), Tensor::from_vec(next.clone(), next.len(), &Device::Cpu).unwrap());
        candle_core::safetensors::save(&map, &path).unwrap();
        dense += fs::metadata(&path).unwrap().len();
    }
    (sparse, dense)
}

#[test]
fn replay_chunks_store_next_states_once_and_the_dense_layout_still_resumes_bit_identically() {
    let s = spec(0.005, 4);
    let full_tmp = tmp("sparse");
    let full = run(&s, Some(full_tmp.path()), false);
    let dir_tmp = tmp("dense");
    let dir = dir_tmp.path();
    copy_dir(full_tmp.path(), dir);
    let (sparse, dense) = densify_replay_chunks(dir);
    // 14 floats a transition instead of 25, plus an episode end's next
    // state every ~150 steps.
    eprintln!("replay chunks of 2000 transitions: sparse {sparse} B, dense {dense} B");
    assert!(sparse * 100 < dense * 60, "sparse {sparse} B, dense {dense} B");
    fs::write(dir.join("LATEST"), format!("ckpt-{:012}", 1000)).unwrap();
    assert_eq!(run(&s, Some(dir), true), full, "a checkpoint of the dense layout resumes exactly");
}

/// FNV-1a over the bits of every training record.
fn digest(out: &JobOutput) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for r in &out.records {
        for word in [r.end_step, r.episode_return.to_bits(), u64::from(r.length)] {
            for byte in word.to_le_bytes() {
                h = (h ^ u64::from(byte)).wrapping_mul(0x0100_0000_01b3);
            }
        }
    }
    h
}

/// One short job's bits, written down on 2026-12-16 (before the global
/// allocator and any speed work on the learner): work that makes training
/// faster must leave every one of them unchanged.
#[test]
fn a_short_job_gives_the_bits_pinned_before_the_speed_work() {
    let out = run(&spec(0.00075, 3), None, false);
    let metrics = serde_json::to_string(&out.metrics).unwrap();
    // `worker train --wj 0.00075 --seed 3 --train-steps 2000 --test-steps
    // 3000 --json` printed the same metrics, from a release build.
    let pinned = concat!(
        r#"{"episodes":68,"collision_rate":0.8676470588235294,"success_rate":0.1323529411764706,"#,
        r#""stop_rate":0.0,"timeout_rate":0.0,"avg_jerk":0.6326994881652264,"avg_accel":2.5947940565880314,"#,
        r#""avg_velocity":30.450962701659083,"merge_ahead_rate":0.6617647058823529,"merge_behind_rate":0.0,"#,
        r#""multi_order_change_rate":0.0,"avg_return":-1.1605379722474103}"#
    );
    assert_eq!(metrics, pinned);
    assert_eq!((out.records.len(), digest(&out)), (35, 0x38ff_0d07_5cf7_f9f9));
}

/// The same job with its products split over 2 and 4 threads, and with a
/// count that changes as it runs (as `--threads-per-job auto` does when
/// other jobs end), gives the single-threaded bits.
#[test]
fn the_thread_count_does_not_change_the_bits() {
    let s = spec(0.00075, 3);
    let want = run(&s, None, false);
    let stop = AtomicBool::new(false);
    let calls = std::sync::atomic::AtomicUsize::new(0);
    let changing = || 1 + calls.fetch_add(1, std::sync::atomic::Ordering::Relaxed) % 4;
    for threads in [Threads::fixed(2), Threads::fixed(4), Threads { max: 4, now: Some(&changing) }] {
        let got = run_job_with(&s, None, false, &mut |_| {}, &stop, &threads).expect("job runs");
        assert_eq!(got.metrics, want.metrics, "{} threads", threads.max);
        assert_eq!(digest(&got), digest(&want), "{} threads", threads.max);
    }
    assert!(calls.into_inner() >= 2, "the count was asked for again as the job ran");
}

fn td3(w_j: f64, seed: u64) -> JobSpec {
    let mut s = spec(w_j, seed);
    s.ddpg.algorithm = worker::Algorithm::Td3;
    s
}

/// TD3 keeps DDPG's guarantees: resumed from any checkpoint (its second
/// critic, that critic's target and moments in them) and at any thread
/// count it gives the uninterrupted single-threaded bits; and it is not
/// DDPG's run.
#[test]
fn td3_resumes_bit_identically_at_any_thread_count() {
    let s = td3(0.005, 4);
    let full_tmp = tmp("td3-full");
    let full = run(&s, Some(full_tmp.path()), false);
    assert!(full.metrics.episodes > 10);
    assert_ne!(digest(&full), digest(&run(&spec(0.005, 4), None, false)), "TD3 trains otherwise than DDPG");
    for k in [500u64, 1500] {
        let dir_tmp = tmp(&format!("td3-from-{k}"));
        copy_dir(full_tmp.path(), dir_tmp.path());
        fs::write(dir_tmp.path().join("LATEST"), format!("ckpt-{k:012}")).unwrap();
        assert_eq!(run(&s, Some(dir_tmp.path()), true), full, "TD3 resumed from step {k}");
    }
    let stop = AtomicBool::new(false);
    let got = run_job_with(&s, None, false, &mut |_| {}, &stop, &Threads::fixed(3)).expect("job runs");
    assert_eq!((got.metrics, digest(&got)), (full.metrics, digest(&full)));
    // A DDPG checkpoint does not resume as TD3: the spec differs.
    let ddpg_tmp = tmp("td3-ddpg");
    run(&spec(0.005, 4), Some(ddpg_tmp.path()), false);
    assert!(run_job(&s, Some(ddpg_tmp.path()), true, &mut |_| {}).is_err());
}
