//! One `(w_j, seed)` job: train DDPG on sim-core for `train_steps` control
//! steps, checkpointing every `checkpoint_every`, then test the
//! deterministic policy for `test_steps` on an env seeded apart.
//!
//! Every RNG of the job (agent, training env, test env) is derived from the
//! job's seed, and everything they and the learner hold is in the
//! checkpoint, so a resumed job ends bit-identical to an uninterrupted one.
//! The test phase is never checkpointed: it is deterministic and quick, and
//! restarts from the final training checkpoint.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sim_core::{EpisodeMetrics, MergeEnv, MergeSide, Observation, Outcome, RunAccumulator, RunMetrics, TraceRow};

use crate::agent::{AgentError, Ddpg};
use crate::checkpoint::{self, CheckpointError, State};
use crate::config::{JobSpec, SpecError};
use crate::record::{EpisodeRecord, Traces};
use crate::replay::Transition;
use crate::update::Workspace;

/// How often progress is reported, in control steps.
const PROGRESS_EVERY: u64 = 1000;
/// Episodes averaged in the progress report's recent return.
const RECENT: usize = 100;

/// Why a job did not produce metrics.
#[derive(Debug, thiserror::Error)]
pub enum JobError {
    /// The spec is invalid.
    #[error(transparent)]
    Spec(#[from] SpecError),
    /// Training diverged; this is a result of the seed, not an infrastructure failure.
    #[error("diverged at training step {step}: {source}")]
    Diverged {
        /// The control step at which it happened.
        step: u64,
        /// What went non-finite.
        source: AgentError,
    },
    /// A checkpoint could not be written or read.
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    /// The job was asked to stop (lease revoked or worker shutting down);
    /// a checkpoint of `step` was written if checkpoints are on.
    #[error("stopped at training step {step}")]
    Stopped {
        /// Training steps done.
        step: u64,
    },
    /// A resumed checkpoint belongs to another job.
    #[error("checkpoint in {dir} is for another job: {reason}")]
    Mismatch {
        /// The checkpoint directory.
        dir: PathBuf,
        /// What differs.
        reason: String,
    },
}

/// What a job reports as it runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Progress<'a> {
    /// Training.
    Train {
        /// Steps done.
        step: u64,
        /// Budget.
        total: u64,
        /// Every training episode finished so far, resumed ones included.
        records: &'a [EpisodeRecord],
        /// Mean return of the last episodes, if any.
        recent_return: Option<f64>,
    },
    /// A checkpoint was written and is complete on disk.
    Checkpointed {
        /// Its training step (the `ckpt-<step>` directory).
        step: u64,
        /// Replay pushes it covers: chunks ending past this are not part of it.
        replay_pushed: u64,
    },
    /// Testing.
    Test {
        /// Steps done.
        step: u64,
        /// Budget.
        total: u64,
        /// Episodes finished.
        episodes: u64,
    },
}

/// A finished job.
#[derive(Debug, Clone, PartialEq)]
pub struct JobOutput {
    /// Section 8 metrics over the test episodes.
    pub metrics: RunMetrics,
    /// Per-episode training records.
    pub records: Vec<EpisodeRecord>,
    /// Representative test episodes: `merge_ahead`, `merge_behind`, `collision`
    /// (the first of each, where one happened).
    pub traces: Traces,
}

/// Seeds of the job's RNGs, derived from the job seed.
struct Seeds {
    agent: u64,
    train_env: u64,
    test_env: u64,
}

impl Seeds {
    fn of(seed: u64) -> Self {
        let mut r = ChaCha8Rng::seed_from_u64(seed);
        Self { agent: r.next_u64(), train_env: r.next_u64(), test_env: r.next_u64() }
    }
}

/// Runs a job. With `checkpoints`, checkpoints go there, and with `resume`
/// the job continues from the newest one in it.
pub fn run_job(
    spec: &JobSpec,
    checkpoints: Option<&Path>,
    resume: bool,
    progress: &mut dyn FnMut(Progress),
) -> Result<JobOutput, JobError> {
    run_job_until(spec, checkpoints, resume, progress, &AtomicBool::new(false))
}

/// [`run_job`], stopping early with [`JobError::Stopped`] once `stop` is
/// set; a stop during training first writes a checkpoint.
pub fn run_job_until(
    spec: &JobSpec,
    checkpoints: Option<&Path>,
    resume: bool,
    progress: &mut dyn FnMut(Progress),
    stop: &AtomicBool,
) -> Result<JobOutput, JobError> {
    run(spec, checkpoints, resume, progress, stop, &Threads::ONE)
}

