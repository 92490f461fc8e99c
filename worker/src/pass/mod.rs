//! Batched forward and backward passes of an [`Mlp`], on buffers that live
//! from one update to the next, so that steady-state training allocates
//! nothing.
//!
//! Each layer is `[x, 1] @ [W; b]`: since each `b_k` follows its `W_k` in
//! the flat layout, `[W_k; b_k]` is one `(in + 1) × out` matrix, a layer is
//! one matmul with no broadcast add, and its gradient `[x, 1]^T @ dz` is
//! `dW` and `db` at once, written straight into the flat gradient. A pass
//! keeps each layer's input with its ones column (set once, when the
//! buffer is made); the hidden activations sit in those inputs, and the
//! backward pass reads its ReLU masks from them rather than from a copy.
//!
//! The arithmetic is candle's, op for op: the products go through
//! [`crate::gemm`] on the views candle's tensors had, ReLU is
//! `max(v, 0)`, and its derivative multiplies by `1[h > 0]`.

use crate::gemm::{matmul, matmul_then, Then, View};
use crate::mlp::{Dims, Mlp};

/// One batched forward pass through a net of fixed dims and batch size.
#[derive(Debug, Clone)]
pub struct Pass {
    dims: Dims,
    batch: usize,
    /// Layer `k`'s input with its ones column, `batch × (dims[k] + 1)`.
    x: [Vec<f32>; 3],
    /// The output, `batch × dims[3]`.
    out: Vec<f32>,
}

/// Offsets of `[W_k; b_k]` in the flat parameters.
fn offsets(d: &Dims) -> [usize; 3] {
    let l0 = (d[0] + 1) * d[1];
    let l1 = (d[1] + 1) * d[2];
    [0, l0, l0 + l1]
}

/// `[W_k; b_k]` of layer `k` as a view, and `W_k` alone.
fn layer(d: &Dims, k: usize) -> (View, View) {
    let wb = View::rows(d[k] + 1, d[k + 1]);
    (wb, wb.top(d[k]))
}

impl Pass {
    /// Buffers for `batch` rows, the ones columns set.
    pub fn new(dims: Dims, batch: usize) -> Self {
        let x = std::array::from_fn(|k| {
            let w = dims[k] + 1;
            let mut v = vec![0.0; batch * w];
            v.iter_mut().skip(dims[k]).step_by(w).for_each(|one| *one = 1.0);
            v
        });
        Self { dims, batch, x, out: vec![0.0; batch * dims[3]] }
    }

    /// The `dims[0]` inputs of row `r`, to be written before [`Self::forward`].
    pub fn input_row(&mut self, r: usize) -> &mut [f32] {
        let w = self.dims[0] + 1;
        &mut self.x[0][r * w..r * w + self.dims[0]]
    }

    /// Input `c` of every row, from `values` (one a row).
    pub fn set_input_column(&mut self, c: usize, values: &[f32]) {
        assert!(c < self.dims[0] && values.len() == self.batch, "pass: input column {c} of {} rows", values.len());
        let w = self.dims[0] + 1;
        for (row, &v) in self.x[0].chunks_exact_mut(w).zip(values) {
            row[c] = v;
        }
    }

    /// The output of the last forward pass, `batch × dims[3]`.
    pub fn out(&self) -> &[f32] {
        &self.out
    }

    /// The forward pass of `net` on the inputs written, each product on up
    /// to `threads` threads of the current rayon pool (the bits do not
    /// depend on it).
    pub fn forward(&mut self, net: &Mlp, threads: usize) {
        let d = net.dims();
        assert_eq!(d, self.dims, "a pass runs nets of its own dims");
        let (p, off, b, t) = (net.params(), offsets(&d), self.batch, threads);
        let [x0, x1, x2] = &mut self.x;
        hidden_layer(&d, 0, b, &p[off[0]..], x0, x1, t);
        hidden_layer(&d, 1, b, &p[off[1]..], x1, x2, t);
        matmul(&mut self.out, d[3], x2, View::rows(b, d[2] + 1), &p[off[2]..], layer(&d, 2).0, t);
    }
}

