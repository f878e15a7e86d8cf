//! A model buffer from the four components of a dataset (trained or fetched): Algorithm 4's
//! conservative bidirectional rollouts, keyed by the rollout config and the five inputs.

use anyhow::Context;
use cobimo_check::Validate;
use cobimo_cvae::{Cvae, CvaeConfig};
use cobimo_data::Direction;
use cobimo_env::{NeverTerminal, Termination};
use cobimo_models::{Ensemble, EnsembleConfig};
use cobimo_rollout::{BufferSource, Components, RewardSource, RolloutConfig, SuccessorSource};
use cobimo_store::{Artifact, Spec, Store, derive_seed};
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::artifacts::{
    ArtifactKind, BUFFER_FILE, BUFFER_SCHEMA, DATASET_FILE, log_outcome, seed_label,
};
use crate::components::{train_cvae, train_dynamics};

/// Everything a buffer depends on besides the data and the seed; `--set` paths start with
/// `dynamics.`, `cvae.` or `rollout.`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, Validate)]
#[serde(deny_unknown_fields, default)]
pub struct BufferJob {
    #[garde(dive)]
    pub dynamics: EnsembleConfig,
    #[garde(dive)]
    pub cvae: CvaeConfig,
    #[garde(dive)]
    pub rollout: RolloutConfig,
}

/// The termination rule of the dataset's environment, or none with a warning.
pub(crate) fn termination_for(env: &str) -> Box<dyn Termination> {
    match cobimo_env::termination_rule(env) {
        Ok(t) => t,
        Err(_) => {
            tracing::warn!(
                "no termination rule known for '{env}': model rollouts will not stop at terminal states"
            );
            Box::new(NeverTerminal)
        }
    }
}

/// The four components of a dataset and seed, trained or fetched: forward and backward
/// ensembles, forward and backward CVAEs.
pub struct ComponentArtifacts {
    pub forward_model: Artifact,
    pub backward_model: Artifact,
    pub forward_policy: Artifact,
    pub backward_policy: Artifact,
}

pub fn component_artifacts(
    store: &Store,
    data: &Artifact,
    job: &BufferJob,
    seed: u64,
    device: &str,
) -> anyhow::Result<ComponentArtifacts> {
    Ok(ComponentArtifacts {
        forward_model: train_dynamics(
            store,
            data,
            Direction::Forward,
            &job.dynamics,
            seed,
            device,
        )?,
        backward_model: train_dynamics(
            store,
            data,
            Direction::Backward,
            &job.dynamics,
            seed,
            device,
        )?,
        forward_policy: train_cvae(store, data, Direction::Forward, &job.cvae, seed, device)?,
        backward_policy: train_cvae(store, data, Direction::Backward, &job.cvae, seed, device)?,
    })
}

/// The loaded components, with the environment's termination rule.
pub struct LoadedComponents {
    pub forward_model: Ensemble,
    pub backward_model: Ensemble,
    pub forward_policy: Cvae,
    pub backward_policy: Cvae,
    pub termination: Box<dyn Termination>,
}

impl ComponentArtifacts {
    pub fn load(
        &self,
        ds: &cobimo_data::Dataset,
        dev: &candle_core::Device,
    ) -> anyhow::Result<LoadedComponents> {
        let forward_model = Ensemble::load(&self.forward_model.dir, dev)?;
        forward_model.check_dataset(ds)?;
        Ok(LoadedComponents {
            forward_model,
            backward_model: Ensemble::load(&self.backward_model.dir, dev)?,
            forward_policy: Cvae::load(&self.forward_policy.dir, dev)?,
            backward_policy: Cvae::load(&self.backward_policy.dir, dev)?,
            termination: termination_for(&ds.meta.env),
        })
    }
}

impl LoadedComponents {
    pub fn borrow(&self) -> Components<'_> {
        Components {
            forward_model: &self.forward_model,
            forward_steps: None,
            backward_model: &self.backward_model,
            forward_policy: &self.forward_policy,
            backward_policy: &self.backward_policy,
            termination: self.termination.as_ref(),
        }
    }
}

/// The buffer's spec: the rollout config, its derived seed, the dataset and the four
/// components (forward model, backward model, forward policy, backward policy).
pub fn buffer_spec(
    rollout: &cobimo_rollout::RolloutConfig,
    seed: u64,
    dataset: cobimo_store::Key,
    components: [cobimo_store::Key; 4],
) -> anyhow::Result<Spec> {
    let mut spec = data_buffer_spec(rollout, seed, dataset)?;
    for k in components {
        spec = spec.input(k);
    }
    Ok(spec)
}

