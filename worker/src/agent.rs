//! The DDPG agent (spec section 7): actor, critic, their targets, two Adam
//! optimizers, the replay memory and the agent's own RNG; its update, and
//! `observe`, which runs it, are in the `update` module, which builds on
//! this one. A TD3 agent is the same with a [`Twin`]: a second critic,
//! its target and its optimizer.
//!
//! Actions live in the actor's tanh space `u in [-1, 1]`; the env gets
//! `a = mid + half * u`, so `u = ±1` are exactly `a_max` and `a_min`.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use sim_core::{EnvConfig, STATE_DIM};

use crate::adam::{Adam, AdamParams};
use crate::config::{Algorithm, DdpgConfig};
use crate::mlp::Mlp;
use crate::replay::Replay;

/// Scale of the output layers' initial weights (DDPG paper).
const FINAL_INIT: f32 = 3e-3;

/// Why an update failed.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    /// A loss or gradient became NaN or infinite: training diverged.
    #[error("training diverged: {what} is not finite")]
    Diverged {
        /// What went bad.
        what: String,
    },
}

/// Losses of one update.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UpdateStats {
    /// Mean squared TD error (TD3: the mean of its two critics').
    pub critic_loss: f32,
    /// `-mean Q(s, mu(s))`, where the actor stepped (TD3's delay skips it
    /// on most updates).
    pub actor_loss: Option<f32>,
}

/// TD3's second critic (`Q2`), with its target and optimizer.
#[derive(Debug, Clone, PartialEq)]
pub struct Twin {
    /// The second value network `(s, u) -> Q2`.
    pub critic: Mlp,
    /// Its target.
    pub critic_target: Mlp,
    /// Its optimizer, which steps with the first critic's.
    pub critic_opt: Adam,
}

/// The agent and everything an exact checkpoint needs from it.
#[derive(Debug, Clone, PartialEq)]
pub struct Ddpg {
    /// Hyperparameters.
    pub cfg: DdpgConfig,
    /// The policy network `s -> pre-tanh u`.
    pub actor: Mlp,
    /// The value network `(s, u) -> Q`.
    pub critic: Mlp,
    /// Target of the actor.
    pub actor_target: Mlp,
    /// Target of the critic.
    pub critic_target: Mlp,
    /// Optimizer of the actor.
    pub actor_opt: Adam,
    /// Optimizer of the critic.
    pub critic_opt: Adam,
    /// Replay memory.
    pub replay: Replay,
    /// Exploration noise and batch sampling.
    pub rng: ChaCha8Rng,
    /// `(a_max + a_min) / 2` and `(a_max - a_min) / 2` of the merging vehicle.
    pub action_map: (f64, f64),
    /// TD3's second critic; `None` for DDPG.
    pub twin: Option<Twin>,
}

impl Ddpg {
    /// A fresh agent; every weight comes from `seed`, drawn in a fixed
    /// order: the actor, the critic, then (TD3) the second critic, so that
    /// a TD3 agent's first three nets are its DDPG twin's.
    pub fn new(cfg: DdpgConfig, env: &EnvConfig, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let [h1, h2] = cfg.hidden;
        let actor = Mlp::init([STATE_DIM, h1, h2, 1], FINAL_INIT, &mut rng);
        let critic = Mlp::init([STATE_DIM + 1, h1, h2, 1], FINAL_INIT, &mut rng);
        let adam =
            |lr| AdamParams { lr, beta1: cfg.beta1, beta2: cfg.beta2, eps: cfg.eps, weight_decay: cfg.weight_decay };
        let twin = (cfg.algorithm == Algorithm::Td3).then(|| {
            let critic = Mlp::init([STATE_DIM + 1, h1, h2, 1], FINAL_INIT, &mut rng);
            Twin {
                critic_opt: Adam::new(adam(cfg.critic_lr), critic.params().len()),
                critic_target: critic.clone(),
                critic,
            }
        });
        let m = &env.merger;
        Self {
            twin,
            actor_opt: Adam::new(adam(cfg.actor_lr), actor.params().len()),
            critic_opt: Adam::new(adam(cfg.critic_lr), critic.params().len()),
            actor_target: actor.clone(),
            critic_target: critic.clone(),
            actor,
            critic,
            replay: Replay::new(cfg.replay_capacity),
            rng,
            action_map: ((m.a_max + m.a_min) / 2.0, (m.a_max - m.a_min) / 2.0),
            cfg,
        }
    }

    /// The deterministic policy's `u = tanh(actor(s))`.
    pub fn policy(&self, s: &[f32; STATE_DIM]) -> f32 {
        let mut z = [0f32];
        self.actor.forward_one(s, &mut z);
        crate::tanh::tanh(z[0])
    }

    /// The exploring policy: `u` plus Gaussian noise, clipped to [-1, 1].
    pub fn explore(&mut self, s: &[f32; STATE_DIM]) -> f32 {
        let u = self.policy(s);
        let noise = match Normal::new(0.0, self.cfg.noise_std) {
            Ok(n) => n.sample(&mut self.rng) as f32,
            Err(_) => 0.0, // validated non-negative and finite: unreachable
        };
        (u + noise).clamp(-1.0, 1.0)
    }

    /// Maps `u` onto the merging vehicle's acceleration range.
    pub fn accel(&self, u: f32) -> f64 {
        self.action_map.0 + self.action_map.1 * f64::from(u)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn agent(seed: u64) -> Ddpg {
        let cfg = DdpgConfig { batch_size: 4, replay_capacity: 100, ..DdpgConfig::default() };
        Ddpg::new(cfg, &EnvConfig::default(), seed)
    }

    #[test]
    fn actions_stay_in_bounds_and_map_onto_the_acceleration_range() {
        let mut a = agent(1);
        assert!((a.accel(1.0) - 2.6).abs() < 1e-12 && (a.accel(-1.0) + 4.5).abs() < 1e-12);
        for k in 0..200 {
            let s = [(k as f32 - 100.0) * 0.3; STATE_DIM];
            let u = a.explore(&s);
            assert!((-1.0..=1.0).contains(&u) && (-1.0..=1.0).contains(&a.policy(&s)));
        }
    }

    #[test]
    fn the_same_seed_gives_the_same_agent() {
        assert_eq!(agent(5), agent(5));
        assert_ne!(agent(5).actor, agent(6).actor);
    }
}
