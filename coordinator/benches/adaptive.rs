//! How many runs adaptive seeds save (`analysis::adaptive`), on synthetic
//! results with no training: per-seed metrics drawn from a model of the
//! spread this product measured (README: the quick and study-budget
//! sweeps). Most seeds are good, near a weight's typical collision rate
//! and jerk; some are erratic: at `w_j = 0` their jerk is 2–4 times the
//! good seeds' (1.5 to 3.5 times; the study's seeds spread from 5.5 to
//! 23.2 m/s³), and at the two largest weights they collide 2 to 8
//! percentage points more often (the study's CI at 0.015 was 3.5 times as
//! wide as at 0.00075). A fifth of the seeds are erratic there.
//!
//! For each of several draws of the model, it finds the fewest seeds that
//! meet the targets at every weight when every weight gets the same number
//! (uniform), and the runs the adaptive rule spends for the same targets,
//! both with the `pareto` bootstrap (10,000 resamples). Goal: adaptive
//! needs at most 60% of the uniform runs.
//!
//! Run: `cargo bench -p coordinator --bench adaptive`.

use coordinator::analysis::adaptive::{self, Adaptive, Standing};
use coordinator::analysis::aggregate::{Run, RunState};
use coordinator::analysis::bootstrap::Bootstrap;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sim_core::RunMetrics;

/// The paper grid (spec section 9).
const GRID: [f64; 10] = [0.0, 0.00025, 0.0005, 0.00075, 0.001, 0.0025, 0.005, 0.0075, 0.01, 0.015];
/// Model draws (each a different "study").
const DRAWS: u64 = 20;
/// The fraction of erratic seeds where there are some.
const ERRATIC: f64 = 0.2;

/// The metrics seed `seed` reaches at weight `w_j` in draw `draw`.
fn model(draw: u64, w_j: f64, seed: u64) -> RunMetrics {
    let mut rng = ChaCha8Rng::seed_from_u64(draw ^ seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ w_j.to_bits());
    let mut normal = || {
        let (u, v): (f64, f64) = (rng.random_range(f64::EPSILON..1.0), rng.random());
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    };
    let (zc, zj) = (normal(), normal());
    let good_c = 0.002 + 2.0 * w_j;
    let good_j = 2.5 + 4.0 / (1.0 + 2000.0 * w_j);
    let mut c = (good_c + (0.001 + 0.2 * w_j) * zc).max(0.0);
    let mut j = good_j * (1.0 + 0.05 * zj);
    let mut rng = ChaCha8Rng::seed_from_u64(!draw ^ seed ^ w_j.to_bits().rotate_left(17));
    if w_j == 0.0 && rng.random_bool(ERRATIC) {
        j *= rng.random_range(1.5..3.5);
    }
    if w_j >= 0.01 && rng.random_bool(ERRATIC) {
        c += rng.random_range(0.02..0.08);
    }
    RunMetrics {
        episodes: 1000,
        collision_rate: c.min(1.0),
        avg_jerk: j,
        success_rate: 1.0 - c.min(1.0),
        ..Default::default()
    }
}

fn finished(draw: u64, w_j: f64, seed: u64) -> Run {
    Run { w_j, seed, state: RunState::Succeeded, metrics: Some(model(draw, w_j, seed)) }
}

/// Whether every weight meets its targets with `runs`.
fn all_met(cfg: &Adaptive, runs: &[Run]) -> bool {
    let never = Adaptive { max_seeds: cfg.min_seeds, refine_front: 0, ..cfg.clone() };
    let plan = adaptive::decide(&never, GRID.len(), &GRID, runs, Bootstrap::default());
    plan.groups.iter().all(|g| g.standing == Standing::Met)
}

fn main() {
    let cfg = Adaptive {
        min_seeds: 3,
        max_seeds: 40,
        ci_width: [("collision_rate".to_owned(), 0.02), ("avg_jerk".to_owned(), 1.0)].into(),
        refine_front: 0,
        max_runs: 10_000,
    };
    println!("targets: IQM 95% CI width collision_rate 0.02, avg_jerk 1.0 m/s³; 10 weights; seeds 3 to 40");
    println!("| draw | uniform seeds | uniform runs | adaptive runs | adaptive / uniform | seeds per w_j (adaptive) |");
    println!("|---|---|---|---|---|---|");
    let mut ratios = Vec::new();
    let (mut spent, mut uniform_spent) = (0, 0);
    for draw in 1..=DRAWS {
        // Uniform: the fewest seeds for all weights at which all meet.
        let uniform = (cfg.min_seeds..=cfg.max_seeds).find(|&n| {
            let runs: Vec<Run> =
                GRID.iter().flat_map(|&w| (1..=u64::from(n)).map(move |s| finished(draw, w, s))).collect();
            all_met(&cfg, &runs)
        });
        // Adaptive: every run it adds finishes before the next decision.
        let mut runs: Vec<Run> =
            GRID.iter().flat_map(|&w| (1..=u64::from(cfg.min_seeds)).map(move |s| finished(draw, w, s))).collect();
        let plan = loop {
            let plan = adaptive::decide(&cfg, GRID.len(), &GRID, &runs, Bootstrap::default());
            if plan.add.is_empty() {
                break plan;
            }
            runs.extend(plan.add.iter().map(|a| finished(draw, a.w_j, a.seed)));
        };
        let met = plan.groups.iter().all(|g| g.standing == Standing::Met);
        let per: Vec<String> = plan.groups.iter().map(|g| g.seeds.to_string()).collect();
        match uniform {
            Some(n) => {
                let u = n as usize * GRID.len();
                let ratio = runs.len() as f64 / u as f64;
                ratios.push(ratio);
                spent += runs.len();
                uniform_spent += u;
                println!(
                    "| {draw} | {n} | {u} | {}{} | {:.0}% | {} |",
                    runs.len(),
                    if met { "" } else { " (not all met)" },
                    100.0 * ratio,
                    per.join(" ")
                );
            }
            None => println!(
                "| {draw} | > {} | > {} | {} | | {} |",
                cfg.max_seeds,
                cfg.max_seeds as usize * GRID.len(),
                runs.len(),
                per.join(" ")
            ),
        }
    }
    ratios.sort_by(f64::total_cmp);
    if let (Some(lo), Some(hi)) = (ratios.first(), ratios.last()) {
        println!(
            "adaptive / uniform: median {:.0}%, from {:.0}% to {:.0}% over {} draws; all draws together {spent} runs \
             against {uniform_spent}, {:.0}% (goal: at most 60%)",
            100.0 * ratios[ratios.len() / 2],
            100.0 * lo,
            100.0 * hi,
            ratios.len(),
            100.0 * spent as f64 / uniform_spent.max(1) as f64
        );
    }
}
