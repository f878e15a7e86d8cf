//! # cobimo-models
//!
//! The dynamics models of COBiMO (paper §3.1, Algorithm 2): an ensemble of Gaussian
//! networks, forward `T_f(s', r | s, a)` or backward `T_b(s, r | s', a)`, one type for both
//! ([`Ensemble`], whose direction is a `cobimo_data::Direction`). Members are trained
//! together as one batched network (`[E, in, out]` weights), each with its bootstrap
//! sample, keeping its best holdout weights; the K members of least model error (eq. 38/39) are the elites used in rollouts.
//!
//! ```no_run
//! use cobimo_data::Direction;
//! use cobimo_models::{Ensemble, EnsembleConfig};
//! let ds = cobimo_data::read_parquet(std::path::Path::new("umaze.parquet")).unwrap();
//! let model = Ensemble::train(&ds, Direction::Backward, &EnsembleConfig::default(), 0, &candle_core::Device::Cpu).unwrap();
//! let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(1);
//! let earlier = model.sample(ds.next_observation(0), ds.action(0), &mut rng).unwrap();
//! println!("{:?} from member {}", earlier.states, earlier.members[0]);
//! ```

pub mod config;
pub mod ensemble;
pub mod error;

pub use config::EnsembleConfig;
pub use ensemble::{Ensemble, EpochRecord, Prediction, Sample, TrainReport};
pub use error::{ModelError, Result};
