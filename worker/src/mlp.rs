//! A three-layer perceptron (in → h1 → h2 → out, ReLU hidden layers) with
//! its parameters in one flat `f32` buffer, and a hand-written backward pass
//! on candle matmuls.
//!
//! Why not candle-nn's `Linear` plus autograd: a DDPG update is dominated by
//! per-op overhead on these tiny 64-wide nets, not by arithmetic. Keeping the
//! parameters flat lets the optimizer, the soft update and checkpointing be
//! single loops, builds each net's tensors with one `Tensor::from_slice`, and
//! the explicit backward computes only the gradients an update needs (none
//! for target nets, only the input gradient of the critic for the actor).
//! Batch-1 inference runs on the CPU directly from the flat buffer, since at
//! that size a dozen candle ops cost more than the arithmetic.

use candle_core::{DType, Device, Tensor};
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

/// A net's parameters as candle tensors, views into one flat tensor. Since
/// each `b_k` follows its `W_k`, `[W_k; b_k]` is one `(in+1) × out` matrix,
/// and a layer is `[x, 1] @ [W; b]`: one matmul, no broadcast add, and its
/// gradient `[x, 1]^T @ dz` gives `dW` and `db` at once.
pub struct Layers {
    /// `[W_k; b_k]`, `(in_k + 1) × out_k`.
    wb: [Tensor; 3],
    /// `W_k` alone, `in_k × out_k`, for the input gradients.
    w: [Tensor; 3],
}

/// What a forward pass keeps for the backward pass: each layer's input with
/// its ones column, and the hidden activations.
pub struct Cache {
    inputs: [Tensor; 3],
    h1: Tensor,
    h2: Tensor,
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

