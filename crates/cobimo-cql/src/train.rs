//! The training loop every learner shares: minibatches from D ∪ B, JSON-lines metrics,
//! periodic evaluation through a caller's hook, and checkpoints that let a killed run
//! resume and end with the same weights as an uninterrupted one.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde_json::{Value, json};

use crate::error::{LearnError, Result};
use crate::learner::{Metrics, OfflineLearner};
use crate::model_buffer::PeriodicRollouts;
use crate::registry;
use crate::sampler::UnionSampler;

/// When the loop logs, evaluates and checkpoints (none of it changes the result).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LoopConfig {
    /// Gradient steps in all.
    pub steps: u64,
    pub log_every: u64,
    /// 0: never during training.
    pub eval_every: u64,
    /// 0: never (a killed run starts over).
    pub checkpoint_every: u64,
}

/// What an evaluation hook reports: the mean return and, where the environment has
/// reference scores, the mean normalised score.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EvalPoint {
    pub mean_return: f64,
    pub mean_score: Option<f64>,
}

impl EvalPoint {
    /// The figure "best" is taken over: the score where there is one.
    pub fn figure(&self) -> f64 {
        self.mean_score.unwrap_or(self.mean_return)
    }
}

/// Runs a policy in its environment; supplied by the caller (this crate knows no
/// environments).
pub type EvalHook<'a> =
    dyn FnMut(&mut dyn OfflineLearner) -> std::result::Result<EvalPoint, String> + 'a;

/// Sees each metrics line as the loop writes it (a live view of the run); an error stops
/// the run.
pub type LineHook<'a> = dyn FnMut(&Value) -> std::result::Result<(), String> + 'a;

/// What the caller plugs into the loop; `Hooks::default()` for neither.
#[derive(Default)]
pub struct Hooks<'a> {
    /// Runs the policy in its environment at every evaluation step.
    pub eval: Option<&'a mut EvalHook<'a>>,
    /// Every metrics line, a resumed run's kept lines first.
    pub on_line: Option<&'a mut LineHook<'a>>,
}

impl<'a> Hooks<'a> {
    /// An evaluation hook alone.
    pub fn eval(hook: &'a mut EvalHook<'a>) -> Self {
        Hooks {
            eval: Some(hook),
            on_line: None,
        }
    }
}

pub struct Trained {
    pub learner: Box<dyn OfflineLearner>,
    /// Best evaluation figure during training (over the whole run, resumed parts included).
    pub best: Option<f64>,
    /// The step a checkpoint resumed from.
    pub resumed_from: Option<u64>,
    /// `metrics.jsonl` in the work folder: one JSON object per logged step.
    pub metrics: PathBuf,
}

