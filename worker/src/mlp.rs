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

/// A net's parameters as candle tensors, views into one flat tensor.
pub struct Layers {
    w: [Tensor; 3],
    b: [Tensor; 3],
}

/// What a forward pass keeps for the backward pass.
pub struct Cache {
    x: Tensor,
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
        let mut w = Vec::with_capacity(3);
        let mut b = Vec::with_capacity(3);
        for k in 0..3 {
            let (i, o) = (self.dims[k], self.dims[k + 1]);
            w.push(flat.narrow(0, off, i * o)?.reshape((i, o))?);
            off += i * o;
            b.push(flat.narrow(0, off, o)?);
            off += o;
        }
        let [w0, w1, w2]: [Tensor; 3] = w.try_into().expect("three layers");
        let [b0, b1, b2]: [Tensor; 3] = b.try_into().expect("three layers");
        Ok(Layers { w: [w0, w1, w2], b: [b0, b1, b2] })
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
        let h1 = x.matmul(&self.w[0])?.broadcast_add(&self.b[0])?.relu()?;
        let h2 = h1.matmul(&self.w[1])?.broadcast_add(&self.b[1])?.relu()?;
        let out = h2.matmul(&self.w[2])?.broadcast_add(&self.b[2])?;
        Ok((out, Cache { x: x.clone(), h1, h2 }))
    }

    /// Backward pass from `d_out = dL/d(out)` (`B × out`): the gradient of
    /// every parameter in the flat layout, as one tensor.
    pub fn param_grads(&self, cache: &Cache, d_out: &Tensor) -> candle_core::Result<Tensor> {
        let dz2 = relu_grad(&cache.h2, &d_out.matmul(&self.w[2].t()?)?)?;
        let dz1 = relu_grad(&cache.h1, &dz2.matmul(&self.w[1].t()?)?)?;
        let parts = [
            cache.x.t()?.matmul(&dz1)?.flatten_all()?,
            dz1.sum(0)?,
            cache.h1.t()?.matmul(&dz2)?.flatten_all()?,
            dz2.sum(0)?,
            cache.h2.t()?.matmul(d_out)?.flatten_all()?,
            d_out.sum(0)?,
        ];
        Tensor::cat(&parts, 0)
    }

    /// Backward pass to the input only (`B × in`), for the actor's gradient
    /// through the critic: no parameter gradients are formed.
    pub fn input_grad(&self, cache: &Cache, d_out: &Tensor) -> candle_core::Result<Tensor> {
        let dz2 = relu_grad(&cache.h2, &d_out.matmul(&self.w[2].t()?)?)?;
        let dz1 = relu_grad(&cache.h1, &dz2.matmul(&self.w[1].t()?)?)?;
        dz1.matmul(&self.w[0].t()?)
    }
}

/// `d_h * 1[h > 0]`, ReLU's derivative expressed through its output.
fn relu_grad(h: &Tensor, d_h: &Tensor) -> candle_core::Result<Tensor> {
    d_h.mul(&h.gt(0f32)?.to_dtype(DType::F32)?)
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
