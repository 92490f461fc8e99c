//! One DDPG update (spec section 7) on a [`Workspace`] of buffers kept
//! from one update to the next: no tensor is built and nothing allocated.
//!
//! The critic regresses on `y = r + gamma (1 - terminated) Q'(s',
//! mu'(s'))` (targets are only ever run forward, never differentiated);
//! the actor follows `dQ/du` through the freshly updated critic, of which
//! only the input gradient is formed; both targets move by `tau`, each in
//! the same pass over the parameters as its net's Adam step. Every
//! operation is, bit for bit, the one the earlier candle-tensor version
//! did (`worker/tests/resume.rs` pins a job's metrics to them).

use sim_core::STATE_DIM;

use crate::adam::{Adam, NonFinite};
use crate::agent::{AgentError, Ddpg, UpdateStats};
use crate::mlp::Mlp;
use crate::pass::{Backward, Pass};
use crate::replay::{Batch, Transition};
use crate::tanh::tanh_into;

mod td3;

/// The buffers of an update, sized for one agent's nets and batch.
#[derive(Debug, Clone)]
pub struct Workspace {
    batch: Batch,
    /// The actor target on `s'`.
    actor_next: Pass,
    /// The critic target on `(s', tanh mu'(s'))`.
    critic_next: Pass,
    /// The critic on `(s, u)`, then on `(s, tanh mu(s))`.
    critic: Pass,
    /// The actor on `s`.
    actor: Pass,
    critic_bw: Backward,
    actor_bw: Backward,
    critic_grad: Vec<f32>,
    actor_grad: Vec<f32>,
    /// Per-row scratch: the critic target, the TD errors, `dL/dq`, and the
    /// actions `u` (the target's `tanh mu'(s')`, then `tanh mu(s)`).
    y: Vec<f32>,
    td: Vec<f32>,
    d: Vec<f32>,
    u: Vec<f32>,
    /// Threads each product may use, as set by [`Self::set_threads`].
    threads: usize,
}

impl Workspace {
    /// Buffers for `agent`'s nets and batch size.
    pub fn new(agent: &Ddpg) -> Self {
        let (a, c, b) = (agent.actor.dims(), agent.critic.dims(), agent.cfg.batch_size);
        let rows = || vec![0.0; b];
        Self {
            batch: Batch::default(),
            actor_next: Pass::new(a, b),
            critic_next: Pass::new(c, b),
            critic: Pass::new(c, b),
            actor: Pass::new(a, b),
            critic_bw: Backward::new(c, b),
            actor_bw: Backward::new(a, b),
            critic_grad: vec![0.0; agent.critic.params().len()],
            actor_grad: vec![0.0; agent.actor.params().len()],
            y: rows(),
            td: rows(),
            d: rows(),
            u: rows(),
            threads: 1,
        }
    }

    /// How many threads of the current rayon pool each product may use
    /// (1 to start with); the bits do not depend on it.
    pub fn set_threads(&mut self, threads: usize) {
        self.threads = threads.max(1);
    }

    /// Whether these buffers fit `agent` (a workspace made for another
    /// configuration would panic in the passes).
    fn fits(&self, agent: &Ddpg) -> bool {
        self.y.len() == agent.cfg.batch_size
            && self.actor_grad.len() == agent.actor.params().len()
            && self.critic_grad.len() == agent.critic.params().len()
    }
}

impl Ddpg {
    /// Stores a transition and, once a batch is available, runs one update.
    pub fn observe(&mut self, t: &Transition, ws: &mut Workspace) -> Result<Option<UpdateStats>, AgentError> {
        self.replay.push(t);
        if self.replay.len() < self.cfg.batch_size {
            return Ok(None);
        }
        self.update(ws).map(Some)
    }

