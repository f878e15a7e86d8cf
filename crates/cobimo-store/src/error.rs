//! The store's one error type.

use std::path::PathBuf;

/// Everything that can go wrong in the store. Every I/O error carries its path.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a valid manifest: {source}")]
    Manifest {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error(
        "{path}: an artifact folder without its manifest.json (an interrupted copy, or the manifest was deleted)"
    )]
    NoManifest { path: PathBuf },
    #[error("artifact {key} is corrupted: {path}: {what}")]
    Corrupt {
        key: String,
        path: PathBuf,
        what: String,
    },
    #[error("'{0}' is not an artifact key (expected 64 hex digits)")]
    BadKey(String),
    #[error("'{0}' is not an artifact kind (expected lower-case letters, digits and '-')")]
    BadKind(String),
    #[error("no artifact with key {0} in the store")]
    NotFound(String),
    #[error("config of a '{kind}' artifact cannot be hashed: {what}")]
    Config { kind: String, what: String },
    #[error("making the '{kind}' artifact failed: {source}")]
    Make {
        kind: String,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
}

impl StoreError {
    /// Whether the error is damage to an artifact on disk (a changed or missing file, a bad
    /// or missing manifest): what a maker repairs by moving the artifact aside and making
    /// it again.
    pub fn is_damage(&self) -> bool {
        matches!(
            self,
            StoreError::Corrupt { .. }
                | StoreError::Manifest { .. }
                | StoreError::NoManifest { .. }
        )
    }
}

pub type Result<T> = std::result::Result<T, StoreError>;

/// Attaches a path to an `io::Error`.
pub(crate) trait IoContext<T> {
    fn at(self, path: impl Into<PathBuf>) -> Result<T>;
}

impl<T> IoContext<T> for std::io::Result<T> {
    fn at(self, path: impl Into<PathBuf>) -> Result<T> {
        self.map_err(|source| StoreError::Io {
            path: path.into(),
            source,
        })
    }
}
