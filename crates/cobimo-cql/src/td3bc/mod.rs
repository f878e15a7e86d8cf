//! TD3+BC (Fujimoto & Gu 2021): TD3's twin critics, target policy smoothing and delayed
//! deterministic actor, with the actor's loss −λ·Q1(s, π(s)) + mean (π(s) − a)², where
//! λ = α / mean |Q1(s, π(s))| (held constant in the gradient). Defaults are the authors'
//! code (`TD3_BC.py` and `main.py`): α = 2.5, policy noise 0.2·m clipped at 0.5·m, actor
//! and targets every 2 updates, τ = 0.005, γ = 0.99, 256-256 ReLU networks, lr 3e-4,
//! batch 256, states standardised with the training data's mean and std + 1e-3.
//!
//! On the CPU an update runs as host passes (the crate's host module): the targets without
//! gradients, both critics as one training pass, and the actor's loss through the frozen
//! critic differentiated by hand; elsewhere through candle's autograd.
//!
//! - `config`: [`Td3BcConfig`], with [`BatchRows`] and [`ActorBatch`] (the rows and batch
//!   the actor step covers, study ablations);
//! - `update`: the update on host passes and through autograd, and the actor's loss.

mod config;
mod update;

use candle_core::{Device, Tensor};
use cobimo_nn::host_mlp::{Tape, on_pool};
use cobimo_nn::{Activation, Adam, Mlp, Normalizer};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

pub use config::{ActorBatch, BatchRows, Td3BcConfig};
pub use update::td3bc_actor_loss;

use crate::error::Result;
use crate::host::host_path;
use crate::learner::{
    Algo, LearnerCore, LearnerState, Metrics, OfflineLearner, core_field, resolve_max_action,
    rows_of,
};
use crate::nets::{TwinCritic, resolve_state_norm, sizes, standardise};
use crate::sampler::Batch;

/// The deterministic actor π(s) = m·tanh(f(s)) (TD3's).
#[derive(Debug, Clone)]
pub(crate) struct TanhActor {
    pub net: Mlp,
    pub max_action: Tensor,
}

impl TanhActor {
    pub fn new(
        rng: &mut ChaCha8Rng,
        obs_dim: usize,
        act_dim: usize,
        hidden: &[usize],
        max_action: &[f32],
        device: &Device,
    ) -> Result<Self> {
        Ok(TanhActor {
            net: Mlp::new(
                rng,
                &sizes(obs_dim, hidden, act_dim),
                Activation::Relu,
                device,
            )?,
            max_action: Tensor::from_slice(max_action, act_dim, device)?,
        })
    }

    pub fn forward(&self, s: &Tensor) -> Result<Tensor> {
        Ok(self
            .net
            .forward(s)?
            .tanh()?
            .broadcast_mul(&self.max_action)?)
    }
}

pub struct Td3Bc {
    pub config: Td3BcConfig,
    core: LearnerCore,
    max_action: Vec<f32>,
    norm: Option<Normalizer>,
    actor: TanhActor,
    actor_target: Mlp,
    critic: TwinCritic,
    actor_opt: Adam,
    critic_opt: Adam,
    /// The host passes' buffers, kept between updates.
    tapes: Tapes,
}

#[derive(Default)]
struct Tapes {
    target: Tape,
    critic: Tape,
    actor: Tape,
}

impl Td3Bc {
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        config: &Td3BcConfig,
        seed: u64,
        device: &Device,
    ) -> Result<Td3Bc> {
        let max_action = resolve_max_action(&config.max_action, act_dim)?;
        let norm = resolve_state_norm(config.normalize_states, &config.state_norm, obs_dim)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        // The authors' order: actor, its target copy, then the critics and theirs.
        let actor = TanhActor::new(
            &mut rng,
            obs_dim,
            act_dim,
            &config.hidden,
            &max_action,
            device,
        )?;
        let actor_target = actor.net.deep_copy()?;
        let critic = TwinCritic::new(&mut rng, obs_dim, act_dim, &config.hidden, device)?;
        Ok(Td3Bc {
            actor_opt: Adam::new(actor.net.vars(), config.actor_lr)?,
            critic_opt: Adam::new(critic.vars(), config.critic_lr)?,
            config: config.clone(),
            core: LearnerCore::new(
                Algo::Td3Bc,
                obs_dim,
                act_dim,
                config.batch_size,
                rng,
                device,
            ),
            max_action,
            norm,
            actor,
            actor_target,
            critic,
            tapes: Tapes::default(),
        })
    }

    fn normalise(&self, s: &Tensor) -> Result<Tensor> {
        standardise(&self.norm, s)
    }

    /// Q1(s, a) of the current critic for raw (unstandardised) states, one value per
    /// row (tests).
    pub fn q1(&self, obs: &[f32], actions: &[f32]) -> Result<Vec<f32>> {
        let rows = rows_of(obs, self.core.obs_dim)?;
        let s = Tensor::from_slice(obs, (rows, self.core.obs_dim), &self.core.device)?;
        let a = Tensor::from_slice(actions, (rows, self.core.act_dim), &self.core.device)?;
        Ok(TwinCritic::value(&self.critic.q[0], &self.normalise(&s)?, &a)?.to_vec1()?)
    }
}

impl OfflineLearner for Td3Bc {
    core_field!();

    fn config_value(&self) -> serde_json::Value {
        let mut c = self.config.clone();
        c.max_action = Some(self.max_action.clone());
        c.state_norm = self.norm.clone();
        serde_json::to_value(c).expect("serialisable")
    }

    /// TD3+BC's `train` step: the critics every update; the actor and all targets every
    /// `policy_freq`-th (the authors count updates from 1).
    fn update(&mut self, batch: &Batch) -> Result<Metrics> {
        if host_path(&self.core.device) && !self.config.autograd {
            on_pool(|| self.update_host(batch))
        } else {
            self.update_tensors(batch)
        }
    }

    /// `batch_size` rows of D where `actor_batch` is data and the next update steps the
    /// actor.
    fn actor_batch(&self) -> Option<usize> {
        let actor_step = (self.core.steps + 1).is_multiple_of(self.config.policy_freq.max(1));
        (!self.config.actor_batch.is_shared() && actor_step).then_some(self.config.batch_size)
    }

    /// π(s); TD3+BC evaluates without exploration noise, so a sample is the same action.
    fn act(&mut self, obs: &[f32], _deterministic: bool) -> Result<Vec<f32>> {
        let rows = rows_of(obs, self.core.obs_dim)?;
        let s = Tensor::from_slice(obs, (rows, self.core.obs_dim), &self.core.device)?;
        let a = self.actor.forward(&self.normalise(&s)?)?;
        Ok(a.flatten_all()?.to_vec1()?)
    }

    fn acting_graph(&self) -> Result<Option<crate::acting::ActingGraph>> {
        Ok(Some(crate::acting::ActingGraph::from_mlp(
            &self.actor.net,
            self.core.act_dim,
            self.norm.clone(),
            &self.max_action,
        )?))
    }

    fn state(&mut self) -> LearnerState<'_> {
        let mut params = self.actor.net.named_vars("actor");
        params.extend(self.actor_target.named_vars("actor_target"));
        params.extend(self.critic.named_vars());
        LearnerState {
            params,
            optimisers: vec![
                ("actor", &mut self.actor_opt),
                ("critic", &mut self.critic_opt),
            ],
            rng: &mut self.core.rng,
            steps: &mut self.core.steps,
        }
    }
}
