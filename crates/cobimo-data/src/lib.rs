//! # cobimo-data
//!
//! Offline RL datasets for cobimo: one row per transition (s, a, r, s', terminal, timeout),
//! held in memory as contiguous row-major `f32` arrays ([`Dataset`]) and stored on disk as
//! Parquet ([`write_parquet`], [`read_parquet`]) that pyarrow, polars and DuckDB open as is.
//! Model buffers use the same table with extra columns ([`Column`]).
//!
//! - [`import_d4rl`]: D4RL HDF5 files with the semantics of `d4rl.qlearning_dataset`.
//! - [`import_minari`]: Minari dataset folders (`data/metadata.json`, `data/main_data.hdf5`).
//! - [`import_parquet_table`], [`import_npz`] ([`tabular`]): tables other tools wrote
//!   (pandas, pyarrow, polars, `np.savez`) with D4RL's names, with or without cobimo's
//!   metadata.
//! - [`export_d4rl`], [`export_minari`] ([`export`]): the way back out, read by the
//!   importers to the same rows.
//! - [`scores`]: D4RL reference returns and the normalised score.
//! - [`panic_is_guarded`]: Parquet decoding runs under a guard, so a damaged file that makes
//!   the decoder panic is an error naming the file.
//!
//! The D4RL and Minari importers read HDF5 through Debian's libhdf5 and need the `hdf5` feature; without
//! it they return an error that says so.
//!
//! ```no_run
//! use cobimo_data::{read_parquet, scores};
//! let ds = read_parquet(std::path::Path::new("hopper-medium-v2.parquet"))?;
//! let returns: Vec<f64> = ds.episodes().iter().map(|e| e.ret).collect();
//! println!("{} rows, first return {:?}", ds.len(), returns.first());
//! println!("{:?}", scores::normalized_score("hopper-medium-v2", 1500.0));
//! # Ok::<(), cobimo_data::DataError>(())
//! ```

pub mod dataset;
pub mod direction;
pub mod error;
pub mod export;
mod guard;
#[cfg(feature = "hdf5")]
mod h5;
pub mod import;
pub mod memory;
pub mod parquet_io;
pub mod python_json;
pub mod scores;
pub mod tabular;

pub use dataset::{Column, Dataset, DatasetMeta, EpisodeSummary, TableKind};
pub use direction::Direction;
pub use error::{DataError, Result};
pub use export::{D4rlExport, MinariExport, export_d4rl, export_minari};
pub use guard::panic_is_guarded;
pub use import::{D4rlOptions, MinariOptions, import_d4rl, import_minari};
pub use parquet_io::{SCHEMA_VERSION, read_parquet, read_parquet_meta, schema, write_parquet};
pub use scores::{RefScores, normalize, normalized_score, reference_scores};
pub use tabular::{TableOptions, import_npz, import_parquet_table};