    /// One gradient update of critic and actor, then the soft updates
    /// (TD3's, with its twin critic, in [`td3`]).
    pub fn update(&mut self, ws: &mut Workspace) -> Result<UpdateStats, AgentError> {
        if !ws.fits(self) {
            *ws = Workspace { threads: ws.threads, ..Workspace::new(self) };
        }
        self.sample(ws);
        if self.twin.is_some() {
            return self.update_td3(ws);
        }
        let t = ws.threads;
        let tau = self.cfg.tau as f32;

        // Critic target, forward only: y = Q'(s', tanh mu'(s')) * discount + r.
        ws.actor_next.forward(&self.actor_target, t);
        tanh_into(&mut ws.u, ws.actor_next.out());
        ws.critic_next.set_input_column(STATE_DIM, &ws.u);
        ws.critic_next.forward(&self.critic_target, t);
        let b = &ws.batch;
        for (r, y) in ws.y.iter_mut().enumerate() {
            *y = ws.critic_next.out()[r] * b.discount[r] + b.r[r];
        }

        let critic_loss =
            critic_step(&mut self.critic, &mut self.critic_opt, self.critic_target.params_mut(), tau, ws)?;
        let actor_loss = self.actor_step(ws, tau)?;
        Ok(UpdateStats { critic_loss, actor_loss: Some(actor_loss) })
    }

    /// Samples a batch and copies each state straight into the passes
    /// that read it; the critic's action column is the batch's `u`.
    fn sample(&mut self, ws: &mut Workspace) {
        let n = self.cfg.batch_size;
        let (actor, critic, actor_next, critic_next) =
            (&mut ws.actor, &mut ws.critic, &mut ws.actor_next, &mut ws.critic_next);
        self.replay.sample_into(n, self.cfg.gamma as f32, &mut self.rng, &mut ws.batch, |r, s, s_next| {
            actor_next.input_row(r).copy_from_slice(s_next);
            critic_next.input_row(r)[..STATE_DIM].copy_from_slice(s_next);
            actor.input_row(r).copy_from_slice(s);
            critic.input_row(r)[..STATE_DIM].copy_from_slice(s);
        });
        ws.critic.set_input_column(STATE_DIM, &ws.batch.u);
    }

    /// The actor's step: maximise `Q(s, tanh(actor(s)))` through the
    /// freshly updated (first) critic; the actor's target follows by `tau`
    /// in the same pass. Leaves the critic pass on `(s, tanh mu(s))`.
    fn actor_step(&mut self, ws: &mut Workspace, tau: f32) -> Result<f32, AgentError> {
        let (t, nf) = (ws.threads, self.cfg.batch_size as f32);
        ws.actor.forward(&self.actor, t);
        tanh_into(&mut ws.u, ws.actor.out());
        ws.critic.set_input_column(STATE_DIM, &ws.u);
        ws.critic.forward(&self.critic, t);
        let actor_loss = -ws.critic.out().iter().sum::<f32>() / nf;
        finite("actor loss", actor_loss)?;
        ws.d.fill(1.0);
        let dx = ws.critic_bw.input_grad(&self.critic, &ws.critic, &ws.d, t);
        // dL/dz = -(1/n) dQ/du * (1 - u^2).
        for (r, (d, u)) in ws.d.iter_mut().zip(&ws.u).enumerate() {
            let dq_du = dx[r * (STATE_DIM + 1) + STATE_DIM];
            *d = -dq_du * (1.0 - u * u) / nf;
        }
        ws.actor_bw.param_grads(&self.actor, &ws.actor, &ws.d, &mut ws.actor_grad, t);
        self.actor_opt
            .step_tracked(self.actor.params_mut(), &ws.actor_grad, self.actor_target.params_mut(), tau)
            .map_err(|e| diverged("actor gradient", e))?;
        Ok(actor_loss)
    }
}

