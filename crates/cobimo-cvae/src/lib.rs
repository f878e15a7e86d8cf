//! # cobimo-cvae
//!
//! The rollout policies of COBiMO (paper §3.1 eq. 4–5, Algorithm 3): conditional VAEs in
//! the style of BCQ (Fujimoto et al. 2019), which the paper follows. The forward policy
//! π_f(a | s) conditions on the state, the backward policy π_b(a | s') on the next state.
//! An encoder E(s, a) → (μ, σ) of z and a decoder D(s, z) → a are trained on
//! ‖a − D(s, z)‖² + w·KL(E(s, a) ‖ N(0, I)); sampling decodes z ~ N(0, I) clipped.
//!
//! ```no_run
//! use cobimo_cvae::{Cvae, CvaeConfig};
//! use cobimo_data::Direction;
//! let ds = cobimo_data::read_parquet(std::path::Path::new("umaze.parquet")).unwrap();
//! let policy = Cvae::train(&ds, Direction::Forward, &CvaeConfig::default(), 0, &candle_core::Device::Cpu).unwrap();
//! let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(1);
//! let actions = policy.sample(&ds.observations[..8], &mut rng).unwrap();
//! ```

pub mod cvae;
pub mod error;
pub mod net;

pub use cvae::{Cvae, CvaeConfig, CvaeReport};
pub use error::{CvaeError, Result};
pub use net::{CvaeNet, CvaeStep};
