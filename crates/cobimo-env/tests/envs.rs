//! The native environments against closed forms, the maze controller, walls, seeds.

use cobimo_data::write_parquet;
use cobimo_env::controller::{greedy_path, q_iteration};
use cobimo_env::pendulum::{angle_normalize, dynamics};
use cobimo_env::pointmaze::{DAMPING, DT, GEAR, MASS, MAX_SPEED, RADIUS};
use cobimo_env::{
    BehaviourLog, CollectConfig, Env, EnvError, PolicyKind, WaypointController, behaviour_of,
    collect, make, make_pointmaze, recipe_of, replay_behaviour,
};
use rand::{Rng, SeedableRng};

#[test]
fn pendulum_step_matches_the_closed_form() {
    // θ = 0.5, θ̇ = −1, u = 1.5, worked by hand from Pendulum-v1's step:
    // cost = 0.5² + 0.1·1² + 0.001·1.5² = 0.35225
    // θ̇' = −1 + (15 sin 0.5 + 3·1.5)·0.05 = −1 + (7.191383079063045 + 4.5)·0.05 = −0.4154308460468477
    // θ'  = 0.5 + 0.05 θ̇' = 0.4792284576976576
    let ((th, thdot), r) = dynamics(0.5, -1.0, 1.5);
    assert!((r + 0.35225).abs() < 1e-15, "{r}");
    assert!((thdot + 0.415_430_846_046_847_7).abs() < 1e-15, "{thdot}");
    assert!((th - 0.4792284576976576).abs() < 1e-15, "{th}");
    // Torque is clipped to ±2 and speed to ±8.
    let ((_, v), r) = dynamics(0.0, 7.9, 100.0);
    assert_eq!(v, 8.0);
    assert!((r + (0.1 * 7.9 * 7.9 + 0.001 * 4.0)).abs() < 1e-12);
    // Through the Env interface: observation (cos θ', sin θ', θ̇') as f32, reward −cost.
    let mut env = make("pendulum").unwrap();
    env.reset(Some(3));
    env.set_state(&[0.5, -1.0]).unwrap();
    let s = env.step(&[1.5]).unwrap();
    assert_eq!(
        s.observation,
        vec![
            0.4792284576976576f64.cos() as f32,
            0.4792284576976576f64.sin() as f32,
            -0.415_430_84_f32
        ]
    );
    assert_eq!(s.reward, -0.35225f32);
}

#[test]
fn angle_normalize_uses_python_modulo() {
    let pi = std::f64::consts::PI;
    assert!((angle_normalize(3.0 * pi / 2.0) + pi / 2.0).abs() < 1e-12);
    assert!((angle_normalize(-3.0 * pi / 2.0) - pi / 2.0).abs() < 1e-12);
    assert_eq!(angle_normalize(pi), -pi);
}

#[test]
fn pendulum_episodes_last_200_steps() {
    let mut env = make("pendulum").unwrap();
    env.reset(Some(0));
    for t in 1..=200 {
        let s = env.step(&[0.0]).unwrap();
        assert_eq!(s.truncated, t == 200);
    }
}

#[test]
fn q_iteration_paths_are_shortest() {
    let maze = make_pointmaze("pointmaze-umaze").unwrap();
    let map = maze.map();
    // U-maze: from (3,1) around the bend to the goal (1,1): (3,2) (3,3) (2,3) (1,3) (1,2) (1,1).
    let q = q_iteration(map, map.goal, 0.99);
    assert_eq!(
        greedy_path(map, &q, (3, 1), map.goal),
        vec![(3, 2), (3, 3), (2, 3), (1, 3), (1, 2), (1, 1)]
    );
}

