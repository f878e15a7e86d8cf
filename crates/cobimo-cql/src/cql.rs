//! CQL (Kumar et al. 2020) on a SAC backbone (Haarnoja et al. 2018). Defaults follow
//! OfflineRL-Kit's CQL, which uses the CQL paper's: twin critics and Polyak targets
//! (τ = 0.005), tanh-Gaussian actor, automatic entropy tuning to −|A|, γ = 0.99, CQL(H)
//! with importance-sampled log-sum-exp over 10 uniform, 10 current-policy and 10
//! next-policy actions, temperature 1, weight 5, actor lr 1e-4, critic lr 3e-4, batch 256,
//! 3 × 256 hidden units.
//!
//! On the CPU an update runs as host passes ([`cobimo_nn::host_mlp`]): the actor loss, the
//! sampling of the penalty's actions (once per distinct state), the target critics, and
//! both critics over all B(1 + 3N) rows, each loss head differentiated by hand. Elsewhere
//! the same update runs through candle's autograd; `tests/cql.rs` checks that both compute
//! the straightforward update's losses and gradients.

use candle_core::{Device, Tensor, Var};
use cobimo_nn::Adam;
use cobimo_nn::host_mlp::{Tape, on_pool, with_host_slices};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::learner::{
    Algo, LearnerCore, LearnerState, Metrics, OfflineLearner, resolve_max_action, rows_of,
};
use crate::nets::{
    TanhGaussian, TwinCritic, host_forward, host_net, mlp_params, mlp_sizes, noise, repeat_rows,
    scalar,
};
use crate::sampler::Batch;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CqlConfig {
    /// [256, 256, 256] — actor and critic hidden layers (CQL, OfflineRL-Kit).
    pub hidden: Vec<usize>,
    /// 1e-4 — actor learning rate (OfflineRL-Kit's CQL).
    pub actor_lr: f64,
    /// 3e-4 — critic learning rate (CQL).
    pub critic_lr: f64,
    /// 1e-4 — entropy-temperature learning rate (OfflineRL-Kit).
    pub alpha_lr: f64,
    /// 0.99 (CQL).
    pub gamma: f64,
    /// 0.005 — Polyak rate of the target critics (SAC).
    pub tau: f64,
    /// 256 (CQL).
    pub batch_size: usize,
    /// 10 — actions per state in each of the three groups of the penalty (CQL).
    pub num_actions: usize,
    /// 1.0 — log-sum-exp temperature (CQL).
    pub temperature: f64,
    /// 5.0 — conservative weight α (the default; CQL used 5 or 10 on Gym tasks);
    /// 0 (without the Lagrange version) is plain SAC, and skips the penalty's work.
    pub cql_weight: f64,
    /// false — tune the conservative weight by a Lagrange multiplier (CQL's variant).
    pub with_lagrange: bool,
    /// 10.0 — the Lagrange version's threshold τ on the penalty (OfflineRL-Kit).
    pub lagrange_threshold: f64,
    /// true — learn the entropy temperature towards `target_entropy` (SAC).
    pub auto_alpha: bool,
    /// Target entropy; none means −|A| (SAC).
    pub target_entropy: Option<f64>,
    /// 0.2 — the temperature when `auto_alpha` is off (SAC).
    pub alpha: f64,
    /// true — subtract α log π in the critic target (OfflineRL-Kit's `deterministic_backup`
    /// is false for Gym tasks).
    pub backup_entropy: bool,
    /// 0 — for the first this many updates the actor is trained by behaviour cloning,
    /// mean(α log π(ã|s) − log π(a|s)) on the data's actions a, before SAC's loss takes
    /// over (the original CQL code's `policy_eval_start`, 40 000 in its Gym runs; CORL's
    /// `bc_steps` and OfflineRL-Kit have none, hence 0). Left out of the key while 0.
    #[serde(skip_serializing_if = "is_zero")]
    pub policy_eval_start: u64,
    /// Actions are `max_action · tanh(u)`; none means 1 in every dimension (D4RL's bounds).
    pub max_action: Option<Vec<f32>>,
    /// Tests only: compute the update the straightforward way (a separate actor pass per
    /// state group, a separate critic pass per action group), to check that the batched
    /// passes compute the same losses and gradients. Never serialised, so never in a key.
    #[serde(skip)]
    pub unbatched: bool,
}

