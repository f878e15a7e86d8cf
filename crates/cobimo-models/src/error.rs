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
    /// Every candidate of a whole batch of rollouts was rejected (non-finite, out of
    /// range): the models cannot extend these start states at all.
    #[error(
        "rollouts produced no valid transition in a whole batch (check the models and the range margin)"
    )]
    NoValidTransition,
}

pub type Result<T> = std::result::Result<T, ModelError>;

impl From<ModelError> for std::io::Error {
    fn from(e: ModelError) -> Self {
        std::io::Error::other(e.to_string())
    }
}
