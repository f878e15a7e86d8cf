//! A whole run over the store: dataset (collected, made by a recipe or imported) → four
//! components → buffer → policy → evaluation, every stage an artifact, so a second run
//! makes nothing and a killed run continues where it stopped. One list of stages
//! ([`stage_list`]) drives both the plan and the run.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::PathBuf;

use anyhow::Context;
use cobimo_cql::{Algo, LineHook};
use cobimo_data::Direction;
use cobimo_store::{Artifact, Key, Spec, Store, derive_seed};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::artifacts::{
    ArtifactKind, COLLECT_SCHEMA, DATASET_FILE, dataset_artifact, dataset_artifact_from,
    dataset_spec, log_outcome, seed_label,
};
use crate::buffer::{ComponentArtifacts, buffer_from, buffer_spec, data_buffer, data_buffer_spec};
use crate::components::{cvae_spec, dynamics_spec, train_cvae, train_dynamics};
use crate::config::RunConfig;
use crate::model_based::{Method, Resolved};
use crate::policy::{ModelData, check_env_dims, learn, model_based_spec, policy_spec};
use crate::recipe::{DatasetKind, behaviour_spec, make_behaviour, make_recipe, recipe_spec};
use cobimo_rollout::BufferSource;

fn collect_spec(cfg: &RunConfig) -> anyhow::Result<Spec> {
    let recipe = cfg.data.collect.as_ref().expect("checked in load_config");
    Ok(Spec::new(
        ArtifactKind::Collect.as_str(),
        COLLECT_SCHEMA,
        recipe,
        derive_seed(cfg.seed, seed_label::DATA),
    )?)
}

/// One stage of a run. [`stage_list`] is the one list of them that both [`plan`] (each
/// stage's spec from the keys upstream) and [`run`] (each stage's artifact from the
/// artifacts upstream) walk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Stage {
    /// `[data.collect]`: the dataset collected in the environment.
    Collect,
    /// `[data.recipe]` (but random): the online SAC behaviour run.
    Behaviour,
    /// `[data.recipe]`: the D4RL-style dataset.
    Recipe,
    /// The dataset D by its content (a file given, or the source stage's).
    Dataset,
    Dynamics(Direction),
    Cvae(Direction),
    Buffer,
    Policy,
}

impl Stage {
    /// "dynamics (forward)", "buffer", …: the stage's name in plans, summaries and tables.
    pub fn name(self) -> String {
        match self {
            Stage::Collect => "collect".into(),
            Stage::Behaviour => "behaviour".into(),
            Stage::Recipe => "recipe".into(),
            Stage::Dataset => "dataset".into(),
            Stage::Dynamics(d) => format!("dynamics ({})", d.as_str()),
            Stage::Cvae(d) => format!("cvae ({})", d.as_str()),
            Stage::Buffer => "buffer".into(),
            Stage::Policy => "policy".into(),
        }
    }

    /// Whether the stage makes the dataset's source (not part of a run's summary, which
    /// starts at the dataset).
    pub fn is_source(self) -> bool {
        matches!(self, Stage::Collect | Stage::Behaviour | Stage::Recipe)
    }
}

/// A lookup for planning: a damaged artifact is one the run will remake (its maker moves it
/// aside), so the plan counts it as missing instead of stopping.
fn present(found: cobimo_store::Result<Option<Artifact>>) -> anyhow::Result<Option<Artifact>> {
    match found {
        Err(e) if e.is_damage() => {
            tracing::warn!("{e}: it will be made again");
            Ok(None)
        }
        other => Ok(other?),
    }
}

/// The stages of `cfg`, in the order a run makes them.
pub fn stage_list(cfg: &RunConfig) -> Vec<Stage> {
    let mut list = Vec::new();
    if cfg.data.collect.is_some() {
        list.push(Stage::Collect);
    } else if let (None, Some(r)) = (&cfg.data.path, &cfg.data.recipe) {
        if r.kind != DatasetKind::Random {
            list.push(Stage::Behaviour);
        }
        list.push(Stage::Recipe);
    }
    list.push(Stage::Dataset);
    if cfg.method.is_model_based() {
        list.push(Stage::Dynamics(Direction::Forward));
    } else if cfg.use_buffer && !cfg.rollout.source.is_rollouts() {
        list.push(Stage::Buffer);
    } else if cfg.use_buffer {
        for d in [Direction::Forward, Direction::Backward] {
            list.push(Stage::Dynamics(d));
        }
        for d in [Direction::Forward, Direction::Backward] {
            list.push(Stage::Cvae(d));
        }
        list.push(Stage::Buffer);
    }
    list.push(Stage::Policy);
    list
}

