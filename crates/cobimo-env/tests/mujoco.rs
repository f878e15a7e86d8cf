//! The MuJoCo tasks (the `mujoco` feature): conformance with Gymnasium's v4 classes, whose
//! step semantics are D4RL's (gym v2/v3), state round trips, and the D4RL details that
//! Gymnasium's v5 classes changed.
//!
//! The conformance test needs Python with gymnasium and mujoco 3.17.0 (`cargo xtask setup`
//! installs them): it is a failure, not a skip, when they are missing.
#![cfg(feature = "mujoco")]

use std::path::Path;
use std::process::Command;

use cobimo_env::{Env, Locomotion, make, termination_rule};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};

/// Ours for one episode of seeded uniform actions from `reset(Some(seed))`: the start
/// state, the actions, and what each step returned.
struct Episode {
    qpos: Vec<f64>,
    qvel: Vec<f64>,
    obs0: Vec<f32>,
    actions: Vec<Vec<f32>>,
    steps: Vec<cobimo_env::Step>,
}

fn run_ours(task: Locomotion, seed: u64) -> Episode {
    let mut env = make(task.name()).unwrap();
    let obs0 = env.reset(Some(seed));
    let state = env.state();
    let (nq, _) = task.state_dims();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut actions, mut steps) = (Vec::new(), Vec::new());
    loop {
        let a: Vec<f32> = (0..task.act_dim())
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let s = env.step(&a).unwrap();
        actions.push(a);
        let done = s.terminated || s.truncated;
        steps.push(s);
        if done {
            break;
        }
    }
    Episode {
        qpos: state[..nq].to_vec(),
        qvel: state[nq..].to_vec(),
        obs0,
        actions,
        steps,
    }
}

