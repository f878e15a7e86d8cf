//! `cobimo learn` and `cobimo eval`: an offline learner on D ∪ B into the store, with
//! checkpoints that survive a kill, JSON-lines metrics and evaluation in the environment.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use candle_core::Device;

use anyhow::Context;
use cobimo_cql::{
    Algo, BcConfig, BcqConfig, BearConfig, CqlConfig, EvalPoint, IqlConfig, LoopConfig,
    OfflineLearner, Td3BcConfig, UnionSampler,
};
use cobimo_eval::Evaluation;
use cobimo_store::{Artifact, Spec, Store, derive_seed};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::artifacts::{POLICY_SCHEMA, dataset_artifact, report, table_file, with_overrides};

/// The learner stage of a run: which algorithm, how long, how it samples D ∪ B, and each
/// algorithm's own config (only the chosen one enters the artifact key).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerConfig {
    pub algo: Algo,
    /// Gradient steps (1M at paper scale, CQL).
    pub steps: usize,
    /// None: uniform over D ∪ B (Algorithm 1 adds B to D; the paper's setting); Some(f):
    /// that fraction of real rows in every batch. The peers fix it: ROMI 0.9 real on
    /// MuJoCo and 0.5–0.7 on maze2d, CABI 0.7, MOPO and COMBO 0.05 and 0.5.
    pub real_ratio: Option<f64>,
    /// Evaluate every this many steps (0: only at the end), with `eval_episodes` episodes.
    pub eval_every: usize,
    pub eval_episodes: usize,
    /// Not part of the artifact key: they do not change the result.
    pub checkpoint_every: usize,
    pub log_every: usize,
    pub cql: CqlConfig,
    pub bcq: BcqConfig,
    pub bear: BearConfig,
    pub bc: BcConfig,
    pub td3bc: Td3BcConfig,
    pub iql: IqlConfig,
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
            bcq: BcqConfig::default(),
            bear: BearConfig::default(),
            bc: BcConfig::default(),
            td3bc: Td3BcConfig::default(),
            iql: IqlConfig::default(),
        }
    }
}

impl LearnerConfig {
    /// The chosen algorithm's config as JSON.
    fn algo_config(&self) -> Value {
        match self.algo {
            Algo::Cql => serde_json::to_value(&self.cql),
            Algo::Bcq => serde_json::to_value(&self.bcq),
            Algo::Bear => serde_json::to_value(&self.bear),
            Algo::Bc => serde_json::to_value(&self.bc),
            Algo::Td3Bc => serde_json::to_value(&self.td3bc),
            Algo::Iql => serde_json::to_value(&self.iql),
        }
        .expect("serialisable")
    }

    /// What determines the result: everything but logging, checkpointing and the
    /// algorithms not chosen.
    fn keyed(&self) -> Value {
        let mut v = serde_json::to_value(self).expect("serialisable");
        let obj = v.as_object_mut().expect("a struct");
        for field in ["checkpoint_every", "log_every"] {
            obj.remove(field);
        }
        for algo in Algo::ALL {
            if algo != self.algo {
                obj.remove(algo.as_str());
            }
        }
        v
    }
}

fn parse_algo(s: &str) -> Result<Algo, String> {
    serde_json::from_value(Value::String(s.into())).map_err(|_| {
        let names: Vec<_> = Algo::ALL.iter().map(|a| a.as_str()).collect();
        format!("unknown algorithm '{s}' (one of {})", names.join(", "))
    })
}

