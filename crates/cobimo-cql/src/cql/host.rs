//! The host passes of a CQL update on the CPU: the actor step and the critic step over
//! all B(1 + 3N) rows, each loss head differentiated by hand.

use candle_core::Tensor;
use cobimo_nn::host_mlp::with_host_slices;

use super::Cql;
use crate::error::Result;
use crate::nets::{host_net, mlp_params, mlp_sizes};

/// The host actor step's results: the loss, log π per row, the actor's gradients in its
/// `vars()` order.
pub(super) type HostActor = (f64, Vec<f32>, Vec<Vec<f32>>);

/// What the critic loss needs besides the critics' values: TD targets `[B]`, the policy
/// samples' log-densities `[B, N]`, the uniform proposal's log-density, and the Lagrange
/// multiplier's current value.
pub(super) struct PenaltyGroups<'a> {
    pub(super) y: &'a Tensor,
    pub(super) logp_curr: &'a Tensor,
    pub(super) logp_next: &'a Tensor,
    pub(super) log_uniform: f64,
    pub(super) cql_alpha: f32,
}

/// The host critic step's results: per critic the mean Q of the data actions and the
/// (weighted) penalty, the total loss and every critic parameter's gradient in
/// [`TwinCritic::vars`]' order.
pub(super) struct HostCritic {
    pub(super) q_data_mean: [f64; 2],
    /// Q1 on the batch's own rows, for the metrics by origin.
    pub(super) q1: Vec<f32>,
    pub(super) penalty: [f32; 2],
    /// The weighted penalty minus the Lagrange threshold, per critic (Lagrange only).
    pub(super) gap: [f32; 2],
    pub(super) loss: f64,
    pub(super) grads: Vec<Vec<f32>>,
}

