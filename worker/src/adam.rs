//! Adam on a flat parameter buffer, with its whole state exposed so a
//! checkpoint can restore it exactly.
//!
//! It is candle-nn's `AdamW` update with `weight_decay` 0 by default
//! (`ParamsAdamW::default()` has 0.01, which the spec does not have).
//! candle-nn keeps its moments and step count private, so they could not
//! be checkpointed; this keeps them in plain buffers.

use serde::{Deserialize, Serialize};

/// Adam hyperparameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AdamParams {
    /// Learning rate.
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator epsilon.
    pub eps: f64,
    /// Decoupled weight decay (0 for the spec).
    pub weight_decay: f64,
}

/// Adam's state for one parameter buffer.
#[derive(Debug, Clone, PartialEq)]
pub struct Adam {
    /// Hyperparameters.
    pub params: AdamParams,
    /// Steps taken.
    pub t: u64,
    /// First moments.
    pub m: Vec<f32>,
    /// Second moments.
    pub v: Vec<f32>,
}

/// A gradient that was NaN or infinite: the update is refused.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("non-finite gradient at parameter {index}")]
pub struct NonFinite {
    /// Index of the first bad gradient in the flat layout.
    pub index: usize,
}

impl Adam {
    /// Fresh state for `n` parameters.
    pub fn new(params: AdamParams, n: usize) -> Self {
        Self { params, t: 0, m: vec![0.0; n], v: vec![0.0; n] }
    }

    /// One step: `theta *= 1 - lr*wd`, then the bias-corrected Adam update.
    /// Nothing changes if a gradient is not finite.
    pub fn step(&mut self, theta: &mut [f32], grad: &[f32]) -> Result<(), NonFinite> {
        self.step_tracked(theta, grad, &mut [], 0.0)
    }

    /// [`Self::step`], with the soft update `target = (1 - tau) target +
    /// tau theta'` of each parameter's new value done in the same pass, so
    /// the parameters are read once; an empty `target` skips it. These are
    /// the values a soft update after the step gives, bit for bit.
    pub fn step_tracked(
        &mut self,
        theta: &mut [f32],
        grad: &[f32],
        target: &mut [f32],
        tau: f32,
    ) -> Result<(), NonFinite> {
        // A non-short-circuiting fold vectorizes, for the widest unit the
        // CPU has; the search runs only on failure.
        let finite = crate::simd::wide(
            #[inline(always)]
            || grad.iter().fold(true, |ok, g| ok & g.is_finite()),
        );
        if !finite {
            let index = grad.iter().position(|g| !g.is_finite()).unwrap_or_default();
            return Err(NonFinite { index });
        }
        let p = self.params;
        let t = (self.t + 1) as i32;
        let (b1, b2) = (p.beta1 as f32, p.beta2 as f32);
        let c1 = (1.0 / (1.0 - p.beta1.powi(t))) as f32;
        let c2 = (1.0 / (1.0 - p.beta2.powi(t))) as f32;
        let (lr, eps) = (p.lr as f32, p.eps as f32);
        let decay = 1.0 - (p.lr * p.weight_decay) as f32;
        let n = theta.len();
        assert!(grad.len() == n && self.m.len() == n && self.v.len() == n, "Adam: buffer sizes differ");
        assert!(target.is_empty() || target.len() == n, "Adam: target size differs");
        self.t += 1;
        let k = Step { b1, b2, c1, c2, lr, eps, decay };
        let (m, v) = (&mut self.m[..], &mut self.v[..]);
        crate::simd::wide(
            #[inline(always)]
            || k.run(theta, m, v, grad, target, tau),
        );
        Ok(())
    }
}

/// The constants of one Adam step.
struct Step {
    b1: f32,
    b2: f32,
    c1: f32,
    c2: f32,
    lr: f32,
    eps: f32,
    decay: f32,
}

impl Step {
    /// The step over every parameter, and the soft update of `target`
    /// unless it is empty: two plain zipped loops, with no index and no
    /// branch, so that the compiler vectorizes them, for the widest unit
    /// the CPU has once inlined into [`crate::simd::wide`] (sqrt and
    /// division are exact in SIMD lanes too, and nothing is fused: the bits
    /// are the scalar ones).
    #[inline(always)]
    fn run(&self, theta: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32], target: &mut [f32], tau: f32) {
        let rows = theta.iter_mut().zip(m).zip(v).zip(g);
        if target.is_empty() {
            rows.for_each(|(((th, m), v), &g)| _ = self.apply(th, m, v, g));
        } else {
            for ((((th, m), v), &g), t) in rows.zip(target) {
                *t = (1.0 - tau) * *t + tau * self.apply(th, m, v, g);
            }
        }
    }

    /// One parameter's update; returns its new value.
    #[inline(always)]
    fn apply(&self, theta: &mut f32, m: &mut f32, v: &mut f32, g: f32) -> f32 {
        // Moments decay geometrically towards subnormal floats, whose
        // arithmetic is some 100 times slower; below TINY they move a
        // parameter by less than 1e-20 anyway, so they are flushed.
        *m = flush(self.b1 * *m + (1.0 - self.b1) * g);
        *v = flush(self.b2 * *v + (1.0 - self.b2) * g * g);
        *theta = *theta * self.decay - self.lr * (*m * self.c1) / ((*v * self.c2).sqrt() + self.eps);
        *theta
    }
}

