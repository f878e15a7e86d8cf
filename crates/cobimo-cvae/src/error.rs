//! The CVAE crate's one error type.

#[derive(Debug, thiserror::Error)]
pub enum CvaeError {
    #[error(transparent)]
    Nn(#[from] cobimo_nn::NnError),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// Inputs whose shapes do not fit the policy (an empty dataset, a ragged state slice).
    #[error("{0}")]
    Dims(String),
    #[error("config field '{field}': {what}")]
    Config { field: String, what: String },
    #[error("invalid config: {0}")]
    Invalid(#[from] cobimo_check::Invalid),
    /// Training produced a non-finite loss: nothing is stored.
    #[error("{0}")]
    Diverged(String),
}

pub type Result<T> = std::result::Result<T, CvaeError>;
