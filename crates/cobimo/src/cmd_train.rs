//! `cobimo train dynamics | cvae`: one learned component into the store.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::Subcommand;
use cobimo_cvae::CvaeConfig;
use cobimo_data::Direction;
use cobimo_models::EnsembleConfig;
use cobimo_pipeline::artifacts::dataset_artifact;
use cobimo_pipeline::components::{train_cvae, train_dynamics};
use cobimo_pipeline::overrides::with_overrides;
use cobimo_store::Store;

#[derive(clap::Args)]
pub struct Common {
    /// The dataset (Parquet).
    #[arg(long)]
    data: PathBuf,
    /// forward or backward.
    #[arg(long)]
    direction: Direction,
    #[command(flatten)]
    stage: crate::args::StageArgs,
}

#[derive(Subcommand)]
pub enum TrainCmd {
    /// Train a forward or backward dynamics ensemble (paper §3.1, Algorithm 2).
    #[command(after_help = "Examples:
  cobimo train dynamics --data umaze.parquet --direction forward
  cobimo train dynamics --data umaze.parquet --direction backward --set max_epochs=50 --seed 1")]
    Dynamics(Common),
    /// Train a forward or backward CVAE rollout policy (paper §3.1, Algorithm 3).
    #[command(after_help = "Examples:
  cobimo train cvae --data umaze.parquet --direction forward --set iterations=5000 --set hidden=[256,256]")]
    Cvae(Common),
}

impl TrainCmd {
    /// What the command would read of its flags and config files, checked without
    /// running it (the help-example test).
    #[cfg(test)]
    pub fn check(&self) -> anyhow::Result<()> {
        match self {
            TrainCmd::Dynamics(c) => {
                with_overrides(&EnsembleConfig::default(), &c.stage.sets).map(drop)
            }
            TrainCmd::Cvae(c) => with_overrides(&CvaeConfig::default(), &c.stage.sets).map(drop),
        }
    }

    pub fn run(self, root: &Path, json: bool) -> anyhow::Result<ExitCode> {
        let store = Store::open(root)?;
        match self {
            TrainCmd::Dynamics(c) => {
                let config: EnsembleConfig =
                    with_overrides(&EnsembleConfig::default(), &c.stage.sets)?;
                let a = train_dynamics(
                    &store,
                    &dataset_artifact(&store, &c.data)?,
                    c.direction,
                    &config,
                    c.stage.seed,
                    &c.stage.device,
                )?;
                crate::output::artifact("dynamics", &a, json);
            }
            TrainCmd::Cvae(c) => {
                let config: CvaeConfig = with_overrides(&CvaeConfig::default(), &c.stage.sets)?;
                let a = train_cvae(
                    &store,
                    &dataset_artifact(&store, &c.data)?,
                    c.direction,
                    &config,
                    c.stage.seed,
                    &c.stage.device,
                )?;
                crate::output::artifact("cvae", &a, json);
            }
        }
        Ok(ExitCode::SUCCESS)
    }
}
