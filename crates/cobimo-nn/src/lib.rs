//! # cobimo-nn
//!
//! candle building blocks shared by cobimo's learners.
//!
//! - [`init`]: seeded initialisation and noise (candle's CPU backend cannot be seeded, so
//!   every random tensor comes from a `rand` generator).
//! - [`layers`]: [`Linear`], [`Mlp`], and [`EnsembleLinear`] / [`EnsembleMlp`], which run
//!   E members as one batched matmul over `[E, in, out]` weights.
//! - [`Activation`] ([`activation`]): ReLU and Swish.
//! - [`Normalizer`]: input standardisation fitted on training rows.
//! - [`ops`]: the fused affine op every layer runs on the CPU (one op for act(x)·W + b and a
//!   gemm-shaped backward), with the stock-candle composition elsewhere.
//! - [`host_mlp`]: a whole MLP's forward and backward on host buffers, for the hot
//!   training steps (the ensembles, CQL's critics and actor), beside autograd; its
//!   [`host_mlp::on_pool`] runs a step on a worker thread; [`host_nets`] builds host nets
//!   from [`Mlp`]s; `cpu.rs` holds the raw-pointer primitives they and [`ops`] share.
//! - [`Adam`]: the optimiser (one in-place pass per parameter on the CPU), with
//!   inspectable moments; [`Progress`]: a terminal progress bar.
//! - [`simd`]: the vector [`simd::Level`] (baseline, AVX2, AVX-512) picked at run time, and
//!   the macro that compiles a loop once per level; `elementwise.rs` holds the loops
//!   (activations, bias + activation, e^x) built with it.
//! - [`io`]: safetensors and JSON, written atomically; [`device`](fn@device): `cpu` / `cuda:N`.
//!
//! ```
//! use cobimo_nn::{Activation, EnsembleMlp};
//! use rand::SeedableRng;
//! let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
//! let net = EnsembleMlp::new(&mut rng, 7, &[14, 200, 24], Activation::Swish, &candle_core::Device::Cpu)?;
//! let x = candle_core::Tensor::zeros((7, 256, 14), candle_core::DType::F32, &candle_core::Device::Cpu)?;
//! assert_eq!(net.forward(&x)?.dims(), &[7, 256, 24]);
//! # Ok::<(), cobimo_nn::NnError>(())
//! ```

pub mod activation;
mod cpu;
pub mod device;
mod elementwise;
pub mod error;
pub mod host_mlp;
pub mod host_nets;
pub mod init;
pub mod io;
pub mod layers;
pub mod normalizer;
pub mod ops;
pub mod optim;
pub mod progress;
pub mod simd;

pub use activation::Activation;
pub use device::device;
pub use error::{NnError, Result};
pub use layers::{EnsembleLinear, EnsembleMlp, Linear, Mlp, softplus};
pub use normalizer::Normalizer;
pub use optim::Adam;
pub use progress::Progress;
