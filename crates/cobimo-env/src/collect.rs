//! Behaviour policies and dataset collection.

use cobimo_check::{Validate, rule};
use cobimo_data::{Column, Dataset, DatasetMeta};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::controller::WaypointController;
use crate::env::Env;
use crate::error::{EnvError, Result};
use crate::pendulum::swing_up_action;
use crate::registry::{make, make_pointmaze};
use crate::scores::reference_scores;

/// Which behaviour policy collects the data.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum PolicyKind {
    /// Uniform over the action box.
    Random,
    /// The environment's scripted expert: D4RL's waypoint controller in the mazes, an
    /// energy-pumping swing-up in the pendulum.
    Controller,
}

impl std::str::FromStr for PolicyKind {
    type Err = EnvError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "random" => Ok(PolicyKind::Random),
            "controller" => Ok(PolicyKind::Controller),
            other => Err(EnvError::UnknownPolicy(other.to_string())),
        }
    }
}

/// A collection recipe; as a store config it determines the dataset with the seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema, Validate)]
#[serde(deny_unknown_fields)]
pub struct CollectConfig {
    /// The environment id (`pointmaze-umaze`, `hopper`, …).
    #[garde(custom(crate::registry::check_id))]
    pub env: String,
    /// The behaviour policy: `random` (uniform over the action box) or `controller` (the
    /// environment's scripted expert, D4RL's waypoint controller in the mazes).
    #[garde(skip)]
    pub policy: PolicyKind,
    /// Standard deviation of Gaussian noise added to each action (then clipped); D4RL's
    /// maze2d data used 0.5.
    #[garde(custom(rule::non_negative))]
    pub noise: f32,
    /// Transitions to collect.
    #[garde(custom(rule::at_least(1)))]
    pub steps: usize,
}

/// The per-step decision of a behaviour policy in one environment.
#[derive(Clone)]
enum Actor {
    Random,
    Pendulum,
    /// The controller chases `goal`, re-drawn uniformly over open cells when reached, as
    /// D4RL's maze2d generation does; rewards stay those of the evaluation goal.
    Maze {
        ctrl: Box<WaypointController>,
        cells: Vec<(usize, usize)>,
        goal: [f64; 2],
    },
}

impl Actor {
    fn new(cfg: &CollectConfig, rng: &mut ChaCha8Rng) -> Result<Actor> {
        Ok(match cfg.policy {
            PolicyKind::Random => Actor::Random,
            PolicyKind::Controller if cfg.env == "pendulum" => Actor::Pendulum,
            PolicyKind::Controller => {
                let maze = make_pointmaze(&cfg.env).ok_or_else(|| EnvError::NoController {
                    env: cfg.env.clone(),
                })?;
                let cells = maze.map().reset_cells();
                let c = cells[rng.random_range(0..cells.len())];
                Actor::Maze {
                    ctrl: Box::new(WaypointController::new(maze.map().clone())),
                    cells,
                    goal: [c.0 as f64, c.1 as f64],
                }
            }
        })
    }

    fn act(&mut self, env: &dyn Env, obs: &[f32], rng: &mut ChaCha8Rng) -> Vec<f32> {
        match self {
            Actor::Random => {
                let s = env.action_space();
                s.low
                    .iter()
                    .zip(&s.high)
                    .map(|(&lo, &hi)| rng.random_range(lo..=hi))
                    .collect()
            }
            Actor::Pendulum => vec![swing_up_action(obs)],
            Actor::Maze { ctrl, cells, goal } => {
                let pos = [obs[0] as f64, obs[1] as f64];
                let vel = [obs[2] as f64, obs[3] as f64];
                let (a, solved) = ctrl.action(pos, vel, *goal);
                if solved {
                    let c = cells[rng.random_range(0..cells.len())];
                    *goal = [c.0 as f64, c.1 as f64];
                }
                a.to_vec()
            }
        }
    }

    /// Mazes log one long run cut into horizon-long episodes (D4RL's maze2d layout);
    /// other environments reset at each episode end.
    fn resets(&self) -> bool {
        !matches!(self, Actor::Maze { .. })
    }
}

/// Collects `cfg.steps` transitions with the behaviour policy, deterministically from
/// `seed`. Columns: the transition, `episode`, `step`, and the simulator `state` (f32) of s.
pub fn collect(cfg: &CollectConfig, seed: u64) -> Result<Dataset> {
    Ok(collect_logged(cfg, seed, false)?.0)
}

/// The behaviour policy of a collection as it stood before each of its rows
/// ([`replay_behaviour`]), so that a study can act with it again from D's states.
pub struct BehaviourLog {
    actors: Vec<Actor>,
    noise: Option<Normal<f32>>,
}

/// The behaviour policy as it stood at one row of its collection (a maze controller's
/// goal, plan and waypoint included).
#[derive(Clone)]
pub struct BehaviourAt(Actor);