/// How many threads a job's matrix products may use: `max`, or with `now`
/// as many as it says (clamped to `1..=max`), asked again every
/// [`PROGRESS_EVERY`] training steps (a worker gives a job more as the
/// sweep's last jobs leave cores idle). The bits of the job do not depend
/// on either ([`crate::gemm::matmul`]).
#[derive(Clone, Copy)]
pub struct Threads<'a> {
    /// The size of the job's thread pool.
    pub max: usize,
    /// Threads to use from now on; `None`: always `max`.
    pub now: Option<&'a (dyn Fn() -> usize + Sync)>,
}

impl Threads<'static> {
    /// One thread: no pool.
    pub const ONE: Self = Self::fixed(1);

    /// Always `n` threads.
    pub const fn fixed(n: usize) -> Self {
        Threads { max: if n == 0 { 1 } else { n }, now: None }
    }
}

/// The `--threads-per-job` of `worker join`: a number of threads, or
/// `auto`, the worker's cores shared among the jobs it is running.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ThreadsPerJob {
    /// This many threads each (1, the default: no pool).
    Fixed(usize),
    /// `cores / jobs running` each, at least 1, decided again every
    /// [`PROGRESS_EVERY`] steps.
    Auto,
}

impl Default for ThreadsPerJob {
    /// One thread a job (our choice): on a machine whose vCPUs are
    /// hyperthreads of few cores, as the CI's, a second thread on a
    /// product saves nothing (README, "Threads for a sweep's tail").
    fn default() -> Self {
        Self::Fixed(1)
    }
}

/// The most threads `--threads-per-job` takes.
pub const MAX_THREADS_PER_JOB: usize = 256;

impl std::str::FromStr for ThreadsPerJob {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if s == "auto" {
            return Ok(Self::Auto);
        }
        match s.parse::<usize>() {
            Ok(n @ 1..=MAX_THREADS_PER_JOB) => Ok(Self::Fixed(n)),
            _ => Err(format!("'{s}' is neither 'auto' nor a thread count from 1 to {MAX_THREADS_PER_JOB}")),
        }
    }
}

impl Threads<'_> {
    fn current(&self) -> usize {
        let max = self.max.max(1);
        self.now.map_or(max, |now| now().clamp(1, max))
    }
}

/// [`run_job_until`] with `threads` for the matrix products: with more
/// than one, the job runs inside a rayon pool of `threads.max` threads.
pub fn run_job_with(
    spec: &JobSpec,
    checkpoints: Option<&Path>,
    resume: bool,
    progress: &mut (dyn FnMut(Progress) + Send),
    stop: &AtomicBool,
    threads: &Threads,
) -> Result<JobOutput, JobError> {
    if threads.max <= 1 {
        return run(spec, checkpoints, resume, progress, stop, &Threads::ONE);
    }
    let pool =
        rayon::ThreadPoolBuilder::new().num_threads(threads.max).thread_name(|i| format!("job-products-{i}")).build();
    match pool {
        Ok(pool) => pool.install(|| run(spec, checkpoints, resume, progress, stop, threads)),
        Err(e) => {
            tracing::warn!("no thread pool for the job ({e}): it runs on one thread");
            run(spec, checkpoints, resume, progress, stop, &Threads::ONE)
        }
    }
}