impl Cql {
    /// SAC's actor loss mean(α log π(a|s) − min(Q1, Q2)(s, a)) with a = m·tanh(μ + σε),
    /// on host buffers: the actor's forward and backward, both critics' forward and input
    /// gradient (their weights held constant), and the tanh-Gaussian between them
    /// differentiated by hand (∂ log π/∂u = 2 − 4σ(−2u) from the squash term, −1 from
    /// log σ, which is clamped to [−20, 2]). Returns the loss, log π per row and the
    /// actor's gradients in its `vars()` order; `None` where the tensors are not CPU f32.
    pub(super) fn host_actor_step(
        &mut self,
        s: &Tensor,
        eps: &Tensor,
        alpha: f32,
    ) -> Result<Option<HostActor>> {
        let (b, od) = s.dims2()?;
        let ad = self.core.act_dim;
        let actor = [&self.actor.net];
        let critics = [&self.critic.q[0], &self.critic.q[1]];
        let (a_sizes, c_sizes) = (mlp_sizes(actor[0], od), mlp_sizes(critics[0], od + ad));
        let a_params = 2 * (a_sizes.len() - 1);
        let mut tensors = vec![s, eps];
        tensors.extend(mlp_params(&actor));
        tensors.extend(mlp_params(&critics));
        let max_action = self.actor.max_action.clone();
        let (mut tape_a, mut tape_c) = (
            std::mem::take(&mut self.actor_tape),
            std::mem::take(&mut self.critic_tape),
        );
        let result = with_host_slices(&tensors, |sl| {
            let (sx, ex) = (sl[0], sl[1]);
            let actor_net = host_net(&actor, &a_sizes, &sl[2..2 + a_params]);
            let critic_net = host_net(&critics, &c_sizes, &sl[2 + a_params..]);
            actor_net.forward(sx, b, false, &mut tape_a);
            let out = tape_a.output();
            // The sample, its log-density and what backward needs of it, per value.
            let half_log_2pi = 0.5 * (2.0 * std::f32::consts::PI).ln();
            let mut logp = vec![0f32; b];
            let mut x = vec![0f32; 2 * b * (od + ad)];
            let mut tanh = vec![0f32; b * ad];
            let mut u_all = vec![0f32; b * ad];
            for i in 0..b {
                for j in 0..ad {
                    let mu = out[i * 2 * ad + j];
                    let ls = out[i * 2 * ad + ad + j].clamp(-20.0, 2.0);
                    let e = ex[i * ad + j];
                    let u = mu + ls.exp() * e;
                    let t = u.tanh();
                    let m = max_action[j];
                    let gauss = -0.5 * e * e - ls - half_log_2pi;
                    let sp = (-2.0 * u).max(0.0) + (1.0 + (-(2.0 * u).abs()).exp()).ln();
                    let squash = 2.0 * (std::f32::consts::LN_2 - u - sp) + m.ln();
                    logp[i] += gauss - squash;
                    tanh[i * ad + j] = t;
                    u_all[i * ad + j] = u;
                    for c in 0..2 {
                        x[(c * b + i) * (od + ad) + od + j] = m * t;
                    }
                }
                for c in 0..2 {
                    let row = (c * b + i) * (od + ad);
                    x[row..row + od].copy_from_slice(&sx[i * od..(i + 1) * od]);
                }
            }
            critic_net.forward(&x, b, false, &mut tape_c);
            let q = tape_c.output();
            let inv_b = 1.0 / b as f32;
            let mut loss = 0f64;
            let mut dq = vec![0f32; 2 * b];
            for i in 0..b {
                let (q1, q2) = (q[i], q[b + i]);
                loss += (alpha * logp[i] - q1.min(q2)) as f64;
                // The minimum's gradient goes to the smaller critic (halved on a tie, as
                // candle's `minimum` does).
                let (w1, w2) = match q1.partial_cmp(&q2) {
                    Some(std::cmp::Ordering::Less) => (1.0, 0.0),
                    Some(std::cmp::Ordering::Greater) => (0.0, 1.0),
                    _ => (0.5, 0.5),
                };
                dq[i] = -w1 * inv_b;
                dq[b + i] = -w2 * inv_b;
            }
            let dx = critic_net.input_gradient(&mut tape_c, dq);
            let mut d_out = vec![0f32; b * 2 * ad];
            let w = alpha * inv_b;
            for i in 0..b {
                for j in 0..ad {
                    let k = i * ad + j;
                    let da = dx[i * (od + ad) + od + j] + dx[(b + i) * (od + ad) + od + j];
                    let (t, u) = (tanh[k], u_all[k]);
                    let sig = 1.0 / (1.0 + (2.0 * u).exp());
                    let du = da * max_action[j] * (1.0 - t * t) + w * (2.0 - 4.0 * sig);
                    let raw = out[i * 2 * ad + ad + j];
                    let ls = raw.clamp(-20.0, 2.0);
                    d_out[i * 2 * ad + j] = du;
                    d_out[i * 2 * ad + ad + j] = if raw > -20.0 && raw < 2.0 {
                        du * ls.exp() * ex[k] - w
                    } else {
                        0.0
                    };
                }
            }
            let g = actor_net.backward(&mut tape_a, d_out, false);
            let mut grads = Vec::with_capacity(a_params);
            for (dw, db) in g.weight.into_iter().zip(g.bias) {
                grads.push(dw);
                grads.push(db);
            }
            (loss / b as f64, logp, grads)
        });
        self.actor_tape = tape_a;
        self.critic_tape = tape_c;
        Ok(result)
    }

