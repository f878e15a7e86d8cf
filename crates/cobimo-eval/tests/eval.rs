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
