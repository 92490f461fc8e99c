//! The passes against candle tensor ops doing the same arithmetic (the
//! implementation before [`Pass`] and [`Backward`], kept here as the
//! oracle), bit for bit; and the gradients against finite differences.

use candle_core::{DType, Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::*;

fn v(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

fn bits(a: &[f32]) -> Vec<u32> {
    a.iter().map(|x| x.to_bits()).collect()
}

/// The tensor version: forward, parameter gradients, input gradient.
fn oracle(net: &Mlp, x: &[f32], d_out: &[f32], b: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let dev = Device::Cpu;
    let d = net.dims();
    let flat = Tensor::from_slice(net.params(), net.params().len(), &dev).unwrap();
    let (mut wb, mut w, mut off) = (vec![], vec![], 0);
    for k in 0..3 {
        let (i, o) = (d[k], d[k + 1]);
        let m = flat.narrow(0, off, (i + 1) * o).unwrap().reshape((i + 1, o)).unwrap();
        w.push(m.narrow(0, 0, i).unwrap());
        wb.push(m);
        off += (i + 1) * o;
    }
    let x = Tensor::from_slice(x, (b, d[0]), &dev).unwrap();
    let ones = Tensor::ones((b, 1), DType::F32, &dev).unwrap();
    let x0 = Tensor::cat(&[&x, &ones], 1).unwrap();
    let h1 = x0.matmul(&wb[0]).unwrap().relu().unwrap();
    let x1 = Tensor::cat(&[&h1, &ones], 1).unwrap();
    let h2 = x1.matmul(&wb[1]).unwrap().relu().unwrap();
    let x2 = Tensor::cat(&[&h2, &ones], 1).unwrap();
    let out = x2.matmul(&wb[2]).unwrap();
    let d_out = Tensor::from_slice(d_out, (b, d[3]), &dev).unwrap();
    let mask = |h: &Tensor, g: Tensor| {
        let mut g = v(&g);
        g.iter_mut().zip(v(h)).for_each(|(g, h)| *g *= f32::from(u8::from(h > 0.0)));
        Tensor::from_vec(g, h.shape(), &dev).unwrap()
    };
    let dz2 = mask(&h2, d_out.matmul(&w[2].t().unwrap()).unwrap());
    let dz1 = mask(&h1, dz2.matmul(&w[1].t().unwrap()).unwrap());
    let grads = [
        x0.t().unwrap().matmul(&dz1).unwrap(),
        x1.t().unwrap().matmul(&dz2).unwrap(),
        x2.t().unwrap().matmul(&d_out).unwrap(),
    ];
    let grad = grads.iter().flat_map(v).collect();
    (v(&out), grad, v(&dz1.matmul(&w[0].t().unwrap()).unwrap()))
}

fn fill(n: usize, salt: f32) -> Vec<f32> {
    (0..n).map(|i| ((i as f32 + salt) * 0.917).sin() * 1.3).collect()
}

fn run(net: &Mlp, x: &[f32], d_out: &[f32], b: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let d = net.dims();
    let mut pass = Pass::new(d, b);
    for r in 0..b {
        pass.input_row(r).copy_from_slice(&x[r * d[0]..(r + 1) * d[0]]);
    }
    pass.forward(net, 1);
    let mut bw = Backward::new(d, b);
    let mut grad = vec![f32::NAN; net.params().len()];
    bw.param_grads(net, &pass, d_out, &mut grad, 1);
    let dx = bw.input_grad(net, &pass, d_out, 1).to_vec();
    (pass.out().to_vec(), grad, dx)
}

#[test]
fn passes_have_the_bits_of_the_tensor_ops_at_the_update_s_sizes() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    for (dims, b) in [([12, 64, 64, 1], 128), ([11, 64, 64, 1], 128), ([3, 5, 4, 2], 7)] {
        // Nets as at init: some ReLUs are off and some on.
        let net = Mlp::init(dims, 3e-3, &mut rng);
        let x = fill(b * dims[0], 0.5);
        let d_out = fill(b * dims[3], 3.0);
        let (want, got) = (oracle(&net, &x, &d_out, b), run(&net, &x, &d_out, b));
        assert_eq!(bits(&got.0), bits(&want.0), "forward {dims:?}");
        assert_eq!(bits(&got.1), bits(&want.1), "parameter gradients {dims:?}");
        assert_eq!(bits(&got.2), bits(&want.2), "input gradient {dims:?}");
    }
}

#[test]
fn a_pass_reused_gives_the_same_bits_and_keeps_its_ones_columns() {
    let net = Mlp::init([3, 5, 4, 2], 0.5, &mut ChaCha8Rng::seed_from_u64(9));
    let (x, d_out) = (fill(12, 0.1), fill(8, 0.2));
    let first = run(&net, &x, &d_out, 4);
    let mut pass = Pass::new(net.dims(), 4);
    for round in 0..3 {
        for r in 0..4 {
            pass.input_row(r).copy_from_slice(&x[r * 3..r * 3 + 3]);
        }
        pass.forward(&net, 1);
        assert_eq!(bits(pass.out()), bits(&first.0), "round {round}");
        for (k, w) in [4, 6, 5].into_iter().enumerate() {
            assert!(pass.x[k].iter().skip(w - 1).step_by(w).all(|&one| one == 1.0));
        }
    }
}

#[test]
fn batched_and_batch_one_forward_agree() {
    let m = Mlp::init([3, 5, 4, 2], 0.5, &mut ChaCha8Rng::seed_from_u64(1));
    let x = [0.3f32, -1.2, 0.7];
    let mut pass = Pass::new(m.dims(), 1);
    pass.input_row(0).copy_from_slice(&x);
    pass.forward(&m, 1);
    let mut one = [0f32; 2];
    m.forward_one(&x, &mut one);
    for (a, b) in pass.out().iter().zip(one) {
        assert!((a - b).abs() < 1e-6, "{a} vs {b}");
    }
}

#[test]
fn analytic_gradients_match_finite_differences() {
    // L = sum(out * c) for a fixed c, so dL/dout = c.
    let m = Mlp::init([3, 5, 4, 2], 0.5, &mut ChaCha8Rng::seed_from_u64(3));
    let x = [0.5f32, -0.3, 0.9, -0.7, 0.2, 0.4];
    let c = [1.0f32, -2.0, 0.5, 3.0];
    let loss = |m: &Mlp, x: &[f32]| -> f64 {
        let mut pass = Pass::new(m.dims(), 2);
        for r in 0..2 {
            pass.input_row(r).copy_from_slice(&x[r * 3..r * 3 + 3]);
        }
        pass.forward(m, 1);
        pass.out().iter().zip(&c).map(|(o, c)| f64::from(o * c)).sum()
    };
    let (_, g, gx) = run(&m, &x, &c, 2);
    assert_eq!(g.len(), m.params().len());
    for (i, &gi) in g.iter().enumerate() {
        let (mut hi, mut lo) = (m.clone(), m.clone());
        hi.params_mut()[i] += 1e-2;
        lo.params_mut()[i] -= 1e-2;
        let fd = (loss(&hi, &x) - loss(&lo, &x)) / 2e-2;
        assert!((fd - f64::from(gi)).abs() < 2e-3, "param {i}: fd {fd} vs {gi}");
    }
    for i in 0..x.len() {
        let shifted = |delta: f32| {
            let mut v = x;
            v[i] += delta;
            loss(&m, &v)
        };
        let fd = (shifted(1e-2) - shifted(-1e-2)) / 2e-2;
        assert!((fd - f64::from(gx[i])).abs() < 2e-3, "input {i}: fd {fd} vs {}", gx[i]);
    }
}
