//! Behaviour cloning, the baseline of the paper's tables: regress the data's actions on
//! its states. Defaults are d3rlpy's `BCConfig`: 256-256 ReLU, lr 1e-3, batch 100, and
//! either a deterministic policy m·tanh(f(s)) trained by mean squared error or a Gaussian
//! policy N(m·tanh(μ(s)), σ(s)²) trained by negative log-likelihood.

use candle_core::{D, Device, Tensor};
use cobimo_check::{Validate, rule};
use cobimo_nn::{Activation, Adam, Mlp};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::learner::{
    Algo, LearnerCore, LearnerState, Metrics, OfflineLearner, core_field, resolve_max_action,
    rows_of,
};
use crate::nets::{scalar, sizes};
use crate::sampler::Batch;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum BcPolicy {
    /// m·tanh(f(s)), mean squared error.
    Deterministic,
    /// N(m·tanh(μ(s)), σ(s)²), log σ in [−20, 2], negative log-likelihood.
    Gaussian,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema, Validate)]
#[serde(deny_unknown_fields, default)]
pub struct BcConfig {
    /// deterministic — the policy head: `deterministic` (m·tanh(f(s)), squared error) or
    /// `gaussian` (negative log-likelihood).
    #[garde(skip)]
    pub policy: BcPolicy,
    /// [256, 256] (d3rlpy).
    #[garde(custom(rule::not_empty), inner(custom(rule::at_least(1))))]
    pub hidden: Vec<usize>,
    /// 1e-3 (d3rlpy).
    #[garde(custom(rule::positive))]
    pub lr: f64,
    /// 100 (d3rlpy).
    #[garde(custom(rule::at_least(1)))]
    pub batch_size: usize,
    /// Action bounds m; none means 1 per dimension.
    #[garde(inner(inner(custom(rule::positive))))]
    pub max_action: Option<Vec<f32>>,
}

impl Default for BcConfig {
    fn default() -> Self {
        BcConfig {
            policy: BcPolicy::Deterministic,
            hidden: vec![256, 256],
            lr: 1e-3,
            batch_size: 100,
            max_action: None,
        }
    }
}

pub struct Bc {
    pub config: BcConfig,
    core: LearnerCore,
    max_action: Vec<f32>,
    net: Mlp,
    opt: Adam,
}

impl Bc {
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        config: &BcConfig,
        seed: u64,
        device: &Device,
    ) -> Result<Bc> {
        let max_action = resolve_max_action(&config.max_action, act_dim)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let out = match config.policy {
            BcPolicy::Deterministic => act_dim,
            BcPolicy::Gaussian => 2 * act_dim,
        };
        let net = Mlp::new(
            &mut rng,
            &sizes(obs_dim, &config.hidden, out),
            Activation::Relu,
            device,
        )?;
        Ok(Bc {
            opt: Adam::new(net.vars(), config.lr)?,
            config: config.clone(),
            core: LearnerCore::new(Algo::Bc, obs_dim, act_dim, config.batch_size, rng, device),
            max_action,
            net,
        })
    }

    /// (mean action, log σ if Gaussian) for states `[B, od]`.
    fn forward(&self, s: &Tensor) -> Result<(Tensor, Option<Tensor>)> {
        let ad = self.core.act_dim;
        let m = Tensor::from_slice(&self.max_action, ad, &self.core.device)?;
        let h = self.net.forward(s)?;
        let mean = h.narrow(D::Minus1, 0, ad)?.tanh()?.broadcast_mul(&m)?;
        let log_std = match self.config.policy {
            BcPolicy::Deterministic => None,
            BcPolicy::Gaussian => Some(h.narrow(D::Minus1, ad, ad)?.clamp(-20f32, 2f32)?),
        };
        Ok((mean, log_std))
    }

    /// The policy's σ per action dimension at `obs` (Gaussian only; for tests).
    pub fn std(&self, obs: &[f32]) -> Result<Option<Vec<f32>>> {
        let rows = rows_of(obs, self.core.obs_dim)?;
        let s = Tensor::from_slice(obs, (rows, self.core.obs_dim), &self.core.device)?;
        Ok(match self.forward(&s)?.1 {
            Some(l) => Some(l.exp()?.flatten_all()?.to_vec1()?),
            None => None,
        })
    }
}

impl OfflineLearner for Bc {
    core_field!();

    fn config_value(&self) -> serde_json::Value {
        let mut c = self.config.clone();
        c.max_action = Some(self.max_action.clone());
        serde_json::to_value(c).expect("serialisable")
    }

    fn update(&mut self, batch: &Batch) -> Result<Metrics> {
        let (mean, log_std) = self.forward(&batch.obs)?;
        let err = (mean - &batch.actions)?;
        let loss = match &log_std {
            None => err.sqr()?.mean_all()?,
            // −log N(a; μ, σ²) per dimension, summed over dimensions, averaged over rows.
            Some(l) => {
                let z2 = (err / l.exp()?)?.sqr()?;
                let nll = ((z2 * 0.5)? + l)? + 0.5 * (2.0 * std::f64::consts::PI).ln();
                nll?.sum(D::Minus1)?.mean_all()?
            }
        };
        self.opt.backward_step(&loss)?;
        self.core.steps += 1;
        let mut metrics = Metrics::new();
        metrics.insert("bc_loss".into(), scalar(&loss)?);
        metrics.insert("model_fraction".into(), batch.model_fraction());
        Ok(metrics)
    }

    /// The mean action, or (Gaussian) a sample clipped to the action bounds.
    fn act(&mut self, obs: &[f32], deterministic: bool) -> Result<Vec<f32>> {
        let rows = rows_of(obs, self.core.obs_dim)?;
        let s = Tensor::from_slice(obs, (rows, self.core.obs_dim), &self.core.device)?;
        let (mean, log_std) = self.forward(&s)?;
        let a = match (deterministic, log_std) {
            (false, Some(l)) => {
                let m = Tensor::from_slice(&self.max_action, self.core.act_dim, &self.core.device)?;
                let eps = self.core.noise(rows, self.core.act_dim)?;
                (mean + (l.exp()? * eps)?)?
                    .broadcast_maximum(&m.neg()?)?
                    .broadcast_minimum(&m)?
            }
            _ => mean,
        };
        Ok(a.flatten_all()?.to_vec1()?)
    }

    fn acting_graph(&self) -> Result<Option<crate::acting::ActingGraph>> {
        Ok(Some(crate::acting::ActingGraph::from_mlp(
            &self.net,
            self.core.act_dim,
            None,
            &self.max_action,
        )?))
    }

    fn state(&mut self) -> LearnerState<'_> {
        LearnerState {
            params: self.net.named_vars("policy"),
            optimisers: vec![("policy", &mut self.opt)],
            rng: &mut self.core.rng,
            steps: &mut self.core.steps,
        }
    }
}
