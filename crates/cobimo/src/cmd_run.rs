//! `cobimo run CONFIG.toml`: the whole job. Dataset (collected or imported) → four
//! components → buffer → policy → evaluation, every stage an artifact of the store, so a
//! second run makes nothing and a killed run continues where it stopped.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, bail};
use cobimo_cvae::CvaeConfig;
use cobimo_env::CollectConfig;
use cobimo_models::{Direction, EnsembleConfig};
use cobimo_rollout::RolloutConfig;
use cobimo_store::{Artifact, Spec, Store, derive_seed};
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::artifacts::{COLLECT_SCHEMA, DATASET_FILE, dataset_artifact, report, with_overrides};
use crate::cmd_learn::{LearnerConfig, learn_policy, print_eval};
use crate::cmd_rollout::{BufferJob, make_buffer};

/// Where D comes from: a collection recipe or a D4RL-style recipe (made once, kept in the
/// store), or a file.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    pub collect: Option<CollectConfig>,
    pub path: Option<PathBuf>,
    /// random, medium, medium-replay, expert or medium-expert data of an environment, with
    /// the online SAC behaviour run it needs (`crate::recipe`).
    pub recipe: Option<crate::recipe::RecipeConfig>,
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

#[derive(clap::Args)]
pub struct RunCmd {
    /// The experiment (TOML), e.g. experiments/quickstart.toml.
    config: PathBuf,
    /// Override any field: `--set rollout.k1=3 --set learner.steps=1000`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    #[arg(long)]
    seed: Option<u64>,
    /// Print which artifacts are cached and which would be made, and stop.
    #[arg(long)]
    plan: bool,
    /// Also write one JSON line per stage here: stage, key, whether it was made now, its
    /// making time and its manifest's metrics (the learner's per-step metrics are in the
    /// policy's metrics.jsonl).
    #[arg(long)]
    metrics: Option<PathBuf>,
}

pub fn load_config(path: &Path, sets: &[String], seed: Option<u64>) -> anyhow::Result<RunConfig> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
    let cfg: RunConfig = toml::from_str(&text).map_err(|e| {
        anyhow::anyhow!(
            "{}: {}",
            path.display(),
            e.to_string().lines().collect::<Vec<_>>().join(" ")
        )
    })?;
    let mut cfg = with_overrides(&cfg, sets)?;
    if let Some(s) = seed {
        cfg.seed = s;
    }
    // A relative data path is relative to the config file.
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

fn collect_spec(cfg: &RunConfig) -> anyhow::Result<Spec> {
    let recipe = cfg.data.collect.as_ref().expect("checked in load_config");
    Ok(Spec::new(
        "collect",
        COLLECT_SCHEMA,
        recipe,
        derive_seed(cfg.seed, "data"),
    )?)
}

