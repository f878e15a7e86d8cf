//! `cobimo learn` and `cobimo eval`: an offline learner on D ∪ B into the store, with
//! checkpoints that survive a kill, JSON-lines metrics and evaluation in the environment.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, bail};
use candle_core::Device;
use cobimo_cql::{Cql, CqlConfig, UnionSampler};
use cobimo_eval::Evaluation;
use cobimo_store::{Artifact, Spec, Store, derive_seed};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::artifacts::{POLICY_SCHEMA, dataset_artifact, report, table_file, with_overrides};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Algo {
    Cql,
}

/// The learner stage of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerConfig {
    pub algo: Algo,
    /// Gradient steps (1M at paper scale, CQL).
    pub steps: usize,
    /// None: uniform over D ∪ B (Algorithm 1); Some(f): that fraction of real rows per batch.
    pub real_ratio: Option<f64>,
    /// Evaluate every this many steps (0: only at the end), with `eval_episodes` episodes.
    pub eval_every: usize,
    pub eval_episodes: usize,
    /// Not part of the artifact key: they do not change the result.
    pub checkpoint_every: usize,
    pub log_every: usize,
    pub cql: CqlConfig,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        LearnerConfig {
            algo: Algo::Cql,
            steps: 1_000_000,
            real_ratio: None,
            eval_every: 0,
            eval_episodes: 10,
            checkpoint_every: 5_000,
            log_every: 1_000,
            cql: CqlConfig::default(),
        }
    }
}

#[derive(clap::Args)]
pub struct LearnCmd {
    #[arg(long, value_enum, default_value = "cql")]
    algo: Algo,
    /// The dataset D.
    #[arg(long)]
    data: PathBuf,
    /// A model buffer B to add to D.
    #[arg(long)]
    buffer: Option<PathBuf>,
    #[arg(long)]
    steps: Option<usize>,
    #[command(flatten)]
    stage: crate::artifacts::StageArgs,
    /// Environment to evaluate in (default: the dataset's).
    #[arg(long)]
    env: Option<String>,
}

impl LearnCmd {
    pub fn run(self, root: &Path) -> anyhow::Result<ExitCode> {
        let store = Store::open(root)?;
        let mut cfg = LearnerConfig {
            algo: self.algo,
            ..Default::default()
        };
        if let Some(s) = self.steps {
            cfg.steps = s;
        }
        let cfg: LearnerConfig = with_overrides(&cfg, &self.stage.sets)?;
        let data = dataset_artifact(&store, &self.data)?;
        let buffer = self
            .buffer
            .as_deref()
            .map(|b| dataset_artifact(&store, b))
            .transpose()?;
        let policy = learn_policy(
            &store,
            &data,
            buffer.as_ref(),
            &cfg,
            self.stage.seed,
            &self.stage.device,
            self.env.as_deref(),
        )?;
        print_eval(&policy.manifest.metrics["final"]);
        println!("{}", policy.key());
        Ok(ExitCode::SUCCESS)
    }
}

pub fn print_eval(e: &Value) {
    if e.is_null() {
        return;
    }
    let f = |v: &Value| {
        v.as_f64()
            .map(|x| format!("{x:.2}"))
            .unwrap_or_else(|| "-".into())
    };
    eprintln!(
        "evaluation on {}: return {} ± {}, normalised score {} ± {} ({} episodes)",
        e["env"].as_str().unwrap_or("?"),
        f(&e["mean_return"]),
        f(&e["std_return"]),
        f(&e["mean_score"]),
        f(&e["std_score"]),
        e["episodes"]
    );
}

/// Evaluates a CQL policy (deterministic actions) in `env`.
fn evaluate(cql: &mut Cql, env: &str, episodes: usize, seed: u64) -> anyhow::Result<Evaluation> {
    let mut policy = |o: &[f32]| -> anyhow::Result<Vec<f32>> { Ok(cql.act(o, true)?) };
    cobimo_eval::evaluate(env, &mut policy, episodes, seed)
}

fn eval_env(env: &str) -> Option<String> {
    if cobimo_env::make(env).is_ok() {
        Some(env.to_string())
    } else {
        tracing::warn!(
            "environment '{env}' is not available in this build: the policy is trained but not evaluated"
        );
        None
    }
}

