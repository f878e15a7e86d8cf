//! A whole run over the store: dataset (collected, made by a recipe or imported) → four
//! components → buffer → policy → evaluation, every stage an artifact, so a second run
//! makes nothing and a killed run continues where it stopped.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;

use anyhow::Context;
use cobimo_cql::Algo;
use cobimo_models::Direction;
use cobimo_store::{Artifact, Key, Spec, Store, derive_seed};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::artifacts::{
    ArtifactKind, COLLECT_SCHEMA, DATASET_FILE, dataset_artifact, dataset_spec, log_outcome,
    seed_label,
};
use crate::buffer::{BufferJob, buffer_spec, make_buffer};
use crate::components::{cvae_spec, dynamics_spec};
use crate::config::RunConfig;
use crate::policy::{learn_policy, policy_spec};
use crate::recipe::{Stages, recipe_dataset, recipe_stages};

fn collect_spec(cfg: &RunConfig) -> anyhow::Result<Spec> {
    let recipe = cfg.data.collect.as_ref().expect("checked in load_config");
    Ok(Spec::new(
        ArtifactKind::Collect.as_str(),
        COLLECT_SCHEMA,
        recipe,
        derive_seed(cfg.seed, seed_label::DATA),
    )?)
}

/// The artifact graph of a run, stage by stage: (stage, spec) where the spec is known
/// without making anything upstream. A collected dataset not yet in the store leaves
/// every later key unknown.
pub fn stages(store: &Store, cfg: &RunConfig) -> anyhow::Result<Stages> {
    let mut stages = Vec::new();
    let file = match (&cfg.data.collect, &cfg.data.path, &cfg.data.recipe) {
        (Some(_), ..) => {
            let spec = collect_spec(cfg)?;
            let made = store.lookup(&spec)?.map(|a| a.path(DATASET_FILE));
            stages.push(("collect".to_string(), Some(spec)));
            made
        }
        (None, Some(p), _) => Some(p.clone()),
        (None, None, Some(r)) => {
            let (specs, made) = recipe_stages(store, r, cfg.seed)?;
            stages.extend(specs);
            made
        }
        (None, None, None) => None,
    };
    let dataset = match &file {
        Some(f) => Some(dataset_spec(
            &std::fs::read(f).with_context(|| format!("{}", f.display()))?,
        )?),
        None => None,
    };
    let data_key = dataset.as_ref().map(Spec::key);
    stages.push(("dataset".to_string(), dataset));
    let mut parts = Vec::new();
    for (name, spec) in [
        ("dynamics (forward)", Direction::Forward, true),
        ("dynamics (backward)", Direction::Backward, true),
        ("cvae (forward)", Direction::Forward, false),
        ("cvae (backward)", Direction::Backward, false),
    ]
    .map(|(name, d, dynamics)| {
        let spec = data_key.map(|k| {
            if dynamics {
                dynamics_spec(k, d, &cfg.dynamics, cfg.seed)
            } else {
                cvae_spec(k, d, &cfg.cvae, cfg.seed)
            }
        });
        (name, spec)
    }) {
        let spec = spec.transpose()?;
        parts.push(spec.as_ref().map(Spec::key));
        if cfg.use_buffer {
            stages.push((name.to_string(), spec));
        }
    }
    let buffer = match (
        cfg.use_buffer,
        data_key,
        parts.iter().copied().collect::<Option<Vec<_>>>(),
    ) {
        (true, Some(d), Some(p)) => Some(buffer_spec(
            &cfg.rollout,
            cfg.seed,
            d,
            [p[0], p[1], p[2], p[3]],
        )?),
        _ => None,
    };
    let buffer_key = buffer.as_ref().map(Spec::key);
    if cfg.use_buffer {
        stages.push(("buffer".to_string(), buffer));
    }
    let policy = match (data_key, cfg.use_buffer, buffer_key) {
        (Some(d), false, _) => Some(policy_spec(&cfg.learner, None, cfg.seed, d, None)?),
        (Some(d), true, Some(b)) => Some(policy_spec(&cfg.learner, None, cfg.seed, d, Some(b))?),
        _ => None,
    };
    stages.push(("policy".to_string(), policy));
    Ok(stages)
}

/// The dataset file of a run: collected into the store by its recipe, or the given file.
pub fn dataset_file(store: &Store, cfg: &RunConfig) -> anyhow::Result<PathBuf> {
    if let Some(p) = &cfg.data.path {
        return Ok(p.clone());
    }
    if let Some(r) = &cfg.data.recipe {
        return recipe_dataset(store, r, cfg.seed, &cfg.device);
    }
    let recipe = cfg.data.collect.as_ref().expect("checked in load_config");
    let spec = collect_spec(cfg)?;
    let seed = spec.seed;
    let (a, outcome): (Artifact, _) =
        store.get_or_make(&spec, |dir| -> anyhow::Result<serde_json::Value> {
            let ds = cobimo_env::collect(recipe, seed)?;
            cobimo_data::write_parquet(&ds, &dir.join(DATASET_FILE))?;
            Ok(json!({ "rows": ds.len(), "episodes": ds.episodes().len() }))
        })?;
    log_outcome("collect", &a, outcome);
    Ok(a.path(DATASET_FILE))
}