/// The stage that made the dataset's file, if any.
fn source_of(list: &[Stage]) -> Option<Stage> {
    list.iter()
        .copied()
        .find(|s| matches!(s, Stage::Collect | Stage::Recipe))
}

/// The four components' stages, in the order a buffer's spec takes them.
const COMPONENTS: [Stage; 4] = [
    Stage::Dynamics(Direction::Forward),
    Stage::Dynamics(Direction::Backward),
    Stage::Cvae(Direction::Forward),
    Stage::Cvae(Direction::Backward),
];

/// A stage's spec from the keys of the stages before it (none where one of those is not
/// known without making it).
fn stage_spec(
    store: &Store,
    cfg: &RunConfig,
    stage: Stage,
    keys: &HashMap<Stage, Key>,
    source: Option<Stage>,
) -> anyhow::Result<Option<Spec>> {
    let recipe = || {
        cfg.data
            .recipe
            .as_ref()
            .expect("a recipe stage has a recipe")
    };
    let data = keys.get(&Stage::Dataset).copied();
    Ok(match stage {
        Stage::Collect => Some(collect_spec(cfg)?),
        Stage::Behaviour => Some(behaviour_spec(recipe(), cfg.seed)?),
        Stage::Recipe => match (recipe().kind, keys.get(&Stage::Behaviour)) {
            (DatasetKind::Random, _) => Some(recipe_spec(recipe(), cfg.seed, None)?),
            (_, Some(b)) => Some(recipe_spec(recipe(), cfg.seed, Some(*b))?),
            (_, None) => None,
        },
        Stage::Dataset => {
            let file = match (&cfg.data.path, source.and_then(|s| keys.get(&s))) {
                (Some(p), _) => Some(p.clone()),
                (None, Some(k)) => present(store.get(k))?.map(|a| a.path(DATASET_FILE)),
                (None, None) => None,
            };
            match file {
                Some(f) => Some(dataset_spec(
                    &std::fs::read(&f).with_context(|| format!("{}", f.display()))?,
                )?),
                None => None,
            }
        }
        Stage::Dynamics(d) => data
            .map(|k| dynamics_spec(k, d, &cfg.dynamics, cfg.seed))
            .transpose()?,
        Stage::Cvae(d) => data
            .map(|k| cvae_spec(k, d, &cfg.cvae, cfg.seed))
            .transpose()?,
        Stage::Buffer if !cfg.rollout.source.is_rollouts() => data
            .map(|d| data_buffer_spec(&cfg.rollout, cfg.seed, d))
            .transpose()?,
        Stage::Buffer => match (data, COMPONENTS.map(|c| keys.get(&c).copied())) {
            (Some(d), [Some(a), Some(b), Some(c), Some(e)]) => {
                Some(buffer_spec(&cfg.rollout, cfg.seed, d, [a, b, c, e])?)
            }
            _ => None,
        },
        Stage::Policy if cfg.method.is_model_based() => {
            match (data, keys.get(&Stage::Dynamics(Direction::Forward))) {
                (Some(d), Some(f)) => {
                    let method = resolved_method(cfg)?.expect("a model-based method");
                    Some(model_based_spec(&method, &cfg.learner, cfg.seed, d, *f)?)
                }
                _ => None,
            }
        }
        Stage::Policy => match (data, cfg.use_buffer, keys.get(&Stage::Buffer)) {
            (Some(d), false, _) => Some(policy_spec(&cfg.learner, None, cfg.seed, d, None)?),
            (Some(d), true, Some(b)) => {
                Some(policy_spec(&cfg.learner, None, cfg.seed, d, Some(*b))?)
            }
            _ => None,
        },
    })
}

