//! One trait for every offline learner: a learner lends out its parameters, optimisers,
//! generator and step count ([`LearnerState`]), which [`crate::save`] / [`crate::load`]
//! write and restore, so a resumed run continues bit for bit.

use std::collections::BTreeMap;

use candle_core::{Device, Var};
use cobimo_nn::Adam;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::error::{LearnError, Result};
use crate::sampler::Batch;

/// The offline learners this crate provides.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    PartialOrd,
    Ord,
    Hash,
    Serialize,
    Deserialize,
    Default,
    schemars::JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum Algo {
    /// Conservative Q-learning on SAC (Kumar et al. 2020): the paper's Table 1 backbone.
    #[default]
    Cql,
    /// Batch-constrained Q-learning (Fujimoto et al. 2019): Table 3.
    Bcq,
    /// Bootstrapping error reduction with an MMD constraint (Kumar et al. 2019): Table 3.
    Bear,
    /// Behaviour cloning: the baseline of Tables 1–3.
    Bc,
    /// TD3 with a behaviour-cloning term (Fujimoto & Gu 2021).
    #[serde(rename = "td3bc")]
    Td3Bc,
    /// Implicit Q-learning (Kostrikov et al. 2021).
    Iql,
}

impl Algo {
    pub const ALL: [Algo; 6] = [
        Algo::Cql,
        Algo::Bcq,
        Algo::Bear,
        Algo::Bc,
        Algo::Td3Bc,
        Algo::Iql,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            Algo::Cql => "cql",
            Algo::Bcq => "bcq",
            Algo::Bear => "bear",
            Algo::Bc => "bc",
            Algo::Td3Bc => "td3bc",
            Algo::Iql => "iql",
        }
    }
}

impl std::fmt::Display for Algo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Per-step metrics: name → value (JSON lines in the training loop).
pub type Metrics = BTreeMap<String, f64>;

/// Inserts the means of per-row `values` over a batch's rows from D and from B as
/// `<name>_data` and `<name>_model` (`from_model` as [`Batch::from_model`]); a part with
/// no rows gets no entry. They tell how a learner's values on the buffer's states differ
/// from those on the data's.
pub fn insert_by_origin(metrics: &mut Metrics, name: &str, values: &[f32], from_model: &[bool]) {
    let (mut sum, mut rows) = ([0f64; 2], [0usize; 2]);
    for (v, &m) in values.iter().zip(from_model) {
        sum[m as usize] += *v as f64;
        rows[m as usize] += 1;
    }
    for (part, suffix) in ["data", "model"].iter().enumerate() {
        if rows[part] > 0 {
            metrics.insert(format!("{name}_{suffix}"), sum[part] / rows[part] as f64);
        }
    }
}

/// What a checkpoint holds, borrowed from a learner: every parameter (networks, targets,
/// learned temperatures) by name, every optimiser by name, the generator and the step count.
pub struct LearnerState<'a> {
    pub params: Vec<(String, Var)>,
    pub optimisers: Vec<(&'static str, &'a mut Adam)>,
    pub rng: &'a mut ChaCha8Rng,
    pub steps: &'a mut u64,
}

/// What every learner holds besides its networks: its algorithm, dimensions and batch size,
/// the generator every random draw comes from, the step count and the device.
#[derive(Debug, Clone)]
pub struct LearnerCore {
    pub algo: Algo,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub batch_size: usize,
    pub rng: ChaCha8Rng,
    pub steps: u64,
    pub device: Device,
}

impl LearnerCore {
    /// Standard normal noise `[rows, dim]` on the learner's device, from its generator.
    pub(crate) fn noise(&mut self, rows: usize, dim: usize) -> Result<candle_core::Tensor> {
        Ok(cobimo_nn::init::standard_normal(
            &mut self.rng,
            &[rows, dim],
            &self.device,
        )?)
    }

    pub fn new(
        algo: Algo,
        obs_dim: usize,
        act_dim: usize,
        batch_size: usize,
        rng: ChaCha8Rng,
        device: &Device,
    ) -> Self {
        LearnerCore {
            algo,
            obs_dim,
            act_dim,
            batch_size,
            rng,
            steps: 0,
            device: device.clone(),
        }
    }
}

