//! BEAR (Kumar et al. 2019): a SAC-style tanh-Gaussian actor kept within an MMD ball of
//! the behaviour policy (a CVAE fitted beside it), the constraint enforced by a Lagrange
//! multiplier. Defaults are d3rlpy's `BEARConfig` (a maintained reimplementation that
//! reproduces the paper): actor lr 1e-4, critic and imitator lr 3e-4, temperature lr 1e-4,
//! multiplier lr 1e-3, batch 256, γ = 0.99, τ = 0.005, λ = 0.75, 10 target samples, 4 MMD
//! samples, Laplacian kernel with σ = 20, threshold ε = 0.05, 40k warm-up steps, 100
//! candidates when acting; the imitator is BCQ's 750-750 CVAE as in the authors' code.
//!
//! On the CPU the imitator's step, the target and the critics' step run as host passes
//! ([`crate::host`], [`CvaeNet::host_step`]); the actor's MMD-constrained step and the
//! dual variables go through candle's autograd everywhere.

use candle_core::{D, Device, Tensor, Var};
use cobimo_cvae::CvaeNet;
use cobimo_nn::Adam;
use cobimo_nn::host_mlp::{Tape, on_pool, with_host_slices};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::bcq::pick_best;
use crate::error::{LearnError, Result};
use crate::host::{
    HostBatch, cat_rows, critic_step, host_path, host_values, member_grads, not_host, outputs,
    repeat_host_rows, soft_clipped, tanh_gaussian,
};
use crate::learner::{
    Algo, LearnerCore, LearnerState, Metrics, OfflineLearner, core_field, resolve_max_action,
    rows_of,
};
use crate::mmd::host_mmd;
pub use crate::mmd::{MmdKernel, mmd};
use crate::nets::{
    TanhGaussian, TwinCritic, host_net, mlp_params, mlp_sizes, noise, repeat_rows, scalar,
};
use crate::sampler::Batch;

/// The MMD kernel (BEAR's code offers both; Laplacian is its default for Gym tasks).

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BearConfig {
    /// [256, 256] — actor and critics (d3rlpy's default encoder).
    pub hidden: Vec<usize>,
    /// [750, 750] — the behaviour CVAE (BEAR's code, after BCQ).
    pub vae_hidden: Vec<usize>,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub vae_lr: f64,
    pub temperature_lr: f64,
    pub multiplier_lr: f64,
    /// 1.0 — initial SAC temperature and initial Lagrange multiplier (d3rlpy).
    pub initial_temperature: f64,
    pub initial_multiplier: f64,
    /// 0.05 — the MMD threshold ε (d3rlpy's `alpha_threshold`).
    pub mmd_threshold: f64,
    pub mmd_kernel: MmdKernel,
    /// 20 — kernel width σ (d3rlpy, for the Laplacian kernel).
    pub mmd_sigma: f64,
    /// 4 — samples from actor and imitator per state in the MMD estimate (d3rlpy).
    pub mmd_samples: usize,
    /// 10 — actor samples per next state for the target (d3rlpy).
    pub target_samples: usize,
    /// 100 — candidates per state when acting; the one of highest Q1 is taken (d3rlpy).
    pub act_samples: usize,
    /// 0.75 — weight of the minimum in the target's mix of the twin critics.
    pub lambda: f64,
    pub gamma: f64,
    pub tau: f64,
    pub batch_size: usize,
    /// 0.5 (BCQ's CVAE).
    pub kl_weight: f64,
    /// 40000 — steps in which the actor minimises only the constraint (d3rlpy).
    pub warmup_steps: u64,
    /// Target entropy; none means −|A| (SAC).
    pub target_entropy: Option<f64>,
    /// Action bounds m; none means 1 per dimension.
    pub max_action: Option<Vec<f32>>,
    /// Tests only: update through candle's autograd on the CPU too, to check the host
    /// passes against it. Never serialised, so never in a key.
    #[serde(skip)]
    pub autograd: bool,
}