/// Trains (or fetches, or resumes) a policy on D ∪ B. Checkpoints go to
/// `<store>/.checkpoints/<key>/`, so a killed run continues from its last one and ends with
/// the same weights as an uninterrupted run.
pub fn learn_policy(
    store: &Store,
    data: &Artifact,
    buffer: Option<&Artifact>,
    cfg: &LearnerConfig,
    seed: u64,
    device: &str,
    env: Option<&str>,
) -> anyhow::Result<Artifact> {
    let lseed = derive_seed(seed, "learner");
    let mut keyed = serde_json::to_value(cfg)?;
    for field in ["checkpoint_every", "log_every"] {
        keyed.as_object_mut().expect("a struct").remove(field);
    }
    let mut spec = Spec::new(
        "policy",
        POLICY_SCHEMA,
        &json!({ "learner": keyed, "eval_env": env }),
        lseed,
    )?
    .input(data.key());
    if let Some(b) = buffer {
        spec = spec.input(b.key());
    }
    let key = spec.key();
    let dev = cobimo_nn::device(device)?;
    let (artifact, outcome) = store
        .get_or_make(&spec, |dir| -> anyhow::Result<Value> {
            let d = cobimo_data::read_parquet(&table_file(data))?;
            let b = buffer
                .map(|b| cobimo_data::read_parquet(&table_file(b)))
                .transpose()?;
            let env = eval_env(env.unwrap_or(&d.meta.env));
            train(
                store,
                &key.to_string(),
                &d,
                b.as_ref(),
                cfg,
                lseed,
                &dev,
                env.as_deref(),
                dir,
            )
        })
        .context("training the policy")?;
    report("policy", &artifact, outcome);
    Ok(artifact)
}

