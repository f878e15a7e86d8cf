//! The simulator's rewards for a model buffer: each row's observation set as the simulator's
//! state and its action stepped once, the step's reward kept. A buffer relabelled so has
//! the model's states and actions with the true MDP's rewards, which separates what a
//! model's reward errors cost a learner from what its states cost.

use cobimo_data::Dataset;
use cobimo_env::{Env, EnvError};
use serde::Serialize;

/// A buffer's rewards from the simulator, and how far they moved.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Relabelled {
    /// One reward per row: the simulator's, or the buffer's own where the simulator could
    /// not take the row's observation as a state.
    #[serde(skip)]
    pub rewards: Vec<f32>,
    /// Rows given the simulator's reward.
    pub relabelled: usize,
    /// Rows that kept the buffer's reward (an observation the simulator cannot take:
    /// hopper's clipped velocities).
    pub kept: usize,
    /// The buffer's and the simulator's mean reward over the relabelled rows, and the
    /// mean absolute change.
    pub mean_before: f64,
    pub mean_after: f64,
    pub mean_abs_change: f64,
}

/// The simulator's reward for every row of `buffer`, in row order.
pub fn simulator_rewards(env: &mut dyn Env, buffer: &Dataset) -> Result<Relabelled, EnvError> {
    env.reset(Some(0));
    let mut out = Relabelled {
        rewards: Vec::with_capacity(buffer.len()),
        relabelled: 0,
        kept: 0,
        mean_before: 0.0,
        mean_after: 0.0,
        mean_abs_change: 0.0,
    };
    for (i, &before) in buffer.rewards.iter().enumerate() {
        let Some(state) = env.state_of_observation(buffer.observation(i)) else {
            out.rewards.push(before);
            out.kept += 1;
            continue;
        };
        env.set_state(&state)?;
        let after = env.step(buffer.action(i))?.reward;
        out.rewards.push(after);
        out.relabelled += 1;
        out.mean_before += before as f64;
        out.mean_after += after as f64;
        out.mean_abs_change += (after as f64 - before as f64).abs();
    }
    let n = out.relabelled.max(1) as f64;
    out.mean_before /= n;
    out.mean_after /= n;
    out.mean_abs_change /= n;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use cobimo_env::{BoxSpace, NeverTerminal, Step, Termination};

    /// A one-dimensional simulator whose reward is its state plus the action, and which
    /// cannot take negative observations as states.
    struct Line {
        space: BoxSpace,
        state: f64,
    }

    impl Env for Line {
        fn id(&self) -> &str {
            "line"
        }
        fn observation_space(&self) -> &BoxSpace {
            &self.space
        }
        fn action_space(&self) -> &BoxSpace {
            &self.space
        }
        fn max_episode_steps(&self) -> usize {
            10
        }
        fn reset(&mut self, _: Option<u64>) -> Vec<f32> {
            self.state = 0.0;
            vec![0.0]
        }
        fn step(&mut self, action: &[f32]) -> cobimo_env::Result<Step> {
            let reward = (self.state + action[0] as f64) as f32;
            self.state += 1.0;
            Ok(Step {
                observation: vec![self.state as f32],
                reward,
                terminated: false,
                truncated: false,
            })
        }
        fn state(&self) -> Vec<f64> {
            vec![self.state]
        }
        fn set_state(&mut self, state: &[f64]) -> cobimo_env::Result<()> {
            self.state = state[0];
            Ok(())
        }
        fn state_of_observation(&self, obs: &[f32]) -> Option<Vec<f64>> {
            (obs[0] >= 0.0).then(|| vec![obs[0] as f64])
        }
        fn termination(&self) -> Box<dyn Termination> {
            Box::new(NeverTerminal)
        }
    }

    #[test]
    fn each_row_gets_the_reward_of_its_state_and_action() {
        let mut buffer = Dataset::empty(cobimo_data::DatasetMeta::new("line", 1, 1, "test"));
        // (obs, action, model's reward): the third row's state the simulator cannot take.
        for (obs, act, r) in [(1.0, 0.5, 0.0), (2.0, -1.0, 4.0), (-3.0, 1.0, 7.0)] {
            buffer.push(&[obs], &[act], r, &[obs + 1.0], false, false);
        }
        let mut env = Line {
            space: BoxSpace::new(vec![-10.0], vec![10.0]),
            state: 0.0,
        };
        let out = simulator_rewards(&mut env, &buffer).unwrap();
        assert_eq!(out.rewards, vec![1.5, 1.0, 7.0]);
        assert_eq!((out.relabelled, out.kept), (2, 1));
        assert_eq!(out.mean_before, 2.0);
        assert_eq!(out.mean_after, 1.25);
        assert_eq!(out.mean_abs_change, (1.5 + 3.0) / 2.0);
    }

    #[test]
    fn real_transitions_keep_their_rewards() {
        // A dataset collected in the point maze is its own simulator's transitions, so the
        // simulator gives back every reward it recorded (the goal's 1s among them).
        let cfg = cobimo_env::CollectConfig {
            env: "pointmaze-umaze".into(),
            policy: cobimo_env::PolicyKind::Controller,
            noise: 0.5,
            steps: 3000,
        };
        let data = cobimo_env::collect(&cfg, 3).unwrap();
        assert!(data.rewards.contains(&1.0));
        let mut env = cobimo_env::make("pointmaze-umaze").unwrap();
        let out = simulator_rewards(env.as_mut(), &data).unwrap();
        assert_eq!(out.kept, 0);
        assert_eq!(out.rewards, data.rewards);
        assert_eq!(out.mean_abs_change, 0.0);
    }
}
