//! Evaluation against policies whose scores are known.

use cobimo_env::{EnvError, WaypointController, make_pointmaze, native_reference_scores};
use cobimo_eval::evaluate;

#[test]
fn the_expert_scores_100_and_scores_follow_the_d4rl_formula() {
    // The reference "expert" of the native maze is the controller, measured with seeds
    // 1000000…; evaluated with the same seeds it scores exactly 100.
    // The controller plans per episode, so each episode gets a fresh one.
    let maze = make_pointmaze("pointmaze-umaze").unwrap();
    let goal = maze.target();
    let refs = native_reference_scores("pointmaze-umaze").unwrap();
    let mut total = 0.0;
    for i in 0..100 {
        let mut ctrl = WaypointController::new(maze.map().clone());
        let mut policy = |o: &[f32]| -> Result<Vec<f32>, EnvError> {
            Ok(ctrl
                .action([o[0] as f64, o[1] as f64], [o[2] as f64, o[3] as f64], goal)
                .0
                .to_vec())
        };
        let r = evaluate(
            "pointmaze-umaze",
            &mut policy,
            1,
            cobimo_env::scores::REFERENCE_SEED + i,
        )
        .unwrap();
        let (ret, score) = (r.returns[0], r.scores.as_ref().unwrap()[0]);
        assert!((score - 100.0 * (ret - refs.min) / (refs.max - refs.min)).abs() < 1e-9);
        assert_eq!(r.lengths, vec![300]);
        total += score;
    }
    assert!((total / 100.0 - 100.0).abs() < 1e-6, "{}", total / 100.0);
}

#[test]
fn a_policy_that_errs_stops_the_evaluation() {
    let mut bad = |_: &[f32]| -> Result<Vec<f32>, EnvError> { Ok(vec![f32::NAN, 0.0]) };
    let e = evaluate("pointmaze-umaze", &mut bad, 1, 0).unwrap_err();
    assert!(e.to_string().contains("NaN"));
    let mut any = |_: &[f32]| -> Result<Vec<f32>, EnvError> { Ok(vec![0.0]) };
    assert!(evaluate("no-such-env", &mut any, 1, 0).is_err());
}

/// A "model buffer" written from the true dynamics replays with zero error; one whose
/// states drift by a known amount reports exactly that drift.
#[test]
fn fidelity_is_zero_for_the_true_dynamics_and_measures_a_known_drift() {
    use cobimo_data::{Column, Dataset, DatasetMeta};
    let mut env = cobimo_env::make("pointmaze-umaze").unwrap();
    let mut buf = Dataset::empty(DatasetMeta::new("pointmaze-umaze", 4, 2, "test"));
    let (mut traj, mut offset) = (Vec::new(), Vec::new());
    for t in 0..3i64 {
        let mut s = env.reset(Some(t as u64));
        for k in 0..4i64 {
            let a = [0.3 * (k as f32 - 1.5), 0.5 - 0.2 * t as f32];
            let step = env.step(&a).unwrap();
            let s2 = step.observation;
            buf.push(&s, &a, step.reward, &s2, false, false);
            traj.push(t);
            // Offsets as a joined trajectory has them: −2, −1, 0, 1.
            offset.push(k - 2);
            s = s2;
        }
    }
    buf.extra.insert("trajectory".into(), Column::I64(traj));
    buf.extra.insert("offset".into(), Column::I64(offset));
    let f = cobimo_eval::replay(env.as_mut(), &buf).unwrap();
    assert_eq!((f.trajectories, f.skipped), (3, 0));
    assert_eq!(f.per_step.len(), 4);
    assert!(
        f.mean_per_step().iter().all(|e| *e < 1e-5),
        "{:?}",
        f.mean_per_step()
    );
    assert!(f.mean_reward_per_step().iter().all(|e| *e < 1e-6));
    // Every model reward off by 0.25 (up or down): a reward error of exactly 0.25.
    let mut off = buf.clone();
    for (i, r) in off.rewards.iter_mut().enumerate() {
        *r += if i % 2 == 0 { 0.25 } else { -0.25 };
    }
    let f = cobimo_eval::replay(env.as_mut(), &off).unwrap();
    assert_eq!(f.reward_per_step.len(), 4);
    assert_eq!(f.per_trajectory.len(), f.trajectories);
    assert!(
        (f.mean_errors().1 - 0.25).abs() < 1e-6,
        "{:?}",
        f.mean_errors()
    );
    assert!(f.mean_errors().0 < 1e-5);

    // Shift every model state by (0.03, 0.04): an error of exactly 0.05 at every step once
    // the shift is in the states (the replay starts from the first row's true state).
    let mut shifted = buf.clone();
    for (i, v) in shifted.next_observations.iter_mut().enumerate() {
        match i % 4 {
            0 => *v += 0.03,
            1 => *v += 0.04,
            _ => {}
        }
    }
    let f = cobimo_eval::replay(env.as_mut(), &shifted).unwrap();
    for e in f.mean_per_step() {
        assert!((e - 0.05).abs() < 1e-5, "{e}");
    }
    // Each trajectory's mean over its four steps: the error is 0.05 after every step.
    assert!(f.per_trajectory.iter().all(|e| (e - 0.05).abs() < 1e-5));
    // Not a buffer: a clear error.
    let plain = Dataset::empty(DatasetMeta::new("pointmaze-umaze", 4, 2, "test"));
    assert!(
        cobimo_eval::replay(env.as_mut(), &plain)
            .unwrap_err()
            .to_string()
            .contains("trajectory")
    );
}

