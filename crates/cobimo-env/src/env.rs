//! The `Env` trait, its spaces, and the termination rule shared by simulator and model.

use crate::error::{EnvError, Result};

/// A box space: per-dimension bounds (infinite where unbounded).
#[derive(Debug, Clone, PartialEq)]
pub struct BoxSpace {
    pub low: Vec<f32>,
    pub high: Vec<f32>,
}

impl BoxSpace {
    pub fn new(low: Vec<f32>, high: Vec<f32>) -> Self {
        debug_assert_eq!(low.len(), high.len());
        BoxSpace { low, high }
    }
    pub fn dim(&self) -> usize {
        self.low.len()
    }
    /// Clips `x` into the box, in place.
    pub fn clip(&self, x: &mut [f32]) {
        for ((v, lo), hi) in x.iter_mut().zip(&self.low).zip(&self.high) {
            *v = v.clamp(*lo, *hi);
        }
    }
}

/// What one step returns, as Gymnasium's `step`.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    pub observation: Vec<f32>,
    pub reward: f32,
    /// A true terminal state: no value to bootstrap from.
    pub terminated: bool,
    /// The time limit was reached.
    pub truncated: bool,
}

/// Which (s, a, s') the environment calls terminal, as a pure function of observations, so
/// the rollout code applies the same rule to model predictions as the simulator does.
pub trait Termination: Send + Sync {
    /// Whether an observation is a terminal (e.g. unhealthy) state: the simulator never
    /// continues from one, so a backward rollout must not produce it as an earlier state.
    fn state_is_terminal(&self, obs: &[f32]) -> bool;
    /// Whether the transition (s, a, s') ends the episode; by default, whether s' is a
    /// terminal state (the Gym locomotion rule).
    fn is_terminal(&self, obs: &[f32], action: &[f32], next_obs: &[f32]) -> bool {
        let _ = (obs, action);
        self.state_is_terminal(next_obs)
    }
}

/// Environments that never terminate (pendulum, the mazes): only time limits end episodes.
#[derive(Debug, Clone, Copy, Default)]
pub struct NeverTerminal;

impl Termination for NeverTerminal {
    fn state_is_terminal(&self, _: &[f32]) -> bool {
        false
    }
}

/// A simulator with Gymnasium's interface. `reset(Some(seed))` reseeds its generator;
/// `reset(None)` continues the current stream, as Gymnasium does.
pub trait Env: Send {
    fn id(&self) -> &str;
    fn observation_space(&self) -> &BoxSpace;
    fn action_space(&self) -> &BoxSpace;
    /// The time limit (steps per episode).
    fn max_episode_steps(&self) -> usize;
    fn reset(&mut self, seed: Option<u64>) -> Vec<f32>;
    /// Advances one step. An action of the wrong length or with a non-finite value is an
    /// error; finite actions outside the bounds are clipped, as the Gym environments do.
    fn step(&mut self, action: &[f32]) -> Result<Step>;
    /// The full simulator state (positions then velocities, in `f64`).
    fn state(&self) -> Vec<f64>;
    fn set_state(&mut self, state: &[f64]) -> Result<()>;
    /// The simulator state an observation stands for, where the observation determines it
    /// (a point maze's observation is its state; the pendulum's gives θ through cos and
    /// sin). None where it does not: such tasks need the dataset's state columns.
    fn state_of_observation(&self, obs: &[f32]) -> Option<Vec<f64>> {
        let _ = obs;
        None
    }
    /// One step with `action` from the state `obs` stands for ([`Env::state_of_observation`]
    /// set as the simulator's state); None where the observation does not determine it.
    fn step_from_observation(&mut self, obs: &[f32], action: &[f32]) -> Result<Option<Step>> {
        let Some(state) = self.state_of_observation(obs) else {
            return Ok(None);
        };
        self.set_state(&state)?;
        self.step(action).map(Some)
    }
    fn termination(&self) -> Box<dyn Termination>;
    /// The task's reward for the transition (s, a, s′) as a function of observations, where
    /// they determine it (a point maze pays the goal test on s′; the pendulum its cost at s
    /// and a). None where the reward needs more than the observations (the locomotion
    /// tasks pay the change of an x position they leave out). A model transition priced
    /// by it is paid as the true task would pay that same transition.
    fn reward_of_transition(&self, obs: &[f32], action: &[f32], next_obs: &[f32]) -> Option<f32> {
        let _ = (obs, action, next_obs);
        None
    }
}

/// Checks an action's length and finiteness; the shared first line of every `step`.
pub(crate) fn check_action(env: &str, space: &BoxSpace, action: &[f32]) -> Result<Vec<f32>> {
    if action.len() != space.dim() {
        return Err(EnvError::ActionDim {
            env: env.to_string(),
            got: action.len(),
            want: space.dim(),
        });
    }
    if let Some((index, &value)) = action.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(EnvError::ActionNotFinite {
            env: env.to_string(),
            index,
            value,
        });
    }
    let mut a = action.to_vec();
    space.clip(&mut a);
    Ok(a)
}

pub(crate) fn check_state(env: &str, state: &[f64], want: usize) -> Result<()> {
    if state.len() != want {
        return Err(EnvError::StateDim {
            env: env.to_string(),
            got: state.len(),
            want,
        });
    }
    Ok(())
}