#[derive(clap::Args)]
pub struct LearnCmd {
    /// cql, bcq, bear, bc, td3bc or iql (default: cql).
    #[arg(long, value_parser = parse_algo)]
    algo: Option<Algo>,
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
        let mut cfg = LearnerConfig::default();
        if let Some(a) = self.algo {
            cfg.algo = a;
        }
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

/// Evaluates a policy (deterministic actions) in `env`.
fn evaluate(
    learner: &mut dyn OfflineLearner,
    env: &str,
    episodes: usize,
    seed: u64,
) -> anyhow::Result<Evaluation> {
    let mut policy = |o: &[f32]| -> anyhow::Result<Vec<f32>> { Ok(learner.act(o, true)?) };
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

/// The policy's spec: the learner config (what changes the result), the evaluation
/// environment, the derived seed, the dataset and the buffer.
pub fn policy_spec(
    cfg: &LearnerConfig,
    env: Option<&str>,
    seed: u64,
    data: cobimo_store::Key,
    buffer: Option<cobimo_store::Key>,
) -> anyhow::Result<Spec> {
    let mut spec = Spec::new(
        "policy",
        POLICY_SCHEMA,
        &json!({ "learner": cfg.keyed(), "eval_env": env }),
        derive_seed(seed, "learner"),
    )?
    .input(data);
    if let Some(b) = buffer {
        spec = spec.input(b);
    }
    Ok(spec)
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
    let spec = policy_spec(cfg, env, seed, data.key(), buffer.map(|b| b.key()))?;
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

/// The largest |action| of the data per dimension, at least 1 (D4RL's bounds).
fn data_max_action(d: &cobimo_data::Dataset) -> Vec<f32> {
    let ad = d.act_dim();
    let mut m = vec![1f32; ad];
    for a in d.actions.chunks_exact(ad) {
        for j in 0..ad {
            m[j] = m[j].max(a[j].abs());
        }
    }
    m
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
    let mut algo_cfg = cfg.algo_config();
    if algo_cfg["max_action"].is_null() {
        algo_cfg["max_action"] = json!(data_max_action(d));
    }
    // What TD3+BC and IQL fit on the training data, and IQL's decay over the whole run.
    if algo_cfg["normalize_states"] == json!(true) && algo_cfg["state_norm"].is_null() {
        algo_cfg["state_norm"] = serde_json::to_value(sampler.state_norm())?;
    }
    if cfg.algo == Algo::Iql && algo_cfg["actor_lr_decay_steps"].is_null() {
        algo_cfg["actor_lr_decay_steps"] = json!(cfg.steps);
    }
    let work = store.root().join(".checkpoints").join(key);
    let eval_seed = derive_seed(seed, "eval") % 1_000_000;
    let episodes = cfg.eval_episodes;
    let mut hook = |l: &mut dyn OfflineLearner| -> Result<EvalPoint, String> {
        let env = env.expect("hooked only with an environment");
        let e = evaluate(l, env, episodes, eval_seed).map_err(|e| format!("{e:#}"))?;
        Ok(EvalPoint {
            mean_return: e.mean_return,
            mean_score: e.mean_score,
        })
    };
    let loop_cfg = LoopConfig {
        steps: cfg.steps as u64,
        log_every: cfg.log_every as u64,
        eval_every: cfg.eval_every as u64,
        checkpoint_every: cfg.checkpoint_every as u64,
    };
    let fresh = || cobimo_cql::build(cfg.algo, d.obs_dim(), d.act_dim(), &algo_cfg, seed, dev);
    let hook = env
        .is_some()
        .then_some(&mut hook as &mut cobimo_cql::EvalHook);
    let started = std::time::Instant::now();
    let mut trained = cobimo_cql::train(fresh, &sampler, &loop_cfg, &work, hook)?;
    // This process's updates (a resumed run counts only its own), evaluations included.
    let made = (cfg.steps as u64).saturating_sub(trained.resumed_from.unwrap_or(0));
    let updates_per_s = made as f64 / started.elapsed().as_secs_f64();
    let learner = trained.learner.as_mut();
    cobimo_cql::save(learner, out)?;
    std::fs::copy(&trained.metrics, out.join("metrics.jsonl"))?;
    let final_eval = match env {
        Some(env) => serde_json::to_value(evaluate(learner, env, cfg.eval_episodes, eval_seed)?)?,
        None => Value::Null,
    };
    let summary = json!({
        "algo": cfg.algo,
        "steps": cfg.steps,
        "updates_per_s": updates_per_s,
        "final": final_eval,
        "best_score": trained.best,
    });
    std::fs::write(
        out.join("summary.json"),
        serde_json::to_string_pretty(&summary)?,
    )?;
    let _ = std::fs::remove_dir_all(&work);
    Ok(summary)
}

#[derive(clap::Args)]
pub struct EvalCmd {
    /// A policy artifact key (or prefix), or a folder with learner.json and
    /// learner.safetensors.
    policy: String,
    #[arg(long)]
    env: String,
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long)]
    json: bool,
    /// Where the policy's network runs: cpu or cuda:N (one observation per step: the CPU
    /// is usually the faster).
    #[arg(long, default_value = "cpu")]
    device: String,
}

impl EvalCmd {
    pub fn run(self, root: &Path) -> anyhow::Result<ExitCode> {
        let dir = if Path::new(&self.policy).join(cobimo_cql::META_FILE).exists() {
            PathBuf::from(&self.policy)
        } else {
            let store = Store::open(root)?;
            let key = crate::cmd_store::resolve(&store, &self.policy)?;
            store
                .get(&key)?
                .with_context(|| format!("no artifact {key}"))?
                .dir
        };
        let mut learner = cobimo_cql::load(&dir, &cobimo_nn::device(&self.device)?)?;
        let e = evaluate(learner.as_mut(), &self.env, self.episodes, self.seed)?;
        if self.json {
            println!("{}", serde_json::to_string_pretty(&e)?);
        } else {
            print_eval(&serde_json::to_value(&e)?);
        }
        Ok(ExitCode::SUCCESS)
    }
}
