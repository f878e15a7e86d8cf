//! The ensemble's configuration: the paper's numbers where it gives them (§C.1), MBPO's
//! (Janner et al. 2019, and MOPO which reuses it) where it is silent.

use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};

/// Which conditional a model learns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Direction {
    /// T_f(s', r | s, a): predicts s' − s and r from (s, a) (paper eq. 2).
    Forward,
    /// T_b(s, r | s', a): predicts s − s' and r from (s', a) (paper eq. 3).
    Backward,
}

impl Direction {
    pub fn as_str(self) -> &'static str {
        match self {
            Direction::Forward => "forward",
            Direction::Backward => "backward",
        }
    }
}

impl std::str::FromStr for Direction {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "forward" => Ok(Direction::Forward),
            "backward" => Ok(Direction::Backward),
            other => Err(format!(
                "unknown direction '{other}' (expected forward or backward)"
            )),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnsembleConfig {
    /// 7 — ensemble size N (paper §C.1).
    pub members: usize,
    /// 5 — elites K used in rollouts (paper §C.1).
    pub elites: usize,
    /// [200, 200, 200, 200] — "4-layer feedforward network with 200 hidden units" (§C.1).
    pub hidden: Vec<usize>,
    /// 1e-3 — α_θ = α_φ (§C.1).
    pub learning_rate: f64,
    /// 0.2 — holdout ratio (§C.1).
    pub holdout_ratio: f64,
    /// 5000 — cap on holdout rows (MBPO).
    pub max_holdout: usize,
    /// 256 — minibatch per member (MBPO).
    pub batch_size: usize,
    /// [2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4] — L2 weight decay per layer, input to output
    /// (MBPO); one per layer (hidden layers + output).
    pub weight_decay: Vec<f64>,
    /// 0.5 / −10 — initial soft bounds of the log-variance, learned (MBPO).
    pub max_logvar_init: f32,
    pub min_logvar_init: f32,
    /// 0.01 — weight of the penalty sum(max_logvar) − sum(min_logvar) (MBPO).
    pub logvar_bound_weight: f64,
    /// 5 — stop once no member improved its holdout MSE by more than
    /// `improvement_threshold` (relative) for more than this many epochs (MBPO).
    pub early_stop_epochs: usize,
    /// 0.01 (MBPO).
    pub improvement_threshold: f64,
    /// Epoch cap T_m; none (train until early stopping) in MBPO. CPU configs set one.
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
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &str, what: String| {
            Err(ModelError::Config {
                field: field.into(),
                what,
            })
        };
        if self.members == 0 {
            return bad("members", "must be at least 1".into());
        }
        if self.elites == 0 || self.elites > self.members {
            return bad(
                "elites",
                format!(
                    "must be 1..={} (members), got {}",
                    self.members, self.elites
                ),
            );
        }
        if self.weight_decay.len() != self.hidden.len() + 1 {
            return bad(
                "weight_decay",
                format!(
                    "has {} entries; {} layers ({} hidden + output) need one each",
                    self.weight_decay.len(),
                    self.hidden.len() + 1,
                    self.hidden.len()
                ),
            );
        }
        if !(self.holdout_ratio > 0.0 && self.holdout_ratio < 1.0) {
            return bad(
                "holdout_ratio",
                format!("must be in (0, 1), got {}", self.holdout_ratio),
            );
        }
        if self.batch_size == 0 {
            return bad("batch_size", "must be at least 1".into());
        }
        if self.max_logvar_init <= self.min_logvar_init {
            return bad("max_logvar_init", "must exceed min_logvar_init".into());
        }
        Ok(())
    }
}