impl Default for BearConfig {
    fn default() -> Self {
        BearConfig {
            hidden: vec![256, 256],
            vae_hidden: vec![750, 750],
            actor_lr: 1e-4,
            critic_lr: 3e-4,
            vae_lr: 3e-4,
            temperature_lr: 1e-4,
            multiplier_lr: 1e-3,
            initial_temperature: 1.0,
            initial_multiplier: 1.0,
            mmd_threshold: 0.05,
            mmd_kernel: MmdKernel::Laplacian,
            mmd_sigma: 20.0,
            mmd_samples: 4,
            target_samples: 10,
            act_samples: 100,
            lambda: 0.75,
            gamma: 0.99,
            tau: 0.005,
            batch_size: 256,
            kl_weight: 0.5,
            warmup_steps: 40_000,
            target_entropy: None,
            max_action: None,
            autograd: false,
        }
    }
}

pub struct Bear {
    pub config: BearConfig,
    core: LearnerCore,
    actor: TanhGaussian,
    critic: TwinCritic,
    vae: CvaeNet,
    log_temperature: Var,
    log_multiplier: Var,
    actor_opt: Adam,
    critic_opt: Adam,
    vae_opt: Adam,
    temperature_opt: Adam,
    multiplier_opt: Adam,
    /// The host passes' buffers, kept between updates: the imitator's encoder and
    /// decoder, the target's and the critics' passes.
    tapes: [Tape; 4],
}

impl Bear {
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        config: &BearConfig,
        seed: u64,
        device: &Device,
    ) -> Result<Bear> {
        let max_action = resolve_max_action(&config.max_action, act_dim)?;
        for (field, v) in [
            ("initial_temperature", config.initial_temperature),
            ("initial_multiplier", config.initial_multiplier),
            ("mmd_sigma", config.mmd_sigma),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(LearnError::Config {
                    field: field.into(),
                    what: format!("must be positive, got {v}"),
                });
            }
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let actor = TanhGaussian::new(
            &mut rng,
            obs_dim,
            act_dim,
            &config.hidden,
            max_action.clone(),
            device,
        )?;
        let critic = TwinCritic::new(&mut rng, obs_dim, act_dim, &config.hidden, device)?;
        let low: Vec<f32> = max_action.iter().map(|m| -m).collect();
        let vae = CvaeNet::new(
            &mut rng,
            (obs_dim, act_dim, 2 * act_dim),
            &config.vae_hidden,
            &low,
            &max_action,
            device,
        )?;
        let scalar_var = |v: f64| -> Result<Var> {
            Ok(Var::from_tensor(&Tensor::new(&[v.ln() as f32], device)?)?)
        };
        let log_temperature = scalar_var(config.initial_temperature)?;
        let log_multiplier = scalar_var(config.initial_multiplier)?;
        Ok(Bear {
            actor_opt: Adam::new(actor.net.vars(), config.actor_lr)?,
            critic_opt: Adam::new(critic.vars(), config.critic_lr)?,
            vae_opt: Adam::new(vae.vars(), config.vae_lr)?,
            temperature_opt: Adam::new(vec![log_temperature.clone()], config.temperature_lr)?,
            multiplier_opt: Adam::new(vec![log_multiplier.clone()], config.multiplier_lr)?,
            config: config.clone(),
            core: LearnerCore::new(Algo::Bear, obs_dim, act_dim, config.batch_size, rng, device),
            actor,
            critic,
            vae,
            log_temperature,
            log_multiplier,
            tapes: Default::default(),
        })
    }

    /// n actor samples per state of `s` (`[B·n, …]`, rows grouped by state).
    fn sample_n(&mut self, s: &Tensor, n: usize) -> Result<crate::nets::Sample> {
        let s_rep = repeat_rows(s, n)?;
        let eps = noise(
            &mut self.core.rng,
            s_rep.dims2()?.0,
            self.core.act_dim,
            &self.core.device,
        )?;
        self.actor.sample(&s_rep, &eps)
    }
}

