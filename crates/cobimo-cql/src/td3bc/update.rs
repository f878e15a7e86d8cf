//! One TD3+BC update: as host passes on the CPU (the critics' pass, then the actor's loss
//! through the frozen critic differentiated by hand), elsewhere through candle's autograd.

use candle_core::Tensor;
use cobimo_nn::host_mlp::with_host_slices;

use super::{Tapes, Td3Bc};
use crate::error::Result;
use crate::host::{
    HostBatch, cat_rows, critic_step, host_values, member_grads, not_host, outputs, target_min,
};
use crate::learner::{Metrics, insert_by_origin};
use crate::nets::{TwinCritic, host_net, mlp_params, mlp_sizes, scalar};
use crate::sampler::Batch;

/// TD3+BC's actor loss for Q1(s, π(s)) `[B]` and π(s), a `[B, ad]`: −λ·mean Q + mean
/// (π(s) − a)² with λ = α / mean |Q| held constant. Returns (loss, λ).
pub fn td3bc_actor_loss(q: &Tensor, pi: &Tensor, a: &Tensor, alpha: f64) -> Result<(Tensor, f64)> {
    actor_loss_on(q, pi, a, alpha, None, None)
}

/// [`td3bc_actor_loss`] with the Q term and λ over the rows `acted` marks and the
/// cloning term over those `cloned` marks (none: every row).
fn actor_loss_on(
    q: &Tensor,
    pi: &Tensor,
    a: &Tensor,
    alpha: f64,
    acted: Option<&[bool]>,
    cloned: Option<&[bool]>,
) -> Result<(Tensor, f64)> {
    let lambda = alpha / mean_over(&q.abs()?, acted)?.to_scalar::<f32>()? as f64;
    let bc = mean_over(&(pi - a)?.sqr()?, cloned)?;
    Ok((((mean_over(q, acted)? * -lambda)? + bc)?, lambda))
}

/// The mean of `x` (`[B]` or `[B, k]`) over the rows `rows` marks (none: every row).
fn mean_over(x: &Tensor, rows: Option<&[bool]>) -> Result<Tensor> {
    let Some(rows) = rows else {
        return Ok(x.mean_all()?);
    };
    let n = rows.iter().filter(|r| **r).count().max(1);
    let keep: Vec<f32> = rows.iter().map(|r| *r as u8 as f32).collect();
    let per_row = x.elem_count() / rows.len().max(1);
    let keep = match x.rank() {
        1 => Tensor::from_vec(keep, rows.len(), x.device())?,
        _ => Tensor::from_vec(keep, (rows.len(), 1), x.device())?,
    };
    Ok((x.broadcast_mul(&keep)?.sum_all()? / (n * per_row) as f64)?)
}

/// Per row of the actor's batch: Q1(s, π(s)) and the behaviour-cloning error
/// mean_j (π(s)_j − a_j)², logged by origin ([`insert_by_origin`]).
struct ActorRows {
    q: Vec<f32>,
    bc: Vec<f32>,
}

/// mean_j (π_j − a_j)² per row of `[B, ad]` actions.
fn bc_per_row(pi: &[f32], a: &[f32], ad: usize) -> Vec<f32> {
    pi.chunks(ad)
        .zip(a.chunks(ad))
        .map(|(p, x)| p.iter().zip(x).map(|(p, x)| (p - x) * (p - x)).sum::<f32>() / ad as f32)
        .collect()
}

