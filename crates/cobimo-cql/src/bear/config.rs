//! BEAR's config: its defaults and where each comes from.

use cobimo_check::{Validate, rule};
use serde::{Deserialize, Serialize};

use crate::mmd::MmdKernel;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema, Validate)]
#[serde(deny_unknown_fields, default)]
pub struct BearConfig {
    /// [256, 256] — actor and critics (d3rlpy's default encoder).
    #[garde(custom(rule::not_empty), inner(custom(rule::at_least(1))))]
    pub hidden: Vec<usize>,
    /// [750, 750] — the behaviour CVAE (BEAR's code, after BCQ).
    #[garde(custom(rule::not_empty), inner(custom(rule::at_least(1))))]
    pub vae_hidden: Vec<usize>,
    /// 1e-4 — the actor's learning rate (d3rlpy).
    #[garde(custom(rule::positive))]
    pub actor_lr: f64,
    /// 3e-4 — the critics' learning rate (d3rlpy).
    #[garde(custom(rule::positive))]
    pub critic_lr: f64,
    /// 3e-4 — the behaviour CVAE's learning rate (d3rlpy's `imitator_learning_rate`).
    #[garde(custom(rule::positive))]
    pub vae_lr: f64,
    /// 1e-4 — the SAC temperature's learning rate (d3rlpy).
    #[garde(custom(rule::positive))]
    pub temperature_lr: f64,
    /// 1e-3 — the Lagrange multiplier's learning rate (d3rlpy's `alpha_learning_rate`).
    #[garde(custom(rule::positive))]
    pub multiplier_lr: f64,
    /// 1.0 — initial SAC temperature (d3rlpy).
    #[garde(custom(rule::positive))]
    pub initial_temperature: f64,
    /// 1.0 — initial Lagrange multiplier of the MMD constraint (d3rlpy).
    #[garde(custom(rule::positive))]
    pub initial_multiplier: f64,
    /// 0.05 — the MMD threshold ε (d3rlpy's `alpha_threshold`).
    #[garde(custom(rule::non_negative))]
    pub mmd_threshold: f64,
    /// laplacian — the MMD kernel, `laplacian` or `gaussian` (d3rlpy).
    #[garde(skip)]
    pub mmd_kernel: MmdKernel,
    /// 20 — kernel width σ (d3rlpy, for the Laplacian kernel).
    #[garde(custom(rule::positive))]
    pub mmd_sigma: f64,
    /// 4 — samples from actor and imitator per state in the MMD estimate (d3rlpy).
    #[garde(custom(rule::at_least(1)))]
    pub mmd_samples: usize,
    /// 10 — actor samples per next state for the target (d3rlpy).
    #[garde(custom(rule::at_least(1)))]
    pub target_samples: usize,
    /// 100 — candidates per state when acting; the one of highest Q1 is taken (d3rlpy).
    #[garde(custom(rule::at_least(1)))]
    pub act_samples: usize,
    /// 0.75 — weight of the minimum in the target's mix of the twin critics.
    #[garde(custom(rule::fraction))]
    pub lambda: f64,
    /// 0.99 — discount γ.
    #[garde(custom(rule::fraction))]
    pub gamma: f64,
    /// 0.005 — Polyak rate of the target critics.
    #[garde(custom(rule::fraction))]
    pub tau: f64,
    /// 256 — minibatch (d3rlpy).
    #[garde(custom(rule::at_least(1)))]
    pub batch_size: usize,
    /// 0.5 (BCQ's CVAE).
    #[garde(custom(rule::non_negative))]
    pub kl_weight: f64,
    /// 40000 — steps in which the actor minimises only the constraint (d3rlpy).
    #[garde(skip)]
    pub warmup_steps: u64,
    /// Target entropy; none means −|A| (SAC).
    #[garde(inner(custom(rule::finite)))]
    pub target_entropy: Option<f64>,
    /// Action bounds m; none means 1 per dimension.
    #[garde(inner(inner(custom(rule::positive))))]
    pub max_action: Option<Vec<f32>>,
    /// Tests only: update through candle's autograd on the CPU too, to check the host
    /// passes against it. Never serialised, so never in a key.
    #[serde(skip)]
    #[garde(skip)]
    pub autograd: bool,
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
            autograd: false,
        }
    }
}
