//! The environment crate's one error type.

#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("unknown environment '{id}' (known: {known})")]
    UnknownEnv { id: String, known: String },
    #[error("{env}: action has {got} values, the action space has {want}")]
    ActionDim {
        env: String,
        got: usize,
        want: usize,
    },
    #[error("{env}: action value {index} is {value} (actions must be finite)")]
    ActionNotFinite {
        env: String,
        index: usize,
        value: f32,
    },
    #[error("{env}: state has {got} values, expected {want}")]
    StateDim {
        env: String,
        got: usize,
        want: usize,
    },
    #[error("{env}: step() called before reset()")]
    NotReset { env: String },
    #[error("unknown behaviour policy '{0}' (expected random or controller)")]
    UnknownPolicy(String),
    #[error("{env}: no controller is defined for this environment")]
    NoController { env: String },
    #[error("{0}")]
    BadConfig(String),
    #[error("{env}: {cause}")]
    Simulator { env: String, cause: String },
    #[error(
        "environment '{0}' needs a build with the mujoco feature (cargo xtask setup-mujoco, then cargo build --release --features mujoco)"
    )]
    NeedsMujoco(String),
    #[error(transparent)]
    Data(#[from] cobimo_data::DataError),
}

pub type Result<T> = std::result::Result<T, EnvError>;