const LATEST: &str = "latest";
/// A model-based run's FIFO, saved beside the learner in each checkpoint.
const FIFO_FILE: &str = "model-buffer.parquet";

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> LearnError + '_ {
    move |source| LearnError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Trains to `cfg.steps` gradient steps. `workdir` holds the checkpoints (`step-N/` and an
/// atomically replaced `latest`) and `metrics.jsonl`; if it has a checkpoint the run
/// resumes from it, else `fresh` makes the learner. Each batch is drawn from the learner's
/// own generator, so the checkpointed generator resumes the sampling stream as well.
pub fn train(
    fresh: impl FnOnce() -> Result<Box<dyn OfflineLearner>>,
    sampler: &UnionSampler,
    cfg: &LoopConfig,
    workdir: &Path,
    hooks: Hooks,
) -> Result<Trained> {
    run(fresh, sampler, cfg, workdir, hooks, None)
}

/// As [`train`], with a model buffer refilled by the learner's own policy during training
/// (MOPO, MOBILE, COMBO): `sampler` gives D, `rollouts` the FIFO and its real ratio. The
/// FIFO is saved with every checkpoint, so a resumed run ends in the same bytes.
pub fn train_with_rollouts(
    fresh: impl FnOnce() -> Result<Box<dyn OfflineLearner>>,
    sampler: &UnionSampler,
    cfg: &LoopConfig,
    workdir: &Path,
    hooks: Hooks,
    rollouts: &mut PeriodicRollouts,
) -> Result<Trained> {
    if rollouts.every == 0 {
        return Err(LearnError::Config {
            field: "rollout_freq".into(),
            what: "must be at least 1".into(),
        });
    }
    run(fresh, sampler, cfg, workdir, hooks, Some(rollouts))
}

fn run(
    fresh: impl FnOnce() -> Result<Box<dyn OfflineLearner>>,
    sampler: &UnionSampler,
    cfg: &LoopConfig,
    workdir: &Path,
    hooks: Hooks,
    mut rollouts: Option<&mut PeriodicRollouts>,
) -> Result<Trained> {
    let Hooks {
        mut eval,
        mut on_line,
    } = hooks;
    let mut observe = |line: &Value| match on_line.as_deref_mut() {
        Some(hook) => hook(line).map_err(LearnError::LineHook),
        None => Ok(()),
    };
    std::fs::create_dir_all(workdir).map_err(io(workdir))?;
    let latest = workdir.join(LATEST);
    let (mut learner, resumed_from) = match resume(workdir, sampler.device()) {
        Some((l, dir)) => {
            tracing::info!(
                "resuming the learner from its checkpoint at step {}",
                l.steps()
            );
            if let Some(r) = rollouts.as_deref_mut() {
                r.fifo.rows = cobimo_data::read_parquet(&dir.join(FIFO_FILE))?;
            }
            let at = l.steps();
            (l, Some(at))
        }
        None => (fresh()?, None),
    };
    if learner.dims() != (sampler.obs_dim(), sampler.act_dim()) {
        return Err(LearnError::Dims(format!(
            "the learner takes {:?} (observation, action) dimensions, the data has {:?}",
            learner.dims(),
            (sampler.obs_dim(), sampler.act_dim())
        )));
    }
    // Metrics logged after the checkpoint belong to the lost part of the run.
    let metrics_path = workdir.join("metrics.jsonl");
    let kept: Vec<Value> = std::fs::read_to_string(&metrics_path)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter(|v| v["step"].as_u64().is_some_and(|s| s <= learner.steps()))
        .collect();
    let mut best = kept
        .iter()
        .filter_map(|v| v["eval_figure"].as_f64())
        .reduce(f64::max);
    let mut log = std::fs::File::create(&metrics_path).map_err(io(&metrics_path))?;
    for v in &kept {
        writeln!(log, "{v}").map_err(io(&metrics_path))?;
        observe(v)?;
    }
    let (mut t0, mut last) = (Instant::now(), learner.steps());
    let mut bar = cobimo_nn::Progress::new(cfg.steps, learner.steps());
    while learner.steps() < cfg.steps {
        let (mut batch, penalty) = match rollouts.as_deref_mut() {
            None => (sampler.sample(learner.batch_size(), learner.rng())?, None),
            Some(r) => {
                let step = learner.steps();
                if step % r.every == 0 {
                    let made = (r.generate)(learner.as_mut())
                        .map_err(|what| LearnError::Rollout { step, what })?;
                    r.fifo.push(&made);
                }
                let mut batch = sampler
                    .with_model(&r.fifo.rows, r.real_ratio)?
                    .sample(learner.batch_size(), learner.rng())?;
                let penalty = match r.penalty.as_mut() {
                    Some(p) => Some(penalise(&mut batch, r.real_ratio, p, learner.as_mut())?),
                    None => None,
                };
                (batch, penalty)
            }
        };
        if let Some(n) = learner.actor_batch() {
            batch.actor = Some(Box::new(sampler.sample_data(n, learner.rng())?));
        }
        let mut m = learner.update(&batch)?;
        if let Some(p) = penalty {
            m.insert("model_penalty".into(), p);
        }
        let step = learner.steps();
        if let Some((metric, &value)) = m.iter().find(|(_, v)| !v.is_finite()) {
            bar.finish();
            return Err(LearnError::Diverged {
                step,
                metric: metric.clone(),
                value,
            });
        }
        bar.draw(step);
        // A metrics line at every log step and at every evaluation step: evaluations do
        // not wait for a log step, so an eval_every below log_every is kept.
        let evaluate = cfg.eval_every > 0 && step % cfg.eval_every == 0;
        if evaluate || step % cfg.log_every.max(1) == 0 || step == cfg.steps {
            let rate = (step - last) as f64 / t0.elapsed().as_secs_f64();
            (t0, last) = (Instant::now(), step);
            let mut line = metrics_line(step, &m, rate);
            if evaluate && let Some(hook) = eval.as_deref_mut() {
                let e = hook(learner.as_mut()).map_err(LearnError::Eval)?;
                line["eval_return"] = json!(e.mean_return);
                line["eval_score"] = json!(e.mean_score);
                line["eval_figure"] = json!(e.figure());
                best = Some(best.map_or(e.figure(), |b| b.max(e.figure())));
                bar.suspend(|| {
                    tracing::info!(
                        "{} step {step}/{}: evaluation {}, best so far {:.2}",
                        learner.algo(),
                        cfg.steps,
                        match e.mean_score {
                            Some(s) => format!("score {s:.2} (return {:.2})", e.mean_return),
                            None => format!("return {:.2}", e.mean_return),
                        },
                        best.unwrap_or(e.figure())
                    )
                });
            }
            writeln!(log, "{line}").map_err(io(&metrics_path))?;
            observe(&line)?;
            bar.suspend(|| {
                tracing::info!(
                    "{} step {step}/{}: {}, {rate:.1} steps/s",
                    learner.algo(),
                    cfg.steps,
                    headline(&m)
                )
            });
        }
        if cfg.checkpoint_every > 0 && step % cfg.checkpoint_every == 0 && step < cfg.steps {
            let fifo = rollouts.as_deref().map(|r| &r.fifo.rows);
            checkpoint(learner.as_mut(), fifo, workdir, &mut log, &metrics_path)?;
        }
    }
    if learner.steps() != cfg.steps {
        return Err(LearnError::Checkpoint {
            path: latest,
            what: format!(
                "the checkpoint is at step {}, past the {} steps asked for",
                learner.steps(),
                cfg.steps
            ),
        });
    }
    bar.finish();
    log.sync_all().map_err(io(&metrics_path))?;
    Ok(Trained {
        learner,
        best,
        resumed_from,
        metrics: metrics_path,
    })
}

/// Lowers the rewards of the batch's model rows (those after its real ones) by the
/// penalty; returns the penalty's mean.
fn penalise(
    batch: &mut crate::sampler::Batch,
    real_ratio: f64,
    penalty: &mut crate::model_buffer::PenaltyFn,
    learner: &mut dyn OfflineLearner,
) -> Result<f64> {
    let n = batch.rewards.dims1()?;
    let k = crate::sampler::real_rows(real_ratio, n);
    if k >= n {
        return Ok(0.0);
    }
    let obs: Vec<f32> = batch.obs.narrow(0, k, n - k)?.flatten_all()?.to_vec1()?;
    let acts: Vec<f32> = batch
        .actions
        .narrow(0, k, n - k)?
        .flatten_all()?
        .to_vec1()?;
    let step = learner.steps();
    let p = penalty(learner, &obs, &acts).map_err(|what| LearnError::Rollout { step, what })?;
    let mut r: Vec<f32> = batch.rewards.to_vec1()?;
    for (x, d) in r[k..].iter_mut().zip(&p) {
        *x -= d;
    }
    batch.rewards = candle_core::Tensor::from_vec(r, n, batch.rewards.device())?;
    Ok(p.iter().map(|&x| x as f64).sum::<f64>() / p.len().max(1) as f64)
}

fn metrics_line(step: u64, m: &Metrics, rate: f64) -> Value {
    let mut line = json!({ "step": step, "steps_per_s": rate });
    let obj = line.as_object_mut().expect("an object");
    obj.extend(m.iter().map(|(k, v)| (k.clone(), json!(v))));
    line
}

/// Two figures that say how training goes, whichever the algorithm.
fn headline(m: &Metrics) -> String {
    ["q1", "cql_penalty1", "mmd", "bc_loss", "critic_loss"]
        .iter()
        .filter_map(|k| m.get(*k).map(|v| format!("{k} {v:.3}")))
        .take(2)
        .collect::<Vec<_>>()
        .join(", ")
}

/// The learner of the checkpoint `latest` names, if it is whole: its files must match the
/// hashes saved with it. One that does not (or does not load) is dropped with a warning,
/// and the learner starts over: a resumed run must end in the bytes of an uninterrupted one.
fn resume(
    workdir: &Path,
    device: &candle_core::Device,
) -> Option<(Box<dyn OfflineLearner>, PathBuf)> {
    let latest = workdir.join(LATEST);
    let name = std::fs::read_to_string(&latest).ok()?;
    let dir = workdir.join(name.trim());
    let loaded = cobimo_store::verify_checksums(&dir)
        .and_then(|()| registry::load(&dir, device).map_err(|e| e.to_string()));
    match loaded {
        Ok(l) => Some((l, dir)),
        Err(why) => {
            tracing::warn!(
                "checkpoint {} is not usable ({why}): dropping it and training the learner from the start",
                dir.display()
            );
            let _ = std::fs::remove_file(&latest);
            let _ = std::fs::remove_dir_all(&dir);
            None
        }
    }
}

/// Saves `step-N/` with its files' hashes, then points `latest` at it atomically, then
/// removes older ones: a kill at any moment leaves a complete checkpoint behind `latest`.
fn checkpoint(
    learner: &mut dyn OfflineLearner,
    fifo: Option<&cobimo_data::Dataset>,
    workdir: &Path,
    log: &mut std::fs::File,
    metrics_path: &Path,
) -> Result<()> {
    let name = format!("step-{}", learner.steps());
    let dir = workdir.join(&name);
    std::fs::create_dir_all(&dir).map_err(io(&dir))?;
    registry::save(learner, &dir)?;
    let mut files = vec![registry::WEIGHTS_FILE, registry::META_FILE];
    if let Some(rows) = fifo {
        cobimo_data::write_parquet(rows, &dir.join(FIFO_FILE))?;
        files.push(FIFO_FILE);
    }
    cobimo_store::write_checksums(&dir, &files)?;
    log.sync_all().map_err(io(metrics_path))?;
    cobimo_store::write_atomic(&workdir.join(LATEST), |f| f.write_all(name.as_bytes()))?;
    for e in std::fs::read_dir(workdir).map_err(io(workdir))?.flatten() {
        let n = e.file_name().to_string_lossy().to_string();
        if n.starts_with("step-") && n != name {
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
    Ok(())
}
