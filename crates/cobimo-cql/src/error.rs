//! The learners' one error type.

#[derive(Debug, thiserror::Error)]
pub enum LearnError {
    #[error(transparent)]
    Nn(#[from] cobimo_nn::NnError),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("{0}")]
    Dims(String),
    #[error("config field '{field}': {what}")]
    Config { field: String, what: String },
}

pub type Result<T> = std::result::Result<T, LearnError>;