/// One stage of a plan: whether its artifact is in the store, and its key where known
/// without making anything upstream.
#[derive(Debug, Clone)]
pub struct PlanRow {
    pub stage: String,
    pub cached: bool,
    pub key: Option<Key>,
}

/// For every stage of the run, whether its artifact is in the store or will be made.
pub fn plan(store: &Store, cfg: &RunConfig) -> anyhow::Result<Vec<PlanRow>> {
    let mut rows = Vec::new();
    for (stage, spec) in stages(store, cfg)? {
        let row = match &spec {
            Some(s) => match store.lookup(s)? {
                Some(a) => PlanRow {
                    stage,
                    cached: true,
                    key: Some(a.key()),
                },
                None => PlanRow {
                    stage,
                    cached: false,
                    key: Some(s.key()),
                },
            },
            None => PlanRow {
                stage,
                cached: false,
                key: None,
            },
        };
        rows.push(row);
    }
    Ok(rows)
}

/// What a finished run reports, the last line `cobimo run` prints (fields in the order the
/// line has always had: by name).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSummary {
    pub algo: Algo,
    pub best_score: Option<f64>,
    /// Stage name → artifact key.
    pub keys: BTreeMap<String, String>,
    pub policy: String,
    #[serde(rename = "return")]
    pub mean_return: Option<f64>,
    pub score: Option<f64>,
    pub score_std: Option<f64>,
    /// Stage name → the seconds its making took (when it was made, for cached stages too).
    pub stage_seconds: BTreeMap<String, f64>,
}

/// One stage of a finished run: its artifact, and whether this run made it.
#[derive(Debug, Clone)]
pub struct StageRecord {
    pub name: String,
    pub artifact: Artifact,
    pub made_now: bool,
}

/// A finished run: the policy, every stage in order, the summary.
#[derive(Debug, Clone)]
pub struct Finished {
    pub policy: Artifact,
    pub stages: Vec<StageRecord>,
    pub summary: RunSummary,
}

impl Finished {
    /// One JSON line per stage: stage, kind, key, whether it was made now, its making time
    /// and its manifest's metrics.
    pub fn stage_lines(&self) -> String {
        let mut text = String::new();
        for s in &self.stages {
            let line = json!({
                "stage": s.name,
                "kind": s.artifact.manifest.kind,
                "key": s.artifact.key().to_string(),
                "made_now": s.made_now,
                "wall_time_s": s.artifact.manifest.wall_time_s,
                "metrics": s.artifact.manifest.metrics,
            });
            text.push_str(&line.to_string());
            text.push('\n');
        }
        text
    }
}

/// Runs every stage of `cfg` (making what the store lacks).
pub fn run(store: &Store, cfg: &RunConfig) -> anyhow::Result<Finished> {
    let existed: BTreeSet<Key> = store.list()?.into_iter().map(|m| m.key).collect();
    let file = dataset_file(store, cfg)?;
    let data = dataset_artifact(store, &file)?;
    let buffer = if cfg.use_buffer {
        let job = BufferJob {
            dynamics: cfg.dynamics.clone(),
            cvae: cfg.cvae.clone(),
            rollout: cfg.rollout.clone(),
        };
        Some(make_buffer(store, &data, &job, cfg.seed, &cfg.device)?)
    } else {
        None
    };
    let policy = learn_policy(
        store,
        &data,
        buffer.as_ref(),
        &cfg.learner,
        cfg.seed,
        &cfg.device,
        None,
    )?;
    let mut stages = vec![("dataset".to_string(), data.clone())];
    for inp in buffer.iter().flat_map(|b| b.manifest.inputs.clone()) {
        if let Some(a) = store.get(&inp)?
            && ArtifactKind::of(&a) != Some(ArtifactKind::Dataset)
        {
            let direction = a.manifest.config["direction"].as_str().unwrap_or("");
            stages.push((format!("{} ({direction})", a.manifest.kind), a));
        }
    }
    if let Some(b) = &buffer {
        stages.push(("buffer".to_string(), b.clone()));
    }
    stages.push(("policy".to_string(), policy.clone()));
    let m = &policy.manifest.metrics;
    let summary = RunSummary {
        algo: cfg.learner.algo,
        best_score: m["best_score"].as_f64(),
        keys: stages
            .iter()
            .map(|(name, a)| (name.clone(), a.key().to_string()))
            .collect(),
        policy: policy.key().to_string(),
        mean_return: m["final"]["mean_return"].as_f64(),
        score: m["final"]["mean_score"].as_f64(),
        score_std: m["final"]["std_score"].as_f64(),
        stage_seconds: stages
            .iter()
            .map(|(name, a)| (name.clone(), a.manifest.wall_time_s))
            .collect(),
    };
    let stages = stages
        .into_iter()
        .map(|(name, artifact)| StageRecord {
            made_now: !existed.contains(&artifact.key()),
            name,
            artifact,
        })
        .collect();
    Ok(Finished {
        policy,
        stages,
        summary,
    })
}

/// The final evaluation of a finished run's policy (null where it was not evaluated).
pub fn final_eval(f: &Finished) -> &Value {
    &f.policy.manifest.metrics["final"]
}