impl Bear {
    /// The imitator's and the critics' steps of [`OfflineLearner::update`] on host
    /// buffers, in the same order and drawing the same noise; then the actor's step.
    fn update_host(&mut self, batch: &Batch) -> Result<Metrics> {
        let cfg = self.config.clone();
        let (b, od, ad) = (batch.rewards.dims1()?, self.core.obs_dim, self.core.act_dim);
        let (ld, n) = (self.vae.latent_dim, cfg.target_samples);
        let hb = HostBatch::new(batch, &batch.obs, &batch.next_obs)?;
        let (s, s2, a) = (&hb.s, &hb.s2, &hb.a);
        let mut tapes = std::mem::take(&mut self.tapes);
        let [t_enc, t_dec, t_target, t_critic] = &mut tapes;
        let mut metrics = Metrics::new();

        let eps = host_values(&noise(&mut self.core.rng, b, ld, &self.core.device)?)?;
        let mut vae_tapes = [std::mem::take(t_enc), std::mem::take(t_dec)];
        let vae = self
            .vae
            .host_step(s, a, &eps, cfg.kl_weight as f32, &mut vae_tapes)
            .ok_or_else(not_host)?;
        [*t_enc, *t_dec] = vae_tapes;
        let none = vec![0.0; vae.grads.len()];
        self.vae_opt.apply_host_grads(vae.grads, &none)?;
        metrics.insert("vae_reconstruction".into(), vae.reconstruction);

        // y = r + γ(1 − done)(max_j [λ·min Q̄ + (1 − λ)·max Q̄](s', a_j) − α log π(a_j*|s')).
        let temperature = self.log_temperature.as_tensor().exp()?.detach();
        let temp = host_values(&temperature)?[0];
        let s2_rep = repeat_host_rows(s2, od, n);
        let eps = host_values(&noise(&mut self.core.rng, b * n, ad, &self.core.device)?)?;
        let out = outputs(&[&self.actor.net], &s2_rep, b * n, t_target)?;
        let (next, logp) = tanh_gaussian(&out, &eps, &self.actor.max_action);
        let q = outputs(
            &[&self.critic.target[0], &self.critic.target[1]],
            &cat_rows(&s2_rep, od, &next, ad),
            b * n,
            t_target,
        )?;
        let lambda = cfg.lambda as f32;
        let v2: Vec<f32> = (0..b)
            .map(|i| {
                let mix = |j: usize| soft_clipped(q[i * n + j], q[b * n + i * n + j], lambda);
                // The first of the largest, as candle's argmax.
                let best = (1..n).fold(0, |k, j| if mix(j) > mix(k) { j } else { k });
                mix(best) - logp[i * n + best] * temp
            })
            .collect();
        let y = hb.td_targets(&v2, cfg.gamma);
        let step = critic_step(&self.critic, &cat_rows(s, od, a, ad), &y, 1.0, t_critic)?;
        let none = vec![0.0; step.grads.len()];
        self.critic_opt.apply_host_grads(step.grads, &none)?;
        metrics.insert("q1".into(), step.q_mean[0]);
        metrics.insert("q2".into(), step.q_mean[1]);
        metrics.insert("critic_loss".into(), step.loss);
        self.tapes = tapes;
        self.actor_step(batch, &temperature, true, metrics)
    }

