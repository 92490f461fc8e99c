//! Learning really happens: after 200k training steps at w_j = 0, the
//! deterministic policy succeeds clearly more often than a zero-acceleration
//! policy and a uniformly random one on the same task.
//!
//! Calibration (an independent prototype of the spec, 300 test episodes):
//! zero ≈ 48%, random ≈ 63%, DDPG after 200k steps ≈ 96–99%. Our env gives
//! about 56% and 62% for the baselines, and seed 1 learns to about 99%.
//! DDPG is unstable: some seeds fall into a "stop before merging" optimum
//! for a while (the study's jagged curves), which is why this test pins a
//! seed and the product runs many.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sim_core::{EnvConfig, MergeEnv, RunAccumulator};
use worker::{run_job, JobSpec};

// What the binaries that train use.
#[global_allocator]
static GLOBAL: worker::alloc::Allocator = worker::alloc::ALLOCATOR;

/// Success rate of a fixed policy over `episodes` episodes.
fn baseline(episodes: u32, mut policy: impl FnMut() -> f64) -> f64 {
    let mut env = MergeEnv::new(EnvConfig::default(), 99).expect("valid");
    let mut run = RunAccumulator::default();
    for _ in 0..episodes {
        env.reset();
        loop {
            if let Some(e) = env.step(policy()).episode {
                run.add(&e);
                break;
            }
        }
    }
    run.metrics().success_rate
}

#[test]
fn ddpg_beats_zero_and_random_policies_after_200k_steps() {
    worker::alloc::keep_memory();
    let zero = baseline(300, || 0.0);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let random = baseline(300, || rng.random_range(-4.5..=2.6));
    assert!((0.4..0.75).contains(&zero) && (0.45..0.8).contains(&random), "baselines {zero} {random}");

    let spec =
        JobSpec { train_steps: 200_000, test_steps: 25_000, checkpoint_every: 200_000, ..JobSpec::study(0.0, 1) };
    let out = run_job(&spec, None, false, &mut |_| {}).expect("training runs");
    let m = out.metrics;
    eprintln!("DDPG after 200k steps: {m:?}; zero {zero:.3}, random {random:.3}");
    assert!(m.episodes >= 200, "{} test episodes", m.episodes);
    let best_baseline = zero.max(random);
    assert!(m.success_rate > best_baseline + 0.2, "DDPG {:.3} vs baselines {zero:.3} / {random:.3}", m.success_rate);
    // It merges mostly ahead of its first follower, as in the prototype.
    assert!(m.merge_ahead_rate > 0.8, "merge-ahead {}", m.merge_ahead_rate);
}
