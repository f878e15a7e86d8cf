//! D4RL's dataset kinds as store recipes (`[data.recipe]` in a run config): random, medium,
//! medium-replay, expert and medium-expert, each made once. A recipe with a behaviour
//! policy has two artifacts: the `behaviour` run (online SAC checkpoints and the replay,
//! keyed by environment, schedule, SAC config and seed, so every kind of one environment
//! shares it) and the `recipe` dataset made from it.
//!
//! As D4RL defines the kinds: random — a uniform policy; medium — the stochastic policy of
//! the checkpoint a third of the way from the random return to the expert's; expert — the
//! best checkpoint's; medium-replay — the replay buffer up to the medium checkpoint;
//! medium-expert — medium and expert data concatenated.

use anyhow::{Context, bail};
use cobimo_check::{Validate, rule};
use cobimo_data::{Dataset, read_parquet};
use cobimo_store::{Artifact, Spec, Store, derive_seed};
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::artifacts::{ArtifactKind, DATASET_FILE, log_outcome, seed_label};
use crate::behaviour::{
    BehaviourConfig, BehaviourSummary, REPLAY_FILE, SUMMARY_FILE, collect_with_checkpoint,
    train_behaviour,
};

/// 2: online SAC's actor step by a host pass.
pub const BEHAVIOUR_SCHEMA: u32 = 2;
pub const RECIPE_SCHEMA: u32 = 1;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum DatasetKind {
    Random,
    Medium,
    MediumReplay,
    Expert,
    MediumExpert,
}

/// A D4RL-style dataset recipe.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema, Validate)]
#[serde(deny_unknown_fields)]
pub struct RecipeConfig {
    /// The environment id (`hopper`, `walker2d`, `halfcheetah`, …).
    #[garde(custom(cobimo_env::check_id))]
    pub env: String,
    /// D4RL's dataset kind: which checkpoints of the behaviour run collect the rows.
    #[garde(skip)]
    pub kind: DatasetKind,
    /// Transitions per collecting policy (D4RL: 1M; medium-expert holds twice this;
    /// medium-replay holds what the replay had up to the medium checkpoint).
    #[garde(custom(rule::at_least(1)))]
    pub rows: usize,
    /// How the behaviour policy is trained (not used by `random`).
    #[serde(default)]
    #[garde(dive)]
    pub behaviour: BehaviourConfig,
    /// The behaviour run's seed; unset, the run's own. D4RL trains one behaviour policy per
    /// environment: a grid over seeds that fixes this shares one behaviour run and collects
    /// each seed's rows from it (the rows still differ per seed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[garde(skip)]
    pub behaviour_seed: Option<u64>,
}

/// The behaviour run's spec (keyed by environment, schedule, SAC config and seed).
pub fn behaviour_spec(recipe: &RecipeConfig, seed: u64) -> anyhow::Result<Spec> {
    Ok(Spec::new(
        ArtifactKind::Behaviour.as_str(),
        BEHAVIOUR_SCHEMA,
        &json!({ "env": recipe.env, "behaviour": recipe.behaviour }),
        derive_seed(recipe.behaviour_seed.unwrap_or(seed), seed_label::BEHAVIOUR),
    )?)
}

/// The recipe dataset's spec; `behaviour` is the behaviour artifact's key (none for random).
pub fn recipe_spec(
    recipe: &RecipeConfig,
    seed: u64,
    behaviour: Option<cobimo_store::Key>,
) -> anyhow::Result<Spec> {
    let spec = Spec::new(
        ArtifactKind::Recipe.as_str(),
        RECIPE_SCHEMA,
        &json!({ "env": recipe.env, "kind": recipe.kind, "rows": recipe.rows }),
        derive_seed(seed, seed_label::DATA),
    )?;
    Ok(match behaviour {
        Some(k) => spec.input(k),
        None => spec,
    })
}

/// The behaviour run of a recipe, trained or fetched (on `device`, not part of its key).
pub fn make_behaviour(
    store: &Store,
    recipe: &RecipeConfig,
    seed: u64,
    device: &str,
) -> anyhow::Result<Artifact> {
    let spec = behaviour_spec(recipe, seed)?;
    let train_seed = spec.seed;
    let (a, outcome) = store.get_or_make(&spec, |dir| -> anyhow::Result<serde_json::Value> {
        let s = train_behaviour(&recipe.env, &recipe.behaviour, train_seed, dir, device)?;
        Ok(json!({ "expert": s.expert, "medium": s.medium, "checkpoints": s.checkpoints.len() }))
    })?;
    log_outcome("behaviour", &a, outcome);
    Ok(a)
}

/// The rows of one checkpoint's stochastic policy (seeded from `seed`).
fn collect_from(
    behaviour: &Artifact,
    env: &str,
    step: u64,
    rows: usize,
    seed: u64,
) -> anyhow::Result<Dataset> {
    collect_with_checkpoint(
        &behaviour.dir.join(format!("step-{step}")),
        env,
        &format!("checkpoint:step-{step}"),
        0.0,
        rows,
        seed,
    )
}

