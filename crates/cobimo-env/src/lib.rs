//! # cobimo-env
//!
//! Environments to evaluate policies in and to make datasets with.
//!
//! - [`Env`]: Gymnasium's interface (reset with an optional seed, step → observation,
//!   reward, terminated, truncated), box spaces, `state()` / `set_state()`.
//! - [`Termination`]: an environment's terminal rule as a pure function of (s, a, s'), so
//!   rollouts apply the simulator's rule to model predictions.
//! - Native environments, always built: [`Pendulum`] (Gymnasium's Pendulum-v1) and
//!   [`PointMaze`] (D4RL's Maze2D layouts: `pointmaze-umaze | -medium | -large`, `-dense`).
//! - [`Locomotion`]: hopper, walker2d, halfcheetah with the semantics of D4RL's data (gym's
//!   v2/v3 classes, kept by Gymnasium's v4): their termination rule always, and with the
//!   `mujoco` feature the simulator, `MujocoEnv` (MuJoCo 3.17 through mujoco-rs); and
//!   D4RL's own MuJoCo maze, `Maze2d` (`maze2d-umaze | -medium | -large`, `-dense`).
//! - [`WaypointController`]: D4RL's maze controller (Q-iteration waypoints + PD).
//! - [`collect`](mod@collect): D4RL-style datasets from a behaviour policy, and
//!   [`replay_behaviour`]: that policy as it stood at each row; [`scores`]: the native
//!   tasks' reference returns; [`synthetic_dataset`]: seeded data of any dimensions from a
//!   smooth random system (benchmarks, paper-scale timing runs).
//!
//! ```
//! use cobimo_env::{make, Env};
//! let mut env = make("pointmaze-umaze")?;
//! let obs = env.reset(Some(0));
//! let step = env.step(&[1.0, 0.0])?;
//! assert_eq!(obs.len(), 4);
//! assert!(!step.terminated);
//! # Ok::<(), cobimo_env::EnvError>(())
//! ```

pub mod collect;
pub mod controller;
pub mod env;
pub mod error;
pub mod locomotion;
#[cfg(feature = "mujoco")]
pub mod maze2d;
#[cfg(feature = "mujoco")]
pub mod mujoco_env;
pub mod pendulum;
pub mod pointmaze;
pub mod registry;
pub mod scores;
pub mod synthetic;

pub use collect::{
    BehaviourAt, BehaviourFn, BehaviourLog, CollectConfig, PolicyKind, behaviour_of, collect,
    collect_with, recipe_of, replay_behaviour,
};
pub use controller::WaypointController;
pub use env::{BoxSpace, Env, NeverTerminal, Step, Termination};
pub use error::{EnvError, Result};
pub use locomotion::{Locomotion, LocomotionTermination};
#[cfg(feature = "mujoco")]
pub use maze2d::Maze2d;
#[cfg(feature = "mujoco")]
pub use mujoco_env::MujocoEnv;
pub use pendulum::Pendulum;
pub use pointmaze::{MazeMap, PointMaze, Reward};
pub use registry::{
    check_id, known_ids, make, make_pointmaze, native_ids, qpos_width, termination_rule,
};
pub use scores::{measure_reference_scores, native_reference_scores, reference_scores};
pub use synthetic::{SYNTHETIC_ENV, SyntheticConfig, synthetic_dataset};
