//! The policy stage: an offline learner on D ∪ B into the store, with checkpoints that
//! survive a kill, JSON-lines metrics and evaluation in the environment.

use std::path::Path;

use candle_core::Device;

use anyhow::{Context, bail};
use cobimo_check::{Validate, rule};
use cobimo_cql::{
    Algo, AlgoConfig, BcConfig, BcqConfig, BearConfig, CosineLr, CqlConfig, EvalPoint, IqlConfig,
    LineHook, LoopConfig, OfflineLearner, PeriodicRollouts, Td3BcConfig, UnionSampler,
};
use cobimo_eval::Evaluation;
use cobimo_store::{Artifact, Spec, Store, derive_seed};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::artifacts::{ArtifactKind, POLICY_SCHEMA, log_outcome, seed_label, table_file};
use crate::model_based::{Method, Resolved};

/// The learner stage of a run: which algorithm, how long, how it samples D ∪ B, and each
/// algorithm's own config (only the chosen one enters the artifact key).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema, Validate)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerConfig {
    /// cql — the offline learner: cql, bcq, bear, bc, td3bc or iql (the paper pairs CQL
    /// with locomotion and BCQ with the mazes).
    #[garde(skip)]
    pub algo: Algo,
    /// Gradient steps (1M at paper scale, CQL).
    #[garde(custom(rule::at_least(1)))]
    pub steps: usize,
    /// None: the learner's seed (its initial weights and its stream of minibatches) is
    /// derived from the run seed; Some(s): from `s` instead, with the dataset, components,
    /// buffer and evaluation episodes still the run seed's. Varies the learner alone over
    /// one set of components (in the key only when set).
    #[garde(skip)]
    pub seed: Option<u64>,
    /// None: uniform over D ∪ B (Algorithm 1 adds B to D; the paper's setting); Some(f):
    /// that fraction of real rows in every batch. The peers fix it: ROMI 0.9 real on
    /// MuJoCo and 0.5–0.7 on maze2d, CABI 0.7, MOPO and COMBO 0.05 and 0.5.
    #[garde(inner(custom(rule::fraction)))]
    pub real_ratio: Option<f64>,
    /// Evaluate every this many steps (0: only at the end), with `eval_episodes` episodes.
    #[garde(skip)]
    pub eval_every: usize,
    /// 10 — episodes per evaluation (D4RL's).
    #[garde(custom(rule::at_least(1)))]
    pub eval_episodes: usize,
    /// Checkpoint every this many steps, so a killed run resumes (not part of the
    /// artifact key, as it does not change the result).
    #[garde(skip)]
    pub checkpoint_every: usize,
    /// Metrics line every this many steps (not part of the key).
    #[garde(custom(rule::at_least(1)))]
    pub log_every: usize,
    #[garde(dive)]
    pub cql: CqlConfig,
    #[garde(dive)]
    pub bcq: BcqConfig,
    #[garde(dive)]
    pub bear: BearConfig,
    #[garde(dive)]
    pub bc: BcConfig,
    #[garde(dive)]
    pub td3bc: Td3BcConfig,
    #[garde(dive)]
    pub iql: IqlConfig,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        LearnerConfig {
            algo: Algo::Cql,
            steps: 1_000_000,
            seed: None,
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
    /// The chosen algorithm's config.
    pub fn algo_config(&self) -> AlgoConfig {
        match self.algo {
            Algo::Cql => AlgoConfig::Cql(self.cql.clone()),
            Algo::Bcq => AlgoConfig::Bcq(self.bcq.clone()),
            Algo::Bear => AlgoConfig::Bear(self.bear.clone()),
            Algo::Bc => AlgoConfig::Bc(self.bc.clone()),
            Algo::Td3Bc => AlgoConfig::Td3Bc(self.td3bc.clone()),
            Algo::Iql => AlgoConfig::Iql(self.iql.clone()),
        }
    }

    /// What determines the result: everything but logging, checkpointing and the
    /// algorithms not chosen.
    fn keyed(&self) -> Value {
        let mut v = serde_json::to_value(self).expect("serialisable");
        let obj = v.as_object_mut().expect("a struct");
        for field in ["checkpoint_every", "log_every"] {
            obj.remove(field);
        }
        // Unset, the learner's seed is the run's: keys stay what they were without it.
        if self.seed.is_none() {
            obj.remove("seed");
        }
        for algo in Algo::ALL {
            if algo != self.algo {
                obj.remove(algo.as_str());
            }
        }
        v
    }
}

