//! Simulates episodes with a scripted policy and prints the section 8
//! metrics: the quickest end-to-end look at the simulator.
//!
//! `cargo run --release -p sim-core --example scripted -- [POLICY] [EPISODES] [SEED]`
//! with POLICY one of `gap` (default), `zero`, `random`, `brake`.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sim_core::{EnvConfig, MergeEnv, Observation, RunAccumulator};

/// Aims for the middle of the gap it is heading into, at the gap's speed;
/// drops back one gap when the one ahead of it is too short to fit.
fn gap_seeking(o: &Observation) -> f64 {
    let room = o.f1.d - o.p1.d - 5.0;
    let (front, back) = if room < 20.0 && o.m.d > 0.0 { (o.f1, o.f2) } else { (o.p1, o.f1) };
    let mid = (front.d + back.d) / 2.0;
    let dv = (front.v + back.v) / 2.0 - o.m.v;
    0.4 * (o.m.d - mid) + 0.5 * dv
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let policy = args.first().map_or("gap", String::as_str).to_owned();
    let parse = |i: usize, default: u64| -> u64 {
        args.get(i).map_or(default, |s| {
            s.parse().unwrap_or_else(|_| {
                eprintln!("error: argument {} must be a whole number, got `{s}`", i + 1);
                std::process::exit(2)
            })
        })
    };
    let (episodes, seed) = (parse(1, 1000), parse(2, 1));
    if !["gap", "zero", "random", "brake"].contains(&policy.as_str()) {
        eprintln!("error: unknown policy `{policy}`; use gap, zero, random or brake");
        std::process::exit(2);
    }

    let cfg = EnvConfig::default();
    let (a_min, a_max) = (cfg.merger.a_min, cfg.merger.a_max);
    let mut env = MergeEnv::new(cfg, seed).expect("the default config is valid");
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
    let mut run = RunAccumulator::default();
    let start = std::time::Instant::now();
    let mut steps = 0u64;
    for _ in 0..episodes {
        let mut obs = env.reset();
        loop {
            let a = match policy.as_str() {
                "zero" => 0.0,
                "random" => rng.random_range(a_min..=a_max),
                "brake" => a_min,
                _ => gap_seeking(&obs),
            };
            let r = env.step(a);
            steps += 1;
            obs = r.obs;
            if let Some(e) = r.episode {
                run.add(&e);
                break;
            }
        }
    }
    let m = run.metrics();
    let secs = start.elapsed().as_secs_f64();
    println!("policy {policy}, seed {seed}: {} episodes, {steps} steps in {secs:.2} s", m.episodes);
    println!("  success rate        {:.4}", m.success_rate);
    println!("  collision rate      {:.4}", m.collision_rate);
    println!("  stop rate           {:.4}", m.stop_rate);
    println!("  timeout rate        {:.4}", m.timeout_rate);
    println!("  average jerk        {:.4} m/s^3", m.avg_jerk);
    println!("  average |accel|     {:.4} m/s^2", m.avg_accel);
    println!("  average velocity    {:.4} m/s", m.avg_velocity);
    println!("  merge-ahead rate    {:.4}", m.merge_ahead_rate);
    println!("  merge-behind rate   {:.4}", m.merge_behind_rate);
    println!("  >1 order change     {:.4}", m.multi_order_change_rate);
    println!("  average return      {:.4}", m.avg_return);
}
