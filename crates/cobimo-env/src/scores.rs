//! Reference scores of the native environments, measured the way D4RL defines them: the
//! mean return of a uniform random policy (score 0) and of the scripted expert (score 100),
//! over 100 episodes each, episode i reset with seed `REFERENCE_SEED + i`. The table is
//! what [`measure_reference_scores`] printed; a test re-measures it.

use cobimo_data::RefScores;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::controller::WaypointController;
use crate::env::Env;
use crate::error::Result;
use crate::pendulum::swing_up_action;
use crate::registry::{make, make_pointmaze};

pub const REFERENCE_EPISODES: usize = 100;
pub const REFERENCE_SEED: u64 = 1_000_000;

/// (env id, random mean return, expert mean return), from `measure_reference_scores`.
const NATIVE: &[(&str, f64, f64)] = &[
    ("pendulum", -1263.7399164790556, -172.36908670755463),
    ("pointmaze-umaze", 22.54, 213.25),
    ("pointmaze-medium", 10.46, 409.81),
    ("pointmaze-large", 2.71, 528.61),
    (
        "pointmaze-umaze-dense",
        57.975774560421705,
        226.5432492397353,
    ),
    (
        "pointmaze-medium-dense",
        34.131203175327975,
        426.8974772616819,
    ),
    (
        "pointmaze-large-dense",
        17.18558931571728,
        553.0499920524294,
    ),
];

/// The recorded reference scores of a native environment.
pub fn native_reference_scores(env_id: &str) -> Option<RefScores> {
    NATIVE
        .iter()
        .find(|(id, ..)| *id == env_id)
        .map(|&(_, min, max)| RefScores { min, max })
}

/// Reference scores of `env_id` by any table: D4RL's, then the native one.
pub fn reference_scores(env_id: &str) -> Option<RefScores> {
    cobimo_data::reference_scores(env_id)
        .or_else(|| native_reference_scores(env_id))
        // A bare MuJoCo task: D4RL's scores are per task, the same for all its datasets.
        .or_else(|| {
            let task = crate::Locomotion::parse(env_id)?;
            cobimo_data::reference_scores(&format!("{}-medium-v2", task.name()))
        })
        // A maze2d task: D4RL's v1 table.
        .or_else(|| cobimo_data::reference_scores(&format!("{env_id}-v1")))
}

/// A policy as a closure of the environment and the observation.
pub type PolicyFn<'a> = dyn FnMut(&dyn Env, &[f32]) -> Vec<f32> + 'a;

/// Return of one episode of `act` from `env.reset(Some(seed))` to its end.
pub fn episode_return(env: &mut dyn Env, seed: u64, act: &mut PolicyFn<'_>) -> Result<f64> {
    let mut obs = env.reset(Some(seed));
    let mut ret = 0.0;
    loop {
        let a = act(&*env, &obs);
        let step = env.step(&a)?;
        ret += step.reward as f64;
        if step.terminated || step.truncated {
            return Ok(ret);
        }
        obs = step.observation;
    }
}

/// Measures (random, expert) mean returns over `episodes` episodes.
pub fn measure_reference_scores(env_id: &str, episodes: usize) -> Result<RefScores> {
    let mut env = make(env_id)?;
    let mut rng = ChaCha8Rng::seed_from_u64(REFERENCE_SEED);
    let mut random = 0.0;
    for i in 0..episodes {
        random += episode_return(env.as_mut(), REFERENCE_SEED + i as u64, &mut |e, _| {
            let s = e.action_space();
            s.low
                .iter()
                .zip(&s.high)
                .map(|(&lo, &hi)| rng.random_range(lo..=hi))
                .collect()
        })?;
    }
    let mut expert = 0.0;
    for i in 0..episodes {
        let seed = REFERENCE_SEED + i as u64;
        expert += match make_pointmaze(env_id) {
            Some(maze) => {
                let goal = maze.target();
                let mut ctrl = WaypointController::new(maze.map().clone());
                episode_return(env.as_mut(), seed, &mut |_, o| {
                    let (a, _) =
                        ctrl.action([o[0] as f64, o[1] as f64], [o[2] as f64, o[3] as f64], goal);
                    a.to_vec()
                })?
            }
            None => episode_return(env.as_mut(), seed, &mut |_, o| vec![swing_up_action(o)])?,
        };
    }
    Ok(RefScores {
        min: random / episodes as f64,
        max: expert / episodes as f64,
    })
}
