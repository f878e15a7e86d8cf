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
