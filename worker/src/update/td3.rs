//! TD3's update (Fujimoto, van Hoof and Meger, 2018): DDPG's, changed in
//! the three ways the paper makes and no other, so that a comparison
//! isolates them.
//!
//! 1. Twin critics: both regress on `y = r + gamma (1 - terminated)
//!    min(Q1'(s', u'), Q2'(s', u'))`.
//! 2. Target policy smoothing: `u' = clip(tanh mu'(s') + clip(eps, -c, c),
//!    -1, 1)`, `eps ~ N(0, target_noise)` drawn per row from the agent's
//!    RNG after the batch, `c = target_noise_clip`.
//! 3. Delayed updates: the actor (through `Q1`) and all three targets move
//!    only on every `policy_delay`-th critic step, counted by the critic
//!    optimizer's step, which the checkpoint keeps.

use rand_distr::{Distribution, Normal};
use sim_core::STATE_DIM;

use super::{critic_step, Workspace};
use crate::agent::{AgentError, Ddpg, UpdateStats};
use crate::tanh::tanh_into;

impl Ddpg {
    /// TD3's update on a sampled batch (see the module's doc).
    pub(super) fn update_td3(&mut self, ws: &mut Workspace) -> Result<UpdateStats, AgentError> {
        let Some(mut twin) = self.twin.take() else {
            return Err(AgentError::Diverged { what: "TD3's twin critic (missing)".into() });
        };
        let result = self.td3_steps(&mut twin, ws);
        self.twin = Some(twin);
        result
    }

    fn td3_steps(&mut self, twin: &mut crate::agent::Twin, ws: &mut Workspace) -> Result<UpdateStats, AgentError> {
        let t = ws.threads;
        let tau = self.cfg.tau as f32;
        self.smoothed_target_actions(ws);
        ws.critic_next.set_input_column(STATE_DIM, &ws.u);
        ws.critic_next.forward(&self.critic_target, t);
        ws.y.copy_from_slice(ws.critic_next.out());
        ws.critic_next.forward(&twin.critic_target, t);
        let b = &ws.batch;
        for (r, y) in ws.y.iter_mut().enumerate() {
            *y = y.min(ws.critic_next.out()[r]) * b.discount[r] + b.r[r];
        }

        // Both critics on (s, u) of the batch; the targets wait for the delay.
        let l1 = critic_step(&mut self.critic, &mut self.critic_opt, &mut [], 0.0, ws)?;
        let l2 = critic_step(&mut twin.critic, &mut twin.critic_opt, &mut [], 0.0, ws)?;
        let critic_loss = (l1 + l2) / 2.0;
        if !self.critic_opt.t.is_multiple_of(u64::from(self.cfg.policy_delay)) {
            return Ok(UpdateStats { critic_loss, actor_loss: None });
        }
        let actor_loss = self.actor_step(ws, tau)?;
        self.critic_target.soft_update(&self.critic, tau);
        twin.critic_target.soft_update(&twin.critic, tau);
        Ok(UpdateStats { critic_loss, actor_loss: Some(actor_loss) })
    }

    /// `ws.u = clip(tanh mu'(s') + clip(eps, -c, c), -1, 1)`, one `eps`
    /// per row, in row order.
    fn smoothed_target_actions(&mut self, ws: &mut Workspace) {
        ws.actor_next.forward(&self.actor_target, ws.threads);
        tanh_into(&mut ws.u, ws.actor_next.out());
        let c = self.cfg.target_noise_clip as f32;
        // Validated finite and >= 0, so the distribution exists.
        let Ok(noise) = Normal::new(0.0, self.cfg.target_noise) else { return };
        for u in &mut ws.u {
            let eps = (noise.sample(&mut self.rng) as f32).clamp(-c, c);
            *u = (*u + eps).clamp(-1.0, 1.0);
        }
    }
}

#[cfg(test)]
mod tests {
    use rand_distr::{Distribution, Normal};
    use sim_core::{EnvConfig, STATE_DIM};

    use crate::agent::Ddpg;
    use crate::config::{Algorithm, DdpgConfig};
    use crate::mlp::Mlp;
    use crate::replay::Transition;
    use crate::update::Workspace;

