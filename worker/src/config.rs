//! The DDPG hyperparameters (spec section 7) and the spec of one
//! `(w_j, seed)` job. Defaults are the study's values.

use serde::{Deserialize, Serialize};
use sim_core::EnvConfig;

/// The largest values a spec may ask for, so that a job that is accepted
/// can be run: each bounds memory or time a careless or hostile sweep file
/// could otherwise claim (the study's values are far inside).
pub mod limits {
    /// Hidden layer width.
    pub const MAX_HIDDEN: usize = 4096;
    /// Mini-batch size.
    pub const MAX_BATCH: usize = 65_536;
    /// Replay capacity in transitions (about 1.1 GiB of replay; the study
    /// uses 1.5M).
    pub const MAX_REPLAY: usize = 10_000_000;
    /// Training or test budget, in control steps.
    pub const MAX_STEPS: u64 = 10_000_000_000;
    /// The jerk weight (the study sweeps up to 0.015).
    pub const MAX_W_J: f64 = 1000.0;
}

/// Why a job or DDPG config was rejected; `field` names the offending value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SpecError {
    /// A DDPG or job field is out of range.
    #[error("invalid job spec: `{field}` = {value}: {reason}")]
    Invalid {
        /// Dotted path of the field.
        field: &'static str,
        /// The rejected value.
        value: String,
        /// What it must satisfy.
        reason: &'static str,
    },
    /// The env config is invalid.
    #[error(transparent)]
    Env(#[from] sim_core::ConfigError),
}

/// The learning algorithm of a run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Algorithm {
    /// DDPG (spec section 7), the study's.
    #[default]
    Ddpg,
    /// TD3 (Fujimoto, van Hoof and Meger, 2018): DDPG with twin critics,
    /// target policy smoothing and delayed actor and target updates.
    Td3,
}

impl Algorithm {
    /// Its name in sweep files, `ddpg` or `td3`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Ddpg => "ddpg",
            Self::Td3 => "td3",
        }
    }

    fn is_ddpg(&self) -> bool {
        *self == Self::Ddpg
    }
}

impl std::fmt::Display for Algorithm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// TD3's own values (the paper's; our choice for this scenario), in the
/// actor's tanh space.
pub mod td3 {
    /// Std of the Gaussian noise on the target action.
    pub const TARGET_NOISE: f64 = 0.2;
    /// That noise is clipped to `[-TARGET_NOISE_CLIP, TARGET_NOISE_CLIP]`.
    pub const TARGET_NOISE_CLIP: f64 = 0.5;
    /// Critic updates per actor and target update.
    pub const POLICY_DELAY: u32 = 2;
    /// The longest delay a spec may ask for.
    pub const MAX_POLICY_DELAY: u32 = 1000;
}

fn is_target_noise(v: &f64) -> bool {
    v.to_bits() == td3::TARGET_NOISE.to_bits()
}

fn is_target_noise_clip(v: &f64) -> bool {
    v.to_bits() == td3::TARGET_NOISE_CLIP.to_bits()
}

fn is_policy_delay(v: &u32) -> bool {
    *v == td3::POLICY_DELAY
}

/// DDPG hyperparameters (spec 7), and TD3's three on top of them. A key at
/// its default is not serialised, so the content (and the run ids) of
/// every spec written before TD3 existed stays what it was.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DdpgConfig {
    /// Hidden layer widths of both networks (64, 64).
    pub hidden: [usize; 2],
    /// Actor learning rate (1e-4).
    pub actor_lr: f64,
    /// Critic learning rate (1e-3).
    pub critic_lr: f64,
    /// Adam weight decay: 0, deliberately (candle's `ParamsAdamW` default is 0.01).
    pub weight_decay: f64,
    /// Adam first-moment decay (0.9).
    pub beta1: f64,
    /// Adam second-moment decay (0.999).
    pub beta2: f64,
    /// Adam epsilon (1e-8).
    pub eps: f64,
    /// Soft target update coefficient (0.001).
    pub tau: f64,
    /// Discount (0.99).
    pub gamma: f64,
    /// Mini-batch size (128).
    pub batch_size: usize,
    /// Replay memory capacity in transitions (1,500,000).
    pub replay_capacity: usize,
    /// Std of the Gaussian exploration noise in the actor's [-1, 1] output space (0.02).
    pub noise_std: f64,
    /// DDPG (default) or TD3.
    #[serde(skip_serializing_if = "Algorithm::is_ddpg")]
    pub algorithm: Algorithm,
    /// TD3: std of the target policy smoothing noise (0.2).
    #[serde(skip_serializing_if = "is_target_noise")]
    pub target_noise: f64,
    /// TD3: the clip of that noise (0.5).
    #[serde(skip_serializing_if = "is_target_noise_clip")]
    pub target_noise_clip: f64,
    /// TD3: critic updates per actor and target update (2).
    #[serde(skip_serializing_if = "is_policy_delay")]
    pub policy_delay: u32,
}