/// Trains or fetches the four components of `dataset` and makes (or fetches) the buffer;
/// the study controls' buffers (`rollout.source` `data` or `behaviour`) need no component.
pub fn make_buffer(
    store: &Store,
    dataset: &Artifact,
    job: &BufferJob,
    seed: u64,
    device: &str,
) -> anyhow::Result<Artifact> {
    if !job.rollout.source.is_rollouts() {
        return data_buffer(store, dataset, &job.rollout, seed);
    }
    let parts = component_artifacts(store, dataset, job, seed, device)?;
    buffer_from(store, dataset, &parts, &job.rollout, seed, device)
}

/// The spec of a study control's buffer (D's own rows, the behaviour policy's rollouts):
/// the rollout config, its derived seed and the dataset, no component.
pub fn data_buffer_spec(
    rollout: &RolloutConfig,
    seed: u64,
    dataset: cobimo_store::Key,
) -> anyhow::Result<Spec> {
    Ok(Spec::new(
        ArtifactKind::Buffer.as_str(),
        BUFFER_SCHEMA,
        &json!({ "rollout": rollout }),
        derive_seed(seed, seed_label::ROLLOUT),
    )?
    .input(dataset))
}

/// A study control's buffer, made or fetched: D's own rows around its start states
/// (`rollout.source = "data"`) or the behaviour policy's forward rollouts in the
/// simulator from them (`"behaviour"`, its collection replayed from the dataset's source).
pub fn data_buffer(
    store: &Store,
    dataset: &Artifact,
    rollout: &RolloutConfig,
    seed: u64,
) -> anyhow::Result<Artifact> {
    let spec = data_buffer_spec(rollout, seed, dataset.key())?;
    let rseed = spec.seed;
    let whose = match rollout.source {
        BufferSource::Behaviour => "the behaviour policy's rollouts",
        _ => "D's own rows",
    };
    let (artifact, outcome) = store
        .get_or_make(&spec, |dir| -> anyhow::Result<serde_json::Value> {
            let ds = cobimo_data::read_parquet(&dataset.path(DATASET_FILE))?;
            let (buffer, stats) = match rollout.source {
                BufferSource::Behaviour => {
                    let log =
                        cobimo_env::behaviour_of(&ds).context("rollout.source = \"behaviour\"")?;
                    let mut env = behaviour_simulator(&ds.meta.env)?;
                    cobimo_rollout::behaviour_rows(&ds, &log, env.as_mut(), rollout, rseed)?
                }
                _ => cobimo_rollout::data_rows(&ds, rollout, rseed)?,
            };
            cobimo_data::write_parquet(&buffer, &dir.join(BUFFER_FILE))?;
            tracing::info!(
                "buffer: {} rows of {whose} around {} start states",
                buffer.len(),
                stats.starts
            );
            log_directions(&stats);
            Ok(json!({ "stats": stats, "rows": buffer.len() }))
        })
        .with_context(|| format!("making the buffer of {whose}"))?;
    log_outcome("buffer", &artifact, outcome);
    Ok(artifact)
}

/// The dataset's environment for the behaviour policy's rollouts, refused where its
/// observations do not determine its state.
pub(crate) fn behaviour_simulator(env: &str) -> anyhow::Result<Box<dyn cobimo_env::Env>> {
    stateful_simulator(env, "rollout.source = \"behaviour\"")
}

/// The dataset's environment for a setting (`what`) that steps it from observations,
/// refused where its observations do not determine its state.
fn stateful_simulator(env: &str, what: &str) -> anyhow::Result<Box<dyn cobimo_env::Env>> {
    let mut sim = cobimo_env::make(env)
        .with_context(|| format!("{what} needs the dataset's environment '{env}'"))?;
    let obs = sim.reset(Some(0));
    anyhow::ensure!(
        sim.state_of_observation(&obs).is_some(),
        "{what}: '{env}' has observations that do not determine its state"
    );
    Ok(sim)
}

/// Each direction's transitions and how its candidates ended.
fn log_directions(stats: &cobimo_rollout::RolloutStats) {
    for (dir, st) in [("forward", &stats.forward), ("backward", &stats.backward)] {
        let e = &st.ended;
        tracing::info!(
            "buffer, {dir}: {} transitions; candidates ended by {} non-finite, {} out-of-range and {} terminal states, {} at terminal transitions",
            st.transitions,
            e.non_finite,
            e.out_of_range,
            e.terminal_state,
            e.terminal
        );
    }
}

