//! The data crate's one error type. Every variant names the file (and where it helps the
//! field and row) so a bad input is a one-line diagnosis.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a Parquet file, or truncated: {source}")]
    Parquet {
        path: PathBuf,
        #[source]
        source: parquet::errors::ParquetError,
    },
    #[error("{path}: {what}")]
    NotOurs { path: PathBuf, what: String },
    #[error("{path}: schema mismatch: {what}\n  expected: {expected}\n  found:    {found}")]
    Schema {
        path: PathBuf,
        what: String,
        expected: String,
        found: String,
    },
    #[error("{path}: field '{field}': {what}")]
    Field {
        path: PathBuf,
        field: String,
        what: String,
    },
    #[error("dataset: field '{field}': {what}")]
    Invalid { field: String, what: String },
    #[error("{path}: dataset is empty")]
    Empty { path: PathBuf },
    #[error("{path}: {what} (rebuild with `--features hdf5` after `cargo xtask setup`)")]
    NoHdf5 { path: PathBuf, what: String },
    #[error("{path}: HDF5: {what}")]
    Hdf5 { path: PathBuf, what: String },
}

pub type Result<T> = std::result::Result<T, DataError>;

pub(crate) trait IoContext<T> {
    fn at(self, path: impl Into<PathBuf>) -> Result<T>;
}

impl<T> IoContext<T> for std::io::Result<T> {
    fn at(self, path: impl Into<PathBuf>) -> Result<T> {
        self.map_err(|source| DataError::Io {
            path: path.into(),
            source,
        })
    }
}

impl DataError {
    /// Attaches a path to an in-memory validation error.
    pub(crate) fn in_file(self, path: &std::path::Path) -> DataError {
        match self {
            DataError::Invalid { field, what } => DataError::Field {
                path: path.to_path_buf(),
                field,
                what,
            },
            other => other,
        }
    }
}