#[test]
fn controller_reaches_the_goal_from_every_open_cell() {
    for id in ["pointmaze-umaze", "pointmaze-medium", "pointmaze-large"] {
        let mut env = make_pointmaze(id).unwrap();
        let goal = env.target();
        let cells = env.map().reset_cells();
        for &(i, j) in &cells {
            let mut ctrl = WaypointController::new(env.map().clone());
            env.reset(Some(0));
            env.set_state(&[i as f64, j as f64, 0.0, 0.0]).unwrap();
            let mut obs: Vec<f32> = env.state().iter().map(|&v| v as f32).collect();
            let mut reached = None;
            for t in 0..env.max_episode_steps() {
                let (a, solved) = ctrl.action(
                    [obs[0] as f64, obs[1] as f64],
                    [obs[2] as f64, obs[3] as f64],
                    goal,
                );
                if solved {
                    reached = Some(t);
                    break;
                }
                obs = env.step(&a).unwrap().observation;
            }
            assert!(
                reached.is_some(),
                "{id}: controller did not reach the goal from cell ({i}, {j})"
            );
        }
    }
}

#[test]
fn the_ball_never_passes_through_a_wall() {
    for id in ["pointmaze-umaze", "pointmaze-medium", "pointmaze-large"] {
        let mut env = make_pointmaze(id).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        env.reset(Some(1));
        let mut prev = env.state();
        let mut hits = 0;
        for t in 0..20_000 {
            // Bang-bang actions push the ball into walls often.
            let a = [
                if rng.random::<bool>() { 1.0 } else { -1.0 },
                rng.random_range(-1.0..=1.0f32),
            ];
            let s = env.step(&a).unwrap();
            let p = env.state();
            assert!(
                !env.map().collides([p[0], p[1]]),
                "{id} step {t}: ball inside a wall at {p:?}"
            );
            // A move is at most dt·(m·5 + dt·gear)/(m + dt·damping) ≈ 0.052 per axis, less
            // than the ball's radius, so no wall can be jumped.
            let max_move = DT * (MASS * MAX_SPEED + DT * GEAR) / (MASS + DT * DAMPING);
            assert!(max_move < RADIUS);
            assert!(
                (p[0] - prev[0]).abs() <= max_move + 1e-12
                    && (p[1] - prev[1]).abs() <= max_move + 1e-12
            );
            let (ci, cj) = (p[0].round() as i64, p[1].round() as i64);
            assert!(!env.map().is_wall(ci, cj), "{id}: centre in a wall cell");
            if p[2] == 0.0 || p[3] == 0.0 {
                hits += 1;
            }
            prev = p;
            if s.truncated {
                env.reset(None);
                prev = env.state();
            }
        }
        assert!(hits > 100, "{id}: the walls were hardly touched ({hits})");
    }
}

/// The reward of a transition, from its observations alone, is the one the step paid: on
/// every task whose observations determine it (the mazes, sparse and dense, and the
/// pendulum), over random actions from random resets, and a sparse maze pays 1 for a next
/// state at its goal; the locomotion tasks have none.
#[test]
fn reward_of_transition_is_what_the_step_paid() {
    for id in cobimo_env::known_ids() {
        let mut env = make(id).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut obs = env.reset(Some(11));
        let mut priced = 0;
        for _ in 0..3000 {
            let a: Vec<f32> = (0..env.action_space().dim())
                .map(|_| rng.random_range(-1.5..1.5f32))
                .collect();
            let step = env.step(&a).unwrap();
            if let Some(r) = env.reward_of_transition(&obs, &a, &step.observation) {
                // The pendulum's θ comes back through atan2 of f32 cos and sin.
                let tol = 1e-5 * (1.0 + step.reward.abs());
                assert!(
                    (r - step.reward).abs() <= tol,
                    "{id}: {r} against {}",
                    step.reward
                );
                priced += 1;
            }
            obs = if step.truncated || step.terminated {
                env.reset(None)
            } else {
                step.observation
            };
        }
        let mazes_or_pendulum = id.contains("maze") || id == "pendulum";
        assert_eq!(priced, if mazes_or_pendulum { 3000 } else { 0 }, "{id}");
        if id.contains("maze") && !id.ends_with("dense") {
            let [x, y] = make_pointmaze(id).unwrap().target().map(|v| v as f32);
            let r = |next: [f32; 4]| env.reward_of_transition(&[0.0; 4], &[0.0; 2], &next);
            assert_eq!(r([x + 0.3, y - 0.3, 1.0, 0.0]), Some(1.0), "{id}");
            assert_eq!(r([x + 0.6, y, 0.0, 0.0]), Some(0.0), "{id}");
        }
    }
}

