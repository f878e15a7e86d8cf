//! The element-wise loops of the fused ops and host passes (activations and their
//! derivatives, bias + activation, e^x), each written once as plain Rust and compiled per
//! vector [`Level`] by [`multiversion!`]; callers pass [`Level::active`].

use crate::activation::Activation;
use crate::simd::{Level, multiversion};

/// e^x to about 2e-7 relative, branch-free so that loops over it vectorise: x = n·ln 2 + r
/// with |r| ≤ ln 2 / 2, a degree-6 Taylor polynomial for e^r, 2^n from the exponent bits.
/// (glibc's `expf` is scalar, and was a tenth of an ensemble forward pass.)
#[inline(always)]
fn exp_approx(x: f32) -> f32 {
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    let x = x.clamp(-87.0, 88.0);
    let n = x.mul_add(std::f32::consts::LOG2_E, 0.5).floor();
    let r = (-n).mul_add(LN2_LO, (-n).mul_add(LN2_HI, x));
    // Horner with fused multiply-adds: one rounding per step, and the same bits with or
    // without FMA hardware (a correctly rounded fma is what both compute).
    let mut p: f32 = 1.0 / 720.0;
    for c in [1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
        p = p.mul_add(r, c);
    }
    // SAFETY: after the clamp n lies in [−126, 127], well inside i32.
    let n: i32 = unsafe { n.to_int_unchecked() };
    p * f32::from_bits(((n + 127) as u32) << 23)
}

#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp_approx(-x))
}

#[inline(always)]
fn activate_block(act: Activation, h: &mut [f32], x: &[f32]) {
    match act {
        Activation::Relu => h.iter_mut().zip(x).for_each(|(h, v)| *h = v.max(0.0)),
        Activation::Swish => h.iter_mut().zip(x).for_each(|(h, &v)| *h = v * sigmoid(v)),
    }
}

/// g ⊙ act'(x) on one block.
#[inline(always)]
fn derivative_block(act: Activation, g: &mut [f32], x: &[f32]) {
    match act {
        // A select, not a branch: the signs are random, and it vectorises.
        Activation::Relu => g
            .iter_mut()
            .zip(x)
            .for_each(|(g, &x)| *g = if x > 0.0 { *g } else { 0.0 }),
        Activation::Swish => g.iter_mut().zip(x).for_each(|(g, &x)| {
            let s = sigmoid(x);
            *g *= s * (1.0 + x * (1.0 - s));
        }),
    }
}

/// z ← act(z + b) row by row (`b` one row), keeping σ for Swish; no activation for `None`.
#[inline(always)]
fn bias_forward_block(act: Option<Activation>, z: &mut [f32], sig: &mut [f32], b: &[f32]) {
    let w = b.len();
    match act {
        None => z
            .chunks_exact_mut(w)
            .for_each(|row| row.iter_mut().zip(b).for_each(|(v, b)| *v += b)),
        Some(Activation::Relu) => z.chunks_exact_mut(w).for_each(|row| {
            row.iter_mut()
                .zip(b)
                .for_each(|(v, b)| *v = (*v + b).max(0.0))
        }),
        Some(Activation::Swish) => {
            z.chunks_exact_mut(w)
                .zip(sig.chunks_exact_mut(w))
                .for_each(|(row, srow)| {
                    row.iter_mut().zip(srow).zip(b).for_each(|((v, s), b)| {
                        let x = *v + b;
                        *s = sigmoid(x);
                        *v = x * *s;
                    })
                })
        }
    }
}

/// g ⊙ act'(z) on one block, from h = act(z) (and σ(z) for Swish):
/// relu' = [h > 0]; swish' = σ + zσ(1 − σ) = σ + h(1 − σ).
#[inline(always)]
fn backward_block(act: Activation, g: &mut [f32], sig: &[f32], h: &[f32]) {
    match act {
        Activation::Relu => g
            .iter_mut()
            .zip(h)
            .for_each(|(g, &h)| *g = if h > 0.0 { *g } else { 0.0 }),
        Activation::Swish => g.iter_mut().zip(sig).zip(h).for_each(|((g, &s), &h)| {
            *g *= s + h * (1.0 - s);
        }),
    }
}