    const LR: f64 = 1e-2;
    const ACTOR_LR: f64 = 1e-3;

    /// A 1-1-1 net by hand: the first layer's weights as given (the rest
    /// 0), the other weights 1 and every bias 0, so that with all ReLUs
    /// active `net(x) = w0 . x`.
    fn net(inputs: usize, w0: &[(usize, f32)]) -> Mlp {
        let mut p = vec![0.0; inputs + 5];
        for &(i, w) in w0 {
            p[i] = w;
        }
        (p[inputs + 1], p[inputs + 3]) = (1.0, 1.0);
        Mlp::from_params([inputs, 1, 1, 1], p).unwrap()
    }

    /// `W2 relu(W1 relu(W0 x + b0) + b1) + b2`, written out.
    fn forward(net: &Mlp, x: &[f32]) -> f64 {
        let p: Vec<f64> = net.params().iter().map(|&v| f64::from(v)).collect();
        let n = x.len();
        let h1 = (p[..n].iter().zip(x).map(|(w, &x)| w * f64::from(x)).sum::<f64>() + p[n]).max(0.0);
        let h2 = (p[n + 1] * h1 + p[n + 2]).max(0.0);
        p[n + 3] * h2 + p[n + 4]
    }

    fn e0(v: f32) -> [f32; STATE_DIM] {
        let mut s = [0.0; STATE_DIM];
        s[0] = v;
        s
    }

    /// A TD3 agent of 1-1-1 nets holding one transition `s = e0, u = 0.5,
    /// r = 1, s' = 2 e0`, without target noise.
    fn tiny() -> Ddpg {
        let cfg = DdpgConfig {
            hidden: [1, 1],
            batch_size: 1,
            replay_capacity: 1,
            gamma: 0.5,
            tau: 0.1,
            actor_lr: ACTOR_LR,
            critic_lr: LR,
            algorithm: Algorithm::Td3,
            target_noise: 0.0,
            ..DdpgConfig::default()
        };
        let mut a = Ddpg::new(cfg, &EnvConfig::default(), 1);
        a.actor = net(STATE_DIM, &[(0, 0.25)]);
        a.actor_target = a.actor.clone();
        // Q1' = 1 s0 + 1 u, Q2' = 0.5 s0 + 1 u; Q1 = 2 s0, Q2 = 1 s0.
        a.critic_target = net(STATE_DIM + 1, &[(0, 1.0), (STATE_DIM, 1.0)]);
        a.critic = net(STATE_DIM + 1, &[(0, 2.0)]);
        let twin = a.twin.as_mut().unwrap();
        twin.critic_target = net(STATE_DIM + 1, &[(0, 0.5), (STATE_DIM, 1.0)]);
        twin.critic = net(STATE_DIM + 1, &[(0, 1.0)]);
        a.replay.push(&Transition { s: e0(1.0), u: 0.5, r: 1.0, terminated: 0.0, s_next: e0(2.0) });
        a
    }