/// A stage's artifact, made or fetched, from the artifacts of the stages before it.
fn make_stage(
    store: &Store,
    cfg: &RunConfig,
    stage: Stage,
    made: &HashMap<Stage, Artifact>,
    source: Option<Stage>,
    on_line: Option<&mut LineHook>,
) -> anyhow::Result<Artifact> {
    let recipe = || {
        cfg.data
            .recipe
            .as_ref()
            .expect("a recipe stage has a recipe")
    };
    let upstream = |s: Stage| {
        made.get(&s)
            .expect("stage_list orders every stage's inputs first")
    };
    let (seed, device) = (cfg.seed, cfg.device.as_str());
    Ok(match stage {
        Stage::Collect => {
            let collect = cfg.data.collect.as_ref().expect("checked in load_config");
            let spec = collect_spec(cfg)?;
            let data_seed = spec.seed;
            let (a, outcome) = store.get_or_make(&spec, |dir| -> anyhow::Result<Value> {
                let ds = cobimo_env::collect(collect, data_seed)?;
                cobimo_data::write_parquet(&ds, &dir.join(DATASET_FILE))?;
                Ok(json!({ "rows": ds.len(), "episodes": ds.episodes().len() }))
            })?;
            log_outcome("collect", &a, outcome);
            a
        }
        Stage::Behaviour => make_behaviour(store, recipe(), seed, device)?,
        Stage::Recipe => make_recipe(store, recipe(), seed, made.get(&Stage::Behaviour))?,
        Stage::Dataset => match (&cfg.data.path, source) {
            (Some(p), _) => dataset_artifact(store, p)?,
            (None, Some(s)) => {
                let from = upstream(s);
                dataset_artifact_from(store, &from.path(DATASET_FILE), Some(from))?
            }
            (None, None) => unreachable!("load_config requires a data source"),
        },
        Stage::Dynamics(d) => train_dynamics(
            store,
            upstream(Stage::Dataset),
            d,
            &cfg.dynamics,
            seed,
            device,
        )?,
        Stage::Cvae(d) => train_cvae(store, upstream(Stage::Dataset), d, &cfg.cvae, seed, device)?,
        Stage::Buffer if !cfg.rollout.source.is_rollouts() => {
            data_buffer(store, upstream(Stage::Dataset), &cfg.rollout, seed)?
        }
        Stage::Buffer => {
            let [a, b, c, e] = COMPONENTS.map(|s| upstream(s).clone());
            let parts = ComponentArtifacts {
                forward_model: a,
                backward_model: b,
                forward_policy: c,
                backward_policy: e,
            };
            buffer_from(
                store,
                upstream(Stage::Dataset),
                &parts,
                &cfg.rollout,
                seed,
                device,
            )?
        }
        Stage::Policy => {
            let method = resolved_method(cfg)?;
            let model = match (&method, made.get(&Stage::Buffer)) {
                (Some(m), _) => ModelData::Rollouts {
                    method: m,
                    dynamics: upstream(Stage::Dynamics(Direction::Forward)),
                },
                (None, Some(b)) => ModelData::Buffer(b),
                (None, None) => ModelData::None,
            };
            learn(
                store,
                upstream(Stage::Dataset),
                model,
                &cfg.learner,
                seed,
                device,
                None,
                on_line,
            )?
        }
    })
}

/// The name a model-based method's per-task defaults are looked up by: a recipe's
/// `<env>-<kind>` (`hopper-medium`), else the data's environment id (`hopper-medium-v2`
/// from a D4RL file).
fn task_name(cfg: &RunConfig) -> anyhow::Result<String> {
    if let (None, Some(r)) = (&cfg.data.path, &cfg.data.recipe) {
        let kind = serde_json::to_value(r.kind)?;
        return Ok(format!("{}-{}", r.env, kind.as_str().unwrap_or_default()));
    }
    if let Some(c) = &cfg.data.collect {
        return Ok(c.env.clone());
    }
    let path = cfg
        .data
        .path
        .as_ref()
        .expect("load_config requires a data source");
    Ok(cobimo_data::read_parquet_meta(path)?.0.env)
}

/// The run's model-based method with its defaults resolved for the task; none for COBiMO.
fn resolved_method(cfg: &RunConfig) -> anyhow::Result<Option<Resolved>> {
    if !cfg.method.is_model_based() {
        return Ok(None);
    }
    Ok(Resolved::new(cfg.method, &cfg.methods(), &task_name(cfg)?))
}

/// What can be known wrong once the dataset is there, before hours of training: a buffer
/// this machine cannot hold, simulator rewards or steps asked of a task without a simulator, an
/// evaluation environment of other dimensions than the data.
fn preflight(cfg: &RunConfig, dataset: &Artifact) -> anyhow::Result<()> {
    let (meta, rows) = cobimo_data::read_parquet_meta(&dataset.path(DATASET_FILE))?;
    if cfg.use_buffer && !cfg.method.is_model_based() {
        cobimo_rollout::check_buffer_fits(&cfg.rollout, rows, meta.obs_dim, meta.act_dim)
            .map_err(anyhow::Error::msg)?;
        crate::buffer::reward_simulator(&cfg.rollout, &meta.env)?;
        crate::buffer::forward_simulator(&cfg.rollout, &meta.env)?;
        if cfg.rollout.source == BufferSource::Behaviour {
            crate::buffer::behaviour_simulator(&meta.env)?;
            anyhow::ensure!(
                cobimo_env::recipe_of(&meta.env, &meta.source).is_some(),
                "rollout.source = \"behaviour\" replays the policy that collected D, and this \
                 dataset was not collected by cobimo (its source is '{}'): use [data.collect]",
                meta.source
            );
        }
    }
    check_env_dims(&meta.env, meta.obs_dim, meta.act_dim)
}

