//! The models crate's one error type.

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error(transparent)]
    Nn(#[from] cobimo_nn::NnError),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Data(#[from] cobimo_data::DataError),
    #[error("{0}")]
    Dims(String),
    #[error("config field '{field}': {what}")]
    Config { field: String, what: String },
    #[error("invalid config: {0}")]
    Invalid(#[from] cobimo_check::Invalid),
    /// Training produced a non-finite loss or parameter: nothing is stored.
    #[error("{0}")]
    Diverged(String),
}

pub type Result<T> = std::result::Result<T, ModelError>;

impl From<ModelError> for std::io::Error {
    fn from(e: ModelError) -> Self {
        std::io::Error::other(e.to_string())
    }
}