    /// The critic loss (TD errors plus the CQL(H) penalty of both critics, the same as the
    /// tensor path below computes with [`cql_penalty`]) and its gradients, with both
    /// critics run as one two-member host pass over the `B(1 + 3N)` rows
    /// ([`cobimo_nn::host_mlp::HostNet::train_pass_whole`]: blocks of rows forward, the head
    /// on the whole output, blocks backward with their weight-gradient partials); the loss
    /// head is differentiated by hand: ∂/∂Q of the
    /// temperature-scaled log-sum-exp is the softmax over the 3N values, times the
    /// penalty's weight over B. `None` where the tensors are not CPU f32.
    pub(super) fn host_critic_step(
        &mut self,
        s_all: &Tensor,
        a_all: &Tensor,
        groups: &PenaltyGroups,
    ) -> Result<Option<HostCritic>> {
        let cfg = &self.config;
        let (b, n) = (groups.y.dims1()?, cfg.num_actions);
        let rows = b * (1 + 3 * n);
        let x = Tensor::cat(&[s_all, a_all], 1)?;
        let y: Vec<f32> = groups.y.to_vec1()?;
        let logp_curr: Vec<f32> = groups.logp_curr.flatten_all()?.to_vec1()?;
        let logp_next: Vec<f32> = groups.logp_next.flatten_all()?.to_vec1()?;
        let nets = [&self.critic.q[0], &self.critic.q[1]];
        let sizes = mlp_sizes(nets[0], x.dims2()?.1);
        let depth = sizes.len() - 1;
        let mut tensors = vec![&x];
        tensors.extend(mlp_params(&nets));
        // The penalty's weight on each critic's gradient: α, times the multiplier in the
        // Lagrange version (whose threshold shifts the value, not the gradient).
        let lagrange = cfg
            .with_lagrange
            .then_some((groups.cql_alpha, cfg.lagrange_threshold));
        let weight = cfg.cql_weight as f32 * lagrange.map_or(1.0, |(a, _)| a);
        let (temp, log_u) = (cfg.temperature as f32, groups.log_uniform as f32);
        let mut tape = std::mem::take(&mut self.critic_tape);
        let result = with_host_slices(&tensors, |sl| {
            let net = host_net(&nets, &sizes, &sl[1..]);
            let mut out = HostCritic {
                q_data_mean: [0.0; 2],
                q1: Vec::new(),
                penalty: [0.0; 2],
                gap: [0.0; 2],
                loss: 0.0,
                grads: Vec::new(),
            };
            let inv_b = 1.0 / b as f32;
            let mut x = vec![0f32; 3 * n];
            // Every value of dq is written: the data rows and each state's 3N samples.
            let head = |q_all: &[f32], dq: &mut [f32]| {
                for c in 0..2 {
                    let q = &q_all[c * rows..(c + 1) * rows];
                    let d = &mut dq[c * rows..(c + 1) * rows];
                    let (mut mse, mut lse_sum, mut q_sum) = (0f64, 0f64, 0f64);
                    for i in 0..b {
                        let err = q[i] - y[i];
                        mse += (err * err) as f64;
                        q_sum += q[i] as f64;
                        d[i] = 2.0 * err * inv_b - weight * inv_b;
                        // The 3N values of state i: uniform, current-policy, next-policy.
                        let (rand, curr, next) =
                            (b + i * n, b + b * n + i * n, b + 2 * b * n + i * n);
                        for j in 0..n {
                            x[j] = (q[rand + j] - log_u) / temp;
                            x[n + j] = (q[curr + j] - logp_curr[i * n + j]) / temp;
                            x[2 * n + j] = (q[next + j] - logp_next[i * n + j]) / temp;
                        }
                        let m = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                        x.iter_mut().for_each(|v| *v = (*v - m).exp());
                        let sum: f32 = x.iter().sum();
                        lse_sum += ((sum.ln() + m) * temp) as f64;
                        let w = weight * inv_b / sum;
                        for j in 0..n {
                            d[rand + j] = w * x[j];
                            d[curr + j] = w * x[n + j];
                            d[next + j] = w * x[2 * n + j];
                        }
                    }
                    let pen = cfg.cql_weight * (lse_sum - q_sum) / b as f64;
                    let pen = match lagrange {
                        Some((a, threshold)) => {
                            out.gap[c] = (pen - threshold) as f32;
                            (pen - threshold) * a as f64
                        }
                        None => pen,
                    };
                    out.q_data_mean[c] = q_sum / b as f64;
                    if c == 0 {
                        out.q1 = q[..b].to_vec();
                    }
                    out.penalty[c] = pen as f32;
                    out.loss += mse / b as f64 + pen;
                }
            };
            let (g, ()) = net.train_pass_whole(sl[0], rows, true, &mut tape, head);
            for c in 0..2 {
                for l in 0..depth {
                    let (din, dout) = (sizes[l], sizes[l + 1]);
                    out.grads
                        .push(g.weight[l][c * din * dout..(c + 1) * din * dout].to_vec());
                    out.grads.push(g.bias[l][c * dout..(c + 1) * dout].to_vec());
                }
            }
            out
        });
        self.critic_tape = tape;
        Ok(result)
    }
}
