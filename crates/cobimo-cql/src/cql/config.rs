//! CQL's config: its defaults and where each comes from.

use cobimo_check::{Validate, rule};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema, Validate)]
#[serde(deny_unknown_fields, default)]
pub struct CqlConfig {
    /// [256, 256, 256] — actor and critic hidden layers (CQL, OfflineRL-Kit).
    #[garde(custom(rule::not_empty), inner(custom(rule::at_least(1))))]
    pub hidden: Vec<usize>,
    /// 1e-4 — actor learning rate (OfflineRL-Kit's CQL).
    #[garde(custom(rule::positive))]
    pub actor_lr: f64,
    /// 3e-4 — critic learning rate (CQL).
    #[garde(custom(rule::positive))]
    pub critic_lr: f64,
    /// 1e-4 — entropy-temperature learning rate (OfflineRL-Kit).
    #[garde(custom(rule::positive))]
    pub alpha_lr: f64,
    /// 0.99 (CQL).
    #[garde(custom(rule::fraction))]
    pub gamma: f64,
    /// 0.005 — Polyak rate of the target critics (SAC).
    #[garde(custom(rule::fraction))]
    pub tau: f64,
    /// 256 (CQL).
    #[garde(custom(rule::at_least(1)))]
    pub batch_size: usize,
    /// 10 — actions per state in each of the three groups of the penalty (CQL).
    #[garde(custom(rule::at_least(1)))]
    pub num_actions: usize,
    /// 1.0 — log-sum-exp temperature (CQL).
    #[garde(custom(rule::positive))]
    pub temperature: f64,
    /// 5.0 — conservative weight α (the default; CQL used 5 or 10 on Gym tasks);
    /// 0 (without the Lagrange version) is plain SAC, and skips the penalty's work.
    #[garde(custom(rule::non_negative))]
    pub cql_weight: f64,
    /// false — tune the conservative weight by a Lagrange multiplier (CQL's variant).
    #[garde(skip)]
    pub with_lagrange: bool,
    /// 10.0 — the Lagrange version's threshold τ on the penalty (OfflineRL-Kit).
    #[garde(custom(rule::non_negative))]
    pub lagrange_threshold: f64,
    /// true — learn the entropy temperature towards `target_entropy` (SAC).
    #[garde(skip)]
    pub auto_alpha: bool,
    /// Target entropy; none means −|A| (SAC).
    #[garde(inner(custom(rule::finite)))]
    pub target_entropy: Option<f64>,
    /// 0.2 — the temperature when `auto_alpha` is off (SAC).
    #[garde(custom(rule::non_negative))]
    pub alpha: f64,
    /// true — subtract α log π in the critic target (OfflineRL-Kit's `deterministic_backup`
    /// is false for Gym tasks).
    #[garde(skip)]
    pub backup_entropy: bool,
    /// 0 — for the first this many updates the actor is trained by behaviour cloning,
    /// mean(α log π(ã|s) − log π(a|s)) on the data's actions a, before SAC's loss takes
    /// over (the original CQL code's `policy_eval_start`, 40 000 in its Gym runs; CORL's
    /// `bc_steps` and OfflineRL-Kit have none, hence 0). Left out of the key while 0.
    #[serde(skip_serializing_if = "is_zero")]
    #[garde(skip)]
    pub policy_eval_start: u64,
    /// Actions are `max_action · tanh(u)`; none means 1 in every dimension (D4RL's bounds).
    #[garde(inner(inner(custom(rule::positive))))]
    pub max_action: Option<Vec<f32>>,
    /// Tests only: compute the update the straightforward way (a separate actor pass per
    /// state group, a separate critic pass per action group), to check that the batched
    /// passes compute the same losses and gradients. Never serialised, so never in a key.
    #[serde(skip)]
    #[garde(skip)]
    pub unbatched: bool,
}

impl Default for CqlConfig {
    fn default() -> Self {
        CqlConfig {
            hidden: vec![256; 3],
            actor_lr: 1e-4,
            critic_lr: 3e-4,
            alpha_lr: 1e-4,
            gamma: 0.99,
            tau: 0.005,
            batch_size: 256,
            num_actions: 10,
            temperature: 1.0,
            cql_weight: 5.0,
            with_lagrange: false,
            lagrange_threshold: 10.0,
            auto_alpha: true,
            target_entropy: None,
            alpha: 0.2,
            backup_entropy: true,
            policy_eval_start: 0,
            max_action: None,
            unbatched: false,
        }
    }
}

fn is_zero(n: &u64) -> bool {
    *n == 0
}
