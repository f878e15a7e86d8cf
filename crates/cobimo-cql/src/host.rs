//! The pieces of a training step that TD3+BC, IQL, BCQ and BEAR share, on host buffers
//! ([`cobimo_nn::host_mlp`]): networks run without gradients, and twin critics fitted to
//! a target by squared error as one two-member pass with its loss head differentiated by
//! hand. Through candle's autograd each of these pays a graph node, fresh buffers and a
//! barrier per op; the learners take this path on the CPU ([`host_path`]) and candle's
//! everywhere else. `tests/host_steps.rs` checks both paths agree.

use candle_core::Tensor;
use cobimo_nn::Mlp;
use cobimo_nn::host_mlp::{HostGrads, Tape, with_host_slices};
pub(crate) use cobimo_nn::host_nets::cat_rows;

pub(crate) use cobimo_nn::host_mlp::host_path;

use crate::error::{LearnError, Result};
use crate::nets::{TwinCritic, host_net, mlp_params, mlp_sizes};
use crate::sampler::Batch;

/// Rows per block of the critics' training pass: fixed, so that the bytes do not depend
/// on the thread count (`HostNet::train_pass`); a batch of 256 gives each of the two
/// critics four blocks, eight tasks for the pool.
const CRITIC_BLOCK_ROWS: usize = 64;

/// The error for parameters that are not contiguous CPU f32 although the device is the
/// CPU (a learner's own variables always are).
pub(crate) fn not_host() -> LearnError {
    LearnError::Dims("a CPU learner's parameters are not contiguous f32 host buffers".into())
}

/// A tensor's values, row-major.
pub(crate) fn host_values(t: &Tensor) -> Result<Vec<f32>> {
    Ok(t.flatten_all()?.to_vec1()?)
}

/// A minibatch's host values: states and next states as the learner sees them
/// (standardised or not), actions, rewards and terminal flags, row-major.
pub(crate) struct HostBatch {
    pub s: Vec<f32>,
    pub s2: Vec<f32>,
    pub a: Vec<f32>,
    pub r: Vec<f32>,
    pub done: Vec<f32>,
}

impl HostBatch {
    /// `batch`'s values with the states `s` and next states `s2` the learner computed.
    pub fn new(batch: &Batch, s: &Tensor, s2: &Tensor) -> Result<HostBatch> {
        Ok(HostBatch {
            s: host_values(s)?,
            s2: host_values(s2)?,
            a: host_values(&batch.actions)?,
            r: host_values(&batch.rewards)?,
            done: host_values(&batch.dones)?,
        })
    }

    /// r + γ(1 − done)·v per row, for next-state values `v`.
    pub fn td_targets(&self, v: &[f32], gamma: f64) -> Vec<f32> {
        let gamma = gamma as f32;
        (0..self.r.len())
            .map(|i| self.r[i] + (1.0 - self.done[i]) * v[i] * gamma)
            .collect()
    }
}

/// The outputs `[E, n, out]` of `nets` (one shape) on the same input `x` `[n, in]`.
pub(crate) fn outputs(nets: &[&Mlp], x: &[f32], rows: usize, tape: &mut Tape) -> Result<Vec<f32>> {
    let sizes = mlp_sizes(nets[0], x.len() / rows);
    with_host_slices(&mlp_params(nets), |sl| {
        host_net(nets, &sizes, sl).forward(x, rows, true, tape);
        tape.output().to_vec()
    })
    .ok_or_else(not_host)
}

/// Min(Q̄1, Q̄2)(x) of the target critics, per row of `x` `[n, od + ad]`.
pub(crate) fn target_min(
    critic: &TwinCritic,
    x: &[f32],
    rows: usize,
    tape: &mut Tape,
) -> Result<Vec<f32>> {
    let q = outputs(&[&critic.target[0], &critic.target[1]], x, rows, tape)?;
    Ok((0..rows).map(|i| q[i].min(q[rows + i])).collect())
}

/// λ·min + (1 − λ)·max of two critics' values ([`TwinCritic::mix`]; λ = 1 is the
/// minimum).
pub(crate) fn soft_clipped(q1: f32, q2: f32, lambda: f32) -> f32 {
    if lambda == 1.0 {
        q1.min(q2)
    } else {
        q1.min(q2) * lambda + q1.max(q2) * (1.0 - lambda)
    }
}

/// Member `m`'s gradients of a host pass in the optimiser's order (weight, bias per
/// layer).
pub(crate) fn member_grads(g: &HostGrads, sizes: &[usize], m: usize) -> Vec<Vec<f32>> {
    let mut out = Vec::with_capacity(2 * (sizes.len() - 1));
    for l in 0..sizes.len() - 1 {
        let (din, dout) = (sizes[l], sizes[l + 1]);
        out.push(g.weight[l][m * din * dout..(m + 1) * din * dout].to_vec());
        out.push(g.bias[l][m * dout..(m + 1) * dout].to_vec());
    }
    out
}

