//! Environments by id.

use crate::env::{Env, Termination};
use crate::error::{EnvError, Result};
use crate::locomotion::{Locomotion, LocomotionTermination};
use crate::pendulum::Pendulum;
use crate::pointmaze::{PointMaze, Reward};

/// Every environment id this build knows: the native ones, and the MuJoCo tasks with the
/// `mujoco` feature (a D4RL dataset id of a task, e.g. `hopper-medium-v2`, names it too).
pub fn known_ids() -> Vec<&'static str> {
    let mut ids = native_ids();
    if cfg!(feature = "mujoco") {
        ids.extend(Locomotion::ALL.iter().map(|t| t.name()));
        ids.extend([
            "maze2d-umaze",
            "maze2d-medium",
            "maze2d-large",
            "maze2d-umaze-dense",
            "maze2d-medium-dense",
            "maze2d-large-dense",
        ]);
    }
    ids
}

/// The native environments, always built, with their own reference scores.
pub fn native_ids() -> Vec<&'static str> {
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

/// A point maze by id, for callers that need its map or goal: a native `pointmaze-*`, or
/// the map, goal and reward of a MuJoCo `maze2d-*` task (D4RL's controller drives both).
pub fn make_pointmaze(id: &str) -> Option<PointMaze> {
    let rest = id
        .strip_prefix("pointmaze-")
        .or_else(|| maze2d_id(id)?.strip_prefix("maze2d-"))?;
    let (layout, reward) = match rest.strip_suffix("-dense") {
        Some(l) => (l, Reward::Dense),
        None => (rest, Reward::Sparse),
    };
    PointMaze::new(layout, reward)
}

/// The `maze2d-*` id of `id`, also given as a D4RL dataset id (`maze2d-umaze-v1`).
fn maze2d_id(id: &str) -> Option<&str> {
    let base = id
        .strip_suffix("-v1")
        .or_else(|| id.strip_suffix("-v0"))
        .unwrap_or(id);
    let rest = base.strip_prefix("maze2d-")?;
    let layout = rest.strip_suffix("-dense").unwrap_or(rest);
    matches!(layout, "umaze" | "medium" | "large").then_some(base)
}

/// Whether `id` names an environment (a config rule: a MuJoCo id counts in every build,
/// and a build without the feature says so when it makes one).
pub fn check_id(id: &str, _: &()) -> garde::Result {
    let named = id == "pendulum"
        || (id.starts_with("pointmaze-") && make_pointmaze(id).is_some())
        || maze2d_id(id).is_some()
        || Locomotion::parse(id).is_some();
    if named {
        Ok(())
    } else {
        Err(garde::Error::new(format!(
            "unknown environment '{id}' (known: {})",
            known_ids().join(", ")
        )))
    }
}

/// How many of the values of `id`'s simulator state ([`crate::Env::state`]) are positions
/// (qpos; the rest are velocities): D4RL's `infos/qpos` width, for exports.
pub fn qpos_width(id: &str) -> Option<usize> {
    if let Some(task) = Locomotion::parse(id) {
        return Some(task.state_dims().0);
    }
    let maze =
        (id.starts_with("pointmaze-") && make_pointmaze(id).is_some()) || maze2d_id(id).is_some();
    match (id, maze) {
        (_, true) => Some(2),
        ("pendulum", _) => Some(1),
        _ => None,
    }
}

/// A new environment by id.
pub fn make(id: &str) -> Result<Box<dyn Env>> {
    if id == "pendulum" {
        return Ok(Box::new(Pendulum::new()));
    }
    if id.starts_with("pointmaze-")
        && let Some(m) = make_pointmaze(id)
    {
        return Ok(Box::new(m));
    }
    if let Some(layout) = maze2d_id(id) {
        #[cfg(feature = "mujoco")]
        return Ok(Box::new(crate::maze2d::Maze2d::new(layout)?));
        #[cfg(not(feature = "mujoco"))]
        {
            let _ = layout;
            return Err(EnvError::NeedsMujoco(id.to_string()));
        }
    }
    if let Some(task) = Locomotion::parse(id) {
        #[cfg(feature = "mujoco")]
        return Ok(Box::new(crate::mujoco_env::MujocoEnv::new(task, id)?));
        #[cfg(not(feature = "mujoco"))]
        {
            let _ = task;
            return Err(EnvError::NeedsMujoco(id.to_string()));
        }
    }
    Err(EnvError::UnknownEnv {
        id: id.to_string(),
        known: known_ids().join(", "),
    })
}

/// The termination rule of an environment, for applying to model predictions (the MuJoCo
/// tasks' in every build: it needs no simulator).
pub fn termination_rule(id: &str) -> Result<Box<dyn Termination>> {
    if let Some(task) = Locomotion::parse(id) {
        return Ok(Box::new(LocomotionTermination(task)));
    }
    Ok(make(id)?.termination())
}
