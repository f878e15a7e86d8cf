//! The nn crate's one error type.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum NnError {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {what}")]
    File { path: PathBuf, what: String },
    /// Training diverged: weights that are not finite are not saved.
    #[error("training diverged: {count} values of '{tensor}' are not finite (not saved to {path})")]
    NotFinite {
        path: PathBuf,
        tensor: String,
        count: usize,
    },
    #[error("unknown device '{0}' (expected cpu or cuda:N)")]
    BadDevice(String),
    #[error("device '{0}' needs a build with the cuda feature")]
    NoCuda(String),
    #[error("device '{spec}' could not be opened: {cause}")]
    DeviceOpen { spec: String, cause: String },
}

pub type Result<T> = std::result::Result<T, NnError>;