impl Default for CqlConfig {
    fn default() -> Self {
        CqlConfig {
            hidden: vec![256; 3],
            actor_lr: 1e-4,
            critic_lr: 3e-4,
            alpha_lr: 1e-4,
            gamma: 0.99,
            tau: 0.005,
            batch_size: 256,
            num_actions: 10,
            temperature: 1.0,
            cql_weight: 5.0,
            with_lagrange: false,
            lagrange_threshold: 10.0,
            auto_alpha: true,
            target_entropy: None,
            alpha: 0.2,
            backup_entropy: true,
            policy_eval_start: 0,
            max_action: None,
            unbatched: false,
        }
    }
}

fn is_zero(n: &u64) -> bool {
    *n == 0
}

/// The Lagrange multiplier's loss (CQL's `alpha_prime_loss`, OfflineRL-Kit's
/// `cql_alpha_loss`): −½ α′ (g₁ + g₂), α′ = clamp(exp(log α′), 0, 1e6), where gᵢ is critic
/// i's weighted penalty minus the threshold, a constant. Its gradient in log α′ is
/// −½ α′ (g₁ + g₂): α′ grows while the penalties exceed the threshold.
pub fn lagrange_loss(log_cql_alpha: &Tensor, gaps: [f32; 2]) -> Result<Tensor> {
    let cql_alpha = log_cql_alpha.exp()?.clamp(0f32, 1e6f32)?;
    Ok((cql_alpha * (-0.5 * (gaps[0] + gaps[1]) as f64))?.sum_all()?)
}

/// What the CQL(H) penalty of one critic is computed from. Shapes: `q_data` `[B]`, the
/// rest `[B, N]`; `log_uniform` is the log density of the uniform proposal.
pub struct PenaltyInputs<'a> {
    pub q_data: &'a Tensor,
    pub q_rand: &'a Tensor,
    pub log_uniform: f64,
    pub q_next: &'a Tensor,
    pub logp_next: &'a Tensor,
    pub q_curr: &'a Tensor,
    pub logp_curr: &'a Tensor,
}

/// The CQL(H) penalty (CQL's importance-sampled estimate of log ∫ exp Q): per state,
/// log-sum-exp at temperature T over the 3N values
/// `[Q(s, a_rand) − log U, Q(s, a_next) − log π(a_next|s'), Q(s, a_curr) − log π(a_curr|s)]`,
/// averaged over states, minus the mean Q of the data actions.
pub fn cql_penalty(p: &PenaltyInputs, temperature: f64) -> Result<Tensor> {
    let cat = Tensor::cat(
        &[
            (p.q_rand - p.log_uniform)?,
            (p.q_next - p.logp_next)?,
            (p.q_curr - p.logp_curr)?,
        ],
        1,
    )?;
    let x = (cat / temperature)?;
    let m = x.max_keepdim(1)?;
    let lse = (x.broadcast_sub(&m)?.exp()?.sum_keepdim(1)?.log()? + m)?.squeeze(1)?;
    Ok(((lse * temperature)?.mean_all()? - p.q_data.mean_all()?)?)
}

pub struct Cql {
    pub config: CqlConfig,
    core: LearnerCore,
    actor: TanhGaussian,
    critic: TwinCritic,
    log_alpha: Var,
    log_cql_alpha: Var,
    actor_opt: Adam,
    critic_opt: Adam,
    alpha_opt: Adam,
    cql_alpha_opt: Adam,
    /// The host passes' buffers, kept between updates.
    critic_tape: Tape,
    actor_tape: Tape,
    target_tape: Tape,
    sample_tape: Tape,
}

