//! IQL (Kostrikov, Nair & Levine 2021): implicit Q-learning. V(s) is fitted to the
//! target critics' min Q̄(s, a) by expectile regression, the twin critics to
//! r + γ(1 − done)·V(s'), and the policy by advantage-weighted regression with weights
//! exp(β·(min Q̄ − V)) clipped at 100 — no action outside the data is ever evaluated.
//! Defaults are the authors' code and CORL's `iql.py` for locomotion: expectile τ = 0.7,
//! β = 3.0, 256-256 ReLU networks, every learning rate 3e-4, cosine decay of the actor's
//! rate over the run, Polyak 0.005, γ = 0.99, batch 256, a Gaussian actor with a
//! state-independent log σ, states standardised (CORL's `normalize`). [`IqlConfig::maze`]
//! is the authors' AntMaze setting (τ = 0.9, β = 10). The update runs in CORL's order:
//! V, then the critics, then the actor.

use candle_core::{D, Device, Tensor, Var};
use cobimo_nn::{Activation, Adam, Mlp, Normalizer};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::learner::{
    Algo, LearnerCore, LearnerState, Metrics, OfflineLearner, resolve_max_action, rows_of,
};
use crate::nets::{TwinCritic, noise, resolve_state_norm, scalar, sizes, standardise};
use crate::sampler::Batch;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum IqlPolicy {
    /// N(m·tanh(f(s)), σ²) with a learned, state-independent log σ in [−20, 2]; loss the
    /// weighted negative log-likelihood (the authors' and CORL's default).
    Gaussian,
    /// m·tanh(f(s)); loss the weighted squared error summed over action dimensions
    /// (CORL's `DeterministicPolicy`).
    Deterministic,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IqlConfig {
    pub policy: IqlPolicy,
    /// [256, 256] — actor, critics and value network (IQL).
    pub hidden: Vec<usize>,
    /// 3e-4 — actor, critic and value learning rates (IQL).
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub value_lr: f64,
    /// The actor's rate decays as lr·(1 + cos(π t / T))/2 over T updates (IQL, CORL's
    /// `CosineAnnealingLR`); none means no decay. `cobimo learn` sets it to the run's
    /// step count when none is given.
    pub actor_lr_decay_steps: Option<u64>,
    /// 0.7 — the expectile τ of the value regression (IQL, locomotion).
    pub expectile: f64,
    /// 3.0 — inverse temperature β of the advantage weights (IQL, locomotion).
    pub beta: f64,
    /// 100 — the advantage weights are clipped at this (IQL).
    pub max_weight: f64,
    /// 0.99 (IQL).
    pub gamma: f64,
    /// 0.005 — Polyak rate of the target critics (IQL).
    pub tau: f64,
    /// 256 (IQL).
    pub batch_size: usize,
    /// true — standardise states by the training data's mean and std (CORL's
    /// `normalize`).
    pub normalize_states: bool,
    /// The standardisation; `cobimo learn` fits it on D ∪ B when none is given.
    pub state_norm: Option<Normalizer>,
    /// Action bounds m; none means 1 per dimension.
    pub max_action: Option<Vec<f32>>,
}

impl Default for IqlConfig {
    fn default() -> Self {
        IqlConfig {
            policy: IqlPolicy::Gaussian,
            hidden: vec![256, 256],
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            value_lr: 3e-4,
            actor_lr_decay_steps: None,
            expectile: 0.7,
            beta: 3.0,
            max_weight: 100.0,
            gamma: 0.99,
            tau: 0.005,
            batch_size: 256,
            normalize_states: true,
            state_norm: None,
            max_action: None,
        }
    }
}

impl IqlConfig {
    /// The authors' AntMaze setting: expectile 0.9, β = 10 (the rest as the default).
    pub fn maze() -> IqlConfig {
        IqlConfig {
            expectile: 0.9,
            beta: 10.0,
            ..IqlConfig::default()
        }
    }
}

/// The expectile loss of advantages u = Q − V: mean |τ − 1(u < 0)|·u². Its gradient in V
/// is −2|τ − 1(u < 0)|·u / n per row.
pub fn expectile_loss(u: &Tensor, tau: f64) -> Result<Tensor> {
    let below = u.lt(0f32)?.to_dtype(u.dtype())?;
    // |τ − 1(u < 0)| = τ + (1 − 2τ)·1(u < 0).
    let weight = ((below * (1.0 - 2.0 * tau))? + tau)?;
    Ok((weight * u.sqr()?)?.mean_all()?)
}

/// IQL's advantage weights min(exp(β·u), max): constants for the actor's loss.
pub fn advantage_weights(u: &Tensor, beta: f64, max: f64) -> Result<Tensor> {
    Ok((u * beta)?.exp()?.clamp(0f64, max)?.detach())
}

pub struct Iql {
    pub config: IqlConfig,
    core: LearnerCore,
    max_action: Vec<f32>,
    norm: Option<Normalizer>,
    actor: Mlp,
    log_std: Var,
    critic: TwinCritic,
    value: Mlp,
    actor_opt: Adam,
    critic_opt: Adam,
    value_opt: Adam,
}

impl Iql {
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        config: &IqlConfig,
        seed: u64,
        device: &Device,
    ) -> Result<Iql> {
        let max_action = resolve_max_action(&config.max_action, act_dim)?;
        let norm = resolve_state_norm(config.normalize_states, &config.state_norm, obs_dim)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        // CORL's order: critics (and their targets), value, actor; log σ starts at 0.
        let critic = TwinCritic::new(&mut rng, obs_dim, act_dim, &config.hidden, device)?;
        let value = Mlp::new(
            &mut rng,
            &sizes(obs_dim, &config.hidden, 1),
            Activation::Relu,
            device,
        )?;
        let actor = Mlp::new(
            &mut rng,
            &sizes(obs_dim, &config.hidden, act_dim),
            Activation::Relu,
            device,
        )?;
        let log_std = Var::zeros(act_dim, candle_core::DType::F32, device)?;
        let mut actor_vars = actor.vars();
        if config.policy == IqlPolicy::Gaussian {
            actor_vars.push(log_std.clone());
        }
        Ok(Iql {
            actor_opt: Adam::new(actor_vars, config.actor_lr)?,
            critic_opt: Adam::new(critic.vars(), config.critic_lr)?,
            value_opt: Adam::new(value.vars(), config.value_lr)?,
            config: config.clone(),
            core: LearnerCore::new(Algo::Iql, obs_dim, act_dim, config.batch_size, rng, device),
            max_action,
            norm,
            actor,
            log_std,
            critic,
            value,
        })
    }

    fn normalise(&self, s: &Tensor) -> Result<Tensor> {
        standardise(&self.norm, s)
    }

    fn mean_action(&self, s: &Tensor) -> Result<Tensor> {
        let m = Tensor::from_slice(&self.max_action, self.core.act_dim, &self.core.device)?;
        Ok(self.actor.forward(s)?.tanh()?.broadcast_mul(&m)?)
    }

    fn clamped_log_std(&self) -> Result<Tensor> {
        Ok(self.log_std.as_tensor().clamp(-20f32, 2f32)?)
    }

    /// V(s) for raw (unstandardised) states (tests).
    pub fn values(&self, obs: &[f32]) -> Result<Vec<f32>> {
        let rows = rows_of(obs, self.core.obs_dim)?;
        let s = Tensor::from_slice(obs, (rows, self.core.obs_dim), &self.core.device)?;
        Ok(self
            .value
            .forward(&self.normalise(&s)?)?
            .squeeze(1)?
            .to_vec1()?)
    }

    /// The actor's learning rate at update `t` (0-based).
    fn actor_lr_at(&self, t: u64) -> f64 {
        match self.config.actor_lr_decay_steps {
            Some(total) if total > 0 => {
                let frac = t.min(total) as f64 / total as f64;
                self.config.actor_lr * 0.5 * (1.0 + (std::f64::consts::PI * frac).cos())
            }
            _ => self.config.actor_lr,
        }
    }
}

