//! [`MergeEnv`]: continuous main-road traffic plus one merging vehicle at a
//! time, stepped by the policy's acceleration (spec sections 3 to 6).
//!
//! The env owns its only RNG, and its whole state (traffic, RNG, episode
//! sums, trace) is plain serde data, so a restored env continues bit for
//! bit. That is what lets a training job be checkpointed and resumed exactly.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::config::{ConfigError, EnvConfig};
use crate::idm::Idm;
use crate::metrics::{EpisodeAccumulator, EpisodeMetrics, MergeSide};
use crate::observation::{Kinematics, Observation};
use crate::reward::{self, Outcome, RewardParts};
use crate::trace::{TraceRow, Tracer};
use crate::traffic::{Intruder, Traffic};

/// What one control step produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepResult {
    /// The state after the step.
    pub obs: Observation,
    /// The step's reward, by part.
    pub reward: RewardParts,
    /// Set when the episode ended in this step.
    pub outcome: Option<Outcome>,
    /// The finished episode's metrics, set together with `outcome`.
    pub episode: Option<EpisodeMetrics>,
}

/// The merging vehicle of the current episode and its bookkeeping.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
struct Merger {
    kin: Kinematics,
    /// Id of the sensed `f1` at the start, `None` if it was virtual.
    first_follower: Option<u64>,
    /// Id of the first main-road vehicle behind the projection (or the next
    /// id to enter if none): every smaller id is ahead. Its change counts
    /// order changes, since no one overtakes on one lane.
    split: u64,
    acc: EpisodeAccumulator,
}

/// The on-ramp merging environment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MergeEnv {
    cfg: EnvConfig,
    idm: Idm,
    rng: ChaCha8Rng,
    traffic: Traffic,
    filled: bool,
    merger: Option<Merger>,
    episodes: u64,
    trace: Option<Tracer>,
}

impl MergeEnv {
    /// A new env: empty road, no episode. The road is filled on the first
    /// [`MergeEnv::reset`].
    pub fn new(cfg: EnvConfig, seed: u64) -> Result<Self, ConfigError> {
        cfg.validate()?;
        Ok(Self {
            idm: Idm::new(&cfg.idm, cfg.dt),
            rng: ChaCha8Rng::seed_from_u64(seed),
            traffic: Traffic::new(&cfg),
            filled: false,
            merger: None,
            episodes: 0,
            trace: None,
            cfg,
        })
    }

    /// The config this env runs.
    pub fn config(&self) -> &EnvConfig {
        &self.cfg
    }

    /// The main road.
    pub fn traffic(&self) -> &Traffic {
        &self.traffic
    }

    /// Episodes started since the env was created.
    pub fn episodes(&self) -> u64 {
        self.episodes
    }

    /// Whether an episode is running (reset called, no outcome yet).
    pub fn in_episode(&self) -> bool {
        self.merger.is_some()
    }

    /// Turns the per-step trace on or off; it starts at the next reset.
    pub fn set_trace(&mut self, on: bool) {
        self.trace = on.then(Tracer::default);
    }

    /// The trace of the current or last episode, if tracing is on; its
    /// neighbours are followed from the merge once the episode has ended
    /// (see [`crate::trace`]).
    pub fn trace(&self) -> Option<&[TraceRow]> {
        self.trace.as_ref().map(Tracer::rows)
    }

    /// The row of the merge in the trace, once the merging vehicle reached
    /// the merge point.
    pub fn trace_merge_row(&self) -> Option<usize> {
        self.trace.as_ref().and_then(Tracer::merge_row)
    }

    /// Starts a new episode: fills the road on the first call, runs the
    /// traffic-only buffer, then places a new merging vehicle (spec 4). An
    /// episode still running is abandoned without metrics.
    pub fn reset(&mut self) -> Observation {
        self.merger = None;
        if !self.filled {
            self.run_traffic(self.cfg.steps(self.cfg.episode.fill_time));
            self.filled = true;
        }
        self.run_traffic(self.cfg.steps(self.cfg.episode.buffer_time));

        let [lo, hi] = self.cfg.merger.initial_speed_range;
        let kin = Kinematics { d: self.cfg.road.zone_start_d, v: self.rng.random_range(lo..=hi), a: 0.0 };
        let (obs, split) = self.observe(kin);
        self.merger = Some(Merger { kin, first_follower: obs.f1.id, split, acc: EpisodeAccumulator::default() });
        self.episodes += 1;
        if let Some(trace) = &mut self.trace {
            trace.start(&obs, self.traffic.vehicles());
        }
        obs
    }