impl BehaviourLog {
    /// Rows logged: the collection's.
    pub fn len(&self) -> usize {
        self.actors.len()
    }

    pub fn is_empty(&self) -> bool {
        self.actors.is_empty()
    }

    /// The policy as it stood before acting at `row`.
    pub fn at(&self, row: usize) -> BehaviourAt {
        BehaviourAt(self.actors[row].clone())
    }

    /// The policy's action at `obs` with the collection's noise (then clipped to the
    /// action box), drawn from `rng` in the collection's order: the policy's own draws
    /// (a random action, a maze's next goal), then the noise.
    pub fn act(
        &self,
        at: &mut BehaviourAt,
        env: &dyn Env,
        obs: &[f32],
        rng: &mut ChaCha8Rng,
    ) -> Vec<f32> {
        let mut a = Self::act_without_noise(at, env, obs, rng);
        add_noise(&mut a, self.noise.as_ref(), env, rng);
        a
    }

    /// The policy's action at `obs` before the collection's noise: what it aims at (for a
    /// maze controller, the push towards its waypoint for its own goal). `rng` serves the
    /// policy's own draws only, as in [`BehaviourLog::act`].
    pub fn act_without_noise(
        at: &mut BehaviourAt,
        env: &dyn Env,
        obs: &[f32],
        rng: &mut ChaCha8Rng,
    ) -> Vec<f32> {
        at.0.act(env, obs, rng)
    }
}

/// Replays [`collect`] with the same recipe and seed: its dataset (the same rows) and the
/// behaviour policy as it stood before each row.
pub fn replay_behaviour(cfg: &CollectConfig, seed: u64) -> Result<(Dataset, BehaviourLog)> {
    let (ds, actors) = collect_logged(cfg, seed, true)?;
    let log = BehaviourLog {
        actors,
        noise: noise_of(cfg.noise),
    };
    Ok((ds, log))
}

/// The behaviour policy of a dataset [`collect`] made, as it stood before each row: the
/// recipe and seed read back from the dataset's `source` (with its environment), the
/// collection replayed, and its rows checked against the dataset's.
pub fn behaviour_of(ds: &Dataset) -> Result<BehaviourLog> {
    let (cfg, seed) = recipe_of(&ds.meta.env, &ds.meta.source).ok_or_else(|| {
        EnvError::BadConfig(format!(
            "the dataset was not collected by `collect` (its source is '{}'), so there is no \
             behaviour policy to replay",
            ds.meta.source
        ))
    })?;
    let (replayed, log) = replay_behaviour(&cfg, seed)?;
    let same = replayed.len() == ds.len()
        && replayed.observations == ds.observations
        && replayed.actions == ds.actions
        && replayed.next_observations == ds.next_observations
        && replayed.rewards == ds.rewards;
    if !same {
        return Err(EnvError::BadConfig(format!(
            "the dataset's rows are not those its source '{}' collects, so its behaviour \
             policy cannot be replayed",
            ds.meta.source
        )));
    }
    Ok(log)
}

/// The recipe and seed in a collected dataset's `source` (`collect:policy=…,noise=…,
/// steps=…,seed=…`, as [`collect`] writes it), or none for any other source.
pub fn recipe_of(env: &str, source: &str) -> Option<(CollectConfig, u64)> {
    let fields = source.strip_prefix("collect:")?;
    let get = |name: &str| {
        fields
            .split(',')
            .find_map(|f| f.strip_prefix(name)?.strip_prefix('='))
            .map(str::to_string)
    };
    let cfg = CollectConfig {
        env: env.to_string(),
        policy: get("policy")?.parse().ok()?,
        noise: get("noise")?.parse().ok()?,
        steps: get("steps")?.parse().ok()?,
    };
    Some((cfg, get("seed")?.parse().ok()?))
}

/// [`collect`], keeping the actor before each row where `log` is set.
fn collect_logged(cfg: &CollectConfig, seed: u64, log: bool) -> Result<(Dataset, Vec<Actor>)> {
    cobimo_check::check(cfg, &cobimo_check::Origin::flags(&[]))
        .map_err(|e| EnvError::BadConfig(e.to_string()))?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut actor = Actor::new(cfg, &mut rng)?;
    let resets = actor.resets();
    let source = format!(
        "collect:policy={},noise={},steps={},seed={seed}",
        serde_plain(&cfg.policy),
        cfg.noise,
        cfg.steps
    );
    let mut actors = Vec::with_capacity(if log { cfg.steps } else { 0 });
    let mut act = |env: &dyn Env, obs: &[f32], rng: &mut ChaCha8Rng| {
        if log {
            actors.push(actor.clone());
        }
        Ok(actor.act(env, obs, rng))
    };
    let ds = run_collection(
        &cfg.env, &source, cfg.noise, cfg.steps, rng, resets, &mut act,
    )?;
    Ok((ds, actors))
}