impl Td3Bc {
    /// The update of [`OfflineLearner::update`] on host buffers: the same arithmetic as the
    /// tensor path, in the same order, drawing the same noise.
    pub(super) fn update_host(&mut self, batch: &Batch) -> Result<Metrics> {
        let cfg = self.config.clone();
        let (b, od, ad) = (batch.rewards.dims1()?, self.core.obs_dim, self.core.act_dim);
        let hb = HostBatch::new(
            batch,
            &self.normalise(&batch.obs)?,
            &self.normalise(&batch.next_obs)?,
        )?;
        let (s, s2, a) = (&hb.s, &hb.s2, &hb.a);
        let eps = host_values(&self.core.noise(b, ad)?)?;
        let m = &self.max_action;
        let mut metrics = Metrics::new();

        // y = r + γ(1 − done)·min Q̄(s', clip(π̄(s') + clip(ε, ±c·m), ±m)), ε ~ N(0, (σm)²).
        let mut a2 = outputs(&[&self.actor_target], s2, b, &mut self.tapes.target)?;
        for (k, v) in a2.iter_mut().enumerate() {
            let mj = m[k % ad];
            let (sigma, clip) = (mj * cfg.policy_noise as f32, mj * cfg.noise_clip as f32);
            let smooth = (eps[k] * sigma).max(-clip).min(clip);
            *v = (v.tanh() * mj + smooth).max(-mj).min(mj);
        }
        let q2 = target_min(
            &self.critic,
            &cat_rows(s2, od, &a2, ad),
            b,
            &mut self.tapes.target,
        )?;
        let y = hb.td_targets(&q2, cfg.gamma);
        let step = critic_step(
            &self.critic,
            &cat_rows(s, od, a, ad),
            &y,
            1.0,
            &mut self.tapes.critic,
        )?;
        let none = vec![0.0; step.grads.len()];
        self.critic_opt.apply_host_grads(step.grads, &none)?;
        metrics.insert("q1".into(), step.q_mean[0]);
        metrics.insert("q2".into(), step.q_mean[1]);
        insert_by_origin(&mut metrics, "q1", &step.q1, &batch.from_model);
        metrics.insert("critic_loss".into(), step.loss);

        self.core.steps += 1;
        if self.core.steps.is_multiple_of(cfg.policy_freq.max(1)) {
            let own = match self.actor_batch_of(batch)? {
                Some(ab) => Some((
                    ab,
                    host_values(&self.normalise(&ab.obs)?)?,
                    host_values(&ab.actions)?,
                )),
                None => None,
            };
            let (ab, s, a) = match &own {
                Some((ab, s, a)) => (*ab, s.as_slice(), a.as_slice()),
                None => (batch, s.as_slice(), a.as_slice()),
            };
            let (acted, cloned) = self.actor_masks(ab);
            let b = acted.len();
            let (loss, lambda, grads, rows) = self.host_actor_step(s, a, b, &acted, &cloned)?;
            insert_by_origin(&mut metrics, "q_pi", &rows.q, &ab.from_model);
            insert_by_origin(&mut metrics, "bc", &rows.bc, &ab.from_model);
            let none = vec![0.0; grads.len()];
            self.actor_opt.apply_host_grads(grads, &none)?;
            self.critic.soft_update(cfg.tau)?;
            self.actor_target.soft_update(&self.actor.net, cfg.tau)?;
            metrics.insert("actor_loss".into(), loss);
            metrics.insert("lambda".into(), lambda);
        }
        metrics.insert("model_fraction".into(), batch.model_fraction());
        Ok(metrics)
    }

