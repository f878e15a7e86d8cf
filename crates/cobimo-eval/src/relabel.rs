//! True rewards for a model buffer, two ways. [`simulator_rewards`]: each row's observation
//! set as the simulator's state and its action stepped once, the step's reward kept (the
//! reward of the true successor of the model's (s, a)). [`task_rewards`]: the task's reward
//! function applied to the row's own (s, a, s′), so the reward belongs to the next state
//! the critic bootstraps from. A buffer relabelled either way has the model's states and
//! actions with the true MDP's rewards, which separates what a model's reward errors cost a
//! learner from what its states cost. [`simulator_successors`] goes one step further: each
//! row's next state, reward and termination from the simulator's step, so the buffer's
//! transitions are true ones from the model's states and the CVAEs' actions.

use cobimo_data::Dataset;
use cobimo_env::{Env, EnvError};
use serde::Serialize;

/// A buffer's true rewards, and how far they moved.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Relabelled {
    /// One reward per row: the true one, or the buffer's own where the task could not price
    /// the row (an observation the simulator cannot take as a state).
    #[serde(skip)]
    pub rewards: Vec<f32>,
    /// Rows given the true reward.
    pub relabelled: usize,
    /// Rows that kept the buffer's reward (an observation the simulator cannot take:
    /// hopper's clipped velocities).
    pub kept: usize,
    /// The buffer's and the true mean reward over the relabelled rows, and the mean
    /// absolute change.
    pub mean_before: f64,
    pub mean_after: f64,
    pub mean_abs_change: f64,
}

/// The simulator's reward for every row of `buffer`, in row order.
pub fn simulator_rewards(env: &mut dyn Env, buffer: &Dataset) -> Result<Relabelled, EnvError> {
    env.reset(Some(0));
    relabel(buffer, |i| {
        Ok(env
            .step_from_observation(buffer.observation(i), buffer.action(i))?
            .map(|step| step.reward))
    })
}

/// What [`simulator_successors`] changed in a buffer.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Resimulated {
    /// Rows given the simulator's transition.
    pub relabelled: usize,
    /// Rows kept as the model made them (an observation the simulator cannot take).
    pub kept: usize,
    /// The buffer's and the simulator's mean reward over the relabelled rows.
    pub mean_reward_before: f64,
    pub mean_reward_after: f64,
    /// Over the relabelled rows, the mean of mean_j (s′_j − s̃′_j)² between the model's
    /// next state s′ and the simulator's s̃′: the models' one-step error on the buffer's
    /// own states and actions.
    pub successor_msd: f64,
    /// Relabelled rows whose terminal flag the simulator's step changed.
    pub terminals_changed: usize,
}

/// Gives every row of `buffer` the simulator's transition from its state and action: its
/// observation set as the simulator's state and its action stepped once, the step's next
/// observation, reward and termination replacing the model's. The rows keep the model's
/// states and the CVAEs' actions; rows whose observation the simulator cannot take as a
/// state keep the model's transition.
pub fn simulator_successors(
    env: &mut dyn Env,
    buffer: &mut Dataset,
) -> Result<Resimulated, EnvError> {
    env.reset(Some(0));
    let od = buffer.meta.obs_dim;
    let mut out = Resimulated {
        relabelled: 0,
        kept: 0,
        mean_reward_before: 0.0,
        mean_reward_after: 0.0,
        successor_msd: 0.0,
        terminals_changed: 0,
    };
    for i in 0..buffer.len() {
        let Some(step) = env.step_from_observation(buffer.observation(i), buffer.action(i))? else {
            out.kept += 1;
            continue;
        };
        let next = &mut buffer.next_observations[i * od..(i + 1) * od];
        out.successor_msd += next
            .iter()
            .zip(&step.observation)
            .map(|(m, t)| (*m as f64 - *t as f64).powi(2))
            .sum::<f64>()
            / od as f64;
        next.copy_from_slice(&step.observation);
        out.mean_reward_before += buffer.rewards[i] as f64;
        out.mean_reward_after += step.reward as f64;
        buffer.rewards[i] = step.reward;
        out.terminals_changed += (buffer.terminals[i] != step.terminated) as usize;
        buffer.terminals[i] = step.terminated;
        out.relabelled += 1;
    }
    let n = out.relabelled.max(1) as f64;
    out.mean_reward_before /= n;
    out.mean_reward_after /= n;
    out.successor_msd /= n;
    Ok(out)
}

/// The task's reward ([`Env::reward_of_transition`]) of every row's own (s, a, s′), in row
/// order; rows it cannot price keep the buffer's reward.
pub fn task_rewards(env: &dyn Env, buffer: &Dataset) -> Relabelled {
    let Ok(out) = relabel(buffer, |i| {
        Ok::<_, std::convert::Infallible>(env.reward_of_transition(
            buffer.observation(i),
            buffer.action(i),
            buffer.next_observation(i),
        ))
    });
    out
}

