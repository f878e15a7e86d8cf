//! Pure pieces of the importers and the score table, checked by hand.

use cobimo_data::import::{KeptRow, qlearning_rows};
use cobimo_data::{normalized_score, python_json, reference_scores, scores};

fn rows(kept: &[KeptRow]) -> Vec<(usize, i64, i64)> {
    kept.iter().map(|k| (k.row, k.episode, k.step)).collect()
}

#[test]
fn qlearning_drops_timeouts_and_the_last_row() {
    let t = [false, true, false, false, false, false];
    let o = [false, false, false, true, false, false];
    // Rows 0..5 are candidates (the last has no successor); row 3 is a timeout.
    assert_eq!(
        rows(&qlearning_rows(&t, Some(&o), usize::MAX)),
        vec![(0, 0, 0), (1, 0, 1), (2, 1, 0), (4, 2, 0)]
    );
}

#[test]
fn qlearning_without_timeouts_counts_steps_like_d4rl() {
    // Horizon 3. D4RL's counter: 0,1 kept, 2 dropped (counter hits 2 = 3-1), 3 kept, 4 is a
    // terminal (counter reset to 0 then incremented to 1), 5 kept (counter 2... hits 2 at
    // row 6), so row 6 is dropped one step early: the off-by-one D4RL really has.
    let t = [false, false, false, false, true, false, false, false, false];
    let kept = qlearning_rows(&t, None, 3);
    assert_eq!(
        rows(&kept),
        vec![
            (0, 0, 0),
            (1, 0, 1),
            (3, 1, 0),
            (4, 1, 1),
            (5, 2, 0),
            (7, 3, 0)
        ]
    );
}

#[test]
fn python_json_with_infinities_parses() {
    let v = python_json::parse(r#"{"low": [-Infinity, 0.5], "high": Infinity, "x": NaN, "s": "Infinity NaN \" -Infinity"}"#).unwrap();
    assert_eq!(v["low"][0].as_f64(), Some(-f64::MAX));
    assert_eq!(python_json::finite(&v["low"][0]), None);
    assert_eq!(python_json::finite(&v["low"][1]), Some(0.5));
    assert!(v["x"].is_null());
    assert_eq!(v["s"].as_str(), Some("Infinity NaN \" -Infinity"));
}

#[test]
fn reference_scores_match_d4rl() {
    let h = reference_scores("hopper-medium-replay-v2").unwrap();
    assert_eq!((h.min, h.max), (-20.272305, 3234.3));
    assert_eq!(
        reference_scores("walker2d-full-replay-v2").unwrap().max,
        4592.3
    );
    assert_eq!(
        reference_scores("halfcheetah-expert-v0").unwrap().min,
        -280.178953
    );
    assert_eq!(reference_scores("maze2d-large-v1").unwrap().max, 273.99);
    assert_eq!(
        reference_scores("antmaze-medium-diverse-v2").unwrap().max,
        1.0
    );
    assert!(reference_scores("hopper-full-replay-v0").is_none());
    assert!(reference_scores("hopper-v4").is_none());
    assert!(reference_scores("pointmaze-umaze").is_none());
    // 100·(ret − min)/(max − min): the expert return scores 100, the random one 0.
    assert_eq!(normalized_score("hopper-medium-v2", 3234.3), Some(100.0));
    assert_eq!(normalized_score("hopper-medium-v2", -20.272305), Some(0.0));
    let mid = normalized_score("maze2d-umaze-v1", (23.85 + 161.86) / 2.0).unwrap();
    assert!((mid - 50.0).abs() < 1e-9);
    for id in scores::known_ids() {
        assert!(reference_scores(&id).is_some(), "{id}");
    }
}
