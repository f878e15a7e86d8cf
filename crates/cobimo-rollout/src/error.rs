//! The rollout crate's one error type: the models' and the policies' errors, and a rollout
//! that could not extend the data at all.

#[derive(Debug, thiserror::Error)]
pub enum RolloutError {
    #[error(transparent)]
    Model(#[from] cobimo_models::ModelError),
    #[error(transparent)]
    Policy(#[from] cobimo_cvae::CvaeError),
    #[error(transparent)]
    Data(#[from] cobimo_data::DataError),
    /// The learner acting in policy rollouts failed.
    #[error("rollout policy: {0}")]
    Acting(String),
    /// Policy-rollout settings that cannot run (no starts, no steps, no data).
    #[error("{0}")]
    Settings(String),
    /// The simulator standing in for the forward model could not take a step.
    #[error("rollout.forward_dynamics = \"simulator\": {0}")]
    Simulator(String),
    #[error("invalid config: {0}")]
    Invalid(#[from] cobimo_check::Invalid),
    /// Every candidate of batch after batch of rollouts was rejected (non-finite, out of
    /// range, terminal): the models cannot extend the data's states at all. The text says
    /// how the candidates ended.
    #[error(
        "rollouts produced no valid transition in {batches} batches in a row ({why}; check the models and the range margin)"
    )]
    NoValidTransition { batches: usize, why: String },
}

pub type Result<T> = std::result::Result<T, RolloutError>;
