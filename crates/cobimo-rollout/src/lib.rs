//! # cobimo-rollout
//!
//! Conservative bidirectional rollouts, the heart of COBiMO (paper §3.2, definitions 3.1,
//! 3.2, A.1, A.2; Algorithms 1 and 4), and the model buffer they fill.
//!
//! - [`RolloutConfig`] / [`Variant`]: k1, k2, C, N and the ablation (`cobimo`, `bimo`,
//!   `forward-only`, `backward-only`) as one field; [`RewardSource`] and
//!   [`SuccessorSource`]: the models' rewards and next states or, as study controls, the
//!   simulator's; [`ForwardDynamics`]: the forward ensemble or, as a study control, the
//!   simulator ([`SimulatorSteps`]) stepping the forward candidates; [`BufferSource`]:
//!   the rollouts or, as study controls, D's own rows around each start ([`replay`]) or
//!   the behaviour policy's own forward rollouts in the simulator ([`behaviour`]).
//! - [`rollout`](mod@rollout): start states from D; C candidates per direction advance as one batch per
//!   step; each is scored by its reconstruction error under the other direction's model;
//!   the best per direction are joined at s0. Forward candidates stop at terminal states;
//!   backward candidates end at states the environment could not be in.
//! - [`stats`]: what a rollout reports (per direction: transitions, reconstruction
//!   errors, how candidates ended), recorded in the buffer's manifest.
//! - [`policy_rollouts`] ([`policy_rollout`]): short forward rollouts with the learner's
//!   own policy (MOPO, MOBILE, COMBO); [`penalty`]: MOPO's penalised model
//!   ([`PenalisedModel`]) and MOBILE's spread of Bellman targets ([`bellman_spread`]).
//! - [`Dynamics`] and [`Policy`]: what a rollout needs of the models (implemented by
//!   `Ensemble` and `Cvae`, and by exact models in the tests).
//!
//! The buffer is a [`cobimo_data::Dataset`] of kind `buffer` with the extra columns
//! `direction`, `offset` (−k2 … k1−1 relative to s0), `origin` (row of s0 in D),
//! `candidate`, `recon_error`, `member` and `trajectory`.

pub mod behaviour;
pub mod config;
pub mod error;
pub mod penalty;
pub mod policy_rollout;
pub mod replay;
pub mod rollout;
pub mod simulator;
pub mod stats;

pub use behaviour::behaviour_rows;
pub use config::{
    BufferSource, ForwardDynamics, RewardSource, RolloutConfig, SuccessorSource, Variant,
    buffer_bytes, check_buffer_fits,
};
pub use error::{Result, RolloutError};
pub use penalty::{PenalisedModel, bellman_spread, elite_next_states, mopo_uncertainty};
pub use policy_rollout::{ActFn, policy_rollouts};
pub use replay::data_rows;
pub use rollout::{Components, Dynamics, MAX_EMPTY_BATCHES, Policy, rollout, select};
pub use simulator::{SIMULATOR_MEMBER, SimulatorSteps};
pub use stats::{DirectionStats, Endings, RolloutStats};