impl OfflineLearner for Iql {
    fn core(&self) -> &LearnerCore {
        &self.core
    }

    fn core_mut(&mut self) -> &mut LearnerCore {
        &mut self.core
    }

    fn config_value(&self) -> serde_json::Value {
        let mut c = self.config.clone();
        c.max_action = Some(self.max_action.clone());
        c.state_norm = self.norm.clone();
        serde_json::to_value(c).expect("serialisable")
    }

    fn update(&mut self, batch: &Batch) -> Result<Metrics> {
        let cfg = self.config.clone();
        let (s, s2) = (
            self.normalise(&batch.obs)?,
            self.normalise(&batch.next_obs)?,
        );
        let a = &batch.actions;
        let mut metrics = Metrics::new();

        // V towards the expectile of min Q̄(s, a).
        let next_v = self.value.forward(&s2)?.squeeze(1)?.detach();
        let q_target = TwinCritic::mix(&self.critic.targets(&s, a)?, 1.0)?.detach();
        let v = self.value.forward(&s)?.squeeze(1)?;
        let adv = (&q_target - &v)?;
        let value_loss = expectile_loss(&adv, cfg.expectile)?;
        self.value_opt.backward_step(&value_loss)?;
        let adv = adv.detach();
        metrics.insert("value_loss".into(), scalar(&value_loss)?);
        metrics.insert("v".into(), scalar(&v.mean_all()?)?);

        // Critics towards r + γ(1 − done)·V(s'), the loss averaged over the two.
        let not_done = (batch.dones.neg()? + 1.0)?;
        let y = (&batch.rewards + ((not_done * next_v)? * cfg.gamma)?)?.detach();
        let [q1, q2] = self.critic.both(&s, a)?;
        let critic_loss =
            (((&q1 - &y)?.sqr()?.mean_all()? + (&q2 - &y)?.sqr()?.mean_all()?)? * 0.5)?;
        self.critic_opt.backward_step(&critic_loss)?;
        self.critic.soft_update(cfg.tau)?;
        metrics.insert("q1".into(), scalar(&q1.mean_all()?)?);
        metrics.insert("q2".into(), scalar(&q2.mean_all()?)?);
        metrics.insert("critic_loss".into(), scalar(&critic_loss)?);

        // Advantage-weighted regression of the policy on the data's actions.
        let w = advantage_weights(&adv, cfg.beta, cfg.max_weight)?;
        let mean = self.mean_action(&s)?;
        let err = (mean - a)?;
        let per_row = match cfg.policy {
            IqlPolicy::Deterministic => err.sqr()?.sum(D::Minus1)?,
            IqlPolicy::Gaussian => {
                let log_std = self.clamped_log_std()?;
                let z2 = err.broadcast_div(&log_std.exp()?)?.sqr()?;
                let nll = ((z2 * 0.5)?.broadcast_add(&log_std)?
                    + 0.5 * (2.0 * std::f64::consts::PI).ln())?;
                nll.sum(D::Minus1)?
            }
        };
        let actor_loss = (w * per_row)?.mean_all()?;
        self.actor_opt.lr = self.actor_lr_at(self.core.steps);
        self.actor_opt.backward_step(&actor_loss)?;
        metrics.insert("actor_loss".into(), scalar(&actor_loss)?);
        metrics.insert("actor_lr".into(), self.actor_opt.lr);
        metrics.insert("model_fraction".into(), batch.model_fraction);
        self.core.steps += 1;
        Ok(metrics)
    }

