//! # cobimo-eval
//!
//! Scores a policy the way the paper reports it (§5.1, the last iteration's score; the
//! spread beside it, which the paper leaves out): episodes in the
//! environment from fixed seeds, the mean and spread of the return, and D4RL's normalised
//! score `100 · (return − random) / (expert − random)` where reference scores are known
//! (D4RL's table, or the native environments' measured ones).
//!
//! [`fidelity`] replays model rollouts in the simulator (the rollout-error measurement);
//! [`relabel`] gives a model buffer the true task's rewards, or the simulator's whole
//! transitions (study controls).
//!
//! ```
//! let mut policy = |obs: &[f32]| -> Result<Vec<f32>, cobimo_env::EnvError> { Ok(vec![0.0; 2]) };
//! let r = cobimo_eval::evaluate("pointmaze-umaze", &mut policy, 2, 0).unwrap();
//! assert_eq!(r.returns.len(), 2);
//! ```

pub mod fidelity;
pub mod relabel;

pub use fidelity::{Fidelity, FidelityError, replay};
pub use relabel::{Relabelled, Resimulated, simulator_rewards, simulator_successors, task_rewards};

use cobimo_data::RefScores;
use cobimo_env::{EnvError, make, reference_scores};
use serde::Serialize;

/// Returns and scores of some episodes.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Evaluation {
    pub env: String,
    pub episodes: usize,
    pub returns: Vec<f64>,
    pub lengths: Vec<usize>,
    pub mean_return: f64,
    pub std_return: f64,
    /// Normalised scores (×100), where the environment has reference scores.
    pub scores: Option<Vec<f64>>,
    pub mean_score: Option<f64>,
    pub std_score: Option<f64>,
    pub reference: Option<RefScores>,
}

/// A policy: one observation to one action.
pub type Policy<'a, E> = dyn FnMut(&[f32]) -> Result<Vec<f32>, E> + 'a;

/// Mean and population standard deviation; (0, 0) for no values.
pub fn mean_std(x: &[f64]) -> (f64, f64) {
    let m = x.iter().sum::<f64>() / x.len().max(1) as f64;
    let v = x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / x.len().max(1) as f64;
    (m, v.sqrt())
}

/// Runs `episodes` episodes of `policy` in `env_id`, episode i from `reset(Some(seed + i))`,
/// each until termination or the time limit. `policy` maps one observation to one action.
pub fn evaluate<E>(
    env_id: &str,
    policy: &mut Policy<'_, E>,
    episodes: usize,
    seed: u64,
) -> Result<Evaluation, E>
where
    E: From<EnvError>,
{
    if episodes == 0 {
        return Err(EnvError::BadConfig("episodes: must be at least 1, got 0".into()).into());
    }
    let mut env = make(env_id)?;
    let (mut returns, mut lengths) = (Vec::new(), Vec::new());
    for i in 0..episodes {
        let mut obs = env.reset(Some(seed + i as u64));
        let (mut ret, mut len) = (0.0, 0);
        loop {
            let a = policy(&obs)?;
            let step = env.step(&a)?;
            ret += step.reward as f64;
            len += 1;
            if step.terminated || step.truncated {
                break;
            }
            obs = step.observation;
        }
        returns.push(ret);
        lengths.push(len);
    }
    let (mean_return, std_return) = mean_std(&returns);
    let reference = reference_scores(env_id);
    let scores = reference.map(|r| {
        returns
            .iter()
            .map(|&x| cobimo_data::normalize(r, x))
            .collect::<Vec<_>>()
    });
    let (mean_score, std_score) = match &scores {
        Some(s) => {
            let (m, d) = mean_std(s);
            (Some(m), Some(d))
        }
        None => (None, None),
    };
    Ok(Evaluation {
        env: env_id.to_string(),
        episodes,
        returns,
        lengths,
        mean_return,
        std_return,
        scores,
        mean_score,
        std_score,
        reference,
    })
}