fn run(
    spec: &JobSpec,
    checkpoints: Option<&Path>,
    resume: bool,
    progress: &mut dyn FnMut(Progress),
    stop: &AtomicBool,
    threads: &Threads,
) -> Result<JobOutput, JobError> {
    spec.validate()?;
    let seeds = Seeds::of(spec.seed);
    let (mut agent, mut st) = start(spec, checkpoints, resume, &seeds)?;

    let cfg = spec.env_config();
    let mut ws = Workspace::new(&agent);
    ws.set_threads(threads.current());
    while st.step < spec.train_steps {
        let obs = match st.obs {
            Some(o) => o,
            None => st.env.reset(),
        };
        let s = obs.normalized(&cfg);
        let u = agent.explore(&s);
        let r = st.env.step(agent.accel(u));
        let t = Transition {
            s,
            u,
            r: r.reward.total() as f32,
            terminated: f32::from(u8::from(r.outcome.is_some_and(Outcome::is_terminal))),
            s_next: r.obs.normalized(&cfg),
        };
        agent.observe(&t, &mut ws).map_err(|source| JobError::Diverged { step: st.step + 1, source })?;
        st.step += 1;
        st.obs = Some(r.obs);
        if let Some(e) = r.episode {
            st.obs = None;
            st.records.push(EpisodeRecord {
                end_step: st.step,
                episode_return: e.episode_return,
                length: e.steps,
                outcome: e.outcome,
            });
        }
        if st.step % PROGRESS_EVERY == 0 || st.step == spec.train_steps {
            ws.set_threads(threads.current());
            let recent = &st.records[st.records.len().saturating_sub(RECENT)..];
            let recent_return = (!recent.is_empty())
                .then(|| recent.iter().map(|r| r.episode_return).sum::<f64>() / recent.len() as f64);
            progress(Progress::Train { step: st.step, total: spec.train_steps, records: &st.records, recent_return });
        }
        #[cfg(feature = "test-hooks")]
        crate::pause::at(
            st.step,
            st.step % PROGRESS_EVERY == 0 || st.step == spec.train_steps,
            st.records.len(),
            spec,
            stop,
        );
        let stopping = stop.load(Ordering::Relaxed);
        if let Some(dir) = checkpoints {
            if stopping || st.step % spec.checkpoint_every == 0 || st.step == spec.train_steps {
                let since = st.replay_pushed;
                st.actor_adam_t = agent.actor_opt.t;
                st.critic_adam_t = agent.critic_opt.t;
                st.agent_rng = agent.rng.clone();
                st.replay_pushed = agent.replay.pushed();
                checkpoint::save(dir, &agent, &st, since)?;
                progress(Progress::Checkpointed { step: st.step, replay_pushed: st.replay_pushed });
            }
        }
        if stopping {
            return Err(JobError::Stopped { step: st.step });
        }
    }

    let (metrics, traces) = test(&agent, spec, seeds.test_env, progress, stop)?;
    Ok(JobOutput { metrics, records: st.records, traces })
}

/// The agent and state a job starts from: its checkpoint in `checkpoints`
/// when resuming (refused if it is another job's), else fresh from its
/// seeds.
fn start(spec: &JobSpec, checkpoints: Option<&Path>, resume: bool, seeds: &Seeds) -> Result<(Ddpg, State), JobError> {
    match (resume, checkpoints) {
        (true, Some(dir)) => {
            let (agent, st) = checkpoint::load(dir)?;
            if st.spec != *spec {
                let reason = format!(
                    "stored w_j {} seed {}, asked w_j {} seed {} (or budgets/configs differ)",
                    st.spec.w_j, st.spec.seed, spec.w_j, spec.seed
                );
                return Err(JobError::Mismatch { dir: dir.to_owned(), reason });
            }
            Ok((agent, st))
        }
        _ => {
            let agent = Ddpg::new(spec.ddpg.clone(), &spec.env_config(), seeds.agent);
            let env = MergeEnv::new(spec.env_config(), seeds.train_env).map_err(SpecError::from)?;
            let st = State::fresh(spec, agent.rng.clone(), env);
            Ok((agent, st))
        }
    }
}

/// Runs the deterministic policy for `test_steps` control steps. An episode
/// still running when the budget ends is not counted.
fn test(
    agent: &Ddpg,
    spec: &JobSpec,
    seed: u64,
    progress: &mut dyn FnMut(Progress),
    stop: &AtomicBool,
) -> Result<(RunMetrics, Traces), JobError> {
    let cfg = spec.env_config();
    let mut env = MergeEnv::new(cfg.clone(), seed).map_err(SpecError::from)?;
    env.set_trace(true);
    let mut run = RunAccumulator::default();
    let mut traces = Traces::new();
    let mut obs: Option<Observation> = None;
    for step in 1..=spec.test_steps {
        let o = match obs {
            Some(o) => o,
            None => env.reset(),
        };
        let r = env.step(agent.accel(agent.policy(&o.normalized(&cfg))));
        obs = Some(r.obs);
        if let Some(e) = r.episode {
            obs = None;
            run.add(&e);
            if let Some(name) = representative(&e) {
                if !traces.iter().any(|(n, _)| n == name) {
                    traces.push((name.to_owned(), env.trace().map(<[TraceRow]>::to_vec).unwrap_or_default()));
                }
            }
        }
        if step % PROGRESS_EVERY == 0 && stop.load(Ordering::Relaxed) {
            return Err(JobError::Stopped { step: spec.train_steps });
        }
        if step % PROGRESS_EVERY == 0 || step == spec.test_steps {
            progress(Progress::Test { step, total: spec.test_steps, episodes: run.metrics().episodes });
        }
    }
    Ok((run.metrics(), traces))
}

/// The trace name an episode stands for, if it is of a kind we keep.
fn representative(e: &EpisodeMetrics) -> Option<&'static str> {
    match (e.outcome, e.merge) {
        (Outcome::Collision, _) => Some("collision"),
        (_, Some(MergeSide::Ahead)) => Some("merge_ahead"),
        (_, Some(MergeSide::Behind)) => Some("merge_behind"),
        _ => None,
    }
}