impl Default for DdpgConfig {
    fn default() -> Self {
        Self {
            hidden: [64, 64],
            actor_lr: 1e-4,
            critic_lr: 1e-3,
            weight_decay: 0.0,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            tau: 0.001,
            gamma: 0.99,
            batch_size: 128,
            replay_capacity: 1_500_000,
            noise_std: 0.02,
            algorithm: Algorithm::Ddpg,
            target_noise: td3::TARGET_NOISE,
            target_noise_clip: td3::TARGET_NOISE_CLIP,
            policy_delay: td3::POLICY_DELAY,
        }
    }
}

fn invalid(field: &'static str, value: impl ToString, reason: &'static str) -> SpecError {
    SpecError::Invalid { field, value: value.to_string(), reason }
}

fn unit_interval(field: &'static str, v: f64, open_top: bool) -> Result<(), SpecError> {
    let ok = v.is_finite() && v >= 0.0 && if open_top { v < 1.0 } else { v <= 1.0 };
    if ok {
        Ok(())
    } else {
        Err(invalid(field, v, if open_top { "must be in [0, 1)" } else { "must be in [0, 1]" }))
    }
}

fn positive(field: &'static str, v: f64) -> Result<(), SpecError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(invalid(field, v, "must be a finite number greater than zero"))
    }
}

impl DdpgConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), SpecError> {
        if self.hidden.contains(&0) {
            return Err(invalid("ddpg.hidden", format!("{:?}", self.hidden), "widths must be at least 1"));
        }
        if self.hidden.iter().any(|&h| h > limits::MAX_HIDDEN) {
            return Err(invalid("ddpg.hidden", format!("{:?}", self.hidden), "widths must be at most 4096"));
        }
        positive("ddpg.actor_lr", self.actor_lr)?;
        positive("ddpg.critic_lr", self.critic_lr)?;
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            return Err(invalid("ddpg.weight_decay", self.weight_decay, "must not be negative"));
        }
        unit_interval("ddpg.beta1", self.beta1, true)?;
        unit_interval("ddpg.beta2", self.beta2, true)?;
        positive("ddpg.eps", self.eps)?;
        unit_interval("ddpg.tau", self.tau, false)?;
        unit_interval("ddpg.gamma", self.gamma, false)?;
        if self.batch_size == 0 {
            return Err(invalid("ddpg.batch_size", 0, "must be at least 1"));
        }
        if self.batch_size > limits::MAX_BATCH {
            return Err(invalid("ddpg.batch_size", self.batch_size, "must be at most 65536"));
        }
        if self.replay_capacity > limits::MAX_REPLAY {
            return Err(invalid("ddpg.replay_capacity", self.replay_capacity, "must be at most 10000000"));
        }
        if self.replay_capacity < self.batch_size {
            return Err(invalid("ddpg.replay_capacity", self.replay_capacity, "must hold at least one batch"));
        }
        if !(self.noise_std.is_finite() && self.noise_std >= 0.0) {
            return Err(invalid("ddpg.noise_std", self.noise_std, "must not be negative"));
        }
        for (field, v) in [("ddpg.target_noise", self.target_noise), ("ddpg.target_noise_clip", self.target_noise_clip)]
        {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(field, v, "must be a finite number >= 0"));
            }
        }
        if self.policy_delay == 0 || self.policy_delay > td3::MAX_POLICY_DELAY {
            return Err(invalid("ddpg.policy_delay", self.policy_delay, "must be from 1 to 1000"));
        }
        Ok(())
    }

    /// This config as it bears on training: TD3's keys do nothing to a
    /// DDPG run, so they are put back to their defaults there, and two
    /// DDPG specs differing only in them are one run.
    pub fn effective(&self) -> Self {
        match self.algorithm {
            Algorithm::Td3 => self.clone(),
            Algorithm::Ddpg => Self {
                target_noise: td3::TARGET_NOISE,
                target_noise_clip: td3::TARGET_NOISE_CLIP,
                policy_delay: td3::POLICY_DELAY,
                ..self.clone()
            },
        }
    }
}

