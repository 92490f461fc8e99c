//! Synthetic stored sweeps for tests and benchmarks of the queries: a real
//! store written through the real [`Scheduler`] (submit, register, lease,
//! complete), with metrics, training records and traces drawn from a
//! seeded RNG so that no training is needed.

use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sim_core::trace::{TracePoint, TraceRow};
use sim_core::{Outcome, RunMetrics};
use worker::EpisodeRecord;

use crate::error::CoordError;
use crate::model::ids::SweepId;
use crate::model::jobs::Failure;
use crate::sched::requests::{LeaseRef, LeaseReply};
use crate::sched::scheduler::Scheduler;
use crate::store::{JobResult, Store};

/// What to store.
#[derive(Debug, Clone)]
pub struct Fixture {
    /// The weights.
    pub grid: Vec<f64>,
    /// Seeds per weight.
    pub seeds: u64,
    /// Training records per run.
    pub records: usize,
    /// Trace rows per representative episode.
    pub trace_rows: usize,
    /// Runs left unfinished: the last `pending` of the sweep's own runs in
    /// job order (runs an earlier fixture of the store holds are shared).
    pub pending: usize,
    /// Runs marked diverged, just before the pending ones.
    pub diverged: usize,
    /// The checkpoints each run uploads before it ends (the pending ones
    /// too): synthetic bytes of real sizes.
    pub history: History,
}

/// A run's checkpoint uploads, as a worker makes them: at each of
/// `checkpoints` steps, the replay rows added since the last one, the nets
/// and the state.
#[derive(Debug, Clone, Copy, Default)]
pub struct History {
    /// Checkpoints per run (0: none).
    pub checkpoints: u64,
    /// Transitions between checkpoints.
    pub rows: u64,
    /// Bytes of each incremental replay chunk (about 58 bytes a
    /// transition: next states are stored only at episode ends).
    pub chunk_bytes: usize,
    /// Bytes of the nets file.
    pub nets_bytes: usize,
    /// Bytes of the state file.
    pub state_bytes: usize,
}

impl History {
    /// A 1.5M-step run checkpointed every 100k steps: 15 chunks of 5.8 MB
    /// (87 MB of replay in all), nets of 160 kB and states of 1 MB.
    pub const STUDY: Self =
        Self { checkpoints: 15, rows: 100_000, chunk_bytes: 5_800_000, nets_bytes: 160_000, state_bytes: 1_000_000 };

    /// Uploads the history through `state`, as the holder of `by`.
    fn upload(&self, state: &Scheduler, by: &LeaseRef, rng: &mut ChaCha8Rng) -> Result<(), CoordError> {
        use worker::checkpoint::{replay_file_name, FileKind};
        let rows = self.rows.max(1);
        let noise = |n: usize, rng: &mut ChaCha8Rng| (0..n).map(|_| rng.random::<u8>()).collect::<Vec<u8>>();
        for k in 1..=self.checkpoints {
            let step = k * rows;
            let files = vec![
                (replay_file_name(step - rows, step), noise(self.chunk_bytes, rng)),
                (FileKind::Nets { step }.name(), noise(self.nets_bytes, rng)),
                (FileKind::State { step }.name(), noise(self.state_bytes, rng)),
            ];
            state.put_checkpoint(by, step, &files)?;
        }
        Ok(())
    }
}

/// Episodes of a fixture run's test.
const EPISODES: u64 = 300;

/// Synthetic metrics of `(w_j, seed)`: jerk falls and collisions rise with
/// `w_j`, plus seed noise, as in the study. Rates are counts over
/// [`EPISODES`], as a real test's are.
pub fn metrics(w_j: f64, rng: &mut ChaCha8Rng) -> RunMetrics {
    let n = EPISODES as f64;
    let count = |rate: f64| (rate.clamp(0.0, 1.0) * n).round();
    let collisions = count(0.01 + 4.0 * w_j + rng.random_range(0.0..0.02));
    let stops = count(rng.random_range(0.0..0.05)).min(n - collisions);
    let ahead = count(rng.random_range(0.5..1.0));
    let behind = count(rng.random_range(0.0..0.5)).min(n - ahead);
    RunMetrics {
        episodes: EPISODES,
        collision_rate: collisions / n,
        success_rate: (n - collisions - stops) / n,
        stop_rate: stops / n,
        timeout_rate: 0.0,
        avg_jerk: 5.0 / (1.0 + 300.0 * w_j) + rng.random_range(0.0..0.8),
        avg_accel: 1.0 + rng.random_range(0.0..0.3),
        avg_velocity: 22.0 + rng.random_range(0.0..3.0),
        merge_ahead_rate: ahead / n,
        merge_behind_rate: behind / n,
        multi_order_change_rate: count(rng.random_range(0.0..0.05)) / n,
        avg_return: -50.0 + rng.random_range(0.0..40.0),
    }
}