/// The dataset file of a run: made into the store by its source stages, or the given file.
pub fn dataset_file(store: &Store, cfg: &RunConfig) -> anyhow::Result<PathBuf> {
    if let Some(p) = &cfg.data.path {
        return Ok(p.clone());
    }
    let list = stage_list(cfg);
    let source = source_of(&list);
    let mut made = HashMap::new();
    for stage in list.into_iter().filter(|s| s.is_source()) {
        let a = make_stage(store, cfg, stage, &made, source, None)?;
        made.insert(stage, a);
    }
    let s = source.expect("load_config requires a data source");
    Ok(made[&s].path(DATASET_FILE))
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
    let list = stage_list(cfg);
    let source = source_of(&list);
    let mut keys = HashMap::new();
    let mut rows = Vec::new();
    for stage in list {
        let spec = stage_spec(store, cfg, stage, &keys, source)?;
        let cached = match &spec {
            Some(s) => present(store.lookup(s))?.is_some(),
            None => false,
        };
        // Keys follow from specs, but the dataset's is its content's: `stage_spec` knows it
        // only once its source is in the store.
        if let Some(s) = &spec {
            keys.insert(stage, s.key());
        }
        rows.push(PlanRow {
            stage: stage.name(),
            cached,
            key: spec.as_ref().map(Spec::key),
        });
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
    /// COBiMO or the model-based baseline the run trained (`cobimo` in run folders from
    /// before the field).
    #[serde(default)]
    pub method: Method,
    pub policy: String,
    #[serde(rename = "return")]
    pub mean_return: Option<f64>,
    pub score: Option<f64>,
    pub score_std: Option<f64>,
    /// Stage name → the seconds its making took (when it was made, for cached stages too).
    pub stage_seconds: BTreeMap<String, f64>,
}

impl RunSummary {
    /// What trained the policy, for tables: the learner (`cql`, `td3bc`, …) for COBiMO, else
    /// the method and its learner (`mopo (sac)`, `combo (cql)`).
    pub fn learner_label(&self) -> String {
        match self.method {
            Method::Cobimo => self.algo.to_string(),
            Method::Mopo | Method::Mobile => format!("{} (sac)", self.method.as_str()),
            Method::Combo => format!("{} ({})", self.method.as_str(), self.algo),
        }
    }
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
    run_with_lines(store, cfg, None)
}

/// As [`run`], with each metrics line of the learner passed to `on_line` as it is written
/// (a live view: [`crate::runs::LiveFolder`]); a policy fetched from the store sends none.
pub fn run_with_lines(
    store: &Store,
    cfg: &RunConfig,
    mut on_line: Option<&mut LineHook>,
) -> anyhow::Result<Finished> {
    let existed: BTreeSet<Key> = store.list()?.into_iter().map(|m| m.key).collect();
    let list = stage_list(cfg);
    let source = source_of(&list);
    let mut made = HashMap::new();
    let mut records = Vec::new();
    for stage in list {
        let artifact = make_stage(store, cfg, stage, &made, source, on_line.as_deref_mut())?;
        if stage == Stage::Dataset {
            preflight(cfg, &artifact)?;
        }
        if !stage.is_source() {
            records.push(StageRecord {
                name: stage.name(),
                made_now: !existed.contains(&artifact.key()),
                artifact: artifact.clone(),
            });
        }
        made.insert(stage, artifact);
    }
    let policy = made
        .remove(&Stage::Policy)
        .expect("every run ends in a policy");
    let m = &policy.manifest.metrics;
    let summary = RunSummary {
        algo: cfg.learner.algo,
        method: cfg.method,
        best_score: m["best_score"].as_f64(),
        keys: records
            .iter()
            .map(|r| (r.name.clone(), r.artifact.key().to_string()))
            .collect(),
        policy: policy.key().to_string(),
        mean_return: m["final"]["mean_return"].as_f64(),
        score: m["final"]["mean_score"].as_f64(),
        score_std: m["final"]["std_score"].as_f64(),
        stage_seconds: records
            .iter()
            .map(|r| (r.name.clone(), r.artifact.manifest.wall_time_s))
            .collect(),
    };
    Ok(Finished {
        policy,
        stages: records,
        summary,
    })
}

/// The final evaluation of a finished run's policy (null where it was not evaluated).
pub fn final_eval(f: &Finished) -> &Value {
    &f.policy.manifest.metrics["final"]
}