    /// The parameters as tensors: one copy, then views.
    pub fn layers(&self, dev: &Device) -> candle_core::Result<Layers> {
        let flat = Tensor::from_slice(&self.params, self.params.len(), dev)?;
        let mut off = 0;
        let mut wb = Vec::with_capacity(3);
        let mut w = Vec::with_capacity(3);
        for k in 0..3 {
            let (i, o) = (self.dims[k], self.dims[k + 1]);
            let m = flat.narrow(0, off, (i + 1) * o)?.reshape((i + 1, o))?;
            w.push(m.narrow(0, 0, i)?);
            wb.push(m);
            off += (i + 1) * o;
        }
        let three = |v: Vec<Tensor>| -> [Tensor; 3] { v.try_into().expect("three layers") };
        Ok(Layers { wb: three(wb), w: three(w) })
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

impl Layers {
    /// Batched forward pass: `x` is `B × in`, the result `B × out`.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<(Tensor, Cache)> {
        let ones = Tensor::ones((x.dim(0)?, 1), DType::F32, x.device())?;
        let x0 = Tensor::cat(&[x, &ones], 1)?;
        let h1 = x0.matmul(&self.wb[0])?.relu()?;
        let x1 = Tensor::cat(&[&h1, &ones], 1)?;
        let h2 = x1.matmul(&self.wb[1])?.relu()?;
        let x2 = Tensor::cat(&[&h2, &ones], 1)?;
        let out = x2.matmul(&self.wb[2])?;
        Ok((out, Cache { inputs: [x0, x1, x2], h1, h2 }))
    }

    /// The hidden-layer gradients `dz2`, `dz1` from `d_out`.
    fn hidden_grads(&self, cache: &Cache, d_out: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
        let dz2 = relu_grad(&cache.h2, &d_out.matmul(&self.w[2].t()?)?)?;
        let dz1 = relu_grad(&cache.h1, &dz2.matmul(&self.w[1].t()?)?)?;
        Ok((dz2, dz1))
    }

    /// Backward pass from `d_out = dL/d(out)` (`B × out`): the gradient of
    /// every parameter in the flat layout, as one tensor.
    pub fn param_grads(&self, cache: &Cache, d_out: &Tensor) -> candle_core::Result<Tensor> {
        let (dz2, dz1) = self.hidden_grads(cache, d_out)?;
        let [x0, x1, x2] = &cache.inputs;
        let parts = [
            x0.t()?.matmul(&dz1)?.flatten_all()?,
            x1.t()?.matmul(&dz2)?.flatten_all()?,
            x2.t()?.matmul(d_out)?.flatten_all()?,
        ];
        Tensor::cat(&parts, 0)
    }

    /// Backward pass to the input only (`B × in`), for the actor's gradient
    /// through the critic: no parameter gradients are formed.
    pub fn input_grad(&self, cache: &Cache, d_out: &Tensor) -> candle_core::Result<Tensor> {
        let (_, dz1) = self.hidden_grads(cache, d_out)?;
        dz1.matmul(&self.w[0].t()?)
    }
}

/// `d_h * 1[h > 0]`, ReLU's derivative expressed through its output. Done
/// on the CPU: candle's comparison, cast and `where_cond` cost 15 to 50 µs
/// on a 128 × 64 batch, the loop about one.
fn relu_grad(h: &Tensor, d_h: &Tensor) -> candle_core::Result<Tensor> {
    let h_v: Vec<f32> = h.flatten_all()?.to_vec1()?;
    let mut g: Vec<f32> = d_h.flatten_all()?.to_vec1()?;
    // Branch-free: the mask pattern is random, so a branch mispredicts.
    for (g, &h) in g.iter_mut().zip(&h_v) {
        *g *= f32::from(u8::from(h > 0.0));
    }
    Tensor::from_vec(g, d_h.shape(), d_h.device())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn net(seed: u64) -> Mlp {
        Mlp::init([3, 5, 4, 2], 0.5, &mut ChaCha8Rng::seed_from_u64(seed))
    }

    #[test]
    fn shapes_and_the_two_forward_paths_agree() {
        let m = net(1);
        assert_eq!(m.params().len(), 3 * 5 + 5 + 5 * 4 + 4 + 4 * 2 + 2);
        let dev = Device::Cpu;
        let x = [0.3f32, -1.2, 0.7];
        let t = Tensor::from_slice(&x, (1, 3), &dev).unwrap();
        let (out, _) = m.layers(&dev).unwrap().forward(&t).unwrap();
        assert_eq!(out.dims(), &[1, 2]);
        let batched: Vec<f32> = out.flatten_all().unwrap().to_vec1().unwrap();
        let mut one = [0f32; 2];
        m.forward_one(&x, &mut one);
        for (a, b) in batched.iter().zip(one) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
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
    fn analytic_gradients_match_finite_differences() {
        // L = sum(out * c) for a fixed c, so dL/dout = c.
        let dev = Device::Cpu;
        let m = net(3);
        let x = Tensor::from_slice(&[0.5f32, -0.3, 0.9, -0.7, 0.2, 0.4], (2, 3), &dev).unwrap();
        let c = Tensor::from_slice(&[1.0f32, -2.0, 0.5, 3.0], (2, 2), &dev).unwrap();
        let loss = |m: &Mlp| -> f64 {
            let (out, _) = m.layers(&dev).unwrap().forward(&x).unwrap();
            let v: Vec<f32> = out.mul(&c).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            v.iter().map(|&e| f64::from(e)).sum()
        };
        let layers = m.layers(&dev).unwrap();
        let (_, cache) = layers.forward(&x).unwrap();
        let g: Vec<f32> = layers.param_grads(&cache, &c).unwrap().to_vec1().unwrap();
        assert_eq!(g.len(), m.params().len());
        for (i, &gi) in g.iter().enumerate() {
            let (mut hi, mut lo) = (m.clone(), m.clone());
            hi.params_mut()[i] += 1e-2;
            lo.params_mut()[i] -= 1e-2;
            let fd = (loss(&hi) - loss(&lo)) / 2e-2;
            assert!((fd - f64::from(gi)).abs() < 2e-3, "param {i}: fd {fd} vs {gi}");
        }
        // Input gradient, the same way.
        let gx: Vec<f32> = layers.input_grad(&cache, &c).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let xs: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
        for i in 0..xs.len() {
            let shifted = |delta: f32| {
                let mut v = xs.clone();
                v[i] += delta;
                let t = Tensor::from_slice(&v, (2, 3), &dev).unwrap();
                let (out, _) = layers.forward(&t).unwrap();
                let o: Vec<f32> = out.mul(&c).unwrap().flatten_all().unwrap().to_vec1().unwrap();
                o.iter().map(|&e| f64::from(e)).sum::<f64>()
            };
            let fd = (shifted(1e-2) - shifted(-1e-2)) / 2e-2;
            assert!((fd - f64::from(gx[i])).abs() < 2e-3, "input {i}: fd {fd} vs {}", gx[i]);
        }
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