    /// Applies `accel` (clipped to `[a_min, a_max]`) for one step.
    ///
    /// # Panics
    /// If no episode is running, or if `accel` is NaN: both are bugs in
    /// the caller, not conditions of the simulation.
    pub fn step(&mut self, accel: f64) -> StepResult {
        assert!(!accel.is_nan(), "MergeEnv::step: the action is NaN");
        let cfg = &self.cfg;
        let mut m = self.merger.expect("MergeEnv::step: no episode is running; call reset()");
        let dt = cfg.dt;
        let a = accel.clamp(cfg.merger.a_min, cfg.merger.a_max);
        let jerk = (a - m.kin.a) / dt;

        // Traffic and the merging vehicle move in parallel from the state at
        // the start of the step. In the junction area and on the main road
        // the merging vehicle is a leader for whoever is behind it (spec 1).
        let intruder = (m.kin.d <= cfg.road.junction_length).then_some(Intruder { d: m.kin.d, v: m.kin.v });
        self.traffic.step(cfg, &self.idm, &mut self.rng, intruder);
        let before_merge_point = m.kin.d > 0.0;
        m.kin = Kinematics { d: m.kin.d - m.kin.v * dt, v: (m.kin.v + a * dt).max(0.0), a };

        let (obs, split) = self.observe(m.kin);
        let order_changes = split.abs_diff(m.split) as u32;
        m.split = split;
        let merged = before_merge_point && m.kin.d <= 0.0;
        if merged {
            // Spec 8 (our choice): compare at the merge point; a virtual f1
            // counts as ahead. Ids below `split` are ahead of the merger.
            let behind = m.first_follower.is_some_and(|f| f < split);
            m.acc.merged(if behind { MergeSide::Behind } else { MergeSide::Ahead });
        }

        let mut outcome = reward::outcome_of(cfg, &obs);
        if outcome.is_none() && m.acc.steps() + 1 >= cfg.episode.max_steps {
            outcome = Some(Outcome::Timeout);
        }
        let parts = RewardParts {
            merge: reward::merge_term(cfg, &obs),
            braking: reward::braking_term(cfg, &obs),
            jerk: reward::jerk_term(cfg, jerk),
            terminal: reward::terminal_reward(cfg, outcome),
        };
        m.acc.record(a, jerk, m.kin.v, parts.total(), order_changes);

        if let Some(trace) = &mut self.trace {
            trace.push(f64::from(m.acc.steps()) * dt, &obs, jerk, self.traffic.vehicles(), merged);
            if outcome.is_some() {
                trace.finish(&obs);
            }
        }
        let episode = outcome.map(|o| m.acc.finish(o));
        self.merger = if outcome.is_some() { None } else { Some(m) };
        StepResult { obs, reward: parts, outcome, episode }
    }

    /// Senses around `kin`, and the split id used to count order changes.
    fn observe(&self, kin: Kinematics) -> (Observation, u64) {
        let vehicles = self.traffic.vehicles();
        let behind = self.traffic.first_behind(kin.d);
        let split = vehicles.get(behind).map_or(self.traffic.next_id(), |v| v.id);
        (Observation::sense(&self.cfg, vehicles, behind, kin), split)
    }

    fn run_traffic(&mut self, steps: u64) {
        for _ in 0..steps {
            self.traffic.step(&self.cfg, &self.idm, &mut self.rng, None);
        }
    }

    /// Replaces the road for scripted scenarios in tests.
    #[cfg(test)]
    pub(crate) fn traffic_mut(&mut self) -> &mut Traffic {
        &mut self.traffic
    }
}