/// The trait's `core` and `core_mut` for a learner whose [`LearnerCore`] is its `core`
/// field (every learner here): `impl OfflineLearner for X { core_field!(); … }`.
macro_rules! core_field {
    () => {
        fn core(&self) -> &$crate::learner::LearnerCore {
            &self.core
        }

        fn core_mut(&mut self) -> &mut $crate::learner::LearnerCore {
            &mut self.core
        }
    };
}
pub(crate) use core_field;

/// An offline learner: gradient steps on minibatches of D ∪ B, and a policy to act with.
/// The training loop, sampling, checkpoints and evaluation are written once, outside it
/// ([`crate::train()`]).
pub trait OfflineLearner: Send {
    fn core(&self) -> &LearnerCore;
    fn core_mut(&mut self) -> &mut LearnerCore;
    fn algo(&self) -> Algo {
        self.core().algo
    }
    /// (observation, action) dimensions.
    fn dims(&self) -> (usize, usize) {
        (self.core().obs_dim, self.core().act_dim)
    }
    /// The algorithm's config, as JSON (what [`crate::AlgoConfig::from_value`] takes back).
    fn config_value(&self) -> Value;
    /// Rows per minibatch.
    fn batch_size(&self) -> usize {
        self.core().batch_size
    }
    /// One gradient step (of every network the algorithm trains) on `batch`.
    fn update(&mut self, batch: &Batch) -> Result<Metrics>;

    /// Rows of a second batch, from D alone, that the next update's actor step trains
    /// on ([`Batch::actor`]); none (every learner's default) trains it on the batch.
    fn actor_batch(&self) -> Option<usize> {
        None
    }
    /// Actions for observation rows: the policy's mode or best candidate when
    /// `deterministic` (without touching the training generator), else a sample.
    fn act(&mut self, obs: &[f32], deterministic: bool) -> Result<Vec<f32>>;
    /// Gradient steps taken.
    fn steps(&self) -> u64 {
        self.core().steps
    }
    /// The learner's generator: minibatch sampling draws from it too, so a checkpoint
    /// resumes the exact stream.
    fn rng(&mut self) -> &mut ChaCha8Rng {
        &mut self.core_mut().rng
    }
    fn state(&mut self) -> LearnerState<'_>;
    /// The learner's backup value of each observation row: the smaller target critic's
    /// Q̄(s, a′) at an action a′ drawn from its policy (MOBILE's penalty is the spread of
    /// these across the ensemble's predicted next states). None for learners without
    /// target critics of that form.
    fn backup_values(&mut self, obs: &[f32]) -> Result<Option<Vec<f32>>> {
        let _ = obs;
        Ok(None)
    }
    /// The deterministic action as one network ([`crate::acting::ActingGraph`]), for
    /// export; `None` where the action is not one network's output (BCQ, BEAR).
    fn acting_graph(&self) -> Result<Option<crate::acting::ActingGraph>> {
        Ok(None)
    }
}

/// Checks a config's action bounds against the action dimension; none means 1 everywhere
/// (D4RL's action space).
pub(crate) fn resolve_max_action(
    max_action: &Option<Vec<f32>>,
    act_dim: usize,
) -> Result<Vec<f32>> {
    let m = max_action.clone().unwrap_or_else(|| vec![1.0; act_dim]);
    if m.len() != act_dim {
        return Err(LearnError::Config {
            field: "max_action".into(),
            what: format!("has {} values, actions have {act_dim}", m.len()),
        });
    }
    if m.iter().any(|x| !(x.is_finite() && *x > 0.0)) {
        return Err(LearnError::Config {
            field: "max_action".into(),
            what: "every bound must be positive and finite".into(),
        });
    }
    Ok(m)
}

/// Checks that `obs` holds whole rows of `obs_dim` values; returns the row count.
pub(crate) fn rows_of(obs: &[f32], obs_dim: usize) -> Result<usize> {
    if obs.is_empty() || !obs.len().is_multiple_of(obs_dim) {
        return Err(LearnError::Dims(format!(
            "got {} observation values; the policy takes rows of {obs_dim}",
            obs.len()
        )));
    }
    Ok(obs.len() / obs_dim)
}