/// The buffer of `dataset` from its four components' rollouts, made or fetched.
pub fn buffer_from(
    store: &Store,
    dataset: &Artifact,
    parts: &ComponentArtifacts,
    rollout: &RolloutConfig,
    seed: u64,
    device: &str,
) -> anyhow::Result<Artifact> {
    let (fdyn, bdyn, fpol, bpol) = (
        &parts.forward_model,
        &parts.backward_model,
        &parts.forward_policy,
        &parts.backward_policy,
    );
    let spec = buffer_spec(
        rollout,
        seed,
        dataset.key(),
        [fdyn.key(), bdyn.key(), fpol.key(), bpol.key()],
    )?;
    let rseed = spec.seed;
    let dev = cobimo_nn::device(device)?;
    let (meta, rows) = cobimo_data::read_parquet_meta(&dataset.path(DATASET_FILE))?;
    cobimo_rollout::check_buffer_fits(rollout, rows, meta.obs_dim, meta.act_dim)
        .map_err(anyhow::Error::msg)?;
    let mut truth = reward_simulator(rollout, &meta.env)?;
    let simulator = forward_simulator(rollout, &meta.env)?;
    let (artifact, outcome) = store
        .get_or_make(&spec, |dir| -> anyhow::Result<serde_json::Value> {
            let ds = cobimo_data::read_parquet(&dataset.path(DATASET_FILE))?;
            let loaded = parts.load(&ds, &dev)?;
            let mut comps = loaded.borrow();
            comps.forward_steps = simulator.as_ref().map(|s| s as &dyn cobimo_rollout::Dynamics);
            let started = std::time::Instant::now();
            let (mut buffer, stats) = cobimo_rollout::rollout(&ds, &comps, rollout, rseed)?;
            let secs = started.elapsed().as_secs_f64();
            let (mut relabelled, mut resimulated) = (None, None);
            if let Some(env) = truth.as_mut() {
                match rollout.successors {
                    SuccessorSource::Model => {
                        relabelled = Some(relabel(rollout.rewards, env.as_mut(), &mut buffer)?)
                    }
                    SuccessorSource::Simulator => {
                        resimulated = Some(resimulate(env.as_mut(), &mut buffer)?)
                    }
                }
            }
            cobimo_data::write_parquet(&buffer, &dir.join(BUFFER_FILE))?;
            tracing::info!(
                "buffer: {} transitions from {} start states, {:.0} model transitions/s",
                buffer.len(),
                stats.starts,
                stats.model_queries as f64 / secs
            );
            log_directions(&stats);
            let mut manifest = json!({ "stats": stats, "rows": buffer.len(), "model_transitions_per_s": stats.model_queries as f64 / secs });
            if let Some(r) = relabelled {
                manifest[format!("{}_rewards", rollout.rewards.name())] =
                    serde_json::to_value(r)?;
            }
            if let Some(r) = resimulated {
                manifest["simulator_successors"] = serde_json::to_value(r)?;
            }
            Ok(manifest)
        })
        .context("making the model buffer")?;
    log_outcome("buffer", &artifact, outcome);
    Ok(artifact)
}

/// The simulator a buffer's true rewards are taken from (`rollout.rewards = "simulator"` or
/// `"task"`), made before any rollout so that a task without one (or, for `"task"`, without
/// a reward function of its observations) fails first; none for the model's rewards.
pub(crate) fn reward_simulator(
    rollout: &RolloutConfig,
    env: &str,
) -> anyhow::Result<Option<Box<dyn cobimo_env::Env>>> {
    let source = rollout.rewards.name();
    anyhow::ensure!(
        rollout.successors.is_model() || rollout.rewards == RewardSource::Simulator,
        "rollout.successors = \"simulator\" needs rollout.rewards = \"simulator\" (a true \
         next state paid the \"{source}\" reward would pay another transition)"
    );
    anyhow::ensure!(
        rollout.forward_dynamics.is_model() || rollout.rewards == RewardSource::Simulator,
        "rollout.forward_dynamics = \"simulator\" needs rollout.rewards = \"simulator\" (the \
         backward half would keep the models' rewards)"
    );
    if rollout.rewards.is_model() {
        return Ok(None);
    }
    let mut sim = cobimo_env::make(env).with_context(|| {
        format!("rollout.rewards = \"{source}\" needs the dataset's environment '{env}'")
    })?;
    if rollout.rewards == RewardSource::Task {
        let obs = sim.reset(Some(0));
        let action = vec![0.0; sim.action_space().dim()];
        anyhow::ensure!(
            sim.reward_of_transition(&obs, &action, &obs).is_some(),
            "rollout.rewards = \"task\": '{env}' pays rewards its observations do not \
             determine (\"simulator\" steps the simulator instead)"
        );
    }
    Ok(Some(sim))
}

