//! Seeded parameter initialisation and noise. candle's CPU backend cannot be seeded, so
//! every random tensor is drawn here from a `rand` generator and copied to the device.

use candle_core::{Device, Tensor};
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::error::Result;

/// `n` draws of N(0, std²) truncated to ±2 std by redrawing, as TensorFlow's
/// `truncated_normal` (MBPO's weight init).
pub fn truncated_normal(rng: &mut impl Rng, n: usize, std: f32) -> Vec<f32> {
    (0..n)
        .map(|_| {
            loop {
                let z: f32 = StandardNormal.sample(rng);
                if z.abs() <= 2.0 {
                    break z * std;
                }
            }
        })
        .collect()
}

/// `n` draws of U(−bound, bound): PyTorch's default `nn.Linear` init with
/// bound = 1/√fan_in, for weights and biases alike.
pub fn uniform(rng: &mut impl Rng, n: usize, bound: f32) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-bound..=bound)).collect()
}

/// A tensor of standard normal noise.
pub fn standard_normal(rng: &mut impl Rng, shape: &[usize], device: &Device) -> Result<Tensor> {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| StandardNormal.sample(rng)).collect();
    Ok(Tensor::from_vec(v, shape, device)?)
}
