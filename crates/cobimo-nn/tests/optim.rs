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
    let (m, v) = opt.moments().unwrap();
    assert!(
        !m[0].track_op() && !v[0].track_op(),
        "optimiser state tracks the graph"
    );
}

/// The stock composition the in-place pass replaces, one step on tensors.
fn stock_step(p: &Tensor, g: &Tensor, m: &Tensor, v: &Tensor, step: i32, lr: f64) -> [Tensor; 3] {
    let (b1, b2, eps) = (0.9f64, 0.999f64, 1e-8);
    let (c1, c2) = (1.0 / (1.0 - b1.powi(step)), 1.0 / (1.0 - b2.powi(step)));
    let m = ((m * b1).unwrap() + (g * (1.0 - b1)).unwrap()).unwrap();
    let v = ((v * b2).unwrap() + (g.sqr().unwrap() * (1.0 - b2)).unwrap()).unwrap();
    let update =
        ((&m * c1).unwrap() / ((&v * c2).unwrap().sqrt().unwrap() + eps).unwrap()).unwrap();
    let p = (p - (update * lr).unwrap()).unwrap();
    [p, m, v]
}

fn bits(t: &Tensor) -> Vec<u32> {
    t.flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .map(|v| v.to_bits())
        .collect()
}

#[test]
fn in_place_adam_gives_the_stock_compositions_bits() {
    // 40 000 values: more than one parallel chunk and a ragged tail; with and without the
    // folded L2 term (the stock side adds decay·θ to the gradient first).
    use rand::SeedableRng;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
    let n = 40_003;
    let p0 = cobimo_nn::init::standard_normal(&mut rng, &[n], &Device::Cpu).unwrap();
    for decay in [0f32, 0.05] {
        let x = Var::from_tensor(&p0.copy().unwrap()).unwrap();
        let mut opt = Adam::new(vec![x.clone()], 0.01).unwrap();
        let (mut p, mut m, mut v) = (
            p0.copy().unwrap(),
            p0.zeros_like().unwrap(),
            p0.zeros_like().unwrap(),
        );
        for step in 1..=3 {
            let g = cobimo_nn::init::standard_normal(&mut rng, &[n], &Device::Cpu).unwrap();
            let want_sq: f64 = p
                .to_vec1::<f32>()
                .unwrap()
                .iter()
                .map(|&a| (a as f64) * (a as f64))
                .sum();
            let sq = opt
                .apply_host_grads(vec![g.to_vec1::<f32>().unwrap()], &[decay])
                .unwrap();
            assert!(
                (sq[0] - want_sq).abs() < 1e-4 * want_sq,
                "{} vs {want_sq}",
                sq[0]
            );
            let g = (g + (&p * decay as f64).unwrap()).unwrap();
            [p, m, v] = stock_step(&p, &g, &m, &v, step, 0.01);
            assert_eq!(
                bits(x.as_tensor()),
                bits(&p),
                "θ after step {step}, decay {decay}"
            );
            let (om, ov) = opt.moments().unwrap();
            assert_eq!(bits(&om[0]), bits(&m), "m after step {step}");
            assert_eq!(bits(&ov[0]), bits(&v), "v after step {step}");
        }
    }
}

#[test]
fn in_place_polyak_update_gives_the_stock_compositions_bits() {
    use rand::SeedableRng;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let dev = Device::Cpu;
    let source =
        cobimo_nn::Mlp::new(&mut rng, &[7, 33, 2], cobimo_nn::Activation::Relu, &dev).unwrap();
    let target =
        cobimo_nn::Mlp::new(&mut rng, &[7, 33, 2], cobimo_nn::Activation::Relu, &dev).unwrap();
    let tau = 0.005;
    let want: Vec<Vec<u32>> = target
        .layers
        .iter()
        .zip(&source.layers)
        .flat_map(|(t, s)| {
            [(&t.weight, &s.weight), (&t.bias, &s.bias)].map(|(t, s)| {
                let v = ((t.as_tensor() * (1.0 - tau)).unwrap() + (s.as_tensor() * tau).unwrap())
                    .unwrap();
                bits(&v)
            })
        })
        .collect();
    target.soft_update(&source, tau).unwrap();
    let got: Vec<Vec<u32>> = target
        .layers
        .iter()
        .flat_map(|l| [bits(l.weight.as_tensor()), bits(l.bias.as_tensor())])
        .collect();
    assert_eq!(got, want);
}