impl Cql {
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        config: &CqlConfig,
        seed: u64,
        device: &Device,
    ) -> Result<Cql> {
        let max_action = resolve_max_action(&config.max_action, act_dim)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let actor = TanhGaussian::new(
            &mut rng,
            obs_dim,
            act_dim,
            &config.hidden,
            max_action,
            device,
        )?;
        let critic = TwinCritic::new(&mut rng, obs_dim, act_dim, &config.hidden, device)?;
        let log_alpha = Var::from_tensor(&Tensor::new(
            &[config.alpha.ln() as f32 * (!config.auto_alpha) as u8 as f32],
            device,
        )?)?;
        let log_cql_alpha = Var::from_tensor(&Tensor::new(&[0f32], device)?)?;
        Ok(Cql {
            actor_opt: Adam::new(actor.net.vars(), config.actor_lr)?,
            critic_opt: Adam::new(critic.vars(), config.critic_lr)?,
            alpha_opt: Adam::new(vec![log_alpha.clone()], config.alpha_lr)?,
            cql_alpha_opt: Adam::new(vec![log_cql_alpha.clone()], config.critic_lr)?,
            config: config.clone(),
            core: LearnerCore::new(Algo::Cql, obs_dim, act_dim, config.batch_size, rng, device),
            actor,
            critic,
            log_alpha,
            log_cql_alpha,
            critic_tape: Tape::default(),
            actor_tape: Tape::default(),
            target_tape: Tape::default(),
            sample_tape: Tape::default(),
        })
    }

    fn alpha(&self) -> Result<Tensor> {
        Ok(self.log_alpha.as_tensor().exp()?)
    }

    /// Q1 and Q2 at the given states and actions (for tests and diagnostics).
    pub fn critic_values(&self, obs: &[f32], actions: &[f32]) -> Result<Vec<Vec<f32>>> {
        let rows = rows_of(obs, self.core.obs_dim)?;
        let s = Tensor::from_slice(obs, (rows, self.core.obs_dim), &self.core.device)?;
        let a = Tensor::from_slice(actions, (rows, self.core.act_dim), &self.core.device)?;
        let mut out = Vec::new();
        for q in self.critic.both(&s, &a)? {
            out.push(q.to_vec1()?);
        }
        Ok(out)
    }

    /// Mean of min(Q1, Q2) at the given states and actions (for tests and diagnostics).
    pub fn q_values(&self, obs: &[f32], actions: &[f32]) -> Result<Vec<f32>> {
        let rows = rows_of(obs, self.core.obs_dim)?;
        let s = Tensor::from_slice(obs, (rows, self.core.obs_dim), &self.core.device)?;
        let a = Tensor::from_slice(actions, (rows, self.core.act_dim), &self.core.device)?;
        Ok(TwinCritic::mix(&self.critic.both(&s, &a)?, 1.0)?.to_vec1()?)
    }
}

impl Cql {
    /// SAC's target r + γ(1 − done)(min Q̄(s', a') − α log π(a'|s')), without gradients
    /// (the entropy term only with `backup_entropy`).
    fn td_target(
        &mut self,
        batch: &Batch,
        a2: &Tensor,
        logp2: &Tensor,
        alpha: &Tensor,
    ) -> Result<Tensor> {
        // Both target critics as one host pass where possible.
        let x = Tensor::cat(&[&batch.next_obs, a2], 1)?;
        let targets = [&self.critic.target[0], &self.critic.target[1]];
        let q = match host_forward(&targets, &x, &mut self.target_tape)? {
            Some(q) => [q.get(0)?.squeeze(1)?, q.get(1)?.squeeze(1)?],
            None => self.critic.targets(&batch.next_obs, a2)?,
        };
        let mut q_next_t = TwinCritic::mix(&q, 1.0)?;
        if self.config.backup_entropy {
            q_next_t = (q_next_t - logp2.broadcast_mul(alpha)?)?;
        }
        let not_done = (batch.dones.neg()? + 1.0)?;
        Ok((&batch.rewards + ((not_done * q_next_t)? * self.config.gamma)?)?.detach())
    }