#[allow(clippy::too_many_arguments)]
fn train(
    store: &Store,
    key: &str,
    d: &cobimo_data::Dataset,
    b: Option<&cobimo_data::Dataset>,
    cfg: &LearnerConfig,
    seed: u64,
    dev: &Device,
    env: Option<&str>,
    out: &Path,
) -> anyhow::Result<Value> {
    let sampler = UnionSampler::new(d, b, cfg.real_ratio, dev)?;
    let mut cql_cfg = cfg.cql.clone();
    if cql_cfg.max_action.is_none() {
        // The largest |action| of the data per dimension, at least 1 (D4RL's bounds).
        let ad = d.act_dim();
        let mut m = vec![1f32; ad];
        for a in d.actions.chunks_exact(ad) {
            for j in 0..ad {
                m[j] = m[j].max(a[j].abs());
            }
        }
        cql_cfg.max_action = Some(m);
    }
    let ckpt = store.root().join(".checkpoints").join(key);
    std::fs::create_dir_all(&ckpt).with_context(|| format!("{}", ckpt.display()))?;
    let metrics_path = ckpt.join("metrics.jsonl");
    let latest = ckpt.join("latest");
    let mut cql = match std::fs::read_to_string(&latest) {
        Ok(name) => {
            let c = Cql::load(&ckpt.join(name.trim()), dev)?;
            tracing::info!(
                "resuming the learner from its checkpoint at step {}",
                c.steps()
            );
            c
        }
        Err(_) => Cql::new(d.obs_dim(), d.act_dim(), &cql_cfg, seed, dev)?,
    };
    // Metrics logged after the checkpoint belong to the lost part of the run.
    let kept: Vec<String> = std::fs::read_to_string(&metrics_path)
        .unwrap_or_default()
        .lines()
        .filter(|l| {
            serde_json::from_str::<Value>(l)
                .ok()
                .and_then(|v| v["step"].as_u64())
                .is_some_and(|s| s <= cql.steps())
        })
        .map(String::from)
        .collect();
    let mut log = std::fs::File::create(&metrics_path)?;
    for l in &kept {
        writeln!(log, "{l}")?;
    }
    let eval_seed = derive_seed(seed, "eval") % 1_000_000;
    let (mut best, mut t0, mut last) = (None::<f64>, Instant::now(), cql.steps());
    while (cql.steps() as usize) < cfg.steps {
        let batch = sampler.sample(cql_cfg.batch_size, cql.rng())?;
        let mut m = cql.update(&batch)?;
        let step = cql.steps();
        if step % cfg.log_every.max(1) as u64 == 0 || step as usize == cfg.steps {
            let rate = (step - last) as f64 / t0.elapsed().as_secs_f64();
            (t0, last) = (Instant::now(), step);
            m.insert("steps_per_s".into(), rate);
            let mut line = json!({ "step": step });
            line.as_object_mut()
                .unwrap()
                .extend(m.into_iter().map(|(k, v)| (k, json!(v))));
            if cfg.eval_every > 0
                && step % cfg.eval_every as u64 == 0
                && let Some(env) = env
            {
                let e = evaluate(&mut cql, env, cfg.eval_episodes, eval_seed)?;
                line["eval_return"] = json!(e.mean_return);
                line["eval_score"] = json!(e.mean_score);
                best = Some(
                    best.map_or(e.mean_score.unwrap_or(e.mean_return), |b: f64| {
                        b.max(e.mean_score.unwrap_or(e.mean_return))
                    }),
                );
            }
            writeln!(log, "{line}")?;
            tracing::info!(
                "learner step {step}/{}: q1 {:.3}, cql penalty {:.3}, {rate:.1} steps/s",
                cfg.steps,
                line["q1"].as_f64().unwrap_or(f64::NAN),
                line["cql_penalty1"].as_f64().unwrap_or(f64::NAN)
            );
        }
        if step % cfg.checkpoint_every.max(1) as u64 == 0 && (step as usize) < cfg.steps {
            let name = format!("step-{step}");
            let dir = ckpt.join(&name);
            std::fs::create_dir_all(&dir)?;
            cql.save(&dir)?;
            cobimo_store::write_atomic(&latest, |f| f.write_all(name.as_bytes()))?;
            log.sync_all()?;
            for e in std::fs::read_dir(&ckpt)?.flatten() {
                let n = e.file_name().to_string_lossy().to_string();
                if n.starts_with("step-") && n != name {
                    let _ = std::fs::remove_dir_all(e.path());
                }
            }
        }
    }
    drop(log);
    if cql.steps() as usize != cfg.steps {
        bail!(
            "the checkpoint is at step {}, past the {} steps asked for",
            cql.steps(),
            cfg.steps
        );
    }
    cql.save(out)?;
    std::fs::copy(&metrics_path, out.join("metrics.jsonl"))?;
    let final_eval = match env {
        Some(env) => serde_json::to_value(evaluate(&mut cql, env, cfg.eval_episodes, eval_seed)?)?,
        None => Value::Null,
    };
    let summary = json!({ "steps": cfg.steps, "final": final_eval, "best_score": best });
    std::fs::write(
        out.join("summary.json"),
        serde_json::to_string_pretty(&summary)?,
    )?;
    let _ = std::fs::remove_dir_all(&ckpt);
    Ok(summary)
}

#[derive(clap::Args)]
pub struct EvalCmd {
    /// A policy artifact key (or prefix), or a folder with cql.json and cql.safetensors.
    policy: String,
    #[arg(long)]
    env: String,
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long)]
    json: bool,
}

impl EvalCmd {
    pub fn run(self, root: &Path) -> anyhow::Result<ExitCode> {
        let dir = if Path::new(&self.policy).join("cql.json").exists() {
            PathBuf::from(&self.policy)
        } else {
            let store = Store::open(root)?;
            let key = crate::cmd_store::resolve(&store, &self.policy)?;
            store
                .get(&key)?
                .with_context(|| format!("no artifact {key}"))?
                .dir
        };
        let mut cql = Cql::load(&dir, &Device::Cpu)?;
        let e = evaluate(&mut cql, &self.env, self.episodes, self.seed)?;
        if self.json {
            println!("{}", serde_json::to_string_pretty(&e)?);
        } else {
            print_eval(&serde_json::to_value(&e)?);
        }
        Ok(ExitCode::SUCCESS)
    }
}
