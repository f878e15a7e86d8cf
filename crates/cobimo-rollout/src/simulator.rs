//! The simulator as a one-step forward model: a study control that rolls the forward
//! candidates out in the true dynamics, so each forward row's next state is the next
//! row's state and also the simulator's step.

use std::cell::RefCell;

use cobimo_env::Env;
use cobimo_models::Sample;
use rand_chacha::ChaCha8Rng;

use crate::error::{Result, RolloutError};
use crate::rollout::Dynamics;

/// The `member` a simulator step records in the buffer (−1 in the table's `i64` column):
/// no ensemble member made the row.
pub const SIMULATOR_MEMBER: usize = usize::MAX;

/// Steps an environment from each conditioning state: set the state the observation
/// stands for, step with the action, return its observation and reward. Deterministic, so
/// it draws nothing from the rollout's generator.
pub struct SimulatorSteps {
    env: RefCell<Box<dyn Env>>,
}

impl SimulatorSteps {
    pub fn new(mut env: Box<dyn Env>) -> SimulatorSteps {
        env.reset(Some(0));
        SimulatorSteps {
            env: RefCell::new(env),
        }
    }
}

impl Dynamics for SimulatorSteps {
    fn sample(&self, states: &[f32], actions: &[f32], _rng: &mut ChaCha8Rng) -> Result<Sample> {
        let mut env = self.env.borrow_mut();
        let od = env.observation_space().dim();
        let ad = env.action_space().dim();
        let rows = states.len() / od;
        let mut out = Sample {
            states: Vec::with_capacity(states.len()),
            rewards: Vec::with_capacity(rows),
            members: vec![SIMULATOR_MEMBER; rows],
        };
        for (s, a) in states.chunks_exact(od).zip(actions.chunks_exact(ad)) {
            let step = env
                .step_from_observation(s, a)
                .map_err(|e| RolloutError::Simulator(e.to_string()))?
                .ok_or_else(|| {
                    RolloutError::Simulator(format!(
                        "its observations do not determine its state (observation {s:?})"
                    ))
                })?;
            out.states.extend_from_slice(&step.observation);
            out.rewards.push(step.reward);
        }
        Ok(out)
    }
}