    /// The update through candle's autograd (devices other than the CPU).
    fn update_tensors(&mut self, batch: &Batch) -> Result<Metrics> {
        let cfg = self.config.clone();
        let b = batch.rewards.dims1()?;
        let (s, a) = (&batch.obs, &batch.actions);
        let mut metrics = Metrics::new();

        let eps = noise(
            &mut self.core.rng,
            b,
            self.vae.latent_dim,
            &self.core.device,
        )?;
        let (rec, kl) = self.vae.losses(s, a, &eps)?;
        self.vae_opt
            .backward_step(&(&rec + (&kl * cfg.kl_weight)?)?)?;
        metrics.insert("vae_reconstruction".into(), scalar(&rec)?);

        // y = r + γ(1 − done)(max_j [λ·min Q̄ + (1 − λ)·max Q̄](s', a_j) − α log π(a_j*|s')).
        let temperature = self.log_temperature.as_tensor().exp()?.detach();
        let n = cfg.target_samples;
        let next = self.sample_n(&batch.next_obs, n)?;
        let s2_rep = repeat_rows(&batch.next_obs, n)?;
        let q2 = TwinCritic::mix(
            &self.critic.targets(&s2_rep, &next.action.detach())?,
            cfg.lambda,
        )?
        .reshape((b, n))?;
        let best = q2.argmax_keepdim(D::Minus1)?;
        let q2_max = q2.gather(&best, 1)?.squeeze(1)?;
        let logp_max = next
            .log_prob
            .reshape((b, n))?
            .gather(&best, 1)?
            .squeeze(1)?;
        let v2 = (q2_max - logp_max.broadcast_mul(&temperature)?)?;
        let not_done = (batch.dones.neg()? + 1.0)?;
        let y = (&batch.rewards + ((not_done * v2)? * cfg.gamma)?)?.detach();
        let [q1, q2] = self.critic.both(s, a)?;
        let critic_loss = ((&q1 - &y)?.sqr()?.mean_all()? + (&q2 - &y)?.sqr()?.mean_all()?)?;
        self.critic_opt.backward_step(&critic_loss)?;
        metrics.insert("q1".into(), scalar(&q1.mean_all()?)?);
        metrics.insert("q2".into(), scalar(&q2.mean_all()?)?);
        metrics.insert("critic_loss".into(), scalar(&critic_loss)?);

        self.actor_step(batch, &temperature, false, metrics)
    }

    /// The MMD-constrained actor step (host passes where `host`), the temperature, the
    /// multiplier and the targets.
    fn actor_step(
        &mut self,
        batch: &Batch,
        temperature: &Tensor,
        host: bool,
        mut metrics: Metrics,
    ) -> Result<Metrics> {
        let cfg = self.config.clone();
        let ad = self.core.act_dim;
        let (actor_loss, dist, log_prob) = if host {
            let temp = host_values(temperature)?[0];
            let (loss, dist, logp) = self.host_actor_step(&host_values(&batch.obs)?, temp)?;
            let dev = &self.core.device;
            let b = dist.len();
            let as_tensor = |v: Vec<f32>| Tensor::from_vec(v, b, dev);
            (loss, as_tensor(dist)?, as_tensor(logp)?)
        } else {
            self.tensor_actor_step(&batch.obs, temperature)?
        };
        metrics.insert("actor_loss".into(), actor_loss);
        metrics.insert("mmd".into(), scalar(&dist.mean_all()?)?);
        metrics.insert("entropy".into(), -scalar(&log_prob.mean_all()?)?);

        let target_entropy = cfg.target_entropy.unwrap_or(-(ad as f64));
        let temp_loss = (self
            .log_temperature
            .as_tensor()
            .exp()?
            .broadcast_mul(&(log_prob + target_entropy)?)?
            .mean_all()?
            * -1.0)?;
        self.temperature_opt.backward_step(&temp_loss)?;
        // Raise the multiplier while the MMD exceeds ε; log-multiplier kept in [−5, 10].
        let multiplier = self.log_multiplier.as_tensor().exp()?;
        let mult_loss = (&dist - cfg.mmd_threshold)?
            .broadcast_mul(&multiplier)?
            .mean_all()?
            .neg()?;
        self.multiplier_opt.backward_step(&mult_loss)?;
        self.log_multiplier
            .set(&self.log_multiplier.as_tensor().clamp(-5f32, 10f32)?)?;
        metrics.insert(
            "temperature".into(),
            scalar(&self.log_temperature.as_tensor().exp()?)?,
        );
        metrics.insert(
            "multiplier".into(),
            scalar(&self.log_multiplier.as_tensor().exp()?)?,
        );

        self.critic.soft_update(cfg.tau)?;
        metrics.insert("model_fraction".into(), batch.model_fraction);
        self.core.steps += 1;
        Ok(metrics)
    }

