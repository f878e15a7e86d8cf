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
            // And the same reward (what `rollout.rewards = "simulator"` relies on): the
            // forward reward is a difference of x, whatever x starts at.
            let (p, q) = (x.reward, y.reward);
            assert!((p - q).abs() < 1e-3, "{}: reward {p} vs {q}", task.name());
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

/// Away from walls, D4RL's MuJoCo maze and the native point maze are the same point mass
/// (the native one integrates MuJoCo's Euler step with implicit damping by hand): from a
/// cell centre, 20 steps of seeded actions agree to 1e-6.
#[test]
fn maze2d_in_open_space_is_the_native_point_mass() {
    let mut mj = make("maze2d-medium").unwrap();
    let native = cobimo_env::make_pointmaze("pointmaze-medium").unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    // Medium maze, row 1-2 x columns 1-2 is a 2 × 2 open block (in both conventions the
    // ball stays clear of walls for 20 small steps from its middle).
    let mut s = [1.5, 1.5, 0.0, 0.0];
    mj.reset(Some(0));
    mj.set_state(&s).unwrap();
    for t in 0..20 {
        let a = [rng.random_range(-0.3..0.3), rng.random_range(-0.3..0.3)];
        let ours = mj.step(&[a[0] as f32, a[1] as f32]).unwrap();
        s = cobimo_env::PointMaze::dynamics(
            native.map(),
            s,
            [a[0] as f32 as f64, a[1] as f32 as f64],
        );
        let got = mj.state();
        for k in 0..4 {
            assert!(
                (got[k] - s[k]).abs() < 1e-6,
                "step {t}, {k}: MuJoCo {}, native {}",
                got[k],
                s[k]
            );
        }
        assert_eq!(ours.observation[0], got[0] as f32);
    }
}

#[test]
fn maze2d_walls_hold_and_the_goal_pays() {
    let mut env = make("maze2d-umaze").unwrap();
    let map = cobimo_env::make_pointmaze("pointmaze-umaze")
        .unwrap()
        .map()
        .clone();
    env.reset(Some(3));
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for _ in 0..3000 {
        let a = [
            rng.random_range(-1.0..1.0f32),
            rng.random_range(-1.0..1.0f32),
        ];
        let s = env.step(&a).unwrap();
        if s.truncated {
            env.reset(None);
            continue;
        }
        // Wall (w, h) is the box (w + 1, h + 1) ± 0.5 in the world, i.e. (w − 0.2, h − 0.2)
        // in qpos; the ball (radius 0.1) never sinks more than MuJoCo's soft contact into it.
        let (x, y) = (s.observation[0] as f64, s.observation[1] as f64);
        for w in 0..map.rows as i64 {
            for h in 0..map.cols as i64 {
                if map.is_wall(w, h) {
                    let (dx, dy) = ((x - (w as f64 - 0.2)).abs(), (y - (h as f64 - 0.2)).abs());
                    assert!(
                        dx > 0.55 || dy > 0.55,
                        "inside wall ({w}, {h}) at ({x}, {y})"
                    );
                }
            }
        }
    }
    // D4RL's goal for the U-maze is cell (1, 1) in qpos coordinates; sparse reward 1 there.
    env.set_state(&[1.0, 1.0, 0.0, 0.0]).unwrap();
    assert_eq!(env.step(&[0.0, 0.0]).unwrap().reward, 1.0);
    env.set_state(&[3.0, 1.0, 0.0, 0.0]).unwrap();
    assert_eq!(env.step(&[0.0, 0.0]).unwrap().reward, 0.0);
    // D4RL dataset ids name the task; its reference scores are D4RL's.
    assert_eq!(
        make("maze2d-large-dense-v1").unwrap().max_episode_steps(),
        800
    );
    assert!(cobimo_env::reference_scores("maze2d-umaze").is_some());
}

/// D4RL's waypoint controller drives the MuJoCo maze too (its walls 0.2 off the cells):
/// over 20 episodes per maze its mean return is in the range of D4RL's expert reference
/// (umaze 161.9, medium 277.4, large 274.0) — far above the random policy's.
#[test]
fn the_waypoint_controller_solves_the_mujoco_mazes() {
    for (id, expert) in [
        ("maze2d-umaze", 161.86),
        ("maze2d-medium", 277.39),
        ("maze2d-large", 273.99),
    ] {
        let r = cobimo_env::measure_reference_scores(id, 20).unwrap();
        eprintln!(
            "{id}: random {:.1}, controller {:.1} (D4RL expert {expert})",
            r.min, r.max
        );
        assert!(r.max > 0.6 * expert, "{id}: controller {:.1}", r.max);
        assert!(r.max > 3.0 * r.min.max(1.0), "{id}: {r:?}");
    }
}
