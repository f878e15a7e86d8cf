//! BEAR's maximum mean discrepancy between the actor's samples and the imitator's, per
//! state: the tensor version autograd differentiates, and the host version with its
//! gradient by hand.

use candle_core::{D, Tensor};
use serde::{Deserialize, Serialize};

use crate::error::Result;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum MmdKernel {
    /// k(x, y) = exp(−‖x − y‖₁ / (2σ)).
    Laplacian,
    /// k(x, y) = exp(−‖x − y‖₂² / (2σ)).
    Gaussian,
}

/// The MMD estimate between sample sets `x` `[B, n, d]` and `y` `[B, m, d]` per state:
/// √(E k(x, x') + E k(y, y') − 2 E k(x, y) + 1e-6), the V-statistic BEAR's code computes
/// (all pairs, including each sample with itself). Returns `[B]`.
pub fn mmd(x: &Tensor, y: &Tensor, kernel: MmdKernel, sigma: f64) -> Result<Tensor> {
    let k = |a: &Tensor, b: &Tensor| -> Result<Tensor> {
        // [B, n, 1, d] − [B, 1, m, d] → [B, n, m]
        let diff = a.unsqueeze(2)?.broadcast_sub(&b.unsqueeze(1)?)?;
        let dist = match kernel {
            MmdKernel::Laplacian => diff.abs()?.sum(D::Minus1)?,
            MmdKernel::Gaussian => diff.sqr()?.sum(D::Minus1)?,
        };
        Ok((dist / (-2.0 * sigma))?.exp()?.mean((1, 2))?)
    };
    let sq = ((k(x, x)? + k(y, y)?)? - (k(x, y)? * 2.0)?)?;
    Ok((sq + 1e-6)?.sqrt()?)
}

/// [`mmd`] on host buffers for `x` and `y`, both `[B, k, d]`, and its gradient in `x`:
/// with κ(x, y) = exp(−D(x, y)/2σ) (D the L1 distance, or the squared L2 one) and
/// MMD = √S, S = K̄xx + K̄yy − 2K̄xy + 1e-6 (means over the k² pairs), ∂MMD/∂x_p =
/// (1/2MMD)·(1/k²)·Σ_q (2·∂κ(x_p, x_q)/∂x_p − 2·∂κ(x_p, y_q)/∂x_p), ∂κ/∂x = −κ/2σ·∂D/∂x
/// (a sample's pair with itself adds nothing). Returns the MMD per state `[B]` and
/// `scale`·∂MMD_i/∂x `[B, k, d]` (`scale` the loss's ∂/∂MMD_i, the same for every state).
pub(crate) fn host_mmd(
    x: &[f32],
    y: &[f32],
    (k, d): (usize, usize),
    kernel: MmdKernel,
    sigma: f32,
    scale: f32,
) -> (Vec<f32>, Vec<f32>) {
    let b = x.len() / (k * d);
    let (two_sigma, laplacian) = (2.0 * sigma, kernel == MmdKernel::Laplacian);
    let kappa = |u: &[f32], v: &[f32]| -> f32 {
        let dist: f32 = u
            .iter()
            .zip(v)
            .map(|(a, b)| {
                if laplacian {
                    (a - b).abs()
                } else {
                    (a - b) * (a - b)
                }
            })
            .sum();
        (dist / -two_sigma).exp()
    };
    let kk = (k * k) as f32;
    let mut dist = vec![0f32; b];
    let mut grad = vec![0f32; x.len()];
    for i in 0..b {
        let xs = |p: usize| &x[(i * k + p) * d..(i * k + p + 1) * d];
        let ys = |q: usize| &y[(i * k + q) * d..(i * k + q + 1) * d];
        let (mut kxx, mut kyy, mut kxy) = (0f32, 0f32, 0f32);
        for p in 0..k {
            for q in 0..k {
                kxx += kappa(xs(p), xs(q));
                kyy += kappa(ys(p), ys(q));
                kxy += kappa(xs(p), ys(q));
            }
        }
        let m = (kxx / kk + kyy / kk - 2.0 * (kxy / kk) + 1e-6).sqrt();
        dist[i] = m;
        let w = scale / (2.0 * m) / kk;
        for p in 0..k {
            for q in 0..k {
                let pairs = [(xs(q), if p == q { 0.0 } else { 2.0 }), (ys(q), -2.0)];
                for (other, coef) in pairs {
                    if coef == 0.0 {
                        continue;
                    }
                    let kv = kappa(xs(p), other);
                    for j in 0..d {
                        let diff = xs(p)[j] - other[j];
                        let dd = if laplacian {
                            if diff >= 0.0 { 1.0 } else { -1.0 }
                        } else {
                            2.0 * diff
                        };
                        grad[(i * k + p) * d + j] += w * coef * (-kv / two_sigma) * dd;
                    }
                }
            }
        }
    }
    (dist, grad)
}
