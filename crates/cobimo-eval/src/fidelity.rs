//! Rollout fidelity — the empirical side of the paper's Theorem 4.3: how far model rollouts
//! drift from the true dynamics driven by the same actions. Each joined trajectory of a
//! model buffer is replayed in the simulator from its earliest state (s0 for a forward
//! rollout, the generated s₋ₖ₂ for one with a backward part), and after each transition
//! the simulator's observation is compared with the model's, ‖s_sim − s_model‖₂, and the
//! simulator's reward with the model's, |r_sim − r_model|.

use std::collections::BTreeMap;

use cobimo_data::{Column, Dataset};
use cobimo_env::{Env, EnvError};

/// Errors by position along the joined trajectories: `per_step[j]` holds the error after
/// the (j+1)-th transition of every trajectory that has one.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Fidelity {
    pub per_step: Vec<Vec<f64>>,
    /// The reward errors, laid out as `per_step`.
    pub reward_per_step: Vec<Vec<f64>>,
    /// Each replayed trajectory's mean state error over its transitions (for intervals
    /// over start states).
    pub per_trajectory: Vec<f64>,
    /// Trajectories replayed, and those whose earliest state the simulator cannot take.
    pub trajectories: usize,
    pub skipped: usize,
    /// Replayed trajectories the simulator ended before their last transition (it reached a
    /// terminal state, e.g. hopper fell): their later transitions have no true successor and
    /// are left out.
    pub ended_early: usize,
}

impl Fidelity {
    /// Mean state error after each step.
    pub fn mean_per_step(&self) -> Vec<f64> {
        means(&self.per_step)
    }

    /// Mean reward error of each step.
    pub fn mean_reward_per_step(&self) -> Vec<f64> {
        means(&self.reward_per_step)
    }

    /// (state, reward) error over every transition of every trajectory.
    pub fn mean_errors(&self) -> (f64, f64) {
        let all = |v: &[Vec<f64>]| {
            let n: usize = v.iter().map(Vec::len).sum();
            v.iter().flatten().sum::<f64>() / n.max(1) as f64
        };
        (all(&self.per_step), all(&self.reward_per_step))
    }
}

fn means(per_step: &[Vec<f64>]) -> Vec<f64> {
    per_step
        .iter()
        .map(|e| e.iter().sum::<f64>() / e.len().max(1) as f64)
        .collect()
}

#[derive(Debug, thiserror::Error)]
pub enum FidelityError {
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error("the buffer has no integer column '{0}' (not a cobimo model buffer?)")]
    NotABuffer(String),
}

fn i64_column<'a>(ds: &'a Dataset, name: &str) -> Result<&'a [i64], FidelityError> {
    match ds.extra.get(name) {
        Some(Column::I64(v)) => Ok(v),
        _ => Err(FidelityError::NotABuffer(name.into())),
    }
}

/// Replays every trajectory of `buffer` (a model buffer, with its `trajectory` and
/// `offset` columns) in `env`. Rows of one trajectory are taken in offset order, which is
/// time order across the join at s0.
pub fn replay(env: &mut dyn Env, buffer: &Dataset) -> Result<Fidelity, FidelityError> {
    let traj = i64_column(buffer, "trajectory")?;
    let offset = i64_column(buffer, "offset")?;
    let mut rows: BTreeMap<i64, Vec<(i64, usize)>> = BTreeMap::new();
    for (i, (&t, &o)) in traj.iter().zip(offset).enumerate() {
        rows.entry(t).or_default().push((o, i));
    }
    let mut out = Fidelity::default();
    for (_, mut steps) in rows {
        steps.sort();
        let first = steps[0].1;
        let Some(state) = env.state_of_observation(buffer.observation(first)) else {
            out.skipped += 1;
            continue;
        };
        env.reset(Some(0));
        env.set_state(&state)?;
        out.trajectories += 1;
        let (mut sum, mut replayed) = (0.0, 0);
        for (j, &(_, i)) in steps.iter().enumerate() {
            let step = env.step(buffer.action(i))?;
            let ended = step.terminated || step.truncated;
            let sim = step.observation;
            let model = buffer.next_observation(i);
            let reward_err = (step.reward as f64 - buffer.rewards[i] as f64).abs();
            let err = sim
                .iter()
                .zip(model)
                .map(|(a, b)| ((a - b) as f64).powi(2))
                .sum::<f64>()
                .sqrt();
            if out.per_step.len() <= j {
                out.per_step.push(Vec::new());
                out.reward_per_step.push(Vec::new());
            }
            out.per_step[j].push(err);
            out.reward_per_step[j].push(reward_err);
            sum += err;
            replayed += 1;
            if ended {
                out.ended_early += (replayed < steps.len()) as usize;
                break;
            }
        }
        out.per_trajectory.push(sum / replayed as f64);
    }
    Ok(out)
}
