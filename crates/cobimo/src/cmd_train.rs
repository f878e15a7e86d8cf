//! `cobimo train dynamics | cvae`: one learned component into the store.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::Subcommand;
use cobimo_cvae::CvaeConfig;
use cobimo_models::{Direction, EnsembleConfig};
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
    Dynamics(Common),
    /// Train a forward or backward CVAE rollout policy (paper §3.1, Algorithm 3).
    Cvae(Common),
}

impl TrainCmd {
    pub fn run(self, root: &Path) -> anyhow::Result<ExitCode> {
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
                println!("{}", a.key());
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
                println!("{}", a.key());
            }
        }
        Ok(ExitCode::SUCCESS)
    }
}