/// One critic's step on the mean squared TD error against `ws.y`, its
/// input `(s, u)` of the batch already in the critic pass; `target`
/// follows by `tau` in the same pass unless it is empty. Returns the loss.
fn critic_step(
    critic: &mut Mlp,
    opt: &mut Adam,
    target: &mut [f32],
    tau: f32,
    ws: &mut Workspace,
) -> Result<f32, AgentError> {
    let t = ws.threads;
    let nf = ws.y.len() as f32;
    ws.critic.forward(critic, t);
    for ((td, q), y) in ws.td.iter_mut().zip(ws.critic.out()).zip(&ws.y) {
        *td = q - y;
    }
    let critic_loss = ws.td.iter().map(|e| e * e).sum::<f32>() / nf;
    finite("critic loss", critic_loss)?;
    for (d, e) in ws.d.iter_mut().zip(&ws.td) {
        *d = 2.0 * e / nf;
    }
    ws.critic_bw.param_grads(critic, &ws.critic, &ws.d, &mut ws.critic_grad, t);
    opt.step_tracked(critic.params_mut(), &ws.critic_grad, target, tau).map_err(|e| diverged("critic gradient", e))?;
    Ok(critic_loss)
}

fn finite(what: &str, v: f32) -> Result<(), AgentError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(AgentError::Diverged { what: format!("{what} ({v})") })
    }
}

fn diverged(what: &str, e: NonFinite) -> AgentError {
    AgentError::Diverged { what: format!("{what} ({e})") }
}

#[cfg(test)]
mod tests {
    use sim_core::EnvConfig;

    use super::*;
    use crate::config::DdpgConfig;

    fn agent(seed: u64) -> Ddpg {
        let cfg = DdpgConfig { batch_size: 4, replay_capacity: 100, ..DdpgConfig::default() };
        Ddpg::new(cfg, &EnvConfig::default(), seed)
    }

    fn transition(k: usize, terminated: bool) -> Transition {
        let x = (k as f32 * 0.37).sin();
        Transition {
            s: [x; STATE_DIM],
            u: x,
            r: 0.1 * x,
            terminated: f32::from(u8::from(terminated)),
            s_next: [-x; STATE_DIM],
        }
    }

    #[test]
    fn updates_start_with_a_full_batch_and_move_targets_by_tau() {
        let mut a = agent(2);
        let mut ws = Workspace::new(&a);
        for k in 0..3 {
            assert!(a.observe(&transition(k, false), &mut ws).unwrap().is_none());
        }
        let before = (a.actor_target.clone(), a.critic.clone());
        let stats = a.observe(&transition(3, true), &mut ws).unwrap().expect("a batch is available");
        assert!(stats.critic_loss.is_finite() && stats.actor_loss.is_some_and(f32::is_finite));
        assert_ne!(a.critic, before.1);
        // target' = (1 - tau) target + tau actor'.
        let (t0, t1, online) = (before.0.params()[5], a.actor_target.params()[5], a.actor.params()[5]);
        assert!((t1 - (0.999 * t0 + 0.001 * online)).abs() < 1e-9);
        assert_eq!((a.actor_opt.t, a.critic_opt.t), (1, 1));
    }

    #[test]
    fn terminal_transitions_do_not_bootstrap() {
        // All transitions terminal with r = 0.5: the critic target is exactly
        // 0.5 whatever Q' says, so the first TD errors are Q - 0.5.
        let mut a = agent(3);
        for k in 0..4 {
            a.replay.push(&Transition { r: 0.5, ..transition(k, true) });
        }
        let mut b = crate::replay::Batch::default();
        a.replay.sample_into(4, 0.99, &mut a.rng.clone(), &mut b, |_, _, _| {});
        assert!(b.discount.iter().all(|&d| d == 0.0));
        // Initial Q is ~0 (output layer in ±3e-3): loss close to 0.25.
        let stats = a.update(&mut Workspace::new(&a)).unwrap();
        assert!((stats.critic_loss - 0.25).abs() < 0.08, "{}", stats.critic_loss);
    }
}