    /// The actor's loss α log π − min Q + multiplier·(MMD − ε) (the constraint alone in
    /// warm-up) through candle's autograd, and its step. Returns the loss, the MMD per
    /// state and log π of the actor's sample per state.
    fn tensor_actor_step(
        &mut self,
        s: &Tensor,
        temperature: &Tensor,
    ) -> Result<(f64, Tensor, Tensor)> {
        let cfg = self.config.clone();
        let (b, ad) = (s.dims2()?.0, self.core.act_dim);
        // MMD between the actor and the imitator, both before their squash (BEAR's code).
        let k = cfg.mmd_samples;
        let s_rep = repeat_rows(s, k)?;
        let z = self.vae.clipped_latent(&mut self.core.rng, b * k, 0.5)?;
        let behaviour = self
            .vae
            .decode_raw(&s_rep, &z)?
            .detach()
            .reshape((b, k, ad))?;
        let pi_k = self.sample_n(s, k)?;
        let dist = mmd(
            &pi_k.raw.reshape((b, k, ad))?,
            &behaviour,
            cfg.mmd_kernel,
            cfg.mmd_sigma,
        )?;
        let multiplier = self.log_multiplier.as_tensor().exp()?;
        let constraint = (&dist - cfg.mmd_threshold)?.broadcast_mul(&multiplier.detach())?;

        let eps = noise(&mut self.core.rng, b, ad, &self.core.device)?;
        let pi = self.actor.sample(s, &eps)?;
        let actor_loss = if self.core.steps < cfg.warmup_steps {
            constraint.mean_all()?
        } else {
            let q_pi = TwinCritic::mix(&self.critic.both(s, &pi.action)?, 1.0)?;
            ((pi.log_prob.broadcast_mul(temperature)? - q_pi)? + &constraint)?.mean_all()?
        };
        let grads = actor_loss.backward()?;
        self.actor_opt.apply(&grads)?;
        Ok((scalar(&actor_loss)?, dist.detach(), pi.log_prob.detach()))
    }

