//! Behaviour policies: online SAC in an environment (evaluated checkpoints, the replay
//! buffer) and data collected from a checkpoint's stochastic policy — how D4RL-style
//! medium, medium-replay and expert data are made.

use std::path::Path;

use anyhow::{Context, bail};
use cobimo_check::{Validate, rule};
use cobimo_cql::{
    CheckpointRecord, Cql, CqlConfig, EnvStep, Interaction, OfflineLearner, OnlineConfig,
    pick_medium, train_online,
};
use cobimo_data::write_parquet;
use cobimo_env::Env;
use serde::{Deserialize, Serialize};

/// SAC's hyper-parameters (Haarnoja et al. 2018, as SpinningUp and D4RL's behaviour
/// policies use them): 256-256, lr 3e-4 for actor, critics and temperature, batch 256,
/// γ 0.99, τ 0.005, automatic temperature towards −|A|, no conservative term.
pub fn sac_config() -> CqlConfig {
    CqlConfig {
        hidden: vec![256, 256],
        actor_lr: 3e-4,
        critic_lr: 3e-4,
        alpha_lr: 3e-4,
        cql_weight: 0.0,
        ..Default::default()
    }
}

/// An environment of `cobimo-env` as the online loop sees it.
struct EnvInteraction(Box<dyn Env>);

impl Interaction for EnvInteraction {
    fn id(&self) -> String {
        self.0.id().to_string()
    }
    fn reset(&mut self, seed: Option<u64>) -> Vec<f32> {
        self.0.reset(seed)
    }
    fn step(&mut self, action: &[f32]) -> Result<EnvStep, String> {
        let s = self.0.step(action).map_err(|e| e.to_string())?;
        Ok(EnvStep {
            observation: s.observation,
            reward: s.reward,
            terminated: s.terminated,
            truncated: s.truncated,
        })
    }
    fn action_bounds(&self) -> (Vec<f32>, Vec<f32>) {
        let a = self.0.action_space();
        (a.low.clone(), a.high.clone())
    }
}

/// How a behaviour policy is trained: the online schedule, the evaluation, SAC's config
/// (fields given in a config file override [`sac_config`], not CQL's defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema, Validate)]
#[serde(deny_unknown_fields, default)]
pub struct BehaviourConfig {
    #[garde(dive)]
    pub online: OnlineConfig,
    /// 10 — episodes per checkpoint evaluation.
    #[garde(custom(rule::at_least(1)))]
    pub eval_episodes: usize,
    #[serde(deserialize_with = "sac_with_overrides")]
    #[garde(dive)]
    pub sac: CqlConfig,
}

impl Default for BehaviourConfig {
    fn default() -> Self {
        BehaviourConfig {
            online: OnlineConfig::default(),
            eval_episodes: 10,
            sac: sac_config(),
        }
    }
}

/// A `sac` table as overrides of [`sac_config`] (unknown fields stay errors). Merged as
/// TOML, which keeps a NaN for the checks to name.
fn sac_with_overrides<'de, D: serde::Deserializer<'de>>(d: D) -> Result<CqlConfig, D::Error> {
    use serde::de::Error;
    let given = toml::Value::deserialize(d)?;
    let mut base = toml::Value::try_from(sac_config()).map_err(D::Error::custom)?;
    if let (Some(b), Some(g)) = (base.as_table_mut(), given.as_table()) {
        for (k, v) in g {
            b.insert(k.clone(), v.clone());
        }
    }
    base.try_into().map_err(D::Error::custom)
}

/// The checkpoints of a behaviour run, and D4RL's picks among them.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BehaviourSummary {
    pub env: String,
    pub checkpoints: Vec<CheckpointRecord>,
    /// The best checkpoint's step.
    pub expert: Option<u64>,
    /// The first checkpoint a third of the way from the random return to the expert's.
    pub medium: Option<u64>,
}