/// Evaluates a policy (deterministic actions) in `env`.
pub fn evaluate(
    learner: &mut dyn OfflineLearner,
    env: &str,
    episodes: usize,
    seed: u64,
) -> anyhow::Result<Evaluation> {
    let mut policy = |o: &[f32]| -> anyhow::Result<Vec<f32>> { Ok(learner.act(o, true)?) };
    cobimo_eval::evaluate(env, &mut policy, episodes, seed)
}

/// The environment a policy is evaluated in, checked against the data before the first
/// update: one the caller names must exist in this build and have the data's dimensions;
/// the data's own environment, where this build lacks it, means no evaluation (a warning).
fn eval_env(given: Option<&str>, d: &cobimo_data::Dataset) -> anyhow::Result<Option<String>> {
    let id = given.unwrap_or(&d.meta.env);
    let env = match cobimo_env::make(id) {
        Ok(env) => env,
        Err(e) if given.is_some() => bail!("--env {id}: {e}"),
        Err(_) => {
            tracing::warn!(
                "environment '{id}' is not available in this build: the policy is trained but not evaluated"
            );
            return Ok(None);
        }
    };
    dims_match(env.as_ref(), d.obs_dim(), d.act_dim())?;
    Ok(Some(id.to_string()))
}

fn dims_match(env: &dyn cobimo_env::Env, obs_dim: usize, act_dim: usize) -> anyhow::Result<()> {
    let (od, ad) = (env.observation_space().dim(), env.action_space().dim());
    if (od, ad) != (obs_dim, act_dim) {
        bail!(
            "environment '{}' has {od}-dim observations and {ad}-dim actions, the data {obs_dim} and {act_dim}: evaluating there cannot work",
            env.id()
        );
    }
    Ok(())
}

/// The data's environment, where this build has it, must have the data's dimensions.
pub fn check_env_dims(env: &str, obs_dim: usize, act_dim: usize) -> anyhow::Result<()> {
    match cobimo_env::make(env) {
        Ok(e) => dims_match(e.as_ref(), obs_dim, act_dim),
        Err(_) => Ok(()),
    }
}

/// OfflineRL-Kit's `step_per_epoch`: the updates of one epoch of MOPO's and MOBILE's actor
/// schedule.
pub const EPOCH_UPDATES: usize = 1000;

/// The learner the method trains: CQL as configured (COMBO), or SAC — CQL with the
/// conservative weight 0 and no Lagrange tuning, its actor's learning rate annealed by a
/// cosine over the run's epochs unless `learner.cql.actor_lr_cosine` says otherwise
/// (MOPO, MOBILE). Each needs `algo = "cql"`.
pub fn method_learner(method: &Resolved, cfg: &LearnerConfig) -> anyhow::Result<LearnerConfig> {
    if cfg.algo != Algo::Cql {
        anyhow::bail!(
            "learner.algo: {} trains on SAC or CQL; set learner.algo = \"cql\" (got {})",
            method.method.as_str(),
            cfg.algo
        );
    }
    let mut out = cfg.clone();
    out.real_ratio = None;
    if matches!(method.method, Method::Mopo | Method::Mobile) {
        out.cql.cql_weight = 0.0;
        out.cql.with_lagrange = false;
        // OfflineRL-Kit anneals their actors over the run's epochs of 1000 updates.
        if out.cql.actor_lr_cosine.is_none() {
            out.cql.actor_lr_cosine = Some(CosineLr {
                epochs: cfg.steps.div_ceil(EPOCH_UPDATES).max(1) as u64,
                epoch_updates: EPOCH_UPDATES as u64,
            });
        }
    }
    // MOBILE's critics back up without the entropy term (`deterministic_backup=True`).
    if method.method == Method::Mobile {
        out.cql.backup_entropy = false;
    }
    Ok(out)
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
    spec_of(cfg, env, seed, data, buffer, None)
}