    /// [`Bear::tensor_actor_step`] on host buffers, differentiated by hand. The actor runs
    /// once over the k MMD samples of every state and the sample for the SAC term. With
    /// κ(x, y) = exp(−D(x, y)/2σ) (D the L1 distance, or the squared L2 one) and
    /// MMD = √(S), S = K̄xx + K̄yy − 2K̄xy + 1e-6, ∂MMD/∂x_p = (1/2MMD)·(1/k²)·
    /// Σ_q (2·∂κ(x_p, x_q)/∂x_p − 2·∂κ(x_p, y_q)/∂x_p), ∂κ/∂x = −κ/2σ·∂D/∂x; then
    /// u = μ + σε carries it to μ and log σ. The SAC term is CQL's actor loss.
    fn host_actor_step(&mut self, s: &[f32], temp: f32) -> Result<(f64, Vec<f32>, Vec<f32>)> {
        let cfg = self.config.clone();
        let (od, ad, k) = (self.core.obs_dim, self.core.act_dim, cfg.mmd_samples);
        let b = s.len() / od;
        let warm_up = self.core.steps < cfg.warmup_steps;
        let mut tapes = std::mem::take(&mut self.tapes);
        let [t_actor, t_behaviour, _, t_critic] = &mut tapes;
        let s_rep = repeat_host_rows(s, od, k);
        let z = host_values(&self.vae.clipped_latent(&mut self.core.rng, b * k, 0.5)?)?;
        let behaviour = self
            .vae
            .host_decode_raw(&s_rep, &z, t_behaviour)
            .ok_or_else(not_host)?;
        // The k samples of every state, then one per state: [B·k + B] rows of noise.
        let mut eps = host_values(&noise(&mut self.core.rng, b * k, ad, &self.core.device)?)?;
        eps.extend(host_values(&noise(
            &mut self.core.rng,
            b,
            ad,
            &self.core.device,
        )?)?);
        let mut rows_in = s_rep;
        rows_in.extend_from_slice(s);
        let n_rows = b * k + b;
        let sizes = mlp_sizes(&self.actor.net, od);
        let m = self.actor.max_action.clone();
        let multiplier = host_values(&self.log_multiplier.as_tensor().exp()?)?[0];
        let (kernel, sigma) = (cfg.mmd_kernel, cfg.mmd_sigma as f32);
        let threshold = cfg.mmd_threshold as f32;
        let result = with_host_slices(&mlp_params(&[&self.actor.net]), |sl| {
            let net = host_net(&[&self.actor.net], &sizes, sl);
            net.forward(&rows_in, n_rows, false, t_actor);
            let out = t_actor.output().to_vec();
            let (u_all, sd_all): (Vec<f32>, Vec<f32>) = (0..n_rows * ad)
                .map(|q| {
                    let (i, j) = (q / ad, q % ad);
                    let sd = out[i * 2 * ad + ad + j].clamp(-20.0, 2.0).exp();
                    (out[i * 2 * ad + j] + sd * eps[q], sd)
                })
                .unzip();
            let mut d_u = vec![0f32; n_rows * ad];
            // The MMD per state and its gradient in the samples u (∂loss/∂MMD_i = multiplier / B).
            let mmd_rows = b * k * ad;
            let (dist, d_mmd) = host_mmd(
                &u_all[..mmd_rows],
                &behaviour,
                (k, ad),
                kernel,
                sigma,
                multiplier / b as f32,
            );
            d_u[..mmd_rows].copy_from_slice(&d_mmd);
            let constraint: f64 = dist
                .iter()
                .map(|d| ((d - threshold) * multiplier) as f64)
                .sum();
            // The SAC term on the last B rows: α log π − min(Q1, Q2)(s, m·tanh u).
            let last = b * k * ad;
            let (acts, logp) = tanh_gaussian(&out[b * k * 2 * ad..], &eps[last..], &m);
            let mut loss = constraint / b as f64;
            let inv_b = 1.0 / b as f32;
            if !warm_up {
                let critics = [&self.critic.q[0], &self.critic.q[1]];
                let c_sizes = mlp_sizes(critics[0], od + ad);
                let q_pi = with_host_slices(&mlp_params(&critics), |cl| {
                    let c = host_net(&critics, &c_sizes, cl);
                    // Each critic its own copy of the input: its gradient is wanted.
                    let x = cat_rows(s, od, &acts, ad);
                    c.forward(&[x.as_slice(), x.as_slice()].concat(), b, false, t_critic);
                    let q = t_critic.output().to_vec();
                    let mut dq = vec![0f32; 2 * b];
                    for i in 0..b {
                        let (w1, w2) = match q[i].partial_cmp(&q[b + i]) {
                            Some(std::cmp::Ordering::Less) => (1.0, 0.0),
                            Some(std::cmp::Ordering::Greater) => (0.0, 1.0),
                            _ => (0.5, 0.5),
                        };
                        dq[i] = -w1 * inv_b;
                        dq[b + i] = -w2 * inv_b;
                    }
                    let dx = c.input_gradient(t_critic, dq);
                    (q, dx)
                });
                let (q, dx) = q_pi?;
                for i in 0..b {
                    loss += ((temp * logp[i] - q[i].min(q[b + i])) * inv_b) as f64;
                    for j in 0..ad {
                        let qk = last + i * ad + j;
                        let u = u_all[qk];
                        let t = u.tanh();
                        let da = dx[i * (od + ad) + od + j] + dx[(b + i) * (od + ad) + od + j];
                        let sig = 1.0 / (1.0 + (2.0 * u).exp());
                        d_u[qk] += da * m[j] * (1.0 - t * t) + temp * inv_b * (2.0 - 4.0 * sig);
                    }
                }
            }
            // u = μ + σε: ∂/∂μ = ∂/∂u, ∂/∂log σ = ∂/∂u·σε (− α/B from log π's −log σ).
            let mut d_out = vec![0f32; n_rows * 2 * ad];
            for r in 0..n_rows {
                for j in 0..ad {
                    let q = r * ad + j;
                    let raw = out[r * 2 * ad + ad + j];
                    d_out[r * 2 * ad + j] = d_u[q];
                    let own = if !warm_up && r >= b * k {
                        temp * inv_b
                    } else {
                        0.0
                    };
                    d_out[r * 2 * ad + ad + j] = if raw > -20.0 && raw < 2.0 {
                        d_u[q] * sd_all[q] * eps[q] - own
                    } else {
                        0.0
                    };
                }
            }
            let g = net.backward(t_actor, d_out, false);
            Some((loss, dist, logp, member_grads(&g, &sizes, 0)))
        })
        .flatten()
        .ok_or_else(not_host);
        self.tapes = tapes;
        let (loss, dist, logp, grads) = result?;
        let none = vec![0.0; grads.len()];
        self.actor_opt.apply_host_grads(grads, &none)?;
        Ok((loss, dist, logp))
    }
}

