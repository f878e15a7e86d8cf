//! One BEAR update — imitator, critics, actor under the MMD constraint, temperature,
//! multiplier, targets — by host passes on the CPU, else by autograd.

use candle_core::{D, Tensor};
use cobimo_nn::host_mlp::with_host_slices;

use super::*;
use crate::error::Result;
use crate::host::{
    HostBatch, cat_rows, critic_step, host_values, member_grads, not_host, outputs,
    repeat_host_rows, soft_clipped, tanh_gaussian,
};
use crate::learner::{Metrics, insert_by_origin};
use crate::mmd::host_mmd;
use crate::mmd::mmd;
use crate::nets::{TwinCritic, host_net, mlp_params, mlp_sizes, repeat_rows, scalar};
use crate::sampler::Batch;

impl Bear {
    /// The imitator's and the critics' steps of [`OfflineLearner::update`] on host
    /// buffers, in the same order and drawing the same noise; then the actor's step.
    pub(super) fn update_host(&mut self, batch: &Batch) -> Result<Metrics> {
        let cfg = self.config.clone();
        let (b, od, ad) = (batch.rewards.dims1()?, self.core.obs_dim, self.core.act_dim);
        let (ld, n) = (self.vae.latent_dim, cfg.target_samples);
        let hb = HostBatch::new(batch, &batch.obs, &batch.next_obs)?;
        let (s, s2, a) = (&hb.s, &hb.s2, &hb.a);
        let mut tapes = std::mem::take(&mut self.tapes);
        let [t_enc, t_dec, t_target, t_critic] = &mut tapes;
        let mut metrics = Metrics::new();

        let eps = host_values(&self.core.noise(b, ld)?)?;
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
        let eps = host_values(&self.core.noise(b * n, ad)?)?;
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
        insert_by_origin(&mut metrics, "q1", &step.q1, &batch.from_model);
        metrics.insert("critic_loss".into(), step.loss);
        self.tapes = tapes;
        self.actor_step(batch, &temperature, true, metrics)
    }

    /// The update through candle's autograd (devices other than the CPU).
    pub(super) fn update_tensors(&mut self, batch: &Batch) -> Result<Metrics> {
        let cfg = self.config.clone();
        let b = batch.rewards.dims1()?;
        let (s, a) = (&batch.obs, &batch.actions);
        let mut metrics = Metrics::new();

        let eps = self.core.noise(b, self.vae.latent_dim)?;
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
        insert_by_origin(&mut metrics, "q1", &q1.to_vec1::<f32>()?, &batch.from_model);
        metrics.insert("critic_loss".into(), scalar(&critic_loss)?);

        self.actor_step(batch, &temperature, false, metrics)
    }

    /// The MMD-constrained actor step (host passes where `host`), the temperature, the
    /// multiplier and the targets.
    pub(super) fn actor_step(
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
        metrics.insert("model_fraction".into(), batch.model_fraction());
        self.core.steps += 1;
        Ok(metrics)
    }

    /// The actor's loss α log π − min Q + multiplier·(MMD − ε) (the constraint alone in
    /// warm-up) through candle's autograd, and its step. Returns the loss, the MMD per
    /// state and log π of the actor's sample per state.
    pub(super) fn tensor_actor_step(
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

        let eps = self.core.noise(b, ad)?;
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
    pub(super) fn host_actor_step(
        &mut self,
        s: &[f32],
        temp: f32,
    ) -> Result<(f64, Vec<f32>, Vec<f32>)> {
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
        let mut eps = host_values(&self.core.noise(b * k, ad)?)?;
        eps.extend(host_values(&self.core.noise(b, ad)?)?);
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