/// One squared-error step of twin critics.
pub(crate) struct CriticStep {
    /// Mean Q of each critic on the batch.
    pub q_mean: [f64; 2],
    /// Q1 per row, for the metrics by origin ([`crate::learner::insert_by_origin`]).
    pub q1: Vec<f32>,
    /// `scale` · (mean (Q1 − y)² + mean (Q2 − y)²).
    pub loss: f64,
    /// Both critics' gradients in [`TwinCritic::vars`]' order.
    pub grads: Vec<Vec<f32>>,
}

/// The loss `scale`·Σ_c mean (Q_c(x) − y)² of twin critics on rows `x` `[n, od + ad]`
/// and its gradients, as one two-member training pass (the head's ∂/∂Q_c is
/// 2·scale·(Q_c − y)/n). TD3+BC, BCQ and BEAR take scale 1, IQL ½.
pub(crate) fn critic_step(
    critic: &TwinCritic,
    x: &[f32],
    y: &[f32],
    scale: f32,
    tape: &mut Tape,
) -> Result<CriticStep> {
    let rows = y.len();
    let nets = [&critic.q[0], &critic.q[1]];
    let sizes = mlp_sizes(nets[0], x.len() / rows);
    with_host_slices(&mlp_params(&nets), |sl| {
        let net = host_net(&nets, &sizes, sl);
        let k = 2.0 * scale / rows as f32;
        let (g, blocks) = net.train_pass(x, rows, true, tape, CRITIC_BLOCK_ROWS, |blk| {
            let (mut sq, mut sum) = (0f64, 0f64);
            for (i, (q, d)) in blk.output.iter().zip(blk.grad.iter_mut()).enumerate() {
                let err = q - y[blk.first_row + i];
                sq += (err * err) as f64;
                sum += *q as f64;
                *d = k * err;
            }
            let q1 = (blk.member == 0).then(|| (blk.first_row, blk.output.to_vec()));
            (blk.member, sq, sum, q1)
        });
        let (mut sq, mut q_mean, mut q1) = ([0f64; 2], [0f64; 2], vec![0f32; rows]);
        for (m, s, q, out) in blocks {
            sq[m] += s;
            q_mean[m] += q / rows as f64;
            if let Some((first, values)) = out {
                q1[first..first + values.len()].copy_from_slice(&values);
            }
        }
        let mut grads = member_grads(&g, &sizes, 0);
        grads.extend(member_grads(&g, &sizes, 1));
        CriticStep {
            q_mean,
            q1,
            loss: scale as f64 * (sq[0] + sq[1]) / rows as f64,
            grads,
        }
    })
    .ok_or_else(not_host)
}

/// Rows of `x` `[B, d]` repeated `n` times each (the layout of [`crate::nets::repeat_rows`]).
pub(crate) fn repeat_host_rows(x: &[f32], d: usize, n: usize) -> Vec<f32> {
    x.chunks(d)
        .flat_map(|row| std::iter::repeat_n(row, n).flatten())
        .copied()
        .collect()
}

/// Samples of the tanh-Gaussian actor ([`crate::nets::TanhGaussian::sample`]) from its
/// outputs `out` `[n, 2·ad]` (μ, then log σ before its clamp to [−20, 2]) and standard
/// normal `eps` `[n, ad]`: the actions m·tanh(u), u = μ + σε, `[n, ad]`, and log π per
/// row, Σ log N(u) − Σ (2(log 2 − u − softplus(−2u)) + log m).
pub(crate) fn tanh_gaussian(out: &[f32], eps: &[f32], m: &[f32]) -> (Vec<f32>, Vec<f32>) {
    let ad = m.len();
    let rows = eps.len() / ad;
    let half_log_2pi = 0.5 * (2.0 * std::f32::consts::PI).ln();
    let mut actions = vec![0f32; rows * ad];
    let mut logp = vec![0f32; rows];
    for i in 0..rows {
        for j in 0..ad {
            let mu = out[i * 2 * ad + j];
            let ls = out[i * 2 * ad + ad + j].clamp(-20.0, 2.0);
            let e = eps[i * ad + j];
            let u = mu + ls.exp() * e;
            let gauss = -0.5 * e * e - ls - half_log_2pi;
            let sp = (-2.0 * u).max(0.0) + (1.0 + (-(2.0 * u).abs()).exp()).ln();
            let squash = 2.0 * (std::f32::consts::LN_2 - u - sp) + m[j].ln();
            logp[i] += gauss - squash;
            actions[i * ad + j] = m[j] * u.tanh();
        }
    }
    (actions, logp)
}
