//! The behaviour policy's own rollouts as the buffer (`rollout.source = "behaviour"`):
//! each trajectory starts at a state of D, every row is the simulator's step under the
//! policy that collected D as it stood at the start row, and without noise the rollouts
//! retrace D.

use cobimo_data::{Column, Dataset, TableKind};
use cobimo_env::{CollectConfig, PolicyKind, behaviour_of, collect, make};
use cobimo_rollout::{BufferSource, RolloutConfig, SIMULATOR_MEMBER, Variant, behaviour_rows};

fn maze(noise: f32) -> Dataset {
    let cfg = CollectConfig {
        env: "pointmaze-umaze".into(),
        policy: PolicyKind::Controller,
        noise,
        steps: 3_000,
    };
    collect(&cfg, 5).unwrap()
}

fn config(variant: Variant) -> RolloutConfig {
    RolloutConfig {
        variant,
        k1: 5,
        size: Some(2_000),
        source: BufferSource::Behaviour,
        ..Default::default()
    }
}

fn i64s(ds: &Dataset, name: &str) -> Vec<i64> {
    match &ds.extra[name] {
        Column::I64(v) => v.clone(),
        other => panic!("{name}: {other:?}"),
    }
}

fn rows(ds: &Dataset, seed: u64) -> Dataset {
    let log = behaviour_of(ds).unwrap();
    let mut env = make(&ds.meta.env).unwrap();
    behaviour_rows(ds, &log, env.as_mut(), &config(Variant::ForwardOnly), seed)
        .unwrap()
        .0
}

/// Each row is the simulator's step from its state and action, each trajectory starts at
/// its origin's state of D and runs on from row to row, and the provenance says so.
fn check_rollouts(ds: &Dataset, buf: &Dataset) {
    assert_eq!(buf.len(), 2_000);
    assert_eq!(buf.meta.kind, TableKind::Buffer);
    let mut env = make(&ds.meta.env).unwrap();
    let (offset, origin, trajectory) = (
        i64s(buf, "offset"),
        i64s(buf, "origin"),
        i64s(buf, "trajectory"),
    );
    assert!(
        i64s(buf, "member")
            .iter()
            .all(|&m| m == SIMULATOR_MEMBER as i64)
    );
    assert!(buf.timeouts.iter().all(|&t| !t));
    for i in 0..buf.len() {
        let step = env
            .step_from_observation(buf.observation(i), buf.action(i))
            .unwrap()
            .unwrap();
        assert_eq!(step.observation, buf.next_observation(i), "row {i}");
        assert_eq!(step.reward, buf.rewards[i], "row {i}");
        assert!(buf.action(i).iter().all(|v| (-1.0..=1.0).contains(v)));
        if offset[i] == 0 {
            assert_eq!(
                buf.observation(i),
                ds.observation(origin[i] as usize),
                "row {i}"
            );
        } else {
            assert_eq!(trajectory[i], trajectory[i - 1]);
            assert_eq!((offset[i - 1] + 1, origin[i - 1]), (offset[i], origin[i]));
            assert_eq!(buf.observation(i), buf.next_observation(i - 1), "row {i}");
        }
    }
}

#[test]
fn without_noise_the_behaviour_retraces_d_from_each_start() {
    let ds = maze(0.0);
    let buf = rows(&ds, 3);
    check_rollouts(&ds, &buf);
    let (offset, origin) = (i64s(&buf, "offset"), i64s(&buf, "origin"));
    // Each start's first action is D's there, exactly: the policy as it stood at that row
    // acting on D's observation.
    for i in (0..buf.len()).filter(|&i| offset[i] == 0) {
        assert_eq!(buf.action(i), ds.action(origin[i] as usize), "row {i}");
    }
    // Then row by row D's own to within the f32 rounding of each state the simulator is
    // set to (D's steps ran on in f64), but where the controller reached its goal inside
    // a rollout and drew its next goal from the rollout's generator instead of the
    // collection's, or where the start lies within k1 rows of D's end.
    let near = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-3);
    let retraced = (0..buf.len())
        .filter(|&i| {
            let row = (origin[i] + offset[i]) as usize;
            row < ds.len()
                && near(buf.observation(i), ds.observation(row))
                && near(buf.action(i), ds.action(row))
        })
        .count();
    assert!(
        retraced * 100 >= buf.len() * 99,
        "{retraced} of {} rows retrace D",
        buf.len()
    );
}

#[test]
fn with_noise_the_behaviour_leaves_d_from_its_states() {
    let ds = maze(0.5);
    let buf = rows(&ds, 3);
    check_rollouts(&ds, &buf);
    let (offset, origin) = (i64s(&buf, "offset"), i64s(&buf, "origin"));
    let kept = (0..buf.len())
        .filter(|&i| buf.action(i) == ds.action((origin[i] + offset[i]) as usize % ds.len()))
        .count();
    assert!(kept * 10 < buf.len(), "{kept} rows took D's noisy action");
    // The same seed gives the same rows; another seed others.
    let again = rows(&ds, 3);
    assert_eq!(
        (again.observations, again.actions),
        (buf.observations.clone(), buf.actions.clone())
    );
    assert_ne!(rows(&ds, 4).actions, buf.actions);
}

#[test]
fn the_behaviour_rolls_forward_only_over_its_own_log() {
    let ds = maze(0.5);
    let log = behaviour_of(&ds).unwrap();
    let mut env = make(&ds.meta.env).unwrap();
    let err = behaviour_rows(&ds, &log, env.as_mut(), &config(Variant::Cobimo), 0)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("forward-only"), "{err}");
    let short = ds.take(&(0..100).collect::<Vec<_>>());
    let err = behaviour_rows(&short, &log, env.as_mut(), &config(Variant::ForwardOnly), 0)
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("behaviour log has 3000 rows, the dataset 100"),
        "{err}"
    );
}