/// One `(w_j, seed)` job: train for `train_steps` control steps, then test
/// the deterministic policy for `test_steps`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JobSpec {
    /// Jerk weight of the reward (overrides `env.reward.w_j`).
    pub w_j: f64,
    /// The job's seed: every RNG of the job derives from it.
    pub seed: u64,
    /// Training budget in control steps (1.5M in the study).
    pub train_steps: u64,
    /// Test budget in control steps (1.5M in the study).
    pub test_steps: u64,
    /// Training steps between two checkpoints.
    pub checkpoint_every: u64,
    /// DDPG hyperparameters.
    #[serde(default)]
    pub ddpg: DdpgConfig,
    /// The environment.
    #[serde(default)]
    pub env: EnvConfig,
}

/// The version of what a result means. Bump it with any change that alters
/// some job's metrics for the same spec (the simulator, DDPG, the metrics
/// themselves): the coordinator keys stored runs by it, so a run trained
/// under an older version is never taken for one of today's.
pub const RESULT_VERSION: u32 = 1;

impl JobSpec {
    /// The study's budgets for `(w_j, seed)`: 1.5M + 1.5M steps.
    pub fn study(w_j: f64, seed: u64) -> Self {
        Self {
            w_j,
            seed,
            train_steps: 1_500_000,
            test_steps: 1_500_000,
            checkpoint_every: 100_000,
            ddpg: DdpgConfig::default(),
            env: EnvConfig::default(),
        }
    }

    /// The env config with this job's `w_j`.
    pub fn env_config(&self) -> EnvConfig {
        let mut env = self.env.clone();
        env.reward.w_j = self.w_j;
        env
    }