/// Each row's true reward from `truth` (none: keep the buffer's), with the tallies.
fn relabel<E>(
    buffer: &Dataset,
    mut truth: impl FnMut(usize) -> Result<Option<f32>, E>,
) -> Result<Relabelled, E> {
    let mut out = Relabelled {
        rewards: Vec::with_capacity(buffer.len()),
        relabelled: 0,
        kept: 0,
        mean_before: 0.0,
        mean_after: 0.0,
        mean_abs_change: 0.0,
    };
    for (i, &before) in buffer.rewards.iter().enumerate() {
        let Some(after) = truth(i)? else {
            out.rewards.push(before);
            out.kept += 1;
            continue;
        };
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

    /// 3000 rows of the U-maze under D4RL's controller with its action noise.
    fn umaze_data() -> Dataset {
        let cfg = cobimo_env::CollectConfig {
            env: "pointmaze-umaze".into(),
            policy: cobimo_env::PolicyKind::Controller,
            noise: 0.5,
            steps: 3000,
        };
        cobimo_env::collect(&cfg, 3).unwrap()
    }

    #[test]
    fn real_transitions_keep_their_rewards() {
        // A dataset collected in the point maze is its own simulator's transitions, so the
        // simulator gives back every reward it recorded (the goal's 1s among them).
        let data = umaze_data();
        assert!(data.rewards.contains(&1.0));
        let mut env = cobimo_env::make("pointmaze-umaze").unwrap();
        let out = simulator_rewards(env.as_mut(), &data).unwrap();
        assert_eq!(out.kept, 0);
        assert_eq!(out.rewards, data.rewards);
        assert_eq!(out.mean_abs_change, 0.0);
        assert_eq!(task_rewards(env.as_ref(), &data), out);
    }

    #[test]
    fn task_rewards_pay_the_rows_own_next_state() {
        // Two made-up maze transitions: one that jumps from far away onto the goal, one
        // that steps onto the goal and is carried off it. The simulator pays where its
        // own step lands; the task's reward pays where the row says it lands.
        let maze = cobimo_env::make_pointmaze("pointmaze-umaze").unwrap();
        let [gx, gy] = maze.target().map(|v| v as f32);
        let mut buffer = Dataset::empty(cobimo_data::DatasetMeta::new(
            "pointmaze-umaze",
            4,
            2,
            "test",
        ));
        buffer.push(
            &[3.0, 1.0, 0.0, 0.0],
            &[0.0, 0.0],
            0.3,
            &[gx, gy, 0.0, 0.0],
            false,
            false,
        );
        buffer.push(
            &[gx, gy, 0.0, 0.0],
            &[0.0, 0.0],
            0.6,
            &[3.0, 3.0, 0.0, 0.0],
            false,
            false,
        );
        let task = task_rewards(&maze, &buffer);
        assert_eq!(task.rewards, vec![1.0, 0.0]);
        assert_eq!((task.relabelled, task.kept), (2, 0));
        assert!((task.mean_before - 0.45).abs() < 1e-7);
        assert_eq!(task.mean_after, 0.5);
        let mut env = cobimo_env::make("pointmaze-umaze").unwrap();
        assert_eq!(
            simulator_rewards(env.as_mut(), &buffer).unwrap().rewards,
            vec![0.0, 1.0]
        );
    }

    #[test]
    fn each_row_gets_the_simulators_step_from_its_state_and_action() {
        let mut buffer = Dataset::empty(cobimo_data::DatasetMeta::new("line", 1, 1, "test"));
        // (obs, action, model's reward, model's next obs, terminal): the third row's
        // state the simulator cannot take.
        for (obs, act, r, next, done) in [
            (1.0, 0.5, 0.0, 5.0, true),
            (2.0, -1.0, 4.0, 3.0, false),
            (-3.0, 1.0, 7.0, -1.0, true),
        ] {
            buffer.push(&[obs], &[act], r, &[next], done, false);
        }
        let mut env = Line {
            space: BoxSpace::new(vec![-10.0], vec![10.0]),
            state: 0.0,
        };
        let out = simulator_successors(&mut env, &mut buffer).unwrap();
        assert_eq!(buffer.next_observations, vec![2.0, 3.0, -1.0]);
        assert_eq!(buffer.rewards, vec![1.5, 1.0, 7.0]);
        assert_eq!(buffer.terminals, vec![false, false, true]);
        assert_eq!(buffer.observations, vec![1.0, 2.0, -3.0]);
        assert_eq!((out.relabelled, out.kept, out.terminals_changed), (2, 1, 1));
        assert_eq!((out.mean_reward_before, out.mean_reward_after), (2.0, 1.25));
        assert_eq!(out.successor_msd, (3.0f64 * 3.0 + 0.0) / 2.0);
    }

    #[test]
    fn real_transitions_are_their_own_simulated_successors() {
        // A dataset collected in the point maze is its simulator's transitions, so the
        // simulator's step from each row gives back the row, to the rounding of a state
        // set from its f32 observation.
        let data = umaze_data();
        let mut env = cobimo_env::make("pointmaze-umaze").unwrap();
        let mut copy = data.clone();
        let out = simulator_successors(env.as_mut(), &mut copy).unwrap();
        assert_eq!((out.kept, out.terminals_changed), (0, 0));
        assert!(out.successor_msd < 1e-10, "{out:?}");
        for (a, b) in copy.next_observations.iter().zip(&data.next_observations) {
            assert!((a - b).abs() < 1e-4, "{a} against {b}");
        }
        assert_eq!(copy.rewards, data.rewards);
        assert_eq!(copy.observations, data.observations);
    }
}