fn replay_in_gymnasium(task: Locomotion, ep: &Episode, dir: &Path) -> Value {
    let job = dir.join(format!("{}-job.json", task.name()));
    let out = dir.join(format!("{}-out.json", task.name()));
    let actions: Vec<Vec<f64>> = ep
        .actions
        .iter()
        .map(|a| a.iter().map(|&v| v as f64).collect())
        .collect();
    std::fs::write(
        &job,
        json!({"gym_id": task.gymnasium_id(), "qpos": ep.qpos, "qvel": ep.qvel, "actions": actions})
            .to_string(),
    )
    .unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/gymnasium_replay.py");
    // MuJoCo's Python bindings log warnings to MUJOCO_LOG.TXT in the working directory.
    let o = Command::new("python3")
        .current_dir(dir)
        .arg(&script)
        .arg(&job)
        .arg(&out)
        .output()
        .expect("python3 runs");
    assert!(
        o.status.success(),
        "Gymnasium replay failed (cargo xtask setup installs gymnasium and mujoco 3.17.0): {}",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap()
}

fn close(ours: f64, theirs: f64) -> bool {
    (ours - theirs).abs() <= 1e-5 * theirs.abs().max(1.0)
}

fn assert_vec_close(ours: &[f32], theirs: &Value, what: &str) {
    let theirs: Vec<f64> = serde_json::from_value(theirs.clone()).unwrap();
    assert_eq!(ours.len(), theirs.len(), "{what}: lengths");
    for (i, (&a, &b)) in ours.iter().zip(&theirs).enumerate() {
        assert!(close(a as f64, b), "{what}[{i}]: ours {a}, Gymnasium {b}");
    }
}

#[test]
fn every_task_steps_like_gymnasium_v4_for_a_whole_episode() {
    let dir = tempfile::tempdir().unwrap();
    for task in Locomotion::ALL {
        let ep = run_ours(task, 7);
        let theirs = replay_in_gymnasium(task, &ep, dir.path());
        let name = task.gymnasium_id();
        assert_vec_close(&ep.obs0, &theirs["obs0"], &format!("{name} start"));
        let n = theirs["rewards"].as_array().unwrap().len();
        assert_eq!(n, ep.steps.len(), "{name}: episode lengths differ");
        for (t, s) in ep.steps.iter().enumerate() {
            assert_vec_close(
                &s.observation,
                &theirs["obs"][t],
                &format!("{name} obs at {t}"),
            );
            let r = theirs["rewards"][t].as_f64().unwrap();
            assert!(
                close(s.reward as f64, r),
                "{name} reward at {t}: ours {}, Gymnasium {r}",
                s.reward
            );
            assert_eq!(
                s.terminated, theirs["terminated"][t],
                "{name} terminated at {t}"
            );
            assert_eq!(
                s.truncated, theirs["truncated"][t],
                "{name} truncated at {t}"
            );
        }
        match task {
            // Random actions topple hopper and walker2d: the episode ends on a termination.
            Locomotion::Hopper | Locomotion::Walker2d => {
                assert!(ep.steps.last().unwrap().terminated, "{name} never fell")
            }
            Locomotion::HalfCheetah => assert_eq!(ep.steps.len(), 1000),
        }
    }
}

#[test]
fn set_state_of_state_round_trips_and_replays_exactly() {
    for task in Locomotion::ALL {
        let mut env = make(task.name()).unwrap();
        env.reset(Some(3));
        for _ in 0..5 {
            env.step(&vec![0.3; task.act_dim()]).unwrap();
        }
        let state = env.state();
        let a = vec![-0.5; task.act_dim()];
        let first = env.step(&a).unwrap();
        env.set_state(&state).unwrap();
        assert_eq!(env.state(), state, "{}", task.name());
        let again = env.step(&a).unwrap();
        assert_eq!(first.observation, again.observation, "{}", task.name());
        assert_eq!(first.reward, again.reward);
        // An observation that determines the state gives one that steps identically (the
        // dynamics do not depend on x).
        if let Some(s) = env.state_of_observation(&first.observation) {
            let mut other = make(task.name()).unwrap();
            other.set_state(&s).unwrap();
            let mut fresh = make(task.name()).unwrap();
            fresh.set_state(&env.state()).unwrap();
            let (x, y) = (other.step(&a).unwrap(), fresh.step(&a).unwrap());
            for (p, q) in x.observation.iter().zip(&y.observation) {
                assert!((p - q).abs() < 1e-4, "{}: {p} vs {q}", task.name());
            }
        }
        let err = env.set_state(&state[1..]).unwrap_err().to_string();
        assert!(err.contains("expected"), "{err}");
    }
}

#[test]
fn d4rl_semantics_that_gymnasium_v5_changed() {
    // The healthy bonus is paid on the step that ends the episode (v5 pays it only while
    // healthy): the terminating step's reward is Δx/dt + 1 − 1e-3·|a|².
    let mut env = cobimo_env::MujocoEnv::new(Locomotion::Hopper, "hopper").unwrap();
    env.reset(Some(0));
    let a = [1.0f32, -1.0, 1.0];
    let last = loop {
        let x0 = env.state()[0];
        let s = env.step(&a).unwrap();
        if s.terminated {
            break (s, x0, env.state()[0]);
        }
        assert!(!s.truncated);
    };
    let (s, x0, x1) = last;
    let want = (x1 - x0) / env.dt() + 1.0 - 1e-3 * 3.0;
    assert!(
        (s.reward as f64 - want).abs() < 1e-4,
        "{} vs {want}",
        s.reward
    );
    // walker2d.xml, not walker2d_v5.xml: gym's asymmetric feet, the right foot's friction
    // 0.9 and the left's 1.9 (v5: 1.9 both).
    let xml = cobimo_env::mujoco_env::model_xml(Locomotion::Walker2d);
    let friction = |geom: &str| {
        let line = xml
            .lines()
            .find(|l| l.contains(&format!("name=\"{geom}\"")))
            .unwrap_or_else(|| panic!("no {geom}"));
        line.split("friction=\"")
            .nth(1)
            .unwrap()
            .split('"')
            .next()
            .unwrap()
            .to_string()
    };
    assert_eq!(friction("foot_geom"), "0.9");
    assert_eq!(friction("foot_left_geom"), "1.9");
    // Bad actions are errors naming the environment.
    let mut env = make("walker2d-medium-v2").unwrap();
    env.reset(Some(0));
    assert!(
        env.step(&[0.0; 5])
            .unwrap_err()
            .to_string()
            .contains("walker2d-medium-v2")
    );
    assert!(
        env.step(&[f32::NAN; 6])
            .unwrap_err()
            .to_string()
            .contains("finite")
    );
    // The termination rule is the simulator's on healthy and fallen observations.
    let rule = termination_rule("hopper").unwrap();
    let mut env = make("hopper").unwrap();
    let o = env.reset(Some(1));
    assert!(!rule.state_is_terminal(&o));
}
