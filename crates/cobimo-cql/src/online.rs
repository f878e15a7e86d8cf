//! Online off-policy training in an environment the caller supplies (this crate does not
//! depend on the environments): how D4RL made the behaviour policies of its medium and
//! expert datasets, with SAC — [`Cql`](crate::Cql) with `cql_weight = 0`, or any learner of
//! the trait. Every environment step is stored in a replay [`Dataset`] (the medium-replay
//! data is its first rows), one gradient step follows each environment step once
//! `update_after` steps are stored, and every `checkpoint_every` steps the policy is
//! evaluated by the caller's hook and saved, so that a "medium" (about a third of the
//! expert's return) and an "expert" checkpoint can be picked afterwards.
//!
//! Defaults are SpinningUp's SAC (the reference D4RL's behaviour policies follow): 10 000
//! uniform-random actions first, updates from step 1000, one update per step.

use std::path::{Path, PathBuf};

use cobimo_check::{Validate, rule};
use cobimo_data::{Dataset, DatasetMeta};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::error::{LearnError, Result};
use crate::learner::OfflineLearner;
use crate::registry::save;
use crate::sampler::UnionSampler;

/// What one environment step returns.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvStep {
    pub observation: Vec<f32>,
    pub reward: f32,
    pub terminated: bool,
    pub truncated: bool,
}

/// The environment, as the online loop needs it.
pub trait Interaction {
    /// The environment id (recorded in the replay's metadata).
    fn id(&self) -> String;
    fn reset(&mut self, seed: Option<u64>) -> Vec<f32>;
    fn step(&mut self, action: &[f32]) -> std::result::Result<EnvStep, String>;
    /// Per-dimension action bounds (low, high), for the uniform warm-up actions.
    fn action_bounds(&self) -> (Vec<f32>, Vec<f32>);
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema, Validate)]
#[serde(deny_unknown_fields, default)]
pub struct OnlineConfig {
    /// Environment steps.
    #[garde(custom(rule::at_least(1)))]
    pub steps: u64,
    /// 10 000 — uniform-random actions before the policy acts (SpinningUp's SAC).
    #[garde(skip)]
    pub start_steps: u64,
    /// 1000 — stored steps before the first update (SpinningUp).
    #[garde(skip)]
    pub update_after: u64,
    /// 10 000 — evaluate and save the policy this often (and at the end).
    #[garde(custom(rule::at_least(1)))]
    pub checkpoint_every: u64,
}

impl Default for OnlineConfig {
    fn default() -> Self {
        OnlineConfig {
            steps: 1_000_000,
            start_steps: 10_000,
            update_after: 1000,
            checkpoint_every: 10_000,
        }
    }
}

/// One saved policy: its environment step and evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointRecord {
    pub step: u64,
    pub mean_return: f64,
    /// The saved learner (`learner.safetensors`, `learner.json`).
    pub dir: PathBuf,
}

/// What an online run leaves: every transition, and the checkpoints in order.
pub struct OnlineRun {
    pub replay: Dataset,
    pub checkpoints: Vec<CheckpointRecord>,
}

/// Trains `learner` online for `cfg.steps` environment steps from `env.reset(Some(seed))`,
/// saving checkpoints under `out/step-N/`. `evaluate` returns the policy's mean return.
pub fn train_online(
    learner: &mut dyn OfflineLearner,
    env: &mut dyn Interaction,
    cfg: &OnlineConfig,
    seed: u64,
    out: &Path,
    evaluate: &mut dyn FnMut(&mut dyn OfflineLearner) -> std::result::Result<f64, String>,
) -> Result<OnlineRun> {
    if cfg.steps == 0 || cfg.checkpoint_every == 0 {
        return Err(LearnError::Config {
            field: if cfg.steps == 0 {
                "steps"
            } else {
                "checkpoint_every"
            }
            .into(),
            what: "must be at least 1".into(),
        });
    }
    let (od, ad) = learner.dims();
    let (low, high) = env.action_bounds();
    if low.len() != ad {
        return Err(LearnError::Dims(format!(
            "the environment has {}-dim actions, the learner {ad}",
            low.len()
        )));
    }
    let device = learner.core().device.clone();
    let mut replay = Dataset::empty(DatasetMeta::new(
        &env.id(),
        od,
        ad,
        &format!("online:steps={},seed={seed}", cfg.steps),
    ));
    let (mut episode, mut step) = (Vec::new(), Vec::new());
    let (mut ep, mut t_ep) = (0i64, 0i64);
    let mut obs = env.reset(Some(seed));
    if obs.len() != od {
        return Err(LearnError::Dims(format!(
            "the environment has {}-dim observations, the learner {od}",
            obs.len()
        )));
    }
    let mut checkpoints = Vec::new();
    for t in 1..=cfg.steps {
        let a: Vec<f32> = if t <= cfg.start_steps {
            let rng = learner.rng();
            low.iter()
                .zip(&high)
                .map(|(&lo, &hi)| rng.random_range(lo..=hi))
                .collect()
        } else {
            learner.act(&obs, false)?
        };
        let s = env.step(&a).map_err(LearnError::Eval)?;
        let timeout = s.truncated && !s.terminated;
        replay.push(&obs, &a, s.reward, &s.observation, s.terminated, timeout);
        episode.push(ep);
        step.push(t_ep);
        t_ep += 1;
        obs = if s.terminated || s.truncated {
            ep += 1;
            t_ep = 0;
            env.reset(None)
        } else {
            s.observation
        };
        if t >= cfg.update_after {
            let sampler = UnionSampler::new(&replay, None, None, &device)?;
            let batch = sampler.sample(learner.batch_size(), learner.rng())?;
            learner.update(&batch)?;
        }
        if t % cfg.checkpoint_every == 0 || t == cfg.steps {
            let mean_return = evaluate(learner).map_err(LearnError::Eval)?;
            let dir = out.join(format!("step-{t}"));
            std::fs::create_dir_all(&dir).map_err(|source| LearnError::Io {
                path: dir.clone(),
                source,
            })?;
            save(learner, &dir)?;
            let record = CheckpointRecord {
                step: t,
                mean_return,
                dir,
            };
            let json = serde_json::to_string_pretty(&record).expect("serialisable");
            let path = record.dir.join("eval.json");
            std::fs::write(&path, json).map_err(|source| LearnError::Io { path, source })?;
            tracing::info!("online step {t}: mean return {mean_return:.2}");
            checkpoints.push(record);
        }
    }
    replay.episode = Some(episode);
    replay.step = Some(step);
    Ok(OnlineRun {
        replay,
        checkpoints,
    })
}

/// The checkpoint D4RL would call "medium": the first whose return reaches `fraction` (a
/// third) of the best checkpoint's, measured from `floor` (the random policy's return).
pub fn pick_medium(
    checkpoints: &[CheckpointRecord],
    floor: f64,
    fraction: f64,
) -> Option<&CheckpointRecord> {
    let best = checkpoints
        .iter()
        .map(|c| c.mean_return)
        .fold(f64::NEG_INFINITY, f64::max);
    let target = floor + fraction * (best - floor);
    checkpoints.iter().find(|c| c.mean_return >= target)
}
