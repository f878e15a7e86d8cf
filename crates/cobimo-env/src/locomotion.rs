//! The MuJoCo locomotion tasks D4RL's Gym datasets come from — hopper, walker2d,
//! halfcheetah — as data: their dimensions, reward weights, healthy ranges, reset noise and
//! horizon, and their termination rule on observations. Always built: the rule applies to
//! model rollouts of imported D4RL data without the simulator; the simulator itself is
//! `mujoco_env` (the `mujoco` feature).
//!
//! The numbers are those of gym's v2/v3 classes, which D4RL's data and scores were made
//! with, and which Gymnasium's v4 classes keep unchanged (README: Environments):
//! frame skip 4 (hopper, walker2d) or 5 (halfcheetah), reward = Δx/dt + healthy bonus on
//! every step (the episode ends on the first unhealthy step, so it is paid there too) −
//! ctrl_cost_weight·|a|², observation = `qpos[1:] ++ qvel` (clipped to ±10 for hopper and
//! walker2d), reset = the model's initial state plus U(±scale) on qpos and U(±scale)
//! (hopper, walker2d) or scale·N(0, 1) (halfcheetah) on qvel, 1000-step episodes.
//! Gymnasium's v5 classes differ (no bonus on the unhealthy step, `walker2d_v5.xml` with a
//! new foot friction); those are not what D4RL measured.

use crate::env::Termination;

/// One of the three tasks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Locomotion {
    Hopper,
    Walker2d,
    HalfCheetah,
}

/// The healthy set of hopper and walker2d: z and pitch (`qpos[1]`, `qpos[2]`) strictly inside
/// their ranges, and (hopper) every entry of `qpos[2:] ++ qvel` inside ±`state`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HealthyRange {
    pub z: (f64, f64),
    pub angle: (f64, f64),
    pub state: Option<f64>,
}

/// How the initial velocities are perturbed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum VelocityNoise {
    Uniform,
    Gaussian,
}

impl Locomotion {
    pub const ALL: [Locomotion; 3] = [
        Locomotion::Hopper,
        Locomotion::Walker2d,
        Locomotion::HalfCheetah,
    ];

    /// The task of an id: the bare name (`hopper`) or a D4RL dataset id of it
    /// (`hopper-medium-v2`, `halfcheetah-expert-v2`; not `hopper-v9`).
    pub fn parse(id: &str) -> Option<Locomotion> {
        Self::ALL.into_iter().find(|t| {
            let name = t.name();
            id == name
                || (id.strip_prefix(name).is_some_and(|r| r.starts_with('-'))
                    && cobimo_data::reference_scores(id).is_some())
        })
    }