    /// The critic step without the conservative term: SAC's (Haarnoja et al. 2018), what
    /// `cql_weight = 0` asks for — online behaviour training uses it. Nothing of the
    /// penalty is sampled or evaluated.
    fn sac_critic_step(
        &mut self,
        batch: &Batch,
        alpha: &Tensor,
        mut metrics: Metrics,
    ) -> Result<Metrics> {
        let b = batch.rewards.dims1()?;
        let eps = noise(&mut self.core.rng, b, self.core.act_dim, &self.core.device)?;
        let next = self.actor.sample(&batch.next_obs, &eps)?;
        let (a2, logp2) = (next.action.detach(), next.log_prob.detach());
        let y = self.td_target(batch, &a2, &logp2, alpha)?;
        let mut critic_loss = Tensor::zeros((), candle_core::DType::F32, &self.core.device)?;
        for (i, q) in self
            .critic
            .both(&batch.obs, &batch.actions)?
            .iter()
            .enumerate()
        {
            metrics.insert(format!("q{}", i + 1), scalar(&q.mean_all()?)?);
            critic_loss = (critic_loss + (q - &y)?.sqr()?.mean_all()?)?;
        }
        metrics.insert("critic_loss".into(), scalar(&critic_loss)?);
        let grads = critic_loss.backward()?;
        self.critic_opt.apply(&grads)?;
        self.critic.soft_update(self.config.tau)?;
        metrics.insert("model_fraction".into(), batch.model_fraction);
        self.core.steps += 1;
        Ok(metrics)
    }
}

/// The host actor step's results: the loss, log π per row, the actor's gradients in its
/// `vars()` order.
type HostActor = (f64, Vec<f32>, Vec<Vec<f32>>);

/// What the critic loss needs besides the critics' values: TD targets `[B]`, the policy
/// samples' log-densities `[B, N]`, the uniform proposal's log-density, and the Lagrange
/// multiplier's current value.
struct PenaltyGroups<'a> {
    y: &'a Tensor,
    logp_curr: &'a Tensor,
    logp_next: &'a Tensor,
    log_uniform: f64,
    cql_alpha: f32,
}

/// The host critic step's results: per critic the mean Q of the data actions and the
/// (weighted) penalty, the total loss and every critic parameter's gradient in
/// [`TwinCritic::vars`]' order.
struct HostCritic {
    q_data_mean: [f64; 2],
    penalty: [f32; 2],
    /// The weighted penalty minus the Lagrange threshold, per critic (Lagrange only).
    gap: [f32; 2],
    loss: f64,
    grads: Vec<Vec<f32>>,
}