#[test]
fn set_state_round_trips() {
    for id in cobimo_env::known_ids() {
        let mut env = make(id).unwrap();
        env.reset(Some(5));
        let a = vec![0.3; env.action_space().dim()];
        env.step(&a).unwrap();
        let s = env.state();
        let next = env.step(&a).unwrap();
        env.set_state(&s).unwrap();
        assert_eq!(env.state(), s);
        assert_eq!(env.step(&a).unwrap().observation, next.observation, "{id}");
    }
}

#[test]
fn bad_inputs_are_errors() {
    assert!(matches!(
        make("hopper-v9"),
        Err(EnvError::UnknownEnv { .. })
    ));
    let mut env = make("pointmaze-umaze").unwrap();
    assert!(matches!(
        env.step(&[0.0, 0.0]),
        Err(EnvError::NotReset { .. })
    ));
    env.reset(Some(0));
    let e = env.step(&[0.0]).unwrap_err();
    assert_eq!(
        e.to_string(),
        "pointmaze-umaze: action has 1 values, the action space has 2"
    );
    let e = env.step(&[0.0, f32::NAN]).unwrap_err();
    assert!(e.to_string().contains("action value 1 is NaN"), "{e}");
    assert!(env.set_state(&[1.0]).is_err());
    let cfg = CollectConfig {
        env: "pendulum".into(),
        policy: "expert".parse().unwrap_or(PolicyKind::Random),
        noise: 0.0,
        steps: 1,
    };
    assert_eq!(cfg.policy, PolicyKind::Random);
    assert!("expert".parse::<PolicyKind>().is_err());
}

fn collect_bytes(cfg: &CollectConfig, seed: u64) -> Vec<u8> {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("d.parquet");
    write_parquet(&collect(cfg, seed).unwrap(), &path).unwrap();
    std::fs::read(path).unwrap()
}

#[test]
fn same_seed_same_dataset_bytes() {
    let cfg = CollectConfig {
        env: "pointmaze-umaze".into(),
        policy: PolicyKind::Controller,
        noise: 0.5,
        steps: 2_000,
    };
    let a = collect_bytes(&cfg, 7);
    assert_eq!(a, collect_bytes(&cfg, 7));
    assert_ne!(a, collect_bytes(&cfg, 8));
}

#[test]
fn the_replayed_behaviour_acts_at_each_row_as_the_collection_did() {
    let maze = |noise| CollectConfig {
        env: "pointmaze-umaze".into(),
        policy: PolicyKind::Controller,
        noise,
        steps: 1_500,
    };
    let env = make("pointmaze-umaze").unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    // Noiseless: the policy as it stood at each row (its goal, plan and waypoint) gives
    // D's action there, through every goal the controller reached and every waypoint.
    let (ds, log) = replay_behaviour(&maze(0.0), 3).unwrap();
    let collected = collect(&maze(0.0), 3).unwrap();
    assert_eq!(
        (ds.observations.clone(), ds.actions.clone()),
        (collected.observations, collected.actions)
    );
    assert_eq!(log.len(), ds.len());
    for row in 0..ds.len() {
        let mut at = log.at(row);
        let a = log.act(&mut at, env.as_ref(), ds.observation(row), &mut rng);
        assert_eq!(a, ds.action(row), "row {row}");
    }
    // With the collection's noise the actions are the noisy policy's: inside the box,
    // rarely D's own (only where both coordinates clip to the same corner), the same for
    // the same generator.
    let (ds, log) = replay_behaviour(&maze(0.5), 3).unwrap();
    let act = |row: usize, seed: u64| {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        log.act(
            &mut log.at(row),
            env.as_ref(),
            ds.observation(row),
            &mut rng,
        )
    };
    let same = (0..ds.len()).filter(|&r| act(r, 1) == ds.action(r)).count();
    assert!(same < ds.len() / 10, "{same} rows kept D's noisy action");
    assert!((0..ds.len()).all(|r| act(r, 1).iter().all(|v| (-1.0..=1.0).contains(v))));
    assert_eq!(act(700, 2), act(700, 2));
    assert_ne!(act(700, 2), act(700, 4));
    // Before the noise: the policy's own aim, which the collection's noise then moves and
    // the box clips, the generator drawing the policy's own draws first.
    let noise = rand_distr::Normal::new(0.0f32, 0.5).unwrap();
    for row in (0..ds.len()).step_by(37) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let obs = ds.observation(row);
        let mut aim =
            BehaviourLog::act_without_noise(&mut log.at(row), env.as_ref(), obs, &mut rng);
        for v in &mut aim {
            *v = (*v + rand_distr::Distribution::sample(&noise, &mut rng)).clamp(-1.0, 1.0);
        }
        assert_eq!(aim, act(row, 5), "row {row}");
    }
}

