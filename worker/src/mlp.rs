//! A three-layer perceptron (in → h1 → h2 → out, ReLU hidden layers) with
//! its parameters in one flat `f32` buffer; its batched passes are in the
//! `pass` module, which builds on this one.
//!
//! Why not candle-nn's `Linear` plus autograd: a DDPG update is dominated by
//! per-op overhead on these tiny 64-wide nets, not by arithmetic. Keeping the
//! parameters flat lets the optimizer, the soft update and checkpointing be
//! single loops, and the explicit backward computes only the gradients an
//! update needs (none for target nets, only the input gradient of the critic
//! for the actor). Batch-1 inference runs directly from the flat buffer,
//! since at that size a dozen tensor ops cost more than the arithmetic.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Layer sizes `[in, h1, h2, out]`.
pub type Dims = [usize; 4];

/// The parameters of one net. Layout, for layers k = 0, 1, 2: `W_k` as an
/// `in_k × out_k` row-major matrix (so a layer is `x @ W + b`), then `b_k`.
#[derive(Debug, Clone, PartialEq)]
pub struct Mlp {
    dims: Dims,
    params: Vec<f32>,
}

/// Number of parameters of a net with these dims.
pub fn param_count(d: &Dims) -> usize {
    (0..3).map(|k| d[k] * d[k + 1] + d[k + 1]).sum()
}

impl Mlp {
    /// A net initialised from `rng` in a fixed order (layer by layer, weights
    /// then biases): `U(-1/sqrt(fan_in), 1/sqrt(fan_in))` for the hidden
    /// layers, and `U(-final_scale, final_scale)` for the output layer, as in
    /// the DDPG paper (3e-3), so initial outputs are near zero.
    pub fn init(dims: Dims, final_scale: f32, rng: &mut ChaCha8Rng) -> Self {
        let mut params = Vec::with_capacity(param_count(&dims));
        for k in 0..3 {
            let bound = if k == 2 { final_scale } else { 1.0 / (dims[k] as f32).sqrt() };
            for _ in 0..dims[k] * dims[k + 1] + dims[k + 1] {
                params.push(rng.random_range(-bound..=bound));
            }
        }
        Self { dims, params }
    }

    /// A net from stored parameters; `None` if the count does not fit `dims`.
    pub fn from_params(dims: Dims, params: Vec<f32>) -> Option<Self> {
        (params.len() == param_count(&dims)).then_some(Self { dims, params })
    }

    /// Layer sizes.
    pub fn dims(&self) -> Dims {
        self.dims
    }

    /// The flat parameters.
    pub fn params(&self) -> &[f32] {
        &self.params
    }

    /// The flat parameters, for the optimizer and soft updates.
    pub fn params_mut(&mut self) -> &mut [f32] {
        &mut self.params
    }

    /// `self = (1 - tau) self + tau source`, the soft target update.
    pub fn soft_update(&mut self, source: &Mlp, tau: f32) {
        for (t, s) in self.params.iter_mut().zip(&source.params) {
            *t = (1.0 - tau) * *t + tau * s;
        }
    }

    /// Batch-1 forward pass on the CPU, straight from the flat buffer.
    pub fn forward_one(&self, x: &[f32], out: &mut [f32]) {
        let d = self.dims;
        debug_assert_eq!((x.len(), out.len()), (d[0], d[3]));
        let mut h1 = [0f32; 256];
        let mut h2 = [0f32; 256];
        assert!(d[1] <= 256 && d[2] <= 256, "hidden widths above 256 need the batched path");
        let mut off = 0;
        let mut layer = |input: &[f32], output: &mut [f32], relu: bool| {
            let (i, o) = (input.len(), output.len());
            let (w, b) = (&self.params[off..off + i * o], &self.params[off + i * o..off + i * o + o]);
            output.copy_from_slice(b);
            for (r, &xi) in input.iter().enumerate() {
                for (y, &wij) in output.iter_mut().zip(&w[r * o..(r + 1) * o]) {
                    *y += xi * wij;
                }
            }
            if relu {
                output.iter_mut().for_each(|y| *y = y.max(0.0));
            }
            off += i * o + o;
        };
        layer(x, &mut h1[..d[1]], true);
        layer(&h1[..d[1]], &mut h2[..d[2]], true);
        layer(&h2[..d[2]], out, false);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn net(seed: u64) -> Mlp {
        Mlp::init([3, 5, 4, 2], 0.5, &mut ChaCha8Rng::seed_from_u64(seed))
    }

    #[test]
    fn seeded_init_reproduces_and_respects_bounds() {
        assert_eq!(net(7), net(7));
        assert_ne!(net(7), net(8));
        let m = net(7);
        let last = &m.params()[3 * 5 + 5 + 5 * 4 + 4..];
        assert!(last.iter().all(|p| p.abs() <= 0.5));
        let first = &m.params()[..3 * 5];
        assert!(first.iter().all(|p| p.abs() <= 1.0 / 3f32.sqrt()));
    }

    #[test]
    fn soft_update_arithmetic() {
        let mut t = Mlp::from_params([1, 1, 1, 1], vec![1.0; 6]).unwrap();
        let s = Mlp::from_params([1, 1, 1, 1], vec![3.0; 6]).unwrap();
        t.soft_update(&s, 0.25);
        // 0.75 * 1 + 0.25 * 3 = 1.5.
        assert!(t.params().iter().all(|&p| p == 1.5));
        assert!(Mlp::from_params([1, 1, 1, 1], vec![0.0; 5]).is_none());
    }
}
