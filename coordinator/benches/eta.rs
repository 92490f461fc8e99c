//! Does the ETA hold for an adaptive sweep (issue 45)? A replay of a real
//! study's pace through the real scheduler, on a virtual clock.
//!
//! The runs are those of `examples/td3-vs-ddpg.toml` at the study's
//! budgets (`benches/data/td3-vs-ddpg-runs.json`: each run's wall time and
//! test metrics, two workers on a 2-vCPU machine). The replayed sweep is
//! the adaptive study of the issue: `w_j` 0, 0.00075 and 0.015, 3 to 6
//! seeds, a collision-rate CI width target, at most 16 runs. Seeds 1-3 of a
//! weight are its DDPG runs; a later seed, which the study never ran, is
//! one of that weight's six runs (DDPG or TD3) drawn by a seeded RNG, with
//! its wall time and metrics. Two workers lease, heartbeat every 5 s of
//! virtual time (steps in proportion to the run's wall time) and complete
//! with the run's metrics, so the adaptive rule adds runs exactly as it
//! would for those results. Every 5 s the ETA, its range and the elapsed
//! time are read from `status`'s snapshot.
//!
//! Goal, from 25% of the sweep's time on: the time left inside the range
//! shown, and the point estimate within 20% of it.
//! `cargo bench -p coordinator --bench eta -- --bench` (`--all` prints
//! every reading from 25% on to stderr; `ETA_DEBUG=1` also each lease, and
//! the adaptive outlook at each reading). `--draws N` replays N sweeps:
//! the study's, then N - 1 whose every seed replays a run drawn from its
//! weight's six, so that the figures are not those of one order of runs;
//! `--draw K` replays draw K alone.

use std::collections::HashMap;

use coordinator::model::ids::WorkerId;
use coordinator::sched::requests::{LeaseProgress, LeaseRef, LeaseReply};
use coordinator::store::{JobResult, Store};
use coordinator::Scheduler;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Deserialize;

/// Virtual milliseconds between heartbeats (and ETA readings).
const BEAT_MS: u64 = 5_000;
const STEPS: u64 = 1_500_000;

const SWEEP: &str = "name = \"eta-replay\"\nw_j = [0.0, 0.00075, 0.015]\ntrain_steps = 1500000\ntest_steps = 1500000\n\
    checkpoint_every = 100000\n[adaptive]\nmin_seeds = 3\nmax_seeds = 6\nci_width = { collision_rate = 0.004 }\nmax_runs = 16\n";

#[derive(Deserialize)]
struct Data {
    runs: Vec<Real>,
}

#[derive(Deserialize, Clone)]
struct Real {
    w_j: f64,
    seed: u64,
    algorithm: String,
    wall_seconds: f64,
    metrics: sim_core::RunMetrics,
}

/// The real run that (w_j, seed) replays in draw `draw`: in draw 0, the
/// study's own DDPG run for seeds 1-3; else, and for any later seed, one
/// of the weight's six runs drawn by a seeded RNG.
fn real_of(runs: &[Real], w_j: f64, seed: u64, draw: u64) -> Real {
    let at: Vec<&Real> = runs.iter().filter(|r| r.w_j == w_j).collect();
    if let (0, Some(r)) = (draw, at.iter().find(|r| r.algorithm == "ddpg" && r.seed == seed)) {
        return (*r).clone();
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ w_j.to_bits() ^ draw.wrapping_mul(0x9e37_79b9_7f4a_7c15));
    at[rng.random_range(0..at.len())].clone()
}

/// One reading: the virtual time, the ETA and its range, in seconds.
type Reading = (f64, Option<f64>, Option<(f64, f64)>);

struct Slot {
    worker: WorkerId,
    job: Option<(LeaseRef, Real, u64)>,
}

/// A replayed sweep: its runs, its end in virtual seconds, its readings.
struct Replay {
    ran: usize,
    end: f64,
    readings: Vec<Reading>,
}

