//! Flags that several commands share.

/// The flags every training stage shares.
#[derive(clap::Args, Debug, Clone)]
pub struct StageArgs {
    /// Override a field of the stage's config by its dot path: `train dynamics --set
    /// hidden=[64,64]`, `learn --set cql.batch_size=128`. Values are TOML; `null` is the
    /// field's default.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Run seed; each component's own seed is derived from it.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// cpu or cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: String,
}