/// The collection's action noise: none at 0.
fn noise_of(std: f32) -> Option<Normal<f32>> {
    (std > 0.0).then(|| Normal::new(0.0, std).expect("positive std"))
}

/// Adds the collection's Gaussian noise to an action and clips it to the action box.
fn add_noise(a: &mut [f32], noise: Option<&Normal<f32>>, env: &dyn Env, rng: &mut ChaCha8Rng) {
    if let Some(n) = noise {
        for v in a.iter_mut() {
            *v += n.sample(rng);
        }
        env.action_space().clip(a);
    }
}

/// A behaviour policy the caller supplies (a trained learner's, say): observation → action.
pub type BehaviourFn<'a> = dyn FnMut(&[f32]) -> std::result::Result<Vec<f32>, String> + 'a;

/// As [`collect`], with the caller's policy (`policy_name` goes into the dataset's source):
/// the same columns, noise, episodes and determinism given a deterministic policy, and the
/// same checks of `noise` and `steps`.
pub fn collect_with(
    env_id: &str,
    policy_name: &str,
    noise: f32,
    steps: usize,
    seed: u64,
    policy: &mut BehaviourFn<'_>,
) -> Result<Dataset> {
    if !(noise.is_finite() && noise >= 0.0) {
        return Err(EnvError::BadConfig(format!(
            "noise: must be a finite standard deviation of at least 0, got {noise}"
        )));
    }
    if steps == 0 {
        return Err(EnvError::BadConfig("steps: must be at least 1".into()));
    }
    let source = format!("collect:policy={policy_name},noise={noise},steps={steps},seed={seed}");
    let mut act = |env: &dyn Env, obs: &[f32], _: &mut ChaCha8Rng| {
        let a = policy(obs).map_err(|cause| EnvError::Simulator {
            env: env.id().to_string(),
            cause: format!("behaviour policy: {cause}"),
        })?;
        Ok(a)
    };
    let rng = ChaCha8Rng::seed_from_u64(seed);
    run_collection(env_id, &source, noise, steps, rng, true, &mut act)
}

type ActFn<'a> = dyn FnMut(&dyn Env, &[f32], &mut ChaCha8Rng) -> Result<Vec<f32>> + 'a;

/// The collection loop of [`collect`] and [`collect_with`].
fn run_collection(
    env_id: &str,
    source: &str,
    noise: f32,
    steps: usize,
    mut rng: ChaCha8Rng,
    resets: bool,
    act: &mut ActFn<'_>,
) -> Result<Dataset> {
    let mut env = make(env_id)?;
    let noise = noise_of(noise);
    let (od, ad) = (env.observation_space().dim(), env.action_space().dim());
    let mut meta = DatasetMeta::new(env_id, od, ad, source);
    if let Some(r) = reference_scores(env_id) {
        meta.ref_min_score = Some(r.min);
        meta.ref_max_score = Some(r.max);
    }
    meta.extra.insert(
        "max_episode_steps".into(),
        env.max_episode_steps().to_string(),
    );
    let mut ds = Dataset::empty(meta);
    let (mut episode, mut step) = (Vec::with_capacity(steps), Vec::with_capacity(steps));
    let mut states = Vec::new();
    let mut obs = env.reset(Some(rng.random()));
    let (mut ep, mut t) = (0i64, 0i64);
    let horizon = env.max_episode_steps() as i64;
    while ds.len() < steps {
        let mut a = act(env.as_ref(), &obs, &mut rng)?;
        add_noise(&mut a, noise.as_ref(), env.as_ref(), &mut rng);
        let state: Vec<f32> = env.state().iter().map(|&v| v as f32).collect();
        let out = env.step(&a)?;
        let timeout = !out.terminated && (out.truncated || t + 1 >= horizon);
        ds.push(
            &obs,
            &a,
            out.reward,
            &out.observation,
            out.terminated,
            timeout,
        );
        states.extend_from_slice(&state);
        episode.push(ep);
        step.push(t);
        t += 1;
        if out.terminated || timeout {
            ep += 1;
            t = 0;
            obs = if resets || out.terminated {
                env.reset(None)
            } else {
                // The maze log runs on; only the time limit's counter restarts.
                reset_time_limit(env.as_mut())?;
                out.observation
            };
        } else {
            obs = out.observation;
        }
    }
    let sd = states.len() / ds.len();
    ds.episode = Some(episode);
    ds.step = Some(step);
    ds.extra.insert(
        "state".into(),
        Column::F32 {
            dim: sd,
            values: states,
        },
    );
    ds.validate()?;
    Ok(ds)
}

/// Restarts an environment's time-limit counter without moving it: reset, then restore.
fn reset_time_limit(env: &mut dyn Env) -> Result<()> {
    let s = env.state();
    env.reset(None);
    env.set_state(&s)
}

fn serde_plain(p: &PolicyKind) -> &'static str {
    match p {
        PolicyKind::Random => "random",
        PolicyKind::Controller => "controller",
    }
}
