//! Adam against a hand computation, and its state staying free of autograd history.

use candle_core::{Device, Tensor, Var};
use cobimo_nn::Adam;

#[test]
fn first_adam_steps_match_the_closed_form() {
    // f(x) = x², x₀ = 1, lr 0.1. Step 1: g = 2, m̂ = 2, v̂ = 4, x₁ = 1 − 0.1·2/(2 + 1e-8) ≈ 0.9.
    // Step 2: g = 1.8, m = 0.9·0.2 + 0.1·1.8 = 0.36, m̂ = 0.36/0.19 = 1.894737;
    // v = 0.999·0.004 + 0.001·3.24 = 0.007236, v̂ = 0.007236/0.001999 = 3.619810;
    // x₂ = 0.9 − 0.1·1.894737/1.902580 = 0.800412.
    let x = Var::from_tensor(&Tensor::new(&[1f32], &Device::Cpu).unwrap()).unwrap();
    let mut opt = Adam::new(vec![x.clone()], 0.1).unwrap();
    for _ in 0..2 {
        opt.backward_step(&x.as_tensor().sqr().unwrap().sum_all().unwrap())
            .unwrap();
    }
    let v = x.as_tensor().to_vec1::<f32>().unwrap()[0];
    assert!((v - 0.800412).abs() < 1e-5, "{v}");
}

#[test]
fn moments_carry_no_autograd_history() {
    // A moment that tracked the graph would chain every step to the previous one and keep
    // all activations alive (that ran a 50k-row ensemble training out of 24 GB).
    let x = Var::from_tensor(&Tensor::new(&[1f32, 2.0], &Device::Cpu).unwrap()).unwrap();
    let mut opt = Adam::new(vec![x.clone()], 0.01).unwrap();
    opt.backward_step(&x.as_tensor().sqr().unwrap().sum_all().unwrap())
        .unwrap();
    let (m, v) = opt.moments();
    assert!(
        !m[0].track_op() && !v[0].track_op(),
        "optimiser state tracks the graph"
    );
}
