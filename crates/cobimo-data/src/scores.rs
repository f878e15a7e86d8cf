//! D4RL reference scores and the normalised score.
//!
//! The numbers are D4RL's `REF_MIN_SCORE` / `REF_MAX_SCORE` (`d4rl/infos.py`): the return of
//! a uniform random policy and of an expert per task. D4RL gives every dataset of one
//! Gym-MuJoCo environment (random, medium, expert, medium-replay, medium-expert,
//! full-replay; v0, v1 and v2) the same pair, and every AntMaze dataset (0, 1).

use serde::Serialize;

/// A task's reference returns: `min` ↦ score 0, `max` ↦ score 100.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RefScores {
    pub min: f64,
    pub max: f64,
}

/// Gym-MuJoCo environments: (name, random return, expert return).
const MUJOCO: &[(&str, f64, f64)] = &[
    ("halfcheetah", -280.178953, 12135.0),
    ("hopper", -20.272305, 3234.3),
    ("walker2d", 1.629008, 4592.3),
    ("ant", -325.6, 3879.7),
];

const MUJOCO_DATASETS: &[&str] = &[
    "random",
    "medium",
    "expert",
    "medium-replay",
    "medium-expert",
    "full-replay",
];

/// Maze2D datasets, by full id.
const MAZE2D: &[(&str, f64, f64)] = &[
    ("maze2d-open-v0", 0.01, 20.66),
    ("maze2d-umaze-v1", 23.85, 161.86),
    ("maze2d-medium-v1", 13.13, 277.39),
    ("maze2d-large-v1", 6.7, 273.99),
    ("maze2d-open-dense-v0", 11.17817, 27.166538620695782),
    ("maze2d-umaze-dense-v1", 68.537689, 193.66285642381482),
    ("maze2d-medium-dense-v1", 44.264742, 297.4552547777125),
    ("maze2d-large-dense-v1", 30.569041, 303.4857382709002),
];

const ANTMAZE_DATASETS: &[&str] = &[
    "umaze",
    "umaze-diverse",
    "medium-play",
    "medium-diverse",
    "large-play",
    "large-diverse",
];

/// The D4RL reference scores of a dataset id such as `hopper-medium-v2`, if it is one.
pub fn reference_scores(env_id: &str) -> Option<RefScores> {
    if let Some(&(_, min, max)) = MAZE2D.iter().find(|(id, ..)| *id == env_id) {
        return Some(RefScores { min, max });
    }
    let (stem, version) = env_id.rsplit_once("-v")?;
    if !matches!(version, "0" | "1" | "2") {
        return None;
    }
    if let Some(rest) = stem.strip_prefix("antmaze-") {
        return ANTMAZE_DATASETS
            .contains(&rest)
            .then_some(RefScores { min: 0.0, max: 1.0 });
    }
    let (env, dataset) = stem.split_once('-')?;
    let &(_, min, max) = MUJOCO.iter().find(|(name, ..)| *name == env)?;
    // full-replay exists from v1 on.
    let exists =
        MUJOCO_DATASETS.contains(&dataset) && !(dataset == "full-replay" && version == "0");
    exists.then_some(RefScores { min, max })
}

/// D4RL's normalised score, ×100: `100 · (ret − min) / (max − min)`.
pub fn normalize(refs: RefScores, ret: f64) -> f64 {
    100.0 * (ret - refs.min) / (refs.max - refs.min)
}

/// The normalised score of a return on a known D4RL task.
pub fn normalized_score(env_id: &str, ret: f64) -> Option<f64> {
    reference_scores(env_id).map(|r| normalize(r, ret))
}

/// Every dataset id this table knows, for listings and tests.
pub fn known_ids() -> Vec<String> {
    let mut ids: Vec<String> = MAZE2D.iter().map(|(id, ..)| id.to_string()).collect();
    for v in 0..=2 {
        for (env, ..) in MUJOCO {
            for ds in MUJOCO_DATASETS
                .iter()
                .filter(|d| v > 0 || **d != "full-replay")
            {
                ids.push(format!("{env}-{ds}-v{v}"));
            }
        }
        for ds in ANTMAZE_DATASETS {
            ids.push(format!("antmaze-{ds}-v{v}"));
        }
    }
    ids
}