/// Rows `a` then rows `b`, episodes renumbered so that `b`'s follow `a`'s.
fn concat(mut a: Dataset, b: Dataset) -> anyhow::Result<Dataset> {
    let shift = a
        .episode
        .as_ref()
        .and_then(|e| e.last())
        .map_or(0, |l| l + 1);
    a.observations.extend(b.observations);
    a.actions.extend(b.actions);
    a.next_observations.extend(b.next_observations);
    a.rewards.extend(b.rewards);
    a.terminals.extend(b.terminals);
    a.timeouts.extend(b.timeouts);
    if let (Some(ea), Some(eb)) = (a.episode.as_mut(), b.episode) {
        ea.extend(eb.into_iter().map(|e| e + shift));
    }
    if let (Some(sa), Some(sb)) = (a.step.as_mut(), b.step) {
        sa.extend(sb);
    }
    for (name, col) in b.extra {
        match (a.extra.get_mut(&name), col) {
            (
                Some(cobimo_data::Column::F32 { values, .. }),
                cobimo_data::Column::F32 { values: more, .. },
            ) => values.extend(more),
            _ => bail!("medium-expert: column '{name}' differs between the two parts"),
        }
    }
    a.validate()?;
    Ok(a)
}

/// The recipe's dataset, made into the store once from its behaviour run (none for
/// random).
pub fn make_recipe(
    store: &Store,
    recipe: &RecipeConfig,
    seed: u64,
    behaviour: Option<&Artifact>,
) -> anyhow::Result<Artifact> {
    let spec = recipe_spec(recipe, seed, behaviour.map(|a| a.key()))?;
    let data_seed = spec.seed;
    let (a, outcome) = store.get_or_make(&spec, |dir| -> anyhow::Result<serde_json::Value> {
        let ds = make_kind(recipe, behaviour, data_seed)?;
        cobimo_data::write_parquet(&ds, &dir.join(DATASET_FILE))?;
        Ok(json!({ "rows": ds.len(), "episodes": ds.episodes().len() }))
    })?;
    log_outcome("recipe", &a, outcome);
    Ok(a)
}

fn make_kind(recipe: &RecipeConfig, b: Option<&Artifact>, seed: u64) -> anyhow::Result<Dataset> {
    let mut ds = make_rows(recipe, b, seed)?;
    let kind = serde_json::to_value(recipe.kind)?;
    ds.meta.source = format!("recipe:{}", kind.as_str().unwrap_or(""));
    // The replay's metadata knows no reference scores for native tasks; every kind gets them.
    if let Some(r) = cobimo_env::reference_scores(&recipe.env) {
        ds.meta.ref_min_score = Some(r.min);
        ds.meta.ref_max_score = Some(r.max);
    }
    Ok(ds)
}

/// The rows of a recipe's kind.
fn make_rows(recipe: &RecipeConfig, b: Option<&Artifact>, seed: u64) -> anyhow::Result<Dataset> {
    let env = &recipe.env;
    let Some(b) = b else {
        let cfg = cobimo_env::CollectConfig {
            env: env.clone(),
            policy: cobimo_env::PolicyKind::Random,
            noise: 0.0,
            steps: recipe.rows,
        };
        return Ok(cobimo_env::collect(&cfg, seed)?);
    };
    let path = b.path(SUMMARY_FILE);
    let summary: BehaviourSummary = serde_json::from_str(
        &std::fs::read_to_string(&path).with_context(|| format!("{}", path.display()))?,
    )
    .with_context(|| format!("{}", path.display()))?;
    let pick = |which: Option<u64>, name: &str| {
        which.with_context(|| {
            format!(
                "{env}: no {name} checkpoint among the behaviour run's {} (train longer: \
                 data.recipe.behaviour.online.steps)",
                summary.checkpoints.len()
            )
        })
    };
    Ok(match recipe.kind {
        DatasetKind::Random => unreachable!("handled above"),
        DatasetKind::Medium => {
            collect_from(b, env, pick(summary.medium, "medium")?, recipe.rows, seed)?
        }
        DatasetKind::Expert => {
            collect_from(b, env, pick(summary.expert, "expert")?, recipe.rows, seed)?
        }
        DatasetKind::MediumExpert => {
            let m = collect_from(b, env, pick(summary.medium, "medium")?, recipe.rows, seed)?;
            let e = collect_from(
                b,
                env,
                pick(summary.expert, "expert")?,
                recipe.rows,
                derive_seed(seed, seed_label::EXPERT),
            )?;
            concat(m, e)?
        }
        DatasetKind::MediumReplay => {
            let medium = pick(summary.medium, "medium")? as usize;
            let replay = read_parquet(&b.path(REPLAY_FILE))?;
            let rows: Vec<usize> = (0..medium.min(replay.len())).collect();
            replay.take(&rows)
        }
    })
}
