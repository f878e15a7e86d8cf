//! A run's config: what an experiment TOML deserialises into (every default is its
//! component's: the paper's, else its reference code's, named at each field), read with
//! `--set` overrides and checked before anything runs.

use std::path::{Path, PathBuf};

use cobimo_check::Validate;
use cobimo_cvae::CvaeConfig;
use cobimo_env::CollectConfig;
use cobimo_models::EnsembleConfig;
use cobimo_rollout::RolloutConfig;
use serde::{Deserialize, Serialize};

use crate::overrides::read_config;
use crate::policy::LearnerConfig;
use crate::recipe::RecipeConfig;

/// Where D comes from: a collection recipe or a D4RL-style recipe (made once, kept in the
/// store), or a file.
#[derive(
    Debug, Clone, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema, Validate,
)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    #[garde(dive)]
    pub collect: Option<CollectConfig>,
    /// A dataset file (Parquet, as `data import` writes it); relative to the config file.
    #[garde(custom(one_source(self)))]
    pub path: Option<PathBuf>,
    /// random, medium, medium-replay, expert or medium-expert data of an environment, with
    /// the online SAC behaviour run it needs (`crate::recipe`).
    #[garde(dive)]
    pub recipe: Option<RecipeConfig>,
}

/// Everything a run is: what the experiment TOML deserialises into.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema, Validate)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// The run seed; every component's seed is derived from it.
    #[garde(skip)]
    pub seed: u64,
    /// cpu or cuda:N (not part of any key).
    #[garde(custom(device_name))]
    pub device: String,
    #[garde(dive)]
    pub data: DataConfig,
    #[garde(dive)]
    pub dynamics: EnsembleConfig,
    #[garde(dive)]
    pub cvae: CvaeConfig,
    #[garde(dive)]
    pub rollout: RolloutConfig,
    /// false: the learner trains on D alone (the baseline without model data).
    #[garde(skip)]
    pub use_buffer: bool,
    #[garde(dive)]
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

/// The run config at `path` with `sets` applied (and `seed`, if given), every field's
/// rule checked; a relative data path is relative to the config file.
pub fn load_config(path: &Path, sets: &[String], seed: Option<u64>) -> anyhow::Result<RunConfig> {
    let mut cfg: RunConfig = read_config(path, sets)?;
    if let Some(s) = seed {
        cfg.seed = s;
    }
    if let Some(p) = &cfg.data.path
        && p.is_relative()
    {
        cfg.data.path = Some(path.parent().unwrap_or(Path::new(".")).join(p));
    }
    Ok(cfg)
}

/// `[data]` needs exactly one source.
fn one_source(data: &DataConfig) -> impl FnOnce(&Option<PathBuf>, &()) -> garde::Result + '_ {
    move |_, _| {
        let given = [
            data.collect.is_some(),
            data.path.is_some(),
            data.recipe.is_some(),
        ];
        match given.iter().filter(|&&g| g).count() {
            1 => Ok(()),
            _ => Err(garde::Error::new(
                "[data] needs exactly one of `collect`, `path` or `recipe`",
            )),
        }
    }
}

/// `cpu` or `cuda:N`.
fn device_name(device: &str, _: &()) -> garde::Result {
    let cuda = device == "cuda"
        || device
            .strip_prefix("cuda:")
            .is_some_and(|n| n.parse::<usize>().is_ok());
    if device == "cpu" || cuda {
        Ok(())
    } else {
        Err(garde::Error::new(format!(
            "must be cpu, cuda or cuda:N, got '{device}'"
        )))
    }
}