/// A model-based method's policy spec: the method's resolved settings join the learner's
/// (the learner config as the method trains it), and the forward ensemble is the input.
pub fn model_based_spec(
    method: &Resolved,
    cfg: &LearnerConfig,
    seed: u64,
    data: cobimo_store::Key,
    dynamics: cobimo_store::Key,
) -> anyhow::Result<Spec> {
    spec_of(
        &method_learner(method, cfg)?,
        None,
        seed,
        data,
        Some(dynamics),
        Some(method),
    )
}

fn spec_of(
    cfg: &LearnerConfig,
    env: Option<&str>,
    seed: u64,
    data: cobimo_store::Key,
    extra_input: Option<cobimo_store::Key>,
    method: Option<&Resolved>,
) -> anyhow::Result<Spec> {
    let mut keyed = json!({ "learner": cfg.keyed(), "eval_env": env });
    if let Some(m) = method {
        keyed["method"] = m.keyed();
    }
    let mut spec = Spec::new(
        ArtifactKind::Policy.as_str(),
        POLICY_SCHEMA,
        &keyed,
        derive_seed(cfg.seed.unwrap_or(seed), seed_label::LEARNER),
    )?
    .input(data);
    if let Some(b) = extra_input {
        spec = spec.input(b);
    }
    Ok(spec)
}

/// What a policy trains on besides D: nothing, a COBiMO buffer, or a model-based method's
/// rollouts in the forward ensemble.
#[derive(Clone, Copy)]
pub enum ModelData<'a> {
    None,
    Buffer(&'a Artifact),
    Rollouts {
        method: &'a Resolved,
        dynamics: &'a Artifact,
    },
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
    let model = buffer.map_or(ModelData::None, ModelData::Buffer);
    learn(store, data, model, cfg, seed, device, env, None)
}

