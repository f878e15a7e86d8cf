//! One CQL update: SAC's target and critic step, and the whole step of actor, temperature,
//! critics and Lagrange multiplier — by host passes where they apply, else by autograd.

use candle_core::Tensor;
use rand::Rng;

use super::Cql;
use super::host::PenaltyGroups;
use super::penalty::{PenaltyInputs, cql_penalty, lagrange_loss};
use crate::error::Result;
use crate::learner::{Metrics, insert_by_origin};
use crate::nets::{TwinCritic, host_forward, repeat_rows, scalar};
use crate::sampler::Batch;

impl Cql {
    /// SAC's target r + γ(1 − done)(min Q̄(s', a') − α log π(a'|s')), without gradients
    /// (the entropy term only with `backup_entropy`).
    pub(super) fn td_target(
        &mut self,
        batch: &Batch,
        a2: &Tensor,
        logp2: &Tensor,
        alpha: &Tensor,
    ) -> Result<Tensor> {
        let mut q_next_t = self.target_min(&batch.next_obs, a2)?;
        if self.config.backup_entropy {
            q_next_t = (q_next_t - logp2.broadcast_mul(alpha)?)?;
        }
        let not_done = (batch.dones.neg()? + 1.0)?;
        Ok((&batch.rewards + ((not_done * q_next_t)? * self.config.gamma)?)?.detach())
    }

    /// min(Q̄1, Q̄2)(s, a) of the target critics, both as one host pass where possible.
    pub(super) fn target_min(&mut self, s: &Tensor, a: &Tensor) -> Result<Tensor> {
        let x = Tensor::cat(&[s, a], 1)?;
        let targets = [&self.critic.target[0], &self.critic.target[1]];
        let q = match host_forward(&targets, &x, &mut self.target_tape)? {
            Some(q) => [q.get(0)?.squeeze(1)?, q.get(1)?.squeeze(1)?],
            None => self.critic.targets(s, a)?,
        };
        TwinCritic::mix(&q, 1.0)
    }

    /// The critic step without the conservative term: SAC's (Haarnoja et al. 2018), what
    /// `cql_weight = 0` asks for — online behaviour training uses it. Nothing of the
    /// penalty is sampled or evaluated.
    pub(super) fn sac_critic_step(
        &mut self,
        batch: &Batch,
        alpha: &Tensor,
        mut metrics: Metrics,
    ) -> Result<Metrics> {
        let b = batch.rewards.dims1()?;
        let eps = self.core.noise(b, self.core.act_dim)?;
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
            if i == 0 {
                insert_by_origin(&mut metrics, "q1", &q.to_vec1::<f32>()?, &batch.from_model);
            }
            critic_loss = (critic_loss + (q - &y)?.sqr()?.mean_all()?)?;
        }
        metrics.insert("critic_loss".into(), scalar(&critic_loss)?);
        let grads = critic_loss.backward()?;
        self.critic_opt.apply(&grads)?;
        self.critic.soft_update(self.config.tau)?;
        metrics.insert("model_fraction".into(), batch.model_fraction());
        self.core.steps += 1;
        Ok(metrics)
    }
}

impl Cql {
    pub(super) fn update_on_pool(&mut self, batch: &Batch) -> Result<Metrics> {
        let cfg = self.config.clone();
        let b = batch.rewards.dims1()?;
        let (ad, n) = (self.core.act_dim, cfg.num_actions);
        let s = &batch.obs;
        let mut metrics = Metrics::new();

        // Actor and temperature (SAC), against the critics before their update.
        let eps = self.core.noise(b, ad)?;
        let alpha = self.alpha()?.detach();
        let warm_up = self.core.steps < cfg.policy_eval_start;
        if let Some(schedule) = &cfg.actor_lr_cosine {
            self.actor_opt.lr = schedule.rate(cfg.actor_lr, self.core.steps);
        }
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
        let eps = self.core.noise(b + 2 * b * n, ad)?;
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
            insert_by_origin(&mut metrics, "q1", &h.q1, &batch.from_model);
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
                if i == 0 {
                    let q1 = q_data.to_vec1::<f32>()?;
                    insert_by_origin(&mut metrics, "q1", &q1, &batch.from_model);
                }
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
        metrics.insert("model_fraction".into(), batch.model_fraction());
        self.core.steps += 1;
        Ok(metrics)
    }
}
