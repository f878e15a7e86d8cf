//! Gymnasium's Pendulum-v1: swing a pole up and keep it upright with bounded torque.
//!
//! State (θ, θ̇) with θ = 0 upright. Step with torque u ∈ [−2, 2], dt = 0.05, g = 10,
//! m = l = 1: cost = norm(θ)² + 0.1 θ̇² + 0.001 u², θ̇ ← clip(θ̇ + (3g/2l · sin θ + 3/(m l²) · u) dt, ±8),
//! θ ← θ + θ̇ dt; observation (cos θ, sin θ, θ̇); reward −cost; reset θ ~ U(−π, π),
//! θ̇ ~ U(−1, 1); 200-step episodes. The arithmetic is `f64`, as numpy does it.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::env::{BoxSpace, Env, NeverTerminal, Step, Termination, check_action, check_state};
use crate::error::{EnvError, Result};

pub const MAX_SPEED: f64 = 8.0;
pub const MAX_TORQUE: f64 = 2.0;
pub const DT: f64 = 0.05;
pub const G: f64 = 10.0;
pub const HORIZON: usize = 200;

/// Gymnasium's `angle_normalize`: into [−π, π) with Python's (non-negative) modulo.
pub fn angle_normalize(x: f64) -> f64 {
    (x + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI) - std::f64::consts::PI
}

/// Gymnasium's cost of torque `u` (clipped) at (θ, θ̇), the state before the step.
pub fn cost(th: f64, thdot: f64, u: f64) -> f64 {
    let u = u.clamp(-MAX_TORQUE, MAX_TORQUE);
    angle_normalize(th).powi(2) + 0.1 * thdot * thdot + 0.001 * u * u
}

/// One step of the dynamics from (θ, θ̇) under torque `u` (clipped): new state and reward.
pub fn dynamics(th: f64, thdot: f64, u: f64) -> ((f64, f64), f64) {
    let cost = cost(th, thdot, u);
    let u = u.clamp(-MAX_TORQUE, MAX_TORQUE);
    let (m, l) = (1.0, 1.0);
    let newthdot = (thdot + (3.0 * G / (2.0 * l) * th.sin() + 3.0 / (m * l * l) * u) * DT)
        .clamp(-MAX_SPEED, MAX_SPEED);
    let newth = th + newthdot * DT;
    ((newth, newthdot), -cost)
}

pub struct Pendulum {
    obs_space: BoxSpace,
    act_space: BoxSpace,
    state: Option<(f64, f64)>,
    rng: ChaCha8Rng,
    steps: usize,
}

impl Default for Pendulum {
    fn default() -> Self {
        Self::new()
    }
}

impl Pendulum {
    pub fn new() -> Self {
        Pendulum {
            obs_space: BoxSpace::new(
                vec![-1.0, -1.0, -MAX_SPEED as f32],
                vec![1.0, 1.0, MAX_SPEED as f32],
            ),
            act_space: BoxSpace::new(vec![-MAX_TORQUE as f32], vec![MAX_TORQUE as f32]),
            state: None,
            rng: ChaCha8Rng::seed_from_u64(0),
            steps: 0,
        }
    }

    fn obs(th: f64, thdot: f64) -> Vec<f32> {
        vec![th.cos() as f32, th.sin() as f32, thdot as f32]
    }
}

impl Env for Pendulum {
    fn id(&self) -> &str {
        "pendulum"
    }
    fn observation_space(&self) -> &BoxSpace {
        &self.obs_space
    }
    fn action_space(&self) -> &BoxSpace {
        &self.act_space
    }
    fn max_episode_steps(&self) -> usize {
        HORIZON
    }
    fn reset(&mut self, seed: Option<u64>) -> Vec<f32> {
        if let Some(s) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(s);
        }
        let th = self
            .rng
            .random_range(-std::f64::consts::PI..std::f64::consts::PI);
        let thdot = self.rng.random_range(-1.0..1.0);
        self.state = Some((th, thdot));
        self.steps = 0;
        Self::obs(th, thdot)
    }
    fn step(&mut self, action: &[f32]) -> Result<Step> {
        let a = check_action(self.id(), &self.act_space, action)?;
        let (th, thdot) = self.state.ok_or(EnvError::NotReset {
            env: "pendulum".into(),
        })?;
        let ((th, thdot), reward) = dynamics(th, thdot, a[0] as f64);
        self.state = Some((th, thdot));
        self.steps += 1;
        Ok(Step {
            observation: Self::obs(th, thdot),
            reward: reward as f32,
            terminated: false,
            truncated: self.steps >= HORIZON,
        })
    }
    fn state(&self) -> Vec<f64> {
        let (th, thdot) = self.state.unwrap_or((0.0, 0.0));
        vec![th, thdot]
    }
    fn set_state(&mut self, state: &[f64]) -> Result<()> {
        check_state(self.id(), state, 2)?;
        self.state = Some((state[0], state[1]));
        Ok(())
    }
    fn state_of_observation(&self, obs: &[f32]) -> Option<Vec<f64>> {
        // Observations are (cos θ, sin θ, θ̇).
        (obs.len() == 3).then(|| vec![(obs[1] as f64).atan2(obs[0] as f64), obs[2] as f64])
    }
    fn termination(&self) -> Box<dyn Termination> {
        Box::new(NeverTerminal)
    }
    fn reward_of_transition(&self, obs: &[f32], action: &[f32], _: &[f32]) -> Option<f32> {
        let state = self.state_of_observation(obs)?;
        Some(-cost(state[0], state[1], *action.first()? as f64) as f32)
    }
}

/// A swing-up controller: pump energy towards the upright rest energy with maximal torque,
/// and hold the top with PD once near it. Stands in for the "expert" of the reference
/// scores. `obs` is (cos θ, sin θ, θ̇).
pub fn swing_up_action(obs: &[f32]) -> f32 {
    let (c, s, thdot) = (obs[0] as f64, obs[1] as f64, obs[2] as f64);
    let th = s.atan2(c);
    // θ̈ = 15 sin θ + 3u, so E = θ̇²/2 + 15 cos θ is conserved at u = 0 and is 15 upright.
    let energy = 0.5 * thdot * thdot + 15.0 * c;
    let u = if c > 0.9 && thdot.abs() < 4.0 {
        -(10.0 * th + 2.0 * thdot)
    } else {
        (15.0 - energy) * thdot
    };
    u.clamp(-MAX_TORQUE, MAX_TORQUE) as f32
}