/// A one-dimensional walk that ends once x reaches 1: x' = x + a.
struct Walk {
    x: f64,
    ready: bool,
    space: cobimo_env::BoxSpace,
}

impl cobimo_env::Env for Walk {
    fn id(&self) -> &str {
        "walk"
    }
    fn observation_space(&self) -> &cobimo_env::BoxSpace {
        &self.space
    }
    fn action_space(&self) -> &cobimo_env::BoxSpace {
        &self.space
    }
    fn max_episode_steps(&self) -> usize {
        100
    }
    fn reset(&mut self, _: Option<u64>) -> Vec<f32> {
        (self.x, self.ready) = (0.0, true);
        vec![0.0]
    }
    fn step(&mut self, action: &[f32]) -> cobimo_env::Result<cobimo_env::Step> {
        if !self.ready {
            return Err(cobimo_env::EnvError::NotReset { env: "walk".into() });
        }
        self.x += action[0] as f64;
        let terminated = self.x >= 1.0;
        self.ready = !terminated;
        Ok(cobimo_env::Step {
            observation: vec![self.x as f32],
            reward: 1.0,
            terminated,
            truncated: false,
        })
    }
    fn state(&self) -> Vec<f64> {
        vec![self.x]
    }
    fn set_state(&mut self, state: &[f64]) -> cobimo_env::Result<()> {
        (self.x, self.ready) = (state[0], true);
        Ok(())
    }
    fn state_of_observation(&self, obs: &[f32]) -> Option<Vec<f64>> {
        Some(vec![obs[0] as f64])
    }
    fn termination(&self) -> Box<dyn cobimo_env::Termination> {
        Box::new(cobimo_env::NeverTerminal)
    }
}

/// A model trajectory that runs on past the simulator's terminal state is replayed up to
/// it: the steps after have no true successor.
#[test]
fn a_replay_stops_where_the_simulator_ends_the_episode() {
    use cobimo_data::{Column, Dataset, DatasetMeta};
    let mut env = Walk {
        x: 0.0,
        ready: false,
        space: cobimo_env::BoxSpace::new(vec![-1.0], vec![1.0]),
    };
    // From x = 0.5, steps of 0.3: the true walk ends after the second (x = 1.1); the model's
    // four transitions (its states exact until then) would go on to 1.7.
    let mut buf = Dataset::empty(DatasetMeta::new("walk", 1, 1, "test"));
    for k in 0..4 {
        let x = 0.5 + 0.3 * k as f32;
        buf.push(&[x], &[0.3], 1.0, &[x + 0.3], false, false);
    }
    buf.extra
        .insert("trajectory".into(), Column::I64(vec![0; 4]));
    buf.extra
        .insert("offset".into(), Column::I64(vec![0, 1, 2, 3]));
    let f = cobimo_eval::replay(&mut env, &buf).unwrap();
    assert_eq!((f.trajectories, f.ended_early), (1, 1));
    assert_eq!(f.per_step.len(), 2, "two transitions replayed");
    assert!(f.mean_errors().0 < 1e-6, "{:?}", f.mean_errors());
    assert!(f.per_trajectory[0] < 1e-6);
}
