//! TD3+BC's settings, and the rows and batch its actor step covers.

use cobimo_check::{Validate, rule};
use cobimo_nn::Normalizer;
use serde::{Deserialize, Serialize};

use crate::sampler::Batch;

/// The rows of a batch that a term of TD3+BC's actor loss covers.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum BatchRows {
    /// Every row (TD3+BC's own loss).
    #[default]
    All,
    /// Only the rows from D, none of a model buffer's (ablations of the study).
    Data,
}

impl BatchRows {
    pub(super) fn is_all(&self) -> bool {
        *self == BatchRows::All
    }

    /// Per row of `batch`: whether these rows include it.
    pub(super) fn mask(self, batch: &Batch) -> Vec<bool> {
        match self {
            BatchRows::All => vec![true; batch.from_model.len()],
            BatchRows::Data => batch.from_model.iter().map(|m| !m).collect(),
        }
    }
}

/// The batch TD3+BC's actor step trains on.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum ActorBatch {
    /// The critics' batch (TD3+BC's own).
    #[default]
    Shared,
    /// A batch of its own, `batch_size` rows of D alone drawn at each actor step, so the
    /// actor sees what it sees on D alone (ablations of the study).
    Data,
}

impl ActorBatch {
    pub(super) fn is_shared(&self) -> bool {
        *self == ActorBatch::Shared
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema, Validate)]
#[serde(deny_unknown_fields, default)]
pub struct Td3BcConfig {
    /// [256, 256] — actor and critic hidden layers (TD3+BC).
    #[garde(custom(rule::not_empty), inner(custom(rule::at_least(1))))]
    pub hidden: Vec<usize>,
    /// 3e-4 — the actor's learning rate (TD3+BC).
    #[garde(custom(rule::positive))]
    pub actor_lr: f64,
    /// 3e-4 — the critics' learning rate (TD3+BC).
    #[garde(custom(rule::positive))]
    pub critic_lr: f64,
    /// 2.5 — the weight α of the Q term against behaviour cloning (TD3+BC).
    #[garde(custom(rule::non_negative))]
    pub alpha: f64,
    /// 0.99 (TD3+BC).
    #[garde(custom(rule::fraction))]
    pub gamma: f64,
    /// 0.005 — Polyak rate of every target network (TD3+BC).
    #[garde(custom(rule::fraction))]
    pub tau: f64,
    /// 0.2 — σ of the target policy's smoothing noise, as a fraction of the action bound
    /// (TD3+BC).
    #[garde(custom(rule::non_negative))]
    pub policy_noise: f64,
    /// 0.5 — the smoothing noise is clipped to ±this fraction of the action bound (TD3+BC).
    #[garde(custom(rule::non_negative))]
    pub noise_clip: f64,
    /// 2 — the actor and the targets are updated every this many critic updates (TD3+BC).
    #[garde(custom(rule::at_least(1)))]
    pub policy_freq: u64,
    /// 256 (TD3+BC).
    #[garde(custom(rule::at_least(1)))]
    pub batch_size: usize,
    /// all — the rows the cloning term covers: all (TD3+BC) or data (D's rows only, none
    /// of a model buffer's). Left out of the config's JSON at its default, so keys made
    /// before it existed stay as they were.
    #[serde(skip_serializing_if = "BatchRows::is_all")]
    #[garde(skip)]
    pub clone_rows: BatchRows,
    /// all — the rows the whole actor loss covers (its Q term, λ and cloning term): all
    /// (TD3+BC) or data (D's rows only, so a model buffer reaches the actor only through
    /// the critic it trains). Left out of the config's JSON at its default, so keys made
    /// before it existed stay as they were.
    #[serde(skip_serializing_if = "BatchRows::is_all")]
    #[garde(skip)]
    pub actor_rows: BatchRows,
    /// shared — the batch the actor step trains on: shared (the critics' batch, TD3+BC)
    /// or data (`batch_size` rows of its own from D alone, drawn from the learner's
    /// generator after the critics' batch, so a model buffer reaches the actor only
    /// through the critic and the actor's batch is D alone's). `clone_rows` and
    /// `actor_rows` then apply to that batch. Left out of the config's JSON at its
    /// default, so keys made before it existed stay as they were.
    #[serde(skip_serializing_if = "ActorBatch::is_shared")]
    #[garde(skip)]
    pub actor_batch: ActorBatch,
    /// true — standardise states by the training data's mean and std (TD3+BC's
    /// `normalize`).
    #[garde(skip)]
    pub normalize_states: bool,
    /// The standardisation itself; `cobimo learn` fills it in from D ∪ B (std + 1e-3,
    /// as TD3+BC) when `normalize_states` is on and none is given.
    #[garde(skip)]
    pub state_norm: Option<Normalizer>,
    /// Action bounds m (actions in [−m, m]); none means 1 per dimension.
    #[garde(inner(inner(custom(rule::positive))))]
    pub max_action: Option<Vec<f32>>,
    /// Tests only: update through candle's autograd on the CPU too, to check the host
    /// passes against it. Never serialised, so never in a key.
    #[serde(skip)]
    #[garde(skip)]
    pub autograd: bool,
}

impl Default for Td3BcConfig {
    fn default() -> Self {
        Td3BcConfig {
            hidden: vec![256, 256],
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            alpha: 2.5,
            gamma: 0.99,
            tau: 0.005,
            policy_noise: 0.2,
            noise_clip: 0.5,
            policy_freq: 2,
            batch_size: 256,
            clone_rows: BatchRows::All,
            actor_rows: BatchRows::All,
            actor_batch: ActorBatch::Shared,
            normalize_states: true,
            state_norm: None,
            max_action: None,
            autograd: false,
        }
    }
}
