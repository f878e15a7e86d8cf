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

use crate::model_based::{
    ComboConfig, Method, Methods, MobileConfig, MopoConfig, PolicyRolloutsConfig,
};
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
    /// false: the learner trains on D alone (the baseline without model data; COBiMO's
    /// method only).
    #[garde(custom(buffer_needs_cobimo(self)))]
    pub use_buffer: bool,
    #[garde(dive)]
    pub learner: LearnerConfig,
    /// cobimo — or a model-based baseline on the same forward ensemble: mopo, mobile,
    /// combo (`crate::model_based`; these train `learner.algo = "cql"`, SAC for MOPO and
    /// MOBILE).
    #[garde(custom(method_fits_learner(self)))]
    pub method: Method,
    /// When and how much the model-based methods roll the learner's policy out.
    #[garde(dive)]
    pub policy_rollouts: PolicyRolloutsConfig,
    #[garde(dive)]
    pub mopo: MopoConfig,
    #[garde(dive)]
    pub mobile: MobileConfig,
    #[garde(dive)]
    pub combo: ComboConfig,
}

impl RunConfig {
    /// The model-based methods' settings.
    pub fn methods(&self) -> Methods<'_> {
        Methods {
            schedule: &self.policy_rollouts,
            mopo: &self.mopo,
            mobile: &self.mobile,
            combo: &self.combo,
        }
    }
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
            method: Method::Cobimo,
            policy_rollouts: PolicyRolloutsConfig::default(),
            mopo: MopoConfig::default(),
            mobile: MobileConfig::default(),
            combo: ComboConfig::default(),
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

/// `use_buffer = false` is COBiMO's baseline; the model-based methods always use a model.
fn buffer_needs_cobimo(cfg: &RunConfig) -> impl FnOnce(&bool, &()) -> garde::Result + '_ {
    move |&use_buffer, _| {
        if !use_buffer && cfg.method.is_model_based() {
            return Err(garde::Error::new(format!(
                "method = \"{}\" trains on its own model rollouts; use_buffer = false applies to method = \"cobimo\" only",
                cfg.method.as_str()
            )));
        }
        Ok(())
    }
}

/// The model-based methods train SAC or CQL, both `learner.algo = "cql"`.
fn method_fits_learner(cfg: &RunConfig) -> impl FnOnce(&Method, &()) -> garde::Result + '_ {
    move |method, _| {
        if method.is_model_based() && cfg.learner.algo != cobimo_cql::Algo::Cql {
            return Err(garde::Error::new(format!(
                "{} trains SAC or CQL: it needs learner.algo = \"cql\", not \"{}\"",
                method.as_str(),
                cfg.learner.algo
            )));
        }
        Ok(())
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