    #[test]
    fn one_update_by_hand_takes_the_smaller_target_and_delays_the_actor_and_targets() {
        let mut a = tiny();
        let before = a.clone();
        let mut ws = Workspace::new(&a);
        let stats = a.update(&mut ws).unwrap();
        // u' = tanh(0.25 * 2); Q1' = 2 + u', Q2' = 1 + u': the min is Q2'.
        let u_next = 0.5f64.tanh();
        let y = 1.0 + 0.5 * (1.0 + u_next);
        let (l1, l2) = ((2.0 - y).powi(2), (1.0 - y).powi(2));
        assert!((f64::from(stats.critic_loss) - (l1 + l2) / 2.0).abs() < 1e-6, "{stats:?} vs {}", (l1 + l2) / 2.0);
        assert_eq!(stats.actor_loss, None, "the actor waits for the second update");
        // Adam's first step moves each parameter with a gradient by the
        // learning rate against its sign: Q1 > y so critic 1 goes down,
        // Q2 < y so critic 2 goes up; W0 on the zero inputs stays.
        let moved = |new: &Mlp, old: &Mlp, sign: f64| {
            for (i, (n, o)) in new.params().iter().zip(old.params()).enumerate() {
                let want = if (1..STATE_DIM).contains(&i) { 0.0 } else { sign * LR };
                assert!((f64::from(n - o) - want).abs() < 1e-6, "parameter {i}: {o} -> {n}, want a move of {want}");
            }
        };
        moved(&a.critic, &before.critic, -1.0);
        let (twin, was) = (a.twin.as_ref().unwrap(), before.twin.as_ref().unwrap());
        moved(&twin.critic, &was.critic, 1.0);
        assert_eq!(
            (&a.actor, &a.actor_target, &a.critic_target),
            (&before.actor, &before.actor_target, &before.critic_target)
        );
        assert_eq!(twin.critic_target, was.critic_target);
        assert_eq!((a.actor_opt.t, a.critic_opt.t, twin.critic_opt.t), (0, 1, 1));

        // The second update: the actor follows dQ1/du through the new
        // critic 1, whose action weight is now -LR: u goes down, so every
        // actor parameter on the active path moves by -ACTOR_LR.
        let (mid, mut ws) = (a.clone(), ws);
        let stats = a.update(&mut ws).unwrap();
        let u = 0.25f32.tanh();
        let mut x = e0(1.0).to_vec();
        x.push(u);
        let want = -forward(&a.critic, &x);
        assert!((f64::from(stats.actor_loss.unwrap()) - want).abs() < 1e-6, "{stats:?} vs {want}");
        for (i, (n, o)) in a.actor.params().iter().zip(mid.actor.params()).enumerate() {
            let step = if (1..STATE_DIM).contains(&i) { 0.0 } else { -ACTOR_LR };
            assert!((f64::from(n - o) - step).abs() < 1e-7, "actor parameter {i}: {o} -> {n}");
        }
        // Every target moves by tau = 0.1 towards its net, once.
        let soft = |target: &Mlp, old: &Mlp, net: &Mlp| {
            for ((t, o), n) in target.params().iter().zip(old.params()).zip(net.params()) {
                assert!((f64::from(*t) - (0.9 * f64::from(*o) + 0.1 * f64::from(*n))).abs() < 1e-7);
            }
        };
        soft(&a.actor_target, &mid.actor_target, &a.actor);
        soft(&a.critic_target, &mid.critic_target, &a.critic);
        let (twin, was) = (a.twin.as_ref().unwrap(), mid.twin.as_ref().unwrap());
        soft(&twin.critic_target, &was.critic_target, &twin.critic);
        assert_eq!((a.actor_opt.t, a.critic_opt.t), (1, 2));
        // Update 3 waits again; 4 steps the actor.
        assert_eq!(a.update(&mut ws).unwrap().actor_loss, None);
        assert!(a.update(&mut ws).unwrap().actor_loss.is_some());
    }

    #[test]
    fn target_actions_are_smoothed_by_clipped_noise_and_stay_in_range() {
        let mut a = tiny();
        (a.cfg.target_noise, a.cfg.target_noise_clip, a.cfg.batch_size) = (0.3, 0.1, 64);
        a.replay = crate::replay::Replay::new(64);
        // The target actor says tanh(3 * 2) = 0.99998 for s' = 2 e0.
        a.actor_target = net(STATE_DIM, &[(0, 3.0)]);
        for k in 0..64 {
            a.replay.push(&Transition { s: e0(1.0), u: 0.0, r: k as f32, terminated: 0.0, s_next: e0(2.0) });
        }
        let mut ws = Workspace::new(&a);
        a.sample(&mut ws);
        let mut rng = a.rng.clone();
        a.smoothed_target_actions(&mut ws);
        let clean = 6.0f32.tanh();
        let noise = Normal::new(0.0, 0.3).unwrap();
        let (mut clipped, mut at_one) = (0, 0);
        for &u in &ws.u {
            let eps = noise.sample(&mut rng) as f32;
            clipped += usize::from(eps.abs() > 0.1);
            let want = (clean + eps.clamp(-0.1, 0.1)).min(1.0);
            assert_eq!(u, want, "eps {eps}");
            assert!((clean - 0.1..=1.0).contains(&u));
            at_one += usize::from(u == 1.0);
        }
        // P(|eps| > 0.1) = 0.74 at std 0.3; about half push past 1.
        assert!(clipped > 30 && at_one > 15, "{clipped} clipped, {at_one} at 1");
    }
}
