//! The simulator standing in for the forward model: the forward half of the buffer is
//! whole true rollouts, the backward half the models'.

use cobimo_data::{Column, Dataset, DatasetMeta};
use cobimo_env::NeverTerminal;
use cobimo_models::Sample;
use cobimo_rollout::{
    Components, Dynamics, Policy, Result, RolloutConfig, SimulatorSteps, rollout,
};
use rand_chacha::ChaCha8Rng;

const ENV: &str = "pointmaze-umaze";

/// A model no rollout may step with: every next state is far off the maze.
struct Wrong;

impl Dynamics for Wrong {
    fn sample(&self, states: &[f32], _: &[f32], _: &mut ChaCha8Rng) -> Result<Sample> {
        let rows = states.len() / 4;
        Ok(Sample {
            states: vec![1e3; states.len()],
            rewards: vec![7.0; rows],
            members: vec![3; rows],
        })
    }
}

/// A backward model that keeps the state: its earlier states stay in the data's range.
struct Still;

impl Dynamics for Still {
    fn sample(&self, states: &[f32], _: &[f32], _: &mut ChaCha8Rng) -> Result<Sample> {
        let rows = states.len() / 4;
        Ok(Sample {
            states: states.to_vec(),
            rewards: vec![0.0; rows],
            members: vec![0; rows],
        })
    }
}

/// The same action everywhere.
struct Push([f32; 2]);

impl Policy for Push {
    fn sample(&self, states: &[f32], _: &mut ChaCha8Rng) -> Result<Vec<f32>> {
        Ok(self.0.repeat(states.len() / 4))
    }
}

/// 60 rows of one run of the maze under a fixed push.
fn maze_data() -> Dataset {
    let mut env = cobimo_env::make(ENV).unwrap();
    let mut ds = Dataset::empty(DatasetMeta::new(ENV, 4, 2, "test"));
    let mut s = env.reset(Some(3));
    for t in 0..60 {
        let a = [0.6 * ((t / 10) % 2) as f32 - 0.3, 0.4];
        let step = env.step(&a).unwrap();
        ds.push(&s, &a, step.reward, &step.observation, false, false);
        s = step.observation;
    }
    ds
}

fn i64s(ds: &Dataset, name: &str) -> Vec<i64> {
    match &ds.extra[name] {
        Column::I64(v) => v.clone(),
        other => panic!("{name}: {other:?}"),
    }
}

#[test]
fn the_forward_half_is_the_simulators_rollouts_and_the_backward_half_the_models() {
    let ds = maze_data();
    let cfg = RolloutConfig {
        k1: 4,
        k2: 3,
        candidates: 2,
        size: Some(140),
        ..Default::default()
    };
    let steps = SimulatorSteps::new(cobimo_env::make(ENV).unwrap());
    let comps = Components {
        forward_model: &Wrong,
        forward_steps: Some(&steps),
        backward_model: &Still,
        forward_policy: &Push([0.5, -0.25]),
        backward_policy: &Push([0.0, 0.0]),
        termination: &NeverTerminal,
    };
    let (buf, stats) = rollout(&ds, &comps, &cfg, 11).unwrap();
    assert_eq!(buf.len(), 140);
    assert_eq!(
        stats.forward.transitions, 80,
        "20 trajectories of 4 forward steps"
    );
    let (off, member, traj) = (
        i64s(&buf, "offset"),
        i64s(&buf, "member"),
        i64s(&buf, "trajectory"),
    );
    let mut sim = cobimo_env::make(ENV).unwrap();
    sim.reset(Some(0));
    for i in 0..buf.len() {
        if off[i] < 0 {
            // The backward model's rows: its state kept, its member.
            assert_eq!(buf.observation(i), buf.next_observation(i), "row {i}");
            assert_eq!(member[i], 0, "row {i}");
            continue;
        }
        // Each forward row is the simulator's step from its state with the policy's action.
        assert_eq!(buf.action(i), [0.5, -0.25]);
        let state = sim.state_of_observation(buf.observation(i)).unwrap();
        sim.set_state(&state).unwrap();
        let step = sim.step(buf.action(i)).unwrap();
        assert_eq!(buf.next_observation(i), step.observation, "row {i}");
        assert_eq!(buf.rewards[i], step.reward, "row {i}");
        assert_eq!(member[i], -1, "row {i}: no ensemble member made it");
        // And the next forward row starts where this one ended: a whole rollout.
        if i + 1 < buf.len() && traj[i + 1] == traj[i] {
            assert_eq!(buf.next_observation(i), buf.observation(i + 1), "row {i}");
        }
    }
}