    pub fn name(self) -> &'static str {
        match self {
            Locomotion::Hopper => "hopper",
            Locomotion::Walker2d => "walker2d",
            Locomotion::HalfCheetah => "halfcheetah",
        }
    }

    /// Gymnasium's environment of the same semantics, for the conformance test.
    pub fn gymnasium_id(self) -> &'static str {
        match self {
            Locomotion::Hopper => "Hopper-v4",
            Locomotion::Walker2d => "Walker2d-v4",
            Locomotion::HalfCheetah => "HalfCheetah-v4",
        }
    }

    /// The model file (Gymnasium's assets; `walker2d.xml`, not `walker2d_v5.xml`).
    pub fn model_file(self) -> &'static str {
        match self {
            Locomotion::Hopper => "hopper.xml",
            Locomotion::Walker2d => "walker2d.xml",
            Locomotion::HalfCheetah => "half_cheetah.xml",
        }
    }

    /// (qpos, qvel) sizes of the model.
    pub fn state_dims(self) -> (usize, usize) {
        match self {
            Locomotion::Hopper => (6, 6),
            Locomotion::Walker2d | Locomotion::HalfCheetah => (9, 9),
        }
    }

    pub fn obs_dim(self) -> usize {
        let (nq, nv) = self.state_dims();
        nq - 1 + nv
    }

    pub fn act_dim(self) -> usize {
        match self {
            Locomotion::Hopper => 3,
            Locomotion::Walker2d | Locomotion::HalfCheetah => 6,
        }
    }

    pub fn frame_skip(self) -> usize {
        match self {
            Locomotion::HalfCheetah => 5,
            _ => 4,
        }
    }

    pub fn ctrl_cost_weight(self) -> f64 {
        match self {
            Locomotion::HalfCheetah => 0.1,
            _ => 1e-3,
        }
    }

    /// Paid on every step (including the terminating one), 0 for halfcheetah.
    pub fn healthy_reward(self) -> f64 {
        match self {
            Locomotion::HalfCheetah => 0.0,
            _ => 1.0,
        }
    }

    pub fn healthy_range(self) -> Option<HealthyRange> {
        match self {
            Locomotion::Hopper => Some(HealthyRange {
                z: (0.7, f64::INFINITY),
                angle: (-0.2, 0.2),
                state: Some(100.0),
            }),
            Locomotion::Walker2d => Some(HealthyRange {
                z: (0.8, 2.0),
                angle: (-1.0, 1.0),
                state: None,
            }),
            Locomotion::HalfCheetah => None,
        }
    }

    /// |qvel| is clipped to this in observations (hopper, walker2d).
    pub fn velocity_clip(self) -> Option<f64> {
        match self {
            Locomotion::HalfCheetah => None,
            _ => Some(10.0),
        }
    }

    pub fn reset_noise(self) -> (f64, VelocityNoise) {
        match self {
            Locomotion::HalfCheetah => (0.1, VelocityNoise::Gaussian),
            _ => (5e-3, VelocityNoise::Uniform),
        }
    }

    pub fn max_episode_steps(self) -> usize {
        1000
    }

    /// Whether the full state (qpos ++ qvel) is healthy, as the simulator decides.
    pub fn is_healthy_state(self, qpos: &[f64], qvel: &[f64]) -> bool {
        let Some(h) = self.healthy_range() else {
            return true;
        };
        let inside = |v: f64, (lo, hi): (f64, f64)| lo < v && v < hi;
        let state_ok = h.state.is_none_or(|bound| {
            qpos[2..]
                .iter()
                .chain(qvel)
                .all(|&v| inside(v, (-bound, bound)))
        });
        state_ok && inside(qpos[1], h.z) && inside(qpos[2], h.angle)
    }

    /// The observation of a state: `qpos[1:] ++ qvel`, velocities clipped where the task does.
    pub fn observation(self, qpos: &[f64], qvel: &[f64]) -> Vec<f32> {
        let clip = self.velocity_clip().unwrap_or(f64::INFINITY);
        qpos[1..]
            .iter()
            .copied()
            .chain(qvel.iter().map(|v| v.clamp(-clip, clip)))
            .map(|v| v as f32)
            .collect()
    }

    /// A simulator state for an observation, with x = 0 (the dynamics do not depend on it);
    /// None where a clipped velocity hides the true one.
    pub fn state_of_observation(self, obs: &[f32]) -> Option<Vec<f64>> {
        let (nq, _) = self.state_dims();
        if obs.len() != self.obs_dim() {
            return None;
        }
        if let Some(clip) = self.velocity_clip()
            && obs[nq - 1..].iter().any(|v| (*v as f64).abs() >= clip)
        {
            return None;
        }
        Some(
            std::iter::once(0.0)
                .chain(obs.iter().map(|&v| v as f64))
                .collect(),
        )
    }
}

/// The task's termination rule on observations: hopper and walker2d end on an unhealthy
/// state, halfcheetah never. From an observation the rule sees `qpos[1:]` and the (clipped)
/// velocities; hopper's ±100 bound on |qvel| is beyond the ±10 clip, so only the
/// simulator can apply that part.
#[derive(Debug, Clone, Copy)]
pub struct LocomotionTermination(pub Locomotion);