impl OfflineLearner for Bear {
    core_field!();

    fn config_value(&self) -> serde_json::Value {
        let mut c = self.config.clone();
        c.max_action = Some(self.actor.max_action.clone());
        serde_json::to_value(c).expect("serialisable")
    }

    /// d3rlpy's BEAR step: imitator, critics, actor (constraint only during warm-up),
    /// temperature, multiplier, targets.
    fn update(&mut self, batch: &Batch) -> Result<Metrics> {
        if host_path(&self.core.device) && !self.config.autograd {
            on_pool(|| self.update_host(batch))
        } else {
            self.update_tensors(batch)
        }
    }

    /// `act_samples` actor samples per state, the one of highest Q1 (d3rlpy). Deterministic
    /// mode draws them from a generator seeded by the step count (repeatable, training
    /// stream untouched).
    fn act(&mut self, obs: &[f32], deterministic: bool) -> Result<Vec<f32>> {
        let rows = rows_of(obs, self.core.obs_dim)?;
        let s = Tensor::from_slice(obs, (rows, self.core.obs_dim), &self.core.device)?;
        let n = self.config.act_samples.max(1);
        let saved = deterministic.then(|| {
            std::mem::replace(
                &mut self.core.rng,
                ChaCha8Rng::seed_from_u64(self.core.steps),
            )
        });
        let sample = self.sample_n(&s, n);
        if let Some(r) = saved {
            self.core.rng = r;
        }
        let a = sample?.action;
        let q =
            TwinCritic::value(&self.critic.q[0], &repeat_rows(&s, n)?, &a)?.reshape((rows, n))?;
        pick_best(&a, &q, self.core.act_dim)
    }

    fn state(&mut self) -> LearnerState<'_> {
        let mut params = self.actor.net.named_vars("actor");
        params.extend(self.critic.named_vars());
        params.extend(self.vae.named_vars("vae."));
        params.push(("log_temperature".into(), self.log_temperature.clone()));
        params.push(("log_multiplier".into(), self.log_multiplier.clone()));
        LearnerState {
            params,
            optimisers: vec![
                ("actor", &mut self.actor_opt),
                ("critic", &mut self.critic_opt),
                ("vae", &mut self.vae_opt),
                ("temperature", &mut self.temperature_opt),
                ("multiplier", &mut self.multiplier_opt),
            ],
            rng: &mut self.core.rng,
            steps: &mut self.core.steps,
        }
    }
}
