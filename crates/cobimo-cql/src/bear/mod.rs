//! BEAR (Kumar et al. 2019): a SAC-style tanh-Gaussian actor kept within an MMD ball of
//! the behaviour policy (a CVAE fitted beside it), the constraint enforced by a Lagrange
//! multiplier. Defaults are d3rlpy's `BEARConfig` (a maintained reimplementation that
//! reproduces the paper): actor lr 1e-4, critic and imitator lr 3e-4, temperature lr 1e-4,
//! multiplier lr 1e-3, batch 256, γ = 0.99, τ = 0.005, λ = 0.75, 10 target samples, 4 MMD
//! samples, Laplacian kernel with σ = 20, threshold ε = 0.05, 40k warm-up steps, 100
//! candidates when acting; the imitator is BCQ's 750-750 CVAE as in the authors' code.
//!
//! On the CPU the imitator's step, the target and the critics' step run as host passes
//! (the crate's host module, [`CvaeNet::host_step`]); the actor's MMD-constrained step and the
//! dual variables go through candle's autograd everywhere.
//!
//! Here: the learner and its trait; `config.rs` its defaults; `update.rs` one update.

mod config;
mod update;

pub use config::BearConfig;

use candle_core::{Device, Tensor, Var};
use cobimo_cvae::CvaeNet;
use cobimo_nn::Adam;
use cobimo_nn::host_mlp::{Tape, on_pool};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::bcq::pick_best;
use crate::error::{LearnError, Result};
use crate::host::host_path;
use crate::learner::{
    Algo, LearnerCore, LearnerState, Metrics, OfflineLearner, core_field, resolve_max_action,
    rows_of,
};
pub use crate::mmd::{MmdKernel, mmd};
use crate::nets::{TanhGaussian, TwinCritic, repeat_rows};
use crate::sampler::Batch;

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
        let eps = self.core.noise(s_rep.dims2()?.0, self.core.act_dim)?;
        self.actor.sample(&s_rep, &eps)
    }
}