fn replay(data: &Data, draw: u64, debug: bool) -> anyhow::Result<Replay> {
    let dir = tempfile::tempdir()?;
    let c = Scheduler::open(Store::open(dir.path())?, 15_000, 0)?;
    let sweep = c.submit(SWEEP)?.sweep;
    let mut slots: Vec<Slot> = (0..2)
        .map(|i| Ok(Slot { worker: c.register(&format!("w{i}"), 1, 0)?.0, job: None }))
        .collect::<anyhow::Result<_>>()?;
    let mut readings: Vec<Reading> = vec![];
    let mut now = 0u64;
    let mut ran = 0;
    loop {
        for s in &mut slots {
            if s.job.is_none() {
                if let LeaseReply::Job { job, spec, .. } = c.lease(&s.worker, now)? {
                    let by = LeaseRef { worker: s.worker.clone(), job: job.id.clone(), attempt: job.attempt };
                    let real = real_of(&data.runs, spec.w_j, spec.seed, draw);
                    if debug {
                        eprintln!(
                            "lease {} w_j {} seed {} takes {:.0}",
                            now / 1000,
                            spec.w_j,
                            spec.seed,
                            real.wall_seconds
                        );
                    }
                    s.job = Some((by, real, now));
                }
            }
        }
        now += BEAT_MS;
        let mut progress: HashMap<WorkerId, Vec<LeaseProgress>> = HashMap::new();
        for s in &mut slots {
            let Some((by, real, start)) = &s.job else { continue };
            let done = (now - start) as f64 / 1000.0 / real.wall_seconds;
            if done >= 1.0 {
                let result = JobResult { metrics: real.metrics, records: vec![], traces_json: "[]".into() };
                c.complete(by, &result, now)?;
                s.job = None;
                ran += 1;
                continue;
            }
            let step = (done * 2.0 * STEPS as f64) as u64;
            let beat = LeaseProgress {
                job: by.job.clone(),
                attempt: by.attempt,
                step,
                total: 2 * STEPS,
                episodes: 0,
                recent: vec![],
                first: 1,
            };
            progress.entry(s.worker.clone()).or_default().push(beat);
        }
        for (w, beats) in &progress {
            c.heartbeat(w, beats, now)?;
        }
        let snap = c.snapshot(Some(&sweep), now)?;
        if !snap.any_open() {
            break;
        }
        if debug {
            let o = snap.sweeps.first().and_then(|s| s.outlook);
            eprintln!("debug {} outlook {o:?} done {ran}", now / 1000);
        }
        readings.push((now as f64 / 1000.0, snap.eta_seconds, snap.eta_range));
    }
    Ok(Replay { ran, end: now as f64 / 1000.0, readings })
}

/// Readings from 25% of the sweep's time on: how many, how many had the
/// time left in the range, how many the point within 20%, the worst error.
#[derive(Default)]
struct Score {
    checked: usize,
    inside: usize,
    close: usize,
    worst: f64,
}

/// Scores `r`, printing a table row per quarter if `table`, and every
/// reading from 25% on to stderr if `all`.
fn score(r: &Replay, table: bool, all: bool) -> Score {
    let mut sc = Score::default();
    let end = r.end;
    if table {
        println!("| elapsed | time left | eta | range | in range | point error |");
        println!("|---|---|---|---|---|---|");
    }
    let mut quarter_shown = -1;
    for &(t, point, range) in &r.readings {
        let left = end - t;
        let (lo, hi) = range.unwrap_or((point.unwrap_or(f64::NAN), point.unwrap_or(f64::NAN)));
        // The truth is known to a heartbeat: a run ends at the first one
        // after its time.
        let beat = BEAT_MS as f64 / 1000.0;
        let within = left >= lo - beat && left <= hi + beat;
        let error = point.map_or(f64::INFINITY, |p| ((p - left).abs() - beat).max(0.0) / left);
        if t >= 0.25 * end {
            if all {
                eprintln!("{t:.0} left {left:.0} point {point:?} range {range:?} error {:.0}%", 100.0 * error);
            }
            sc.checked += 1;
            sc.inside += usize::from(within);
            sc.close += usize::from(error <= 0.2);
            sc.worst = sc.worst.max(error);
        }
        let quarter = (t / end * 4.0).floor() as i64;
        if table && quarter > quarter_shown {
            quarter_shown = quarter;
            println!(
                "| {t:.0} s ({:.0}%) | {left:.0} s | {} | {} | {within} | {:.0}% |",
                100.0 * t / end,
                point.map_or("—".into(), |p| format!("{p:.0} s")),
                range.map_or("—".into(), |(a, b)| format!("{a:.0}–{b:.0} s")),
                100.0 * error
            );
        }
    }
    sc
}

fn main() -> anyhow::Result<()> {
    let data: Data = serde_json::from_str(include_str!("data/td3-vs-ddpg-runs.json"))?;
    let args: Vec<String> = std::env::args().collect();
    let all = args.iter().any(|a| a == "--all");
    let draws: u64 = match args.iter().position(|a| a == "--draws") {
        Some(i) => args.get(i + 1).and_then(|d| d.parse().ok()).ok_or_else(|| anyhow::anyhow!("--draws N"))?,
        None => 1,
    };
    let only: Option<u64> = args.iter().position(|a| a == "--draw").and_then(|i| args.get(i + 1)?.parse().ok());
    let debug = std::env::var_os("ETA_DEBUG").is_some();
    let mut total = Score::default();
    let first = only.unwrap_or(0);
    for draw in first..only.map_or(draws.max(1), |d| d + 1) {
        let r = replay(&data, draw, debug)?;
        println!("draw {draw}: replayed {} runs in {:.0} s of virtual time (2 workers)", r.ran, r.end);
        let sc = score(&r, draw == first, all && draw == first);
        println!(
            "draw {draw}, from 25% on: {} of {} readings had the time left in the range, {} of {} the point within 20% (worst {:.0}%)",
            sc.inside, sc.checked, sc.close, sc.checked, 100.0 * sc.worst
        );
        total.checked += sc.checked;
        total.inside += sc.inside;
        total.close += sc.close;
        total.worst = total.worst.max(sc.worst);
    }
    if draws > 1 {
        println!(
            "all {draws} draws, from 25% on: {} of {} in the range, {} of {} the point within 20% (worst {:.0}%)",
            total.inside,
            total.checked,
            total.close,
            total.checked,
            100.0 * total.worst
        );
    }
    Ok(())
}