impl Termination for LocomotionTermination {
    fn state_is_terminal(&self, obs: &[f32]) -> bool {
        let task = self.0;
        if task.healthy_range().is_none() || obs.len() != task.obs_dim() {
            return false;
        }
        let (nq, _) = task.state_dims();
        let qpos: Vec<f64> = std::iter::once(0.0)
            .chain(obs[..nq - 1].iter().map(|&v| v as f64))
            .collect();
        let qvel: Vec<f64> = obs[nq - 1..].iter().map(|&v| v as f64).collect();
        // A NaN prediction fails every comparison: unhealthy, as in the simulator.
        !task.is_healthy_state(&qpos, &qvel)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_name_their_task() {
        assert_eq!(Locomotion::parse("hopper"), Some(Locomotion::Hopper));
        assert_eq!(
            Locomotion::parse("hopper-medium-replay-v2"),
            Some(Locomotion::Hopper)
        );
        assert_eq!(
            Locomotion::parse("halfcheetah-expert-v2"),
            Some(Locomotion::HalfCheetah)
        );
        assert_eq!(Locomotion::parse("walker2d"), Some(Locomotion::Walker2d));
        assert_eq!(Locomotion::parse("hopperx"), None);
        assert_eq!(Locomotion::parse("hopper-v9"), None);
        assert_eq!(Locomotion::parse("hopper-mediocre-v2"), None);
        assert_eq!(Locomotion::parse("pointmaze-umaze"), None);
        for t in Locomotion::ALL {
            assert_eq!(Locomotion::parse(t.name()), Some(t));
        }
        assert_eq!(Locomotion::Hopper.obs_dim(), 11);
        assert_eq!(Locomotion::Walker2d.obs_dim(), 17);
        assert_eq!(Locomotion::HalfCheetah.obs_dim(), 17);
    }

    #[test]
    fn termination_follows_the_healthy_ranges() {
        let hopper = LocomotionTermination(Locomotion::Hopper);
        let mut obs = vec![1.25f32, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        assert!(!hopper.state_is_terminal(&obs));
        obs[0] = 0.69; // fell below 0.7
        assert!(hopper.state_is_terminal(&obs));
        obs[0] = 1.25;
        obs[1] = 0.21; // pitched beyond 0.2
        assert!(hopper.state_is_terminal(&obs));
        obs[1] = 0.0;
        obs[3] = 100.5; // a joint angle out of ±100
        assert!(hopper.state_is_terminal(&obs));
        obs[3] = f32::NAN;
        assert!(hopper.state_is_terminal(&obs));

        let walker = LocomotionTermination(Locomotion::Walker2d);
        let mut obs = vec![1.25f32; 17];
        obs[1] = 0.0;
        assert!(!walker.state_is_terminal(&obs));
        obs[0] = 2.01; // walker2d's z must stay below 2
        assert!(walker.state_is_terminal(&obs));
        obs[0] = 1.25;
        obs[1] = -1.01;
        assert!(walker.state_is_terminal(&obs));
        obs[1] = 0.0;
        obs[5] = 500.0; // walker2d has no state bound
        assert!(!walker.state_is_terminal(&obs));

        let cheetah = LocomotionTermination(Locomotion::HalfCheetah);
        assert!(!cheetah.state_is_terminal(&[-50.0; 17]));
    }

    #[test]
    fn observations_clip_velocities_where_the_task_does() {
        let qpos = [3.0, 1.2, 0.1, 0.2, 0.3, 0.4];
        let qvel = [11.0, -12.0, 0.5, 0.0, 9.0, -10.5];
        let obs = Locomotion::Hopper.observation(&qpos, &qvel);
        assert_eq!(
            obs,
            [1.2, 0.1, 0.2, 0.3, 0.4, 10.0, -10.0, 0.5, 0.0, 9.0, -10.0]
        );
        // A clipped observation does not determine the state; an unclipped one does (x = 0).
        assert_eq!(Locomotion::Hopper.state_of_observation(&obs), None);
        let calm = Locomotion::Hopper.observation(&qpos, &[0.5; 6]);
        let state = Locomotion::Hopper.state_of_observation(&calm).unwrap();
        assert_eq!(state[0], 0.0);
        assert!((state[1] - 1.2).abs() < 1e-6 && (state[6] - 0.5).abs() < 1e-9);
        let q9 = [0.0; 9];
        let v9 = [20.0; 9];
        assert!(
            Locomotion::HalfCheetah
                .observation(&q9, &v9)
                .iter()
                .skip(8)
                .all(|&v| v == 20.0)
        );
    }
}
