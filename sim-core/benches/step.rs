//! Env throughput: control steps per second with a fixed simple policy,
//! episode resets (and their 10 s traffic buffers) included in the time.
//!
//! Run: `cargo bench -p sim-core` (single-threaded by construction).

use std::hint::black_box;
use std::time::Instant;

use sim_core::{EnvConfig, MergeEnv, Observation};

/// Steer toward the mean speed of the two neighbours: a fixed, cheap policy.
fn policy(obs: &Observation) -> f64 {
    0.5 * ((obs.p1.v + obs.f1.v) / 2.0 - obs.m.v)
}

fn run(steps: u64) -> (f64, u64, u64) {
    let mut env = MergeEnv::new(EnvConfig::default(), 42).expect("default config is valid");
    let mut obs = env.reset();
    let start = Instant::now();
    let mut episodes = 0;
    for _ in 0..steps {
        let r = env.step(policy(&obs));
        obs = r.obs;
        if r.outcome.is_some() {
            episodes += 1;
            obs = env.reset();
        }
        black_box(&r.reward);
    }
    (start.elapsed().as_secs_f64(), episodes, env.traffic().stats().steps)
}

fn main() {
    // `cargo bench` passes `--bench`; `cargo test --benches` does not, and
    // then a short smoke run is enough.
    let full = std::env::args().any(|a| a == "--bench");
    let steps = if full { 10_000_000 } else { 10_000 };
    run(steps / 10); // warm-up
    let mut best = f64::INFINITY;
    let mut last = (0.0, 0, 0);
    for _ in 0..if full { 3 } else { 1 } {
        last = run(steps);
        best = best.min(last.0);
    }
    let (_, episodes, traffic_steps) = last;
    println!(
        "sim-core step: {steps} control steps, {episodes} episodes, {traffic_steps} traffic steps; \
         best of runs {best:.3} s = {:.0} control steps/s ({:.0} ns/step, resets included)",
        steps as f64 / best,
        best * 1e9 / steps as f64
    );
}
