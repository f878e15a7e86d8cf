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
    #[schemars(extend("default" = 0))]
    #[garde(skip)]
    pub policy_eval_start: u64,
    /// None — the actor's learning rate stays `actor_lr`. Set, it anneals from `actor_lr`
    /// to 0 along a cosine, held within each epoch (PyTorch's `CosineAnnealingLR` stepped
    /// once per epoch, as OfflineRL-Kit's `run_mopo.py` and `run_mobile.py` anneal the
    /// actor of MOPO and MOBILE). Left out of the key while unset.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[garde(dive)]
    pub actor_lr_cosine: Option<CosineLr>,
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
            actor_lr_cosine: None,
            max_action: None,
            unbatched: false,
        }
    }
}

/// A cosine learning-rate schedule over whole epochs: during epoch e (updates
/// e·`epoch_updates` to (e + 1)·`epoch_updates` − 1) the rate is
/// lr₀ · (1 + cos(π · min(e, `epochs`) / `epochs`)) / 2, PyTorch's `CosineAnnealingLR` with
/// `T_max = epochs` and `eta_min = 0`, stepped after every epoch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema, Validate)]
#[serde(deny_unknown_fields)]
pub struct CosineLr {
    /// Epochs from lr₀ to 0 (`T_max`; OfflineRL-Kit: the run's epoch count).
    #[garde(custom(rule::at_least(1)))]
    pub epochs: u64,
    /// Updates per epoch (OfflineRL-Kit's `step_per_epoch`, 1000).
    #[garde(custom(rule::at_least(1)))]
    pub epoch_updates: u64,
}

impl CosineLr {
    /// The rate at update `step` (0-based) for a starting rate `lr0`.
    pub fn rate(&self, lr0: f64, step: u64) -> f64 {
        let e = (step / self.epoch_updates).min(self.epochs) as f64;
        lr0 * 0.5 * (1.0 + (std::f64::consts::PI * e / self.epochs as f64).cos())
    }
}

fn is_zero(n: &u64) -> bool {
    *n == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cosine_rate_is_pytorchs_cosine_annealing_per_epoch() {
        // CosineAnnealingLR(T_max = 4) from lr 1: epochs 0..=4 run at 1, (1 + cos π/4)/2,
        // 1/2, (1 + cos 3π/4)/2 and 0; past T_max the rate stays 0 here.
        let s = CosineLr {
            epochs: 4,
            epoch_updates: 10,
        };
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let want = [1.0, (1.0 + h) / 2.0, 0.5, (1.0 - h) / 2.0, 0.0, 0.0];
        for (e, w) in want.iter().enumerate() {
            for step in [10 * e as u64, 10 * e as u64 + 9] {
                assert!((s.rate(1.0, step) - w).abs() < 1e-12, "step {step}");
            }
        }
        assert!((s.rate(3e-4, 20) - 1.5e-4).abs() < 1e-15);
    }
}