#[test]
fn a_collected_dataset_names_the_behaviour_that_replays_it() {
    let cfg = CollectConfig {
        env: "pointmaze-umaze".into(),
        policy: PolicyKind::Controller,
        noise: 0.3,
        steps: 400,
    };
    let mut ds = collect(&cfg, 9).unwrap();
    assert_eq!(
        recipe_of(&ds.meta.env, &ds.meta.source),
        Some((cfg.clone(), 9))
    );
    assert_eq!(behaviour_of(&ds).unwrap().len(), 400);
    // Rows that are not the recipe's, and a source that is no recipe, are refused.
    ds.actions[10] += 0.01;
    let err = behaviour_of(&ds).err().unwrap().to_string();
    assert!(err.contains("not those its source"), "{err}");
    ds.meta.source = "import:d4rl".into();
    let err = behaviour_of(&ds).err().unwrap().to_string();
    assert!(err.contains("not collected by `collect`"), "{err}");
    assert_eq!(
        recipe_of(
            "pointmaze-umaze",
            "collect:policy=sac,noise=0,steps=5,seed=1"
        ),
        None
    );
}

#[test]
fn maze_collection_is_d4rl_style() {
    let cfg = CollectConfig {
        env: "pointmaze-umaze".into(),
        policy: PolicyKind::Controller,
        noise: 0.0,
        steps: 1_000,
    };
    let ds = collect(&cfg, 0).unwrap();
    assert_eq!(ds.len(), 1_000);
    // One long run cut into 300-step episodes: timeouts at 299, 599, 899; s' of a timeout row
    // is the next row's s (the log runs on).
    let timeouts: Vec<usize> = (0..ds.len()).filter(|&i| ds.timeouts[i]).collect();
    assert_eq!(timeouts, vec![299, 599, 899]);
    assert!(ds.terminals.iter().all(|t| !t));
    for i in 0..ds.len() - 1 {
        assert_eq!(ds.next_observation(i), ds.observation(i + 1), "row {i}");
    }
    assert_eq!(ds.episode.as_ref().unwrap()[300], 1);
    assert_eq!(ds.step.as_ref().unwrap()[300], 0);
    // The controller reaches goals all over the maze, and rewards are for the evaluation
    // goal, so some but not all rows are rewarded.
    let rewarded = ds.rewards.iter().filter(|&&r| r > 0.0).count();
    assert!(rewarded > 20 && rewarded < 900, "{rewarded}");
    assert_eq!(ds.meta.ref_max_score, Some(213.25));
}

#[test]
fn random_pendulum_collection_resets_every_episode() {
    let cfg = CollectConfig {
        env: "pendulum".into(),
        policy: PolicyKind::Random,
        noise: 0.0,
        steps: 450,
    };
    let ds = collect(&cfg, 0).unwrap();
    let timeouts: Vec<usize> = (0..ds.len()).filter(|&i| ds.timeouts[i]).collect();
    assert_eq!(timeouts, vec![199, 399]);
    assert_ne!(
        ds.next_observation(199),
        ds.observation(200),
        "a new episode starts from a reset"
    );
    assert!(ds.actions.iter().all(|a| (-2.0..=2.0).contains(a)));
}

#[test]
fn reference_table_is_what_measurement_gives() {
    // The native tasks (the MuJoCo ones use D4RL's table).
    for id in cobimo_env::native_ids() {
        let measured =
            cobimo_env::measure_reference_scores(id, cobimo_env::scores::REFERENCE_EPISODES)
                .unwrap();
        assert_eq!(
            Some(measured),
            cobimo_env::native_reference_scores(id),
            "{id}: rerun the reference_scores example"
        );
        assert!(measured.max > measured.min);
    }
}
