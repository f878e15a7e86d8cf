//! A run's config: what an experiment TOML deserialises into (every default is its
//! component's: the paper's, else its reference code's, named at each field), read with
//! `--set` overrides and checked before anything runs.

use std::path::{Path, PathBuf};

use anyhow::bail;
use cobimo_cvae::CvaeConfig;
use cobimo_env::CollectConfig;
use cobimo_models::EnsembleConfig;
use cobimo_rollout::RolloutConfig;
use serde::{Deserialize, Serialize};

use crate::overrides::{read_toml, with_overrides};
use crate::policy::LearnerConfig;
use crate::recipe::RecipeConfig;

/// Where D comes from: a collection recipe or a D4RL-style recipe (made once, kept in the
/// store), or a file.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    pub collect: Option<CollectConfig>,
    pub path: Option<PathBuf>,
    /// random, medium, medium-replay, expert or medium-expert data of an environment, with
    /// the online SAC behaviour run it needs (`crate::recipe`).
    pub recipe: Option<RecipeConfig>,
}

/// Everything a run is: what the experiment TOML deserialises into.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// The run seed; every component's seed is derived from it.
    pub seed: u64,
    /// cpu or cuda:N (not part of any key).
    pub device: String,
    pub data: DataConfig,
    pub dynamics: EnsembleConfig,
    pub cvae: CvaeConfig,
    pub rollout: RolloutConfig,
    /// false: the learner trains on D alone (the baseline without model data).
    pub use_buffer: bool,
    pub learner: LearnerConfig,
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig {
            seed: 0,
            device: "cpu".into(),
            data: DataConfig::default(),
            dynamics: EnsembleConfig::default(),
            cvae: CvaeConfig::default(),
            rollout: RolloutConfig::default(),
            use_buffer: true,
            learner: LearnerConfig::default(),
        }
    }
}

/// The run config at `path` with `sets` applied (and `seed`, if given); a relative data path
/// is relative to the config file.
pub fn load_config(path: &Path, sets: &[String], seed: Option<u64>) -> anyhow::Result<RunConfig> {
    let cfg: RunConfig = read_toml(path)?;
    let mut cfg = with_overrides(&cfg, sets)?;
    if let Some(s) = seed {
        cfg.seed = s;
    }
    if let Some(p) = &cfg.data.path
        && p.is_relative()
    {
        cfg.data.path = Some(path.parent().unwrap_or(Path::new(".")).join(p));
    }
    let sources = [
        cfg.data.collect.is_some(),
        cfg.data.path.is_some(),
        cfg.data.recipe.is_some(),
    ];
    if sources.iter().filter(|&&s| s).count() != 1 {
        bail!(
            "{}: [data] needs exactly one of `collect`, `path` or `recipe`",
            path.display()
        );
    }
    cfg.dynamics.validate()?;
    Ok(cfg)
}