/// [`learn_policy`] for any [`ModelData`]; `on_line` sees the learner's metrics lines as
/// they are written (none when the policy is fetched from the store).
#[allow(clippy::too_many_arguments)]
pub fn learn(
    store: &Store,
    data: &Artifact,
    model: ModelData,
    cfg: &LearnerConfig,
    seed: u64,
    device: &str,
    env: Option<&str>,
    on_line: Option<&mut LineHook>,
) -> anyhow::Result<Artifact> {
    let (spec, cfg) = match model {
        ModelData::None => (policy_spec(cfg, env, seed, data.key(), None)?, cfg.clone()),
        ModelData::Buffer(b) => (
            policy_spec(cfg, env, seed, data.key(), Some(b.key()))?,
            cfg.clone(),
        ),
        ModelData::Rollouts { method, dynamics } => (
            model_based_spec(method, cfg, seed, data.key(), dynamics.key())?,
            method_learner(method, cfg)?,
        ),
    };
    let cfg = &cfg;
    let lseed = spec.seed;
    // The evaluation episodes follow the run seed, whatever the learner's own seed.
    let eval_base = derive_seed(seed, seed_label::LEARNER);
    let key = spec.key();
    let dev = cobimo_nn::device(device)?;
    let (artifact, outcome) = store
        .get_or_make(&spec, |dir| -> anyhow::Result<Value> {
            let d = cobimo_data::read_parquet(&table_file(data))?;
            let b = match model {
                ModelData::Buffer(b) => Some(cobimo_data::read_parquet(&table_file(b))?),
                _ => None,
            };
            let env = eval_env(env, &d)?;
            let ensemble = match model {
                ModelData::Rollouts { dynamics, .. } => Some(
                    cobimo_models::Ensemble::load(&dynamics.dir, &dev)
                        .with_context(|| format!("loading {}", dynamics.dir.display()))?,
                ),
                _ => None,
            };
            let termination = crate::buffer::termination_for(&d.meta.env);
            let mut rollouts = match (model, &ensemble) {
                (ModelData::Rollouts { method, .. }, Some(e)) => {
                    Some(method.rollouts(&d, e, termination.as_ref()))
                }
                _ => None,
            };
            train(
                store,
                &key,
                (&d, b.as_ref(), rollouts.as_mut()),
                cfg,
                (lseed, eval_base),
                &dev,
                env.as_deref(),
                dir,
                on_line,
            )
        })
        .context("training the policy")?;
    log_outcome("policy", &artifact, outcome);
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
    key: &cobimo_store::Key,
    (d, b, rollouts): (
        &cobimo_data::Dataset,
        Option<&cobimo_data::Dataset>,
        Option<&mut PeriodicRollouts>,
    ),
    cfg: &LearnerConfig,
    (seed, eval_base): (u64, u64),
    dev: &Device,
    env: Option<&str>,
    out: &Path,
    on_line: Option<&mut LineHook>,
) -> anyhow::Result<Value> {
    let sampler = UnionSampler::new(d, b, cfg.real_ratio, dev)?;
    let mut algo_cfg = cfg.algo_config();
    algo_cfg.fill_from_data(
        &data_max_action(d),
        || sampler.state_norm(),
        cfg.steps as u64,
    );
    let work = store.checkpoint_dir(key);
    let eval_seed = derive_seed(eval_base, seed_label::EVAL) % 1_000_000;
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
    let fresh = || cobimo_cql::build(&algo_cfg, d.obs_dim(), d.act_dim(), seed, dev);
    let hooks = cobimo_cql::Hooks {
        eval: env
            .is_some()
            .then_some(&mut hook as &mut cobimo_cql::EvalHook),
        // Shortens the hook's lifetime to the evaluation hook's.
        on_line: on_line.map(|h| h as &mut LineHook),
    };
    let started = std::time::Instant::now();
    let mut trained = match rollouts {
        None => cobimo_cql::train(fresh, &sampler, &loop_cfg, &work, hooks)?,
        Some(r) => cobimo_cql::train_with_rollouts(fresh, &sampler, &loop_cfg, &work, hooks, r)?,
    };
    // This process's updates (a resumed run counts only its own), evaluations included.
    let made = (cfg.steps as u64).saturating_sub(trained.resumed_from.unwrap_or(0));
    let updates_per_s = made as f64 / started.elapsed().as_secs_f64();
    let learner = trained.learner.as_mut();
    cobimo_cql::save(learner, out)?;
    let metrics = out.join("metrics.jsonl");
    std::fs::copy(&trained.metrics, &metrics).with_context(|| format!("{}", metrics.display()))?;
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
    let path = out.join("summary.json");
    std::fs::write(&path, serde_json::to_string_pretty(&summary)?)
        .with_context(|| format!("{}", path.display()))?;
    let _ = std::fs::remove_dir_all(&work);
    Ok(summary)
}

/// An evaluation's one-line account ("evaluation on ENV: return …, normalised score …"),
/// none for a policy that was not evaluated.
pub fn eval_line(e: &Value) -> Option<String> {
    if e.is_null() {
        return None;
    }
    let f = |v: &Value| {
        v.as_f64()
            .map(|x| format!("{x:.2}"))
            .unwrap_or_else(|| "-".into())
    };
    Some(format!(
        "evaluation on {}: return {} ± {}, normalised score {} ± {} ({} episodes)",
        e["env"].as_str().unwrap_or("?"),
        f(&e["mean_return"]),
        f(&e["std_return"]),
        f(&e["mean_score"]),
        f(&e["std_score"]),
        e["episodes"]
    ))
}