fn trace(rows: usize, rng: &mut ChaCha8Rng) -> Vec<TraceRow> {
    let p = |d: f64, v: f64| TracePoint { d, v, a: 0.0 };
    (0..rows)
        .map(|i| {
            let t = i as f64 * 0.1;
            TraceRow {
                t,
                m: TracePoint { d: 100.0 - 24.0 * t, v: 24.0, a: rng.random_range(-1.0..1.0) },
                p1: p(90.0 - 22.0 * t, 22.0),
                p2: p(60.0 - 22.0 * t, 22.0),
                f1: p(120.0 - 22.0 * t, 22.0),
                f2: p(150.0 - 22.0 * t, 22.0),
                jerk: rng.random_range(-5.0..5.0),
                absent: 0,
            }
        })
        .collect()
}

/// Writes the fixture's sweep into the store in `dir` (made if need be)
/// and returns its id. The first sweep of a store is named `fixture`, the
/// n-th `fixture n`: a file under a stored name would revise that sweep.
pub fn write(dir: &Path, f: &Fixture) -> Result<SweepId, CoordError> {
    let state = Scheduler::open(Store::open(dir)?, 60_000, 0)?;
    let name = match state.store().sweeps()?.len() {
        0 => "fixture".to_owned(),
        n => format!("fixture {}", n + 1),
    };
    let grid: Vec<String> = f.grid.iter().map(|w| format!("{w:?}")).collect();
    let toml = format!(
        "name = {name:?}\nw_j = [{}]\nseeds = {}\ntrain_steps = 1000\ntest_steps = 300000\ncheckpoint_every = 500\nmax_attempts = 1\n",
        grid.join(", "),
        f.seeds
    );
    let submitted = state.submit(&toml)?;
    // Runs an earlier sweep of the store holds are shared, done already:
    // the history below is that of this sweep's own runs.
    let (id, jobs) = (submitted.sweep, submitted.jobs - submitted.shared);
    let (worker, _) = state.register("fixture", 1, 0)?;
    let mut rng = ChaCha8Rng::seed_from_u64(42);
    for i in 0..jobs {
        let pending = i >= jobs.saturating_sub(f.pending);
        if pending && f.history.checkpoints == 0 {
            break; // left queued
        }
        let LeaseReply::Job { job, spec, .. } = state.lease(&worker, 1)? else { break };
        let by = LeaseRef { worker: worker.clone(), job: job.id.clone(), attempt: job.attempt };
        f.history.upload(&state, &by, &mut rng)?;
        if pending {
            continue; // left running, its checkpoints live
        }
        if i + f.diverged >= jobs.saturating_sub(f.pending) {
            state.fail(&by, &Failure::diverged("diverged at step 500"), 2)?;
            continue;
        }
        let records: Vec<EpisodeRecord> = (0..f.records)
            .map(|k| EpisodeRecord {
                end_step: 150 * (k as u64 + 1),
                episode_return: -80.0 + 70.0 * (k as f64 / f.records.max(1) as f64) + rng.random_range(-10.0..10.0),
                length: 150,
                outcome: if rng.random_bool(0.9) { Outcome::Success } else { Outcome::Collision },
            })
            .collect();
        let traces = vec![("merge_ahead".to_owned(), trace(f.trace_rows, &mut rng))];
        let result = JobResult {
            metrics: metrics(spec.w_j, &mut rng),
            records,
            traces_json: serde_json::to_string(&traces).unwrap_or_default(),
        };
        // Leased at 1 ms: each run took 90 s, plus a second per job index.
        state.complete(&by, &result, 1 + 90_000 + 1_000 * i as u64)?;
    }
    state.store().flush()?;
    Ok(id)
}