/// The artifact graph of a run, stage by stage: (stage, spec) where the spec is known
/// without making anything upstream. A collected dataset not yet in the store leaves
/// every later key unknown.
fn run_graph(store: &Store, cfg: &RunConfig) -> anyhow::Result<Vec<(String, Option<Spec>)>> {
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
            let (specs, made) = crate::recipe::recipe_stages(store, r, cfg.seed)?;
            stages.extend(specs);
            made
        }
        (None, None, None) => None,
    };
    let dataset = match &file {
        Some(f) => Some(crate::artifacts::dataset_spec(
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
                crate::cmd_train::dynamics_spec(k, d, &cfg.dynamics, cfg.seed)
            } else {
                crate::cmd_train::cvae_spec(k, d, &cfg.cvae, cfg.seed)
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
        (true, Some(d), Some(p)) => Some(crate::cmd_rollout::buffer_spec(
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
        (Some(d), false, _) => Some(crate::cmd_learn::policy_spec(
            &cfg.learner,
            None,
            cfg.seed,
            d,
            None,
        )?),
        (Some(d), true, Some(b)) => Some(crate::cmd_learn::policy_spec(
            &cfg.learner,
            None,
            cfg.seed,
            d,
            Some(b),
        )?),
        _ => None,
    };
    stages.push(("policy".to_string(), policy));
    Ok(stages)
}

/// Prints, for every stage, whether its artifact is in the store or will be made.
fn print_plan(store: &Store, cfg: &RunConfig) -> anyhow::Result<usize> {
    let mut to_make = 0;
    eprintln!("plan:");
    for (stage, spec) in run_graph(store, cfg)? {
        let (state, key) = match &spec {
            Some(s) => match store.lookup(s)? {
                Some(a) => ("cached", a.key().short()),
                None => ("to make", s.key().short()),
            },
            None => ("to make", "(key known once upstream is made)".to_string()),
        };
        to_make += (state == "to make") as usize;
        eprintln!("  {stage:<22} {state:<8} {key}");
    }
    Ok(to_make)
}

/// The dataset file of a run: collected into the store by its recipe, or the given file.
pub fn dataset_file(store: &Store, cfg: &RunConfig) -> anyhow::Result<PathBuf> {
    if let Some(p) = &cfg.data.path {
        return Ok(p.clone());
    }
    if let Some(r) = &cfg.data.recipe {
        return crate::recipe::recipe_dataset(store, r, cfg.seed, &cfg.device);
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
    report("collect", &a, outcome);
    Ok(a.path(DATASET_FILE))
}

impl RunCmd {
    pub fn run(self, root: &Path) -> anyhow::Result<ExitCode> {
        let cfg = load_config(&self.config, &self.sets, self.seed)?;
        let store = Store::open(root)?;
        let to_make = print_plan(&store, &cfg)?;
        if self.plan {
            println!("{}", json!({ "to_make": to_make }));
            return Ok(ExitCode::SUCCESS);
        }
        let started = std::time::Instant::now();
        let existed: std::collections::BTreeSet<cobimo_store::Key> =
            store.list()?.into_iter().map(|m| m.key).collect();
        let file = dataset_file(&store, &cfg)?;
        let data = dataset_artifact(&store, &file)?;
        let buffer = if cfg.use_buffer {
            let job = BufferJob {
                dynamics: cfg.dynamics.clone(),
                cvae: cfg.cvae.clone(),
                rollout: cfg.rollout.clone(),
            };
            Some(make_buffer(&store, &file, &job, cfg.seed, &cfg.device)?)
        } else {
            None
        };
        let policy = learn_policy(
            &store,
            &data,
            buffer.as_ref(),
            &cfg.learner,
            cfg.seed,
            &cfg.device,
            None,
        )?;

        // The summary: score, per-stage wall time (of the making, for cached stages too), keys.
        let m = &policy.manifest.metrics;
        eprintln!();
        print_eval(&m["final"]);
        if let Some(best) = m["best_score"].as_f64() {
            eprintln!("best evaluation during training: {best:.2}");
        }
        let mut stages = vec![("dataset".to_string(), data.clone())];
        for inp in buffer.iter().flat_map(|b| b.manifest.inputs.clone()) {
            if let Some(a) = store.get(&inp)?
                && a.manifest.kind != "dataset"
            {
                let direction = a.manifest.config["direction"].as_str().unwrap_or("");
                stages.push((format!("{} ({direction})", a.manifest.kind), a));
            }
        }
        if let Some(b) = &buffer {
            stages.push(("buffer".to_string(), b.clone()));
        }
        stages.push(("policy".to_string(), policy.clone()));
        for (name, a) in &stages {
            eprintln!(
                "  {name:<22} {}  {:>8.1}s",
                a.key().short(),
                a.manifest.wall_time_s
            );
        }
        eprintln!("run finished in {:.1}s", started.elapsed().as_secs_f64());
        if let Some(path) = &self.metrics {
            let mut text = String::new();
            for (name, a) in &stages {
                let line = json!({
                    "stage": name,
                    "kind": a.manifest.kind,
                    "key": a.key().to_string(),
                    "made_now": !existed.contains(&a.key()),
                    "wall_time_s": a.manifest.wall_time_s,
                    "metrics": a.manifest.metrics,
                });
                text.push_str(&line.to_string());
                text.push('\n');
            }
            cobimo_store::write_atomic(path, |f| std::io::Write::write_all(f, text.as_bytes()))?;
        }
        let keys: serde_json::Map<String, serde_json::Value> = stages
            .iter()
            .map(|(name, a)| (name.clone(), json!(a.key().to_string())))
            .collect();
        let times: serde_json::Map<String, serde_json::Value> = stages
            .iter()
            .map(|(name, a)| (name.clone(), json!(a.manifest.wall_time_s)))
            .collect();
        println!(
            "{}",
            json!({
                "policy": policy.key().to_string(),
                "algo": cfg.learner.algo,
                "keys": keys,
                "stage_seconds": times,
                "score": m["final"]["mean_score"],
                "score_std": m["final"]["std_score"],
                "return": m["final"]["mean_return"],
                "best_score": m["best_score"],
            })
        );
        Ok(ExitCode::SUCCESS)
    }
}
