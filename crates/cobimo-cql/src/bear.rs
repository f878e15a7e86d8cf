//! BEAR (Kumar et al. 2019): a SAC-style tanh-Gaussian actor kept within an MMD ball of
//! the behaviour policy (a CVAE fitted beside it), the constraint enforced by a Lagrange
//! multiplier. Defaults are d3rlpy's `BEARConfig` (a maintained reimplementation that
//! reproduces the paper): actor lr 1e-4, critic and imitator lr 3e-4, temperature lr 1e-4,
//! multiplier lr 1e-3, batch 256, γ = 0.99, τ = 0.005, λ = 0.75, 10 target samples, 4 MMD
//! samples, Laplacian kernel with σ = 20, threshold ε = 0.05, 40k warm-up steps, 100
//! candidates when acting; the imitator is BCQ's 750-750 CVAE as in the authors' code.

use candle_core::{D, Device, Tensor, Var};
use cobimo_cvae::CvaeNet;
use cobimo_nn::Adam;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::bcq::pick_best;
use crate::error::{LearnError, Result};
use crate::learner::{
    Algo, LearnerCore, LearnerState, Metrics, OfflineLearner, resolve_max_action, rows_of,
};
use crate::nets::{TanhGaussian, TwinCritic, noise, repeat_rows, scalar};
use crate::sampler::Batch;

/// The MMD kernel (BEAR's code offers both; Laplacian is its default for Gym tasks).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MmdKernel {
    /// k(x, y) = exp(−‖x − y‖₁ / (2σ)).
    Laplacian,
    /// k(x, y) = exp(−‖x − y‖₂² / (2σ)).
    Gaussian,
}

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
        }
    }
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

impl OfflineLearner for Bear {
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

    /// d3rlpy's BEAR step: imitator, critics, actor (constraint only during warm-up),
    /// temperature, multiplier, targets.
    fn update(&mut self, batch: &Batch) -> Result<Metrics> {
        let cfg = self.config.clone();
        let b = batch.rewards.dims1()?;
        let (s, a, ad) = (&batch.obs, &batch.actions, self.core.act_dim);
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

        // Actor: α log π − min Q + multiplier·(MMD − ε); the constraint alone in warm-up.
        let eps = noise(&mut self.core.rng, b, ad, &self.core.device)?;
        let pi = self.actor.sample(s, &eps)?;
        let actor_loss = if self.core.steps < cfg.warmup_steps {
            constraint.mean_all()?
        } else {
            let q_pi = TwinCritic::mix(&self.critic.both(s, &pi.action)?, 1.0)?;
            ((pi.log_prob.broadcast_mul(&temperature)? - q_pi)? + &constraint)?.mean_all()?
        };
        let grads = actor_loss.backward()?;
        self.actor_opt.apply(&grads)?;
        metrics.insert("actor_loss".into(), scalar(&actor_loss)?);
        metrics.insert("mmd".into(), scalar(&dist.mean_all()?)?);
        metrics.insert("entropy".into(), -scalar(&pi.log_prob.mean_all()?)?);

        let target_entropy = cfg.target_entropy.unwrap_or(-(ad as f64));
        let temp_loss = (self
            .log_temperature
            .as_tensor()
            .exp()?
            .broadcast_mul(&(pi.log_prob.detach() + target_entropy)?)?
            .mean_all()?
            * -1.0)?;
        self.temperature_opt.backward_step(&temp_loss)?;
        // Raise the multiplier while the MMD exceeds ε; log-multiplier kept in [−5, 10].
        let mult_loss = (&dist.detach() - cfg.mmd_threshold)?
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