/// Moments smaller than this are zeroed (see [`Adam::step`]).
const TINY: f32 = 1e-30;

#[inline]
fn flush(x: f32) -> f32 {
    if x.abs() < TINY {
        0.0
    } else {
        x
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(weight_decay: f64) -> AdamParams {
        AdamParams { lr: 0.1, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay }
    }

    #[test]
    fn first_steps_by_hand_without_weight_decay() {
        let mut adam = Adam::new(params(0.0), 2);
        let mut theta = [1.0f32, -2.0];
        // Step 1: m_hat = g, v_hat = g^2, so each parameter moves by lr * sign(g).
        adam.step(&mut theta, &[0.5, -4.0]).unwrap();
        assert!((theta[0] - 0.9).abs() < 1e-6 && (theta[1] - -1.9).abs() < 1e-6, "{theta:?}");
        // Step 2 with g = 0.5 again: m = 0.095, m_hat = 0.5; v_hat = 0.25: again lr.
        adam.step(&mut theta, &[0.5, 0.0]).unwrap();
        assert!((theta[0] - 0.8).abs() < 1e-5, "{theta:?}");
        // Second parameter, g = 0: m = 0.9 * -0.4 = -0.36 -> m_hat = -0.36 / 0.19;
        // v = 0.999 * 0.016 -> v_hat = 0.015984 / 0.001999; move = 0.1 * m_hat / sqrt(v_hat).
        let m_hat = -0.36f64 / 0.19;
        let v_hat = 0.015984f64 / (1.0 - 0.999f64.powi(2));
        let want = -1.9 - 0.1 * m_hat / v_hat.sqrt();
        assert!((f64::from(theta[1]) - want).abs() < 1e-5, "{} vs {want}", theta[1]);
        assert_eq!(adam.t, 2);
    }

    #[test]
    fn weight_decay_is_off_by_default_and_decoupled_when_on() {
        // Zero gradient: plain Adam leaves parameters alone ...
        let mut adam = Adam::new(params(0.0), 1);
        let mut theta = [3.0f32];
        adam.step(&mut theta, &[0.0]).unwrap();
        assert_eq!(theta[0], 3.0);
        // ... AdamW with decay 0.01 shrinks them by lr * wd = 0.1%.
        let mut adamw = Adam::new(params(0.01), 1);
        adamw.step(&mut theta, &[0.0]).unwrap();
        assert!((theta[0] - 3.0 * 0.999).abs() < 1e-6);
    }

    #[test]
    fn the_tracked_step_is_the_step_then_the_soft_update_bit_for_bit() {
        let grads = [[0.5f32, -4.0, 1e-3], [0.25, 3.0, -2.0], [0.0, 1e-7, 8.0]];
        let (mut plain, mut fused) = (Adam::new(params(0.01), 3), Adam::new(params(0.01), 3));
        let (mut theta_p, mut theta_f) = ([1.0f32, -2.0, 0.3], [1.0f32, -2.0, 0.3]);
        let (mut target_p, mut target_f) = ([0.7f32, -1.0, 0.1], [0.7f32, -1.0, 0.1]);
        for g in &grads {
            plain.step(&mut theta_p, g).unwrap();
            for (t, s) in target_p.iter_mut().zip(&theta_p) {
                *t = (1.0 - 0.001f32) * *t + 0.001 * s;
            }
            fused.step_tracked(&mut theta_f, g, &mut target_f, 0.001).unwrap();
        }
        assert_eq!(plain, fused);
        assert_eq!(theta_p.map(f32::to_bits), theta_f.map(f32::to_bits));
        assert_eq!(target_p.map(f32::to_bits), target_f.map(f32::to_bits));
        // By hand, the first soft update: 0.999 * 0.7 + 0.001 * 0.9 (theta
        // after step 1 is 1 * (1 - 0.1 * 0.01) - 0.1 = 0.899).
        let mut a = Adam::new(params(0.01), 1);
        let (mut th, mut tg) = ([1.0f32], [0.7f32]);
        a.step_tracked(&mut th, &[0.5], &mut tg, 0.001).unwrap();
        assert!((th[0] - 0.899).abs() < 1e-6 && (tg[0] - (0.999 * 0.7 + 0.001 * 0.899)).abs() < 1e-7);
    }

    #[test]
    fn a_non_finite_gradient_is_refused_and_changes_nothing() {
        let mut adam = Adam::new(params(0.0), 2);
        let mut theta = [1.0f32, 1.0];
        assert_eq!(adam.step(&mut theta, &[0.1, f32::NAN]), Err(NonFinite { index: 1 }));
        assert_eq!((theta, adam.t), ([1.0, 1.0], 0));
    }
}