    /// Checks the budgets, the DDPG config and the env config.
    pub fn validate(&self) -> Result<(), SpecError> {
        if !(self.w_j.is_finite() && self.w_j >= 0.0) {
            return Err(invalid("w_j", self.w_j, "must be a finite number >= 0"));
        }
        if self.w_j > limits::MAX_W_J {
            return Err(invalid("w_j", self.w_j, "must be at most 1000"));
        }
        for (field, v) in [("train_steps", self.train_steps), ("test_steps", self.test_steps)] {
            if v == 0 {
                return Err(invalid(field, 0, "must be at least 1"));
            }
            if v > limits::MAX_STEPS {
                return Err(invalid(field, v, "must be at most 10^10"));
            }
        }
        if self.checkpoint_every == 0 {
            return Err(invalid("checkpoint_every", 0, "must be at least 1"));
        }
        self.ddpg.validate()?;
        self.env_config().validate()?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_study() {
        let d = DdpgConfig::default();
        assert_eq!((d.actor_lr, d.critic_lr, d.weight_decay), (1e-4, 1e-3, 0.0));
        assert_eq!((d.tau, d.gamma, d.batch_size, d.replay_capacity), (0.001, 0.99, 128, 1_500_000));
        assert_eq!((d.noise_std, d.hidden), (0.02, [64, 64]));
        let j = JobSpec::study(0.00075, 3);
        assert_eq!((j.train_steps, j.test_steps), (1_500_000, 1_500_000));
        assert_eq!(j.env_config().reward.w_j, 0.00075);
        j.validate().unwrap();
    }

    #[test]
    fn td3_keys_default_to_the_papers_values_and_leave_a_ddpg_specs_content_as_it_was() {
        let d = DdpgConfig::default();
        assert_eq!((d.algorithm, d.target_noise, d.target_noise_clip, d.policy_delay), (Algorithm::Ddpg, 0.2, 0.5, 2));
        // Keys at their defaults are not written: a DDPG spec serialises
        // as before TD3 existed (run ids and sweep ids hash this form).
        let json = serde_json::to_string(&d).unwrap();
        assert!(!json.contains("algorithm") && !json.contains("target_noise") && !json.contains("delay"), "{json}");
        let td3: DdpgConfig = serde_json::from_str(r#"{"algorithm": "td3", "policy_delay": 3}"#).unwrap();
        assert_eq!((td3.algorithm, td3.policy_delay, td3.target_noise), (Algorithm::Td3, 3, 0.2));
        let json = serde_json::to_string(&td3).unwrap();
        assert!(json.contains(r#""algorithm":"td3""#) && json.contains(r#""policy_delay":3"#), "{json}");
        assert_eq!(serde_json::from_str::<DdpgConfig>(&json).unwrap(), td3);
        assert!(serde_json::from_str::<DdpgConfig>(r#"{"algorithm": "sac"}"#).is_err());
        // TD3's keys do nothing to DDPG, so they do not make it another run.
        let odd = DdpgConfig { target_noise: 0.7, policy_delay: 5, ..DdpgConfig::default() };
        assert_eq!(odd.effective(), DdpgConfig::default());
        assert_eq!(td3.effective(), td3);
    }

    #[test]
    fn bad_specs_name_the_field() {
        let field = |j: JobSpec| match j.validate() {
            Err(SpecError::Invalid { field, .. }) => field.to_string(),
            Err(SpecError::Env(e)) => e.field.to_string(),
            Ok(()) => panic!("accepted"),
        };
        assert_eq!(field(JobSpec::study(-1.0, 1)), "w_j");
        assert_eq!(field(JobSpec::study(f64::NAN, 1)), "w_j");
        assert_eq!(field(JobSpec { train_steps: 0, ..JobSpec::study(0.0, 1) }), "train_steps");
        assert_eq!(field(JobSpec { test_steps: 0, ..JobSpec::study(0.0, 1) }), "test_steps");
        let mut j = JobSpec::study(0.0, 1);
        j.ddpg.tau = 2.0;
        assert_eq!(field(j), "ddpg.tau");
        let mut j = JobSpec::study(0.0, 1);
        j.env.dt = -0.1;
        assert_eq!(field(j), "dt");
        for (f, name) in [
            (|j: &mut JobSpec| j.ddpg.target_noise = -0.1) as fn(&mut JobSpec),
            |j| j.ddpg.target_noise = f64::INFINITY,
            |j| j.ddpg.target_noise_clip = f64::NAN,
            |j| j.ddpg.policy_delay = 0,
            |j| j.ddpg.policy_delay = 1001,
        ]
        .into_iter()
        .zip([
            "ddpg.target_noise",
            "ddpg.target_noise",
            "ddpg.target_noise_clip",
            "ddpg.policy_delay",
            "ddpg.policy_delay",
        ]) {
            let mut j = JobSpec::study(0.0, 1);
            f(&mut j);
            assert_eq!(field(j), name);
        }
    }

    #[test]
    fn specs_past_the_limits_are_refused_with_the_field_named() {
        let field = |j: JobSpec| match j.validate() {
            Err(SpecError::Invalid { field, .. }) => field,
            other => panic!("{other:?}"),
        };
        let with = |f: fn(&mut JobSpec)| {
            let mut j = JobSpec::study(0.0, 1);
            f(&mut j);
            j
        };
        assert_eq!(field(with(|j| j.ddpg.hidden = [100_000_000, 100_000_000])), "ddpg.hidden");
        assert_eq!(field(with(|j| j.ddpg.hidden = [64, limits::MAX_HIDDEN + 1])), "ddpg.hidden");
        assert_eq!(field(with(|j| j.ddpg.batch_size = limits::MAX_BATCH + 1)), "ddpg.batch_size");
        assert_eq!(field(with(|j| j.ddpg.replay_capacity = limits::MAX_REPLAY + 1)), "ddpg.replay_capacity");
        assert_eq!(field(with(|j| j.train_steps = i64::MAX as u64)), "train_steps");
        assert_eq!(field(with(|j| j.test_steps = limits::MAX_STEPS + 1)), "test_steps");
        assert_eq!(field(with(|j| j.w_j = 1e300)), "w_j");
        let mut at = JobSpec::study(limits::MAX_W_J, 1);
        (at.train_steps, at.test_steps) = (limits::MAX_STEPS, limits::MAX_STEPS);
        (at.ddpg.hidden, at.ddpg.batch_size) = ([limits::MAX_HIDDEN; 2], limits::MAX_BATCH);
        at.ddpg.replay_capacity = limits::MAX_REPLAY;
        at.validate().unwrap();
    }
}
