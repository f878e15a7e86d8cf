//! # cobimo-cql
//!
//! The last step of COBiMO's Algorithm 1: a model-free offline learner trained on the
//! dataset extended by the model buffer.
//!
//! - [`UnionSampler`]: minibatches from D ∪ B without copying the union (uniform over all
//!   rows, as the paper does, or a fixed real fraction).
//! - [`Cql`]: CQL(H) on a SAC backbone, one batched critic pass over every sampled action,
//!   full checkpoints (weights, targets, optimiser moments, generator position).
//!
//! ```no_run
//! use cobimo_cql::{Cql, CqlConfig, UnionSampler};
//! let d = cobimo_data::read_parquet(std::path::Path::new("umaze.parquet")).unwrap();
//! let dev = candle_core::Device::Cpu;
//! let sampler = UnionSampler::new(&d, None, None, &dev).unwrap();
//! let mut cql = Cql::new(d.obs_dim(), d.act_dim(), &CqlConfig::default(), 0, &dev).unwrap();
//! for _ in 0..10 {
//!     let batch = sampler.sample(256, cql.rng()).unwrap();
//!     cql.update(&batch).unwrap();
//! }
//! ```

pub mod cql;
pub mod error;
pub mod sampler;

pub use cql::{Cql, CqlConfig, PenaltyInputs, cql_penalty};
pub use error::{LearnError, Result};
pub use sampler::{Batch, UnionSampler};
