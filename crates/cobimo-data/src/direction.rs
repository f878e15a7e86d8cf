//! Which way a model or a rollout policy reads a transition: the forward ensemble and CVAE
//! condition on s, the backward ones on s'. Shared by the models, the CVAEs and the rollouts.

use serde::{Deserialize, Serialize};

/// Which conditional a model learns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, schemars::JsonSchema)]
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
