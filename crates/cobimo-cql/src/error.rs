//! The learners' one error type.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum LearnError {
    #[error(transparent)]
    Nn(#[from] cobimo_nn::NnError),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    /// BCQ and BEAR train a CVAE beside their critics.
    Cvae(#[from] cobimo_cvae::CvaeError),
    #[error(transparent)]
    Store(#[from] cobimo_store::StoreError),
    #[error("{0}")]
    Dims(String),
    #[error("config field '{field}': {what}")]
    Config { field: String, what: String },
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("checkpoint {}: {what}", path.display())]
    Checkpoint { path: PathBuf, what: String },
    #[error("evaluation: {0}")]
    Eval(String),
    /// The caller's metrics-line hook stopped the run (a Python callback raised, say).
    #[error("the metrics hook: {0}")]
    LineHook(String),
    /// The policy rollouts of a model-based learner failed.
    #[error("model rollouts at step {step}: {what}")]
    Rollout { step: u64, what: String },
    #[error(transparent)]
    Data(#[from] cobimo_data::DataError),
    /// An update produced a non-finite loss: the learner is not stored.
    #[error(
        "training diverged at step {step}: {metric} is {value} (a smaller learning rate, or check the data's scale)"
    )]
    Diverged {
        step: u64,
        metric: String,
        value: f64,
    },
}

pub type Result<T> = std::result::Result<T, LearnError>;
