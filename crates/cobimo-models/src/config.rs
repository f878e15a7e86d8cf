//! The ensemble's configuration: the paper's numbers where it gives them (§C.1), MBPO's
//! (Janner et al. 2019, and MOPO which reuses it) where it is silent.

use cobimo_check::{Validate, rule};
use serde::{Deserialize, Serialize};

use crate::error::Result;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema, Validate)]
#[serde(deny_unknown_fields, default)]
pub struct EnsembleConfig {
    /// 7 — ensemble size N (paper §C.1).
    #[garde(custom(rule::at_least(1)))]
    pub members: usize,
    /// 5 — elites K used in rollouts (paper §C.1).
    #[garde(custom(rule::at_least(1)), custom(rule::at_most(self.members, "members")))]
    pub elites: usize,
    /// [200, 200, 200, 200] — "4-layer feedforward network with 200 hidden units" (§C.1).
    #[garde(inner(custom(rule::at_least(1))))]
    pub hidden: Vec<usize>,
    /// 1e-3 — α_θ = α_φ (§C.1).
    #[garde(custom(rule::positive))]
    pub learning_rate: f64,
    /// 0.2 — holdout ratio (§C.1).
    #[garde(custom(rule::open_fraction))]
    pub holdout_ratio: f64,
    /// 5000 — cap on holdout rows (MBPO).
    #[garde(custom(rule::at_least(1)))]
    pub max_holdout: usize,
    /// 256 — minibatch per member (MBPO).
    #[garde(custom(rule::at_least(1)))]
    pub batch_size: usize,
    /// [2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4] — L2 weight decay per layer, input to output
    /// (MBPO); one per layer (hidden layers + output).
    #[garde(
        custom(rule::len_is(self.hidden.len() + 1, format!("{} layers ({} hidden + output) need one each", self.hidden.len() + 1, self.hidden.len()))),
        inner(custom(rule::non_negative))
    )]
    pub weight_decay: Vec<f64>,
    /// 0.5 — initial upper soft bound of the log-variance, learned (MBPO).
    #[garde(custom(rule::above(self.min_logvar_init, "min_logvar_init")))]
    pub max_logvar_init: f32,
    /// −10 — initial lower soft bound of the log-variance (MBPO).
    #[garde(custom(rule::finite))]
    pub min_logvar_init: f32,
    /// 0.01 — weight of the penalty sum(max_logvar) − sum(min_logvar) (MBPO).
    #[garde(custom(rule::non_negative))]
    pub logvar_bound_weight: f64,
    /// 5 — stop once no member improved its holdout MSE by more than
    /// `improvement_threshold` (relative) for more than this many epochs (MBPO).
    #[garde(custom(rule::at_least(1)))]
    pub early_stop_epochs: usize,
    /// 0.01 (MBPO).
    #[garde(custom(rule::non_negative))]
    pub improvement_threshold: f64,
    /// Epoch cap T_m; none (train until early stopping) in MBPO. CPU configs set one.
    #[garde(inner(custom(rule::at_least(1))))]
    pub max_epochs: Option<usize>,
}

impl Default for EnsembleConfig {
    fn default() -> Self {
        EnsembleConfig {
            members: 7,
            elites: 5,
            hidden: vec![200; 4],
            learning_rate: 1e-3,
            holdout_ratio: 0.2,
            max_holdout: 5000,
            batch_size: 256,
            weight_decay: vec![2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4],
            max_logvar_init: 0.5,
            min_logvar_init: -10.0,
            logvar_bound_weight: 0.01,
            early_stop_epochs: 5,
            improvement_threshold: 0.01,
            max_epochs: None,
        }
    }
}

impl EnsembleConfig {
    /// Every field's rule (a library caller's guard; configs from files are checked with
    /// their sources by `cobimo_check::check`).
    pub fn check(&self) -> Result<()> {
        Ok(cobimo_check::check(
            self,
            &cobimo_check::Origin::flags(&[]),
        )?)
    }
}
