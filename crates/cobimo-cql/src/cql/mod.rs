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
//!
//! Here: the learner and its trait ([`Cql`]); `config.rs` its defaults; `penalty.rs` the
//! conservative terms as tensors; `host.rs` the host passes; `update.rs` one update.

mod config;
mod host;
mod penalty;
mod update;

pub use config::{CosineLr, CqlConfig};
pub use penalty::{PenaltyInputs, cql_penalty, lagrange_loss};

use candle_core::{Device, Tensor, Var};
use cobimo_nn::Adam;
use cobimo_nn::host_mlp::{Tape, on_pool};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::error::Result;
use crate::learner::{
    Algo, LearnerCore, LearnerState, Metrics, OfflineLearner, core_field, resolve_max_action,
    rows_of,
};
use crate::nets::{TanhGaussian, TwinCritic};
use crate::sampler::Batch;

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

    /// Observation rows as a tensor, and the policy's actions there: the tanh of the mean,
    /// or a sample from the training generator.
    fn states_and_actions(&mut self, obs: &[f32], deterministic: bool) -> Result<(Tensor, Tensor)> {
        let rows = rows_of(obs, self.core.obs_dim)?;
        let s = Tensor::from_slice(obs, (rows, self.core.obs_dim), &self.core.device)?;
        let a = if deterministic {
            self.actor.mode(&s)?
        } else {
            let eps = self.core.noise(rows, self.core.act_dim)?;
            self.actor.sample(&s, &eps)?.action
        };
        Ok((s, a))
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

impl OfflineLearner for Cql {
    core_field!();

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
        let (_, a) = self.states_and_actions(obs, deterministic)?;
        Ok(a.flatten_all()?.to_vec1()?)
    }

    fn backup_values(&mut self, obs: &[f32]) -> Result<Option<Vec<f32>>> {
        let (s, a) = self.states_and_actions(obs, false)?;
        Ok(Some(self.target_min(&s, &a)?.to_vec1()?))
    }

    fn acting_graph(&self) -> Result<Option<crate::acting::ActingGraph>> {
        Ok(Some(crate::acting::ActingGraph::from_mlp(
            &self.actor.net,
            self.core.act_dim,
            None,
            &self.actor.max_action,
        )?))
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