/// Hidden layer `k`: `relu([x, 1] @ [W; b])` into the next layer's input,
/// its ones column left as it is.
fn hidden_layer(d: &Dims, k: usize, batch: usize, wb: &[f32], input: &[f32], output: &mut [f32], threads: usize) {
    let view = View::rows(batch, d[k] + 1);
    matmul_then(output, d[k + 1] + 1, input, view, wb, layer(d, k).0, threads, Then::Relu);
}

/// Gradient buffers for backward passes through nets of one shape.
#[derive(Debug, Clone)]
pub struct Backward {
    dims: Dims,
    batch: usize,
    /// `dL/dz` of the hidden layers, `batch × dims[1]` and `batch × dims[2]`.
    dz1: Vec<f32>,
    dz2: Vec<f32>,
    /// `dL/dx`, `batch × dims[0]`.
    dx: Vec<f32>,
}

impl Backward {
    /// Buffers for `batch` rows.
    pub fn new(dims: Dims, batch: usize) -> Self {
        Self {
            dims,
            batch,
            dz1: vec![0.0; batch * dims[1]],
            dz2: vec![0.0; batch * dims[2]],
            dx: vec![0.0; batch * dims[0]],
        }
    }

    /// `dz2` and `dz1` from `d_out` (`batch × dims[3]`).
    fn hidden(&mut self, net: &Mlp, pass: &Pass, d_out: &[f32], t: usize) {
        let (d, b, p, off) = (self.dims, self.batch, net.params(), offsets(&self.dims));
        assert!(net.dims() == d && pass.dims == d && pass.batch == b, "backward: dims or batch differ");
        // Each ReLU's gradient, `1[h > 0]`, read from the next layer's input.
        let (w2, g2) = (layer(&d, 2).1.t(), Then::Gate(&pass.x[2], d[2] + 1));
        matmul_then(&mut self.dz2, d[2], d_out, View::rows(b, d[3]), &p[off[2]..], w2, t, g2);
        let (w1, g1) = (layer(&d, 1).1.t(), Then::Gate(&pass.x[1], d[1] + 1));
        matmul_then(&mut self.dz1, d[1], &self.dz2, View::rows(b, d[2]), &p[off[1]..], w1, t, g1);
    }

    /// The gradient of every parameter of `net`, in its flat layout, into
    /// `grad`, from `d_out = dL/d(out)` of `pass`; `threads` as in
    /// [`Pass::forward`].
    pub fn param_grads(&mut self, net: &Mlp, pass: &Pass, d_out: &[f32], grad: &mut [f32], threads: usize) {
        self.hidden(net, pass, d_out, threads);
        let (d, b, off) = (self.dims, self.batch, offsets(&self.dims));
        assert_eq!(grad.len(), net.params().len(), "backward: gradient buffer size");
        let parts: [(&[f32], usize); 3] = [(&self.dz1, d[1]), (&self.dz2, d[2]), (d_out, d[3])];
        for (k, (dz, cols)) in parts.into_iter().enumerate() {
            let x = View::rows(b, d[k] + 1).t();
            matmul(&mut grad[off[k]..], cols, &pass.x[k], x, dz, View::rows(b, cols), threads);
        }
    }

    /// `dL/dx` (`batch × dims[0]`) from `d_out`, for the actor's gradient
    /// through the critic: no parameter gradient is formed.
    pub fn input_grad(&mut self, net: &Mlp, pass: &Pass, d_out: &[f32], threads: usize) -> &[f32] {
        self.hidden(net, pass, d_out, threads);
        let (d, b) = (self.dims, self.batch);
        matmul(&mut self.dx, d[0], &self.dz1, View::rows(b, d[1]), net.params(), layer(&d, 0).1.t(), threads);
        &self.dx
    }
}

#[cfg(test)]
mod tests;
