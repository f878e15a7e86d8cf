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
    let mut act = |env: &dyn Env, obs: &[f32], rng: &mut ChaCha8Rng| Ok(actor.act(env, obs, rng));
    run_collection(
        &cfg.env, &source, cfg.noise, cfg.steps, rng, resets, &mut act,
    )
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
    let noise = (noise > 0.0).then(|| Normal::new(0.0, noise).expect("positive std"));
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
        if let Some(n) = &noise {
            for v in a.iter_mut() {
                *v += n.sample(&mut rng);
            }
            env.action_space().clip(&mut a);
        }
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
