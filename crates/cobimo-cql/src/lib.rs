//! # cobimo-cql
//!
//! The last step of COBiMO's Algorithm 1: a model-free offline learner trained on the
//! dataset extended by the model buffer. The crate's name is the design card's; the four
//! learners the paper reports and two modern baselines live here behind one trait.
//!
//! - [`OfflineLearner`] ([`learner`]): update, act, state.
//! - [`AlgoConfig`] ([`registry`]): each learner's typed config; [`build`] makes a learner
//!   from one, [`save`] / [`load`] write and restore any learner exactly (weights, targets,
//!   optimiser moments, generator position).
//! - [`train()`] ([`train`](mod@train)): the one training loop — sampling, metrics,
//!   checkpoints and resume, with the caller's [`Hooks`]: an evaluation, and a view of
//!   each metrics line.
//! - [`train_with_rollouts`] with [`PeriodicRollouts`] ([`model_buffer`]): the same loop
//!   with a FIFO model buffer refilled by the learner's own policy (MOPO, MOBILE, COMBO).
//! - [`UnionSampler`]: minibatches from D ∪ B without copying the union (uniform over all
//!   rows, as the paper does, or a fixed real fraction).
//! - [`Cql`]: CQL(H) on a SAC backbone, one batched critic pass over every sampled action
//!   (on the CPU as hand-differentiated host passes).
//! - [`Bcq`], [`Bear`], [`Bc`]: the paper's Table 3 learners and its baseline.
//! - [`Td3Bc`], [`Iql`]: the modern model-free baselines, a fraction of CQL's cost per
//!   update (what a study of many seeds can afford).
//! - [`nets`]: the tanh-Gaussian actor and twin critics they share.
//! - [`ActingGraph`] ([`acting`]): a policy's deterministic action as plain layers, for
//!   export (CQL/SAC, TD3+BC, IQL, BC).
//! - [`train_online`] ([`online`]): online SAC (CQL with `cql_weight = 0`) in an
//!   environment the caller supplies, with a replay buffer and evaluated checkpoints — the
//!   behaviour policies of D4RL-style datasets.
//!
//! ```no_run
//! use cobimo_cql::{Cql, CqlConfig, OfflineLearner, UnionSampler};
//! let d = cobimo_data::read_parquet(std::path::Path::new("umaze.parquet")).unwrap();
//! let dev = candle_core::Device::Cpu;
//! let sampler = UnionSampler::new(&d, None, None, &dev).unwrap();
//! let mut cql = Cql::new(d.obs_dim(), d.act_dim(), &CqlConfig::default(), 0, &dev).unwrap();
//! for _ in 0..10 {
//!     let batch = sampler.sample(cql.batch_size(), cql.rng()).unwrap();
//!     cql.update(&batch).unwrap();
//! }
//! ```

pub mod acting;
pub mod bc;
pub mod bcq;
pub mod bear;
pub mod cql;
pub mod error;
mod host;
pub mod iql;
pub mod learner;
mod mmd;
pub mod model_buffer;
pub mod nets;
pub mod online;
pub mod registry;
pub mod sampler;
pub mod td3bc;
pub mod train;

pub use acting::{ActingGraph, DenseLayer};
pub use bc::{Bc, BcConfig, BcPolicy};
pub use bcq::{Bcq, BcqConfig};
pub use bear::{Bear, BearConfig, MmdKernel, mmd};
pub use cql::{CosineLr, Cql, CqlConfig, PenaltyInputs, cql_penalty, lagrange_loss};
pub use error::{LearnError, Result};
pub use iql::{Iql, IqlConfig, IqlPolicy, advantage_weights, expectile_loss};
pub use learner::{Algo, LearnerCore, LearnerState, Metrics, OfflineLearner, insert_by_origin};
pub use model_buffer::{ModelFifo, PenaltyFn, PeriodicRollouts, RolloutFn};
pub use online::{
    CheckpointRecord, EnvStep, Interaction, OnlineConfig, OnlineRun, pick_medium, train_online,
};
pub use registry::{AlgoConfig, META_FILE, WEIGHTS_FILE, build, load, save};
pub use sampler::{Batch, UnionSampler};
pub use td3bc::{ActorBatch, BatchRows, Td3Bc, Td3BcConfig, td3bc_actor_loss};
pub use train::{
    EvalHook, EvalPoint, Hooks, LineHook, LoopConfig, Trained, train, train_with_rollouts,
};