    /// [`td3bc_actor_loss`] of π(s) = m·tanh(f(s)) through Q1 held constant, and the
    /// actor's gradients: ∂/∂Q1 = −λ/n_q on the n_q rows the Q term covers (`acted`),
    /// ∂/∂π = ∂Q1/∂a·∂/∂Q1 + 2(π − a)/(n·ad) on the n rows the cloning term covers
    /// (`cloned`; all B in both for TD3+BC), then through
    /// the squash, m(1 − tanh²). Returns (loss, λ, gradients, the rows' Q1 and
    /// behaviour-cloning errors).
    fn host_actor_step(
        &mut self,
        s: &[f32],
        a: &[f32],
        b: usize,
        acted: &[bool],
        cloned: &[bool],
    ) -> Result<(f64, f64, Vec<Vec<f32>>, ActorRows)> {
        let (od, ad) = (self.core.obs_dim, self.core.act_dim);
        let nets = [&self.actor.net, &self.critic.q[0]];
        let (a_sizes, c_sizes) = (mlp_sizes(nets[0], od), mlp_sizes(nets[1], od + ad));
        let a_params = 2 * (a_sizes.len() - 1);
        let params = mlp_params(&nets);
        let (alpha, m) = (self.config.alpha, &self.max_action);
        let Tapes {
            actor: tape_a,
            critic: tape_c,
            ..
        } = &mut self.tapes;
        with_host_slices(&params, |sl| {
            let actor = host_net(&nets[..1], &a_sizes, &sl[..a_params]);
            let critic = host_net(&nets[1..], &c_sizes, &sl[a_params..]);
            actor.forward(s, b, false, tape_a);
            let (tanh, pi): (Vec<f32>, Vec<f32>) = tape_a
                .output()
                .iter()
                .enumerate()
                .map(|(k, f)| {
                    let t = f.tanh();
                    (t, t * m[k % ad])
                })
                .unzip();
            critic.forward(&cat_rows(s, od, &pi, ad), b, false, tape_c);
            let q = tape_c.output().to_vec();
            let n_q = acted.iter().filter(|r| **r).count().max(1);
            let q_acted = || q.iter().zip(acted).filter(|(_, r)| **r).map(|(v, _)| *v);
            let abs_mean = q_acted().map(f32::abs).sum::<f32>() / n_q as f32;
            let lambda = alpha / abs_mean as f64;
            let q_mean = q_acted().sum::<f32>() / n_q as f32;
            let n = cloned.iter().filter(|c| **c).count().max(1);
            let bc = pi
                .iter()
                .zip(a)
                .enumerate()
                .filter(|(k, _)| cloned[k / ad])
                .map(|(_, (p, x))| (p - x) * (p - x))
                .sum::<f32>()
                / (n * ad) as f32;
            let loss = -lambda * q_mean as f64 + bc as f64;
            let d_q = (-lambda / n_q as f64) as f32;
            let dx = critic.input_gradient(
                tape_c,
                acted.iter().map(|r| if *r { d_q } else { 0.0 }).collect(),
            );
            let k_bc = 2.0 / (n * ad) as f32;
            let d_out: Vec<f32> = (0..b * ad)
                .map(|k| {
                    let (i, j) = (k / ad, k % ad);
                    let d_bc = if cloned[i] {
                        k_bc * (pi[k] - a[k])
                    } else {
                        0.0
                    };
                    let d_pi = dx[i * (od + ad) + od + j] + d_bc;
                    d_pi * m[j] * (1.0 - tanh[k] * tanh[k])
                })
                .collect();
            let g = actor.backward(tape_a, d_out, false);
            let rows = ActorRows {
                q,
                bc: bc_per_row(&pi, a, ad),
            };
            (loss, lambda, member_grads(&g, &a_sizes, 0), rows)
        })
        .ok_or_else(not_host)
    }