/// Trains a behaviour policy for `env` into `out` (`step-N/`, `replay.parquet`,
/// `behaviour.json`), its networks on `device` (`cpu` or `cuda:N`).
pub fn train_behaviour(
    env_id: &str,
    cfg: &BehaviourConfig,
    seed: u64,
    out: &Path,
    device: &str,
) -> anyhow::Result<BehaviourSummary> {
    let env = cobimo_env::make(env_id)?;
    let (od, ad) = (env.observation_space().dim(), env.action_space().dim());
    let mut sac_cfg = cfg.sac.clone();
    if sac_cfg.cql_weight != 0.0 || sac_cfg.with_lagrange {
        bail!(
            "behaviour policies are trained by SAC: cql_weight must stay 0 (and with_lagrange false)"
        );
    }
    if sac_cfg.max_action.is_none() {
        // tanh scaled to the environment's bounds (pendulum's torque is ±2).
        sac_cfg.max_action = Some(env.action_space().high.clone());
    }
    let dev = cobimo_nn::device(device)?;
    let mut sac = Cql::new(od, ad, &sac_cfg, seed, &dev)?;
    std::fs::create_dir_all(out).with_context(|| format!("{}", out.display()))?;
    let episodes = cfg.eval_episodes;
    let eval_seed = 1_000_000 + seed;
    let mut evaluate = |l: &mut dyn OfflineLearner| -> Result<f64, String> {
        let mut policy = |o: &[f32]| -> anyhow::Result<Vec<f32>> { Ok(l.act(o, true)?) };
        cobimo_eval::evaluate(env_id, &mut policy, episodes, eval_seed)
            .map(|e| e.mean_return)
            .map_err(|e| format!("{e:#}"))
    };
    let mut interaction = EnvInteraction(env);
    let run = train_online(
        &mut sac,
        &mut interaction,
        &cfg.online,
        seed,
        out,
        &mut evaluate,
    )?;
    let replay_path = out.join(REPLAY_FILE);
    write_parquet(&run.replay, &replay_path)
        .with_context(|| format!("writing {}", replay_path.display()))?;
    let floor = cobimo_env::reference_scores(env_id).map_or_else(
        || {
            run.checkpoints
                .iter()
                .map(|c| c.mean_return)
                .fold(f64::INFINITY, f64::min)
        },
        |r| r.min,
    );
    let expert = run
        .checkpoints
        .iter()
        .max_by(|a, b| a.mean_return.total_cmp(&b.mean_return))
        .map(|c| c.step);
    let medium = pick_medium(&run.checkpoints, floor, 1.0 / 3.0).map(|c| c.step);
    // Checkpoint folders relative to `out`, so an artifact's summary survives a move.
    let checkpoints = run
        .checkpoints
        .into_iter()
        .map(|mut c| {
            c.dir = c
                .dir
                .strip_prefix(out)
                .map(Path::to_path_buf)
                .unwrap_or(c.dir);
            c
        })
        .collect();
    let summary = BehaviourSummary {
        env: env_id.to_string(),
        checkpoints,
        expert,
        medium,
    };
    let path = out.join(SUMMARY_FILE);
    std::fs::write(&path, serde_json::to_string_pretty(&summary)?)
        .with_context(|| format!("{}", path.display()))?;
    Ok(summary)
}

/// Every transition of the online run, in order.
pub const REPLAY_FILE: &str = "replay.parquet";
/// The checkpoints with their returns, and the medium and expert picks.
pub const SUMMARY_FILE: &str = "behaviour.json";

/// `rows` transitions in `env` from the saved learner in `dir`, sampling its stochastic
/// policy as D4RL's data were collected; the samples come from `seed` (not from the
/// checkpoint's training stream), so the same seed gives the same bytes. `name` goes into
/// the dataset's source.
/// `cobimo data collect`: `policy` is `checkpoint:DIR` (a saved learner, see
/// [`collect_with_checkpoint`]) or a scripted [`cobimo_env::PolicyKind`].
pub fn collect(
    env: &str,
    policy: &str,
    noise: f32,
    steps: usize,
    seed: u64,
) -> anyhow::Result<cobimo_data::Dataset> {
    match policy.strip_prefix("checkpoint:") {
        Some(dir) => collect_with_checkpoint(Path::new(dir), env, policy, noise, steps, seed),
        None => {
            let cfg = cobimo_env::CollectConfig {
                env: env.to_string(),
                policy: policy.parse()?,
                noise,
                steps,
            };
            Ok(cobimo_env::collect(&cfg, seed)?)
        }
    }
}

pub fn collect_with_checkpoint(
    dir: &Path,
    env: &str,
    name: &str,
    noise: f32,
    rows: usize,
    seed: u64,
) -> anyhow::Result<cobimo_data::Dataset> {
    let mut learner = checkpoint_policy(dir, env)?;
    learner.core_mut().rng = rand::SeedableRng::seed_from_u64(cobimo_store::derive_seed(
        seed,
        crate::artifacts::seed_label::BEHAVIOUR,
    ));
    let mut act = |o: &[f32]| learner.act(o, false).map_err(|e| e.to_string());
    Ok(cobimo_env::collect_with(
        env, name, noise, rows, seed, &mut act,
    )?)
}

/// A saved learner as a behaviour policy for `env`: checks that it fits the environment's
/// dimensions. It acts on the CPU: one observation per step is too small a batch for a GPU
/// to pay off.
fn checkpoint_policy(dir: &Path, env: &str) -> anyhow::Result<Box<dyn cobimo_cql::OfflineLearner>> {
    let learner = cobimo_cql::load(dir, &candle_core::Device::Cpu)
        .with_context(|| format!("loading the behaviour checkpoint {}", dir.display()))?;
    let e = cobimo_env::make(env)?;
    let want = (e.observation_space().dim(), e.action_space().dim());
    if learner.dims() != want {
        bail!(
            "checkpoint {} is for {}-dim observations and {}-dim actions; {env} has {} and {}",
            dir.display(),
            learner.dims().0,
            learner.dims().1,
            want.0,
            want.1
        );
    }
    Ok(learner)
}
