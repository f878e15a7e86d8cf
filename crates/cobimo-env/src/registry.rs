//! Environments by id.

use crate::env::{Env, Termination};
use crate::error::{EnvError, Result};
use crate::pendulum::Pendulum;
use crate::pointmaze::{PointMaze, Reward};

/// Every environment id this build knows.
pub fn known_ids() -> Vec<&'static str> {
    vec![
        "pendulum",
        "pointmaze-umaze",
        "pointmaze-medium",
        "pointmaze-large",
        "pointmaze-umaze-dense",
        "pointmaze-medium-dense",
        "pointmaze-large-dense",
    ]
}

/// A point maze by id, for callers that need its map or goal.
pub fn make_pointmaze(id: &str) -> Option<PointMaze> {
    let rest = id.strip_prefix("pointmaze-")?;
    let (layout, reward) = match rest.strip_suffix("-dense") {
        Some(l) => (l, Reward::Dense),
        None => (rest, Reward::Sparse),
    };
    PointMaze::new(layout, reward)
}

/// A new environment by id.
pub fn make(id: &str) -> Result<Box<dyn Env>> {
    if id == "pendulum" {
        return Ok(Box::new(Pendulum::new()));
    }
    if let Some(m) = make_pointmaze(id) {
        return Ok(Box::new(m));
    }
    Err(EnvError::UnknownEnv {
        id: id.to_string(),
        known: known_ids().join(", "),
    })
}

/// The termination rule of an environment, for applying to model predictions.
pub fn termination_rule(id: &str) -> Result<Box<dyn Termination>> {
    Ok(make(id)?.termination())
}