    /// The actor step's own batch where `actor_batch` asks for one (none: it trains on
    /// the critics' batch).
    fn actor_batch_of<'b>(&self, batch: &'b Batch) -> Result<Option<&'b Batch>> {
        if self.config.actor_batch.is_shared() {
            return Ok(None);
        }
        match batch.actor.as_deref() {
            Some(ab) => Ok(Some(ab)),
            None => Err(crate::error::LearnError::Config {
                field: "learner.td3bc.actor_batch".into(),
                what: "is data, and the update was given no batch of D for the actor".into(),
            }),
        }
    }

    /// Per row of `batch`: whether the actor loss's Q term covers it, and whether its
    /// cloning term does (only rows the actor loss covers at all).
    fn actor_masks(&self, batch: &Batch) -> (Vec<bool>, Vec<bool>) {
        let acted = self.config.actor_rows.mask(batch);
        let cloned = self.config.clone_rows.mask(batch);
        let cloned = cloned.iter().zip(&acted).map(|(c, a)| *c && *a).collect();
        (acted, cloned)
    }

    /// The update through candle's autograd (devices other than the CPU).
    pub(super) fn update_tensors(&mut self, batch: &Batch) -> Result<Metrics> {
        let cfg = &self.config;
        let b = batch.rewards.dims1()?;
        let ad = self.core.act_dim;
        let (s, s2) = (
            self.normalise(&batch.obs)?,
            self.normalise(&batch.next_obs)?,
        );
        let m = &self.actor.max_action;
        let mut metrics = Metrics::new();

        // y = r + γ(1 − done)·min Q̄(s', clip(π̄(s') + clip(ε, ±c·m), ±m)), ε ~ N(0, (σm)²).
        let eps = self.core.noise(b, ad)?;
        let clip = (m * cfg.noise_clip)?;
        let smooth = (eps.broadcast_mul(&(m * cfg.policy_noise)?)?)
            .broadcast_maximum(&clip.neg()?)?
            .broadcast_minimum(&clip)?;
        let a2 = (self.actor_target.forward(&s2)?.tanh()?.broadcast_mul(m)? + smooth)?
            .broadcast_maximum(&m.neg()?)?
            .broadcast_minimum(m)?;
        let q2 = TwinCritic::mix(&self.critic.targets(&s2, &a2)?, 1.0)?;
        let not_done = (batch.dones.neg()? + 1.0)?;
        let y = (&batch.rewards + ((not_done * q2)? * cfg.gamma)?)?.detach();
        let [q1, q2] = self.critic.both(&s, &batch.actions)?;
        let critic_loss = ((&q1 - &y)?.sqr()?.mean_all()? + (&q2 - &y)?.sqr()?.mean_all()?)?;
        self.critic_opt.backward_step(&critic_loss)?;
        metrics.insert("q1".into(), scalar(&q1.mean_all()?)?);
        metrics.insert("q2".into(), scalar(&q2.mean_all()?)?);
        insert_by_origin(&mut metrics, "q1", &q1.to_vec1::<f32>()?, &batch.from_model);
        metrics.insert("critic_loss".into(), scalar(&critic_loss)?);

        self.core.steps += 1;
        if self.core.steps.is_multiple_of(cfg.policy_freq.max(1)) {
            let (batch, s) = match self.actor_batch_of(batch)? {
                Some(ab) => (ab, self.normalise(&ab.obs)?),
                None => (batch, s),
            };
            let pi = self.actor.forward(&s)?;
            let x = Tensor::cat(&[&s, &pi], 1)?;
            let q = self.critic.q[0].forward_frozen(&x)?.squeeze(1)?;
            // Both masks are left out where they cover every row: TD3+BC's own arithmetic.
            let (acted, cloned) = self.actor_masks(batch);
            let (acted, cloned) = (
                (!cfg.actor_rows.is_all()).then_some(acted),
                (!(cfg.actor_rows.is_all() && cfg.clone_rows.is_all())).then_some(cloned),
            );
            let (actor_loss, lambda) = actor_loss_on(
                &q,
                &pi,
                &batch.actions,
                cfg.alpha,
                acted.as_deref(),
                cloned.as_deref(),
            )?;
            let pi_rows = host_values(&pi)?;
            let bc = bc_per_row(&pi_rows, &host_values(&batch.actions)?, ad);
            insert_by_origin(
                &mut metrics,
                "q_pi",
                &q.to_vec1::<f32>()?,
                &batch.from_model,
            );
            insert_by_origin(&mut metrics, "bc", &bc, &batch.from_model);
            self.actor_opt.backward_step(&actor_loss)?;
            self.critic.soft_update(cfg.tau)?;
            self.actor_target.soft_update(&self.actor.net, cfg.tau)?;
            metrics.insert("actor_loss".into(), scalar(&actor_loss)?);
            metrics.insert("lambda".into(), lambda);
        }
        metrics.insert("model_fraction".into(), batch.model_fraction());
        Ok(metrics)
    }
}