/// The simulator that steps the forward candidates (`rollout.forward_dynamics =
/// "simulator"`), refused before any rollout where the task's observations do not
/// determine its state; none for the forward model.
pub(crate) fn forward_simulator(
    rollout: &RolloutConfig,
    env: &str,
) -> anyhow::Result<Option<cobimo_rollout::SimulatorSteps>> {
    if rollout.forward_dynamics.is_model() {
        return Ok(None);
    }
    let sim = stateful_simulator(env, "rollout.forward_dynamics = \"simulator\"")?;
    Ok(Some(cobimo_rollout::SimulatorSteps::new(sim)))
}

/// Replaces every row's next state, reward and termination by the simulator's step and
/// logs how far the next states moved.
fn resimulate(
    env: &mut dyn cobimo_env::Env,
    buffer: &mut cobimo_data::Dataset,
) -> anyhow::Result<cobimo_eval::Resimulated> {
    let r = cobimo_eval::simulator_successors(env, buffer)
        .context("giving the buffer the simulator's successors")?;
    tracing::info!(
        "buffer: the simulator's successors on {} rows ({} kept the model's): mean squared next-state error {:.5}, mean reward {:.4} against the model's {:.4}, {} terminal flags changed",
        r.relabelled,
        r.kept,
        r.successor_msd,
        r.mean_reward_after,
        r.mean_reward_before,
        r.terminals_changed
    );
    Ok(r)
}

/// Replaces the buffer's rewards by the true ones `source` names and logs how far they
/// moved.
fn relabel(
    source: RewardSource,
    env: &mut dyn cobimo_env::Env,
    buffer: &mut cobimo_data::Dataset,
) -> anyhow::Result<cobimo_eval::Relabelled> {
    let (r, whose) = match source {
        RewardSource::Task => (cobimo_eval::task_rewards(env, buffer), "the task's"),
        RewardSource::Simulator | RewardSource::Model => (
            cobimo_eval::simulator_rewards(env, buffer)
                .context("giving the buffer the simulator's rewards")?,
            "the simulator's",
        ),
    };
    tracing::info!(
        "buffer: {whose} rewards on {} rows ({} kept the model's): mean {:.4} against the model's {:.4}, mean change {:.4}",
        r.relabelled,
        r.kept,
        r.mean_after,
        r.mean_before,
        r.mean_abs_change
    );
    buffer.rewards.clone_from(&r.rewards);
    Ok(r)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rewards(source: RewardSource) -> RolloutConfig {
        RolloutConfig {
            rewards: source,
            ..RolloutConfig::default()
        }
    }

    /// The true rewards' simulator is made only when asked for; `"task"` is refused, naming
    /// the field, where the task's reward is not a function of its observations (the
    /// locomotion tasks, present in a build with MuJoCo), and every task is refused an
    /// unknown environment.
    #[test]
    fn true_rewards_need_a_simulator_and_for_task_a_reward_function() {
        let model = rewards(RewardSource::Model);
        assert!(
            reward_simulator(&model, "a-robot-we-lack")
                .unwrap()
                .is_none()
        );
        for source in [RewardSource::Simulator, RewardSource::Task] {
            let cfg = rewards(source);
            assert!(reward_simulator(&cfg, "pointmaze-umaze").unwrap().is_some());
            assert!(reward_simulator(&cfg, "pendulum").unwrap().is_some());
            let err = format!(
                "{:#}",
                reward_simulator(&cfg, "a-robot-we-lack").err().unwrap()
            );
            let named = format!("rollout.rewards = \"{}\"", source.name());
            assert!(
                err.contains(&named) && err.contains("a-robot-we-lack"),
                "{err}"
            );
        }
        let task = rewards(RewardSource::Task);
        let simulator = rewards(RewardSource::Simulator);
        for id in cobimo_env::known_ids()
            .into_iter()
            .filter(|id| !id.contains("maze"))
        {
            if id == "pendulum" {
                continue;
            }
            let err = format!("{:#}", reward_simulator(&task, id).err().unwrap());
            assert!(
                err.contains("rollout.rewards = \"task\"") && err.contains(id),
                "{err}"
            );
            assert!(reward_simulator(&simulator, id).unwrap().is_some(), "{id}");
        }
    }
}