impl Cql {
    /// SAC's actor loss mean(α log π(a|s) − min(Q1, Q2)(s, a)) with a = m·tanh(μ + σε),
    /// on host buffers: the actor's forward and backward, both critics' forward and input
    /// gradient (their weights held constant), and the tanh-Gaussian between them
    /// differentiated by hand (∂ log π/∂u = 2 − 4σ(−2u) from the squash term, −1 from
    /// log σ, which is clamped to [−20, 2]). Returns the loss, log π per row and the
    /// actor's gradients in its `vars()` order; `None` where the tensors are not CPU f32.
    fn host_actor_step(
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
    fn host_critic_step(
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

impl Cql {
    fn update_on_pool(&mut self, batch: &Batch) -> Result<Metrics> {
        let cfg = self.config.clone();
        let b = batch.rewards.dims1()?;
        let (ad, n) = (self.core.act_dim, cfg.num_actions);
        let s = &batch.obs;
        let mut metrics = Metrics::new();

        // Actor and temperature (SAC), against the critics before their update.
        let eps = noise(&mut self.core.rng, b, ad, &self.core.device)?;
        let alpha = self.alpha()?.detach();
        let warm_up = self.core.steps < cfg.policy_eval_start;
        let host = if cfg.unbatched || warm_up {
            None
        } else {
            self.host_actor_step(s, &eps, scalar(&alpha)? as f32)?
        };
        let (actor_loss, log_prob) = match host {
            Some((loss, logp, grads)) => {
                let none = vec![0.0; grads.len()];
                self.actor_opt.apply_host_grads(grads, &none)?;
                (loss, Tensor::from_vec(logp, b, &self.core.device)?)
            }
            None => {
                let pi = self.actor.sample(s, &eps)?;
                if warm_up {
                    let logp_data = self.actor.log_prob_of(s, &batch.actions)?;
                    let actor_loss =
                        (pi.log_prob.broadcast_mul(&alpha)? - logp_data)?.mean_all()?;
                    self.actor_opt.backward_step(&actor_loss)?;
                    (scalar(&actor_loss)?, pi.log_prob.detach())
                } else {
                    // Off the CPU the critics' weights are constants here (their gradient
                    // would be discarded); the straightforward version keeps them tracked,
                    // for the test that both agree.
                    let q_pi = if cfg.unbatched {
                        self.critic.both(s, &pi.action)?
                    } else {
                        self.critic.both_frozen(s, &pi.action)?
                    };
                    let q_pi = TwinCritic::mix(&q_pi, 1.0)?;
                    let actor_loss = (pi.log_prob.broadcast_mul(&alpha)? - &q_pi)?.mean_all()?;
                    let grads = actor_loss.backward()?;
                    self.actor_opt.apply(&grads)?;
                    (scalar(&actor_loss)?, pi.log_prob.detach())
                }
            }
        };
        let target_entropy = cfg.target_entropy.unwrap_or(-(ad as f64));
        if cfg.auto_alpha {
            let alpha_loss = (self
                .log_alpha
                .as_tensor()
                .broadcast_mul(&(&log_prob + target_entropy)?)?
                .mean_all()?
                * -1.0)?;
            self.alpha_opt.backward_step(&alpha_loss)?;
        }
        metrics.insert("actor_loss".into(), actor_loss);
        metrics.insert("entropy".into(), -scalar(&log_prob.mean_all()?)?);
        let alpha = self.alpha()?.detach();
        metrics.insert("alpha".into(), scalar(&alpha)?);
        if cfg.cql_weight == 0.0 && !cfg.with_lagrange {
            return self.sac_critic_step(batch, &alpha, metrics);
        }

        // One actor pass, without gradients, for the target's next actions and the
        // penalty's current- and next-policy actions: [s' (B); s ×N (BN); s' ×N (BN)].
        let s_rep = repeat_rows(s, n)?;
        let s2_rep = repeat_rows(&batch.next_obs, n)?;
        let eps = noise(&mut self.core.rng, b + 2 * b * n, ad, &self.core.device)?;
        let (acts, logps) = if cfg.unbatched {
            let mut a = Vec::new();
            let mut l = Vec::new();
            for (x, start, rows) in [
                (&batch.next_obs, 0, b),
                (&s_rep, b, b * n),
                (&s2_rep, b + b * n, b * n),
            ] {
                let p = self.actor.sample(x, &eps.narrow(0, start, rows)?)?;
                a.push(p.action);
                l.push(p.log_prob);
            }
            (Tensor::cat(&a, 0)?.detach(), Tensor::cat(&l, 0)?.detach())
        } else {
            // The network runs once per distinct state (s' and s); the N samples of a
            // state share its (μ, log σ).
            let uniq = Tensor::cat(&[&batch.next_obs, s], 0)?.detach();
            let (mu, log_std) =
                match host_forward(&[&self.actor.net], &uniq, &mut self.sample_tape)? {
                    Some(h) => {
                        let h = h.squeeze(0)?;
                        let log_std = h.narrow(1, ad, ad)?.clamp(-20f32, 2f32)?;
                        (h.narrow(1, 0, ad)?, log_std)
                    }
                    None => self.actor.params(&uniq)?,
                };
            let expand = |t: &Tensor| -> Result<Tensor> {
                let (t2, t1) = (t.narrow(0, 0, b)?, t.narrow(0, b, b)?);
                Ok(Tensor::cat(
                    &[&t2, &repeat_rows(&t1, n)?, &repeat_rows(&t2, n)?],
                    0,
                )?)
            };
            let all = self
                .actor
                .sample_from(&expand(&mu)?, &expand(&log_std)?, &eps)?;
            (all.action.detach(), all.log_prob.detach())
        };
        let a2 = acts.narrow(0, 0, b)?;
        let a_curr = acts.narrow(0, b, b * n)?;
        let a_next = acts.narrow(0, b + b * n, b * n)?;
        let logp2 = logps.narrow(0, 0, b)?;
        let logp_curr = logps.narrow(0, b, b * n)?.reshape((b, n))?;
        let logp_next = logps.narrow(0, b + b * n, b * n)?.reshape((b, n))?;

        let y = self.td_target(batch, &a2, &logp2, &alpha)?;

        // Uniform actions in the box, density Π 1/(2 m_j).
        let max_action = self.actor.max_action.clone();
        let rand: Vec<f32> = (0..b * n)
            .flat_map(|_| max_action.clone())
            .map(|m| self.core.rng.random_range(-m..=m))
            .collect();
        let a_rand = Tensor::from_vec(rand, (b * n, ad), &self.core.device)?;
        let log_uniform: f64 = max_action.iter().map(|m| -(2.0 * *m as f64).ln()).sum();

        // One critic pass per critic over [data; uniform; current; next] actions.
        let s_all = Tensor::cat(&[s, &s_rep, &s_rep, &s_rep], 0)?;
        let a_all = Tensor::cat(&[&batch.actions, &a_rand, &a_curr, &a_next], 0)?;
        let cql_alpha = self
            .log_cql_alpha
            .as_tensor()
            .exp()?
            .clamp(0f32, 1e6f32)?
            .squeeze(0)?;
        let host = if cfg.unbatched {
            None
        } else {
            let group = PenaltyGroups {
                y: &y,
                logp_curr: &logp_curr,
                logp_next: &logp_next,
                log_uniform,
                cql_alpha: scalar(&cql_alpha)? as f32,
            };
            self.host_critic_step(&s_all, &a_all, &group)?
        };
        let mut gaps = [0f32; 2];
        if let Some(h) = host {
            for i in 0..2 {
                metrics.insert(format!("q{}", i + 1), h.q_data_mean[i]);
                metrics.insert(format!("cql_penalty{}", i + 1), h.penalty[i] as f64);
            }
            gaps = h.gap;
            metrics.insert("critic_loss".into(), h.loss);
            let none = vec![0.0; h.grads.len()];
            self.critic_opt.apply_host_grads(h.grads, &none)?;
        } else {
            let mut critic_loss = Tensor::zeros((), candle_core::DType::F32, &self.core.device)?;
            let qs = if cfg.unbatched {
                let groups = [
                    (s, &batch.actions),
                    (&s_rep, &a_rand),
                    (&s_rep, &a_curr),
                    (&s_rep, &a_next),
                ];
                let mut per_critic = [Vec::new(), Vec::new()];
                for (x, a) in groups {
                    for (c, q) in self.critic.both(x, a)?.into_iter().enumerate() {
                        per_critic[c].push(q);
                    }
                }
                [
                    Tensor::cat(&per_critic[0], 0)?,
                    Tensor::cat(&per_critic[1], 0)?,
                ]
            } else {
                self.critic.both(&s_all, &a_all)?
            };
            for (i, q) in qs.iter().enumerate() {
                let q_data = q.narrow(0, 0, b)?;
                let q_rand = q.narrow(0, b, b * n)?.reshape((b, n))?;
                let q_curr = q.narrow(0, b + b * n, b * n)?.reshape((b, n))?;
                let q_nxt = q.narrow(0, b + 2 * b * n, b * n)?.reshape((b, n))?;
                let mse = (&q_data - &y)?.sqr()?.mean_all()?;
                let inputs = PenaltyInputs {
                    q_data: &q_data,
                    q_rand: &q_rand,
                    log_uniform,
                    q_next: &q_nxt,
                    logp_next: &logp_next,
                    q_curr: &q_curr,
                    logp_curr: &logp_curr,
                };
                let pen = (cql_penalty(&inputs, cfg.temperature)? * cfg.cql_weight)?;
                let pen = if cfg.with_lagrange {
                    let gap = (pen - cfg.lagrange_threshold)?;
                    gaps[i] = scalar(&gap)? as f32;
                    gap.broadcast_mul(&cql_alpha.detach())?
                } else {
                    pen
                };
                metrics.insert(format!("q{}", i + 1), scalar(&q_data.mean_all()?)?);
                metrics.insert(format!("cql_penalty{}", i + 1), scalar(&pen)?);
                critic_loss = ((critic_loss + mse)? + &pen)?;
            }
            metrics.insert("critic_loss".into(), scalar(&critic_loss)?);
            let grads = critic_loss.backward()?;
            self.critic_opt.apply(&grads)?;
        }
        if cfg.with_lagrange {
            // Raise the multiplier while the penalty exceeds the threshold.
            let lag = lagrange_loss(self.log_cql_alpha.as_tensor(), gaps)?;
            self.cql_alpha_opt.backward_step(&lag)?;
            metrics.insert("cql_alpha".into(), scalar(&cql_alpha)?);
        }
        self.critic.soft_update(cfg.tau)?;
        metrics.insert("model_fraction".into(), batch.model_fraction);
        self.core.steps += 1;
        Ok(metrics)
    }
}

impl OfflineLearner for Cql {
    fn core(&self) -> &LearnerCore {
        &self.core
    }

    fn core_mut(&mut self) -> &mut LearnerCore {
        &mut self.core
    }

    fn config_value(&self) -> serde_json::Value {
        let mut c = self.config.clone();
        c.max_action = Some(self.actor.max_action.clone());
        serde_json::to_value(c).expect("serialisable")
    }

    /// One gradient step of actor, temperature and critics, then the target update (on a
    /// worker of the thread pool: its parallel sections then need no hand-over).
    fn update(&mut self, batch: &Batch) -> Result<Metrics> {
        on_pool(|| self.update_on_pool(batch))
    }

    /// The tanh of the mean, or a sample.
    fn act(&mut self, obs: &[f32], deterministic: bool) -> Result<Vec<f32>> {
        let rows = rows_of(obs, self.core.obs_dim)?;
        let s = Tensor::from_slice(obs, (rows, self.core.obs_dim), &self.core.device)?;
        let a = if deterministic {
            self.actor.mode(&s)?
        } else {
            let eps = noise(
                &mut self.core.rng,
                rows,
                self.core.act_dim,
                &self.core.device,
            )?;
            self.actor.sample(&s, &eps)?.action
        };
        Ok(a.flatten_all()?.to_vec1()?)
    }

    fn state(&mut self) -> LearnerState<'_> {
        let mut params = self.actor.net.named_vars("actor");
        params.extend(self.critic.named_vars());
        params.push(("log_alpha".into(), self.log_alpha.clone()));
        params.push(("log_cql_alpha".into(), self.log_cql_alpha.clone()));
        LearnerState {
            params,
            optimisers: vec![
                ("actor", &mut self.actor_opt),
                ("critic", &mut self.critic_opt),
                ("alpha", &mut self.alpha_opt),
                ("cql_alpha", &mut self.cql_alpha_opt),
            ],
            rng: &mut self.core.rng,
            steps: &mut self.core.steps,
        }
    }
}