    /// The mean action, or (Gaussian) a sample clipped to the action bounds.
    fn act(&mut self, obs: &[f32], deterministic: bool) -> Result<Vec<f32>> {
        let rows = rows_of(obs, self.core.obs_dim)?;
        let s = Tensor::from_slice(obs, (rows, self.core.obs_dim), &self.core.device)?;
        let mean = self.mean_action(&self.normalise(&s)?)?;
        let a = if deterministic || self.config.policy == IqlPolicy::Deterministic {
            mean
        } else {
            let m = Tensor::from_slice(&self.max_action, self.core.act_dim, &self.core.device)?;
            let eps = noise(
                &mut self.core.rng,
                rows,
                self.core.act_dim,
                &self.core.device,
            )?;
            (mean + eps.broadcast_mul(&self.clamped_log_std()?.exp()?)?)?
                .broadcast_maximum(&m.neg()?)?
                .broadcast_minimum(&m)?
        };
        Ok(a.flatten_all()?.to_vec1()?)
    }

    fn state(&mut self) -> LearnerState<'_> {
        let mut params = self.actor.named_vars("actor");
        params.push(("actor_log_std".into(), self.log_std.clone()));
        params.extend(self.critic.named_vars());
        params.extend(self.value.named_vars("value"));
        LearnerState {
            params,
            optimisers: vec![
                ("actor", &mut self.actor_opt),
                ("critic", &mut self.critic_opt),
                ("value", &mut self.value_opt),
            ],
            rng: &mut self.core.rng,
            steps: &mut self.core.steps,
        }
    }
}