multiversion! {
    /// h ← act(x).
    pub(crate) fn activate(act: Activation, h: &mut [f32], x: &[f32]) = activate_block;
}

multiversion! {
    /// g ← g ⊙ act'(x).
    pub(crate) fn times_derivative(act: Activation, g: &mut [f32], x: &[f32]) = derivative_block;
}

multiversion! {
    /// z ← act(z + b) in place, row by row (`b` is one row; σ into `sig` for Swish).
    pub(crate) fn bias_act(act: Option<Activation>, z: &mut [f32], sig: &mut [f32], b: &[f32]) = bias_forward_block;
}

multiversion! {
    /// g ⊙ act'(z) in place, from h = act(z) and the σ(z) [`bias_act`] kept.
    pub(crate) fn act_backward_at(act: Activation, g: &mut [f32], sig: &[f32], h: &[f32]) = backward_block;
}

/// [`bias_act`] at the active level, on the calling thread.
pub(crate) fn bias_act_forward(act: Option<Activation>, z: &mut [f32], sig: &mut [f32], b: &[f32]) {
    bias_act(Level::active(), act, z, sig, b)
}

/// [`act_backward_at`] at the active level, on the calling thread.
pub(crate) fn act_backward(act: Activation, g: &mut [f32], sig: &[f32], h: &[f32]) {
    act_backward_at(Level::active(), act, g, sig, h)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Inputs across the ranges the nets see, with the clamp's edges and zeros.
    fn inputs(n: usize) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut x: Vec<f32> = (0..n).map(|_| rng.random_range(-12.0..12.0)).collect();
        x[..6].copy_from_slice(&[0.0, -0.0, -100.0, 100.0, -87.5, 88.5]);
        x
    }

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// Every level the CPU has gives the baseline's bits, for each kernel and activation
    /// (1003 values: the vector loops' tails included).
    #[test]
    fn every_level_gives_the_baselines_bits() {
        let (x, g0) = (
            inputs(1003),
            inputs(1003).into_iter().rev().collect::<Vec<_>>(),
        );
        let b: Vec<f32> = inputs(17).iter().map(|v| v * 0.1).collect();
        let x_rows = &x[..17 * 59];
        let run = |level: Level| {
            let mut out = Vec::new();
            for act in [Activation::Relu, Activation::Swish] {
                let mut h = vec![0f32; x.len()];
                activate(level, act, &mut h, &x);
                let mut g = g0.clone();
                times_derivative(level, act, &mut g, &x);
                let (mut z, mut sig) = (x_rows.to_vec(), vec![0f32; x_rows.len()]);
                bias_act(level, Some(act), &mut z, &mut sig, &b);
                let mut gb = g0[..x_rows.len()].to_vec();
                act_backward_at(level, act, &mut gb, &sig, &z);
                out.extend([bits(&h), bits(&g), bits(&z), bits(&sig), bits(&gb)]);
            }
            let mut z = x_rows.to_vec();
            bias_act(level, None, &mut z, &mut [], &b);
            out.push(bits(&z));
            out
        };
        let baseline = run(Level::Baseline);
        for level in Level::available() {
            assert!(run(level) == baseline, "{level} differs from the baseline");
        }
    }

    #[test]
    fn exp_is_within_its_stated_error() {
        for x in inputs(1003).into_iter().filter(|x| x.abs() < 80.0) {
            let (ours, exact) = (exp_approx(x) as f64, (x as f64).exp());
            assert!(
                ((ours - exact) / exact).abs() < 3e-7,
                "e^{x}: {ours} vs {exact}"
            );
        }
    }
}
