//! `cobimo train dynamics | cvae`: one learned component into the store.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::Subcommand;
use cobimo_cvae::{Cvae, CvaeConfig};
use cobimo_models::{Direction, Ensemble, EnsembleConfig};
use cobimo_store::{Spec, Store, derive_seed};
use serde_json::json;

use crate::artifacts::{
    CVAE_SCHEMA, DATASET_FILE, DYNAMICS_SCHEMA, dataset_artifact, report, with_overrides,
};

#[derive(clap::Args)]
pub struct Common {
    /// The dataset (Parquet).
    #[arg(long)]
    data: PathBuf,
    /// forward or backward.
    #[arg(long)]
    direction: Direction,
    #[command(flatten)]
    stage: crate::artifacts::StageArgs,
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
                config.validate()?;
                let a = train_dynamics(
                    &store,
                    &c.data,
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
                    &c.data,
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

pub fn train_dynamics(
    store: &Store,
    data: &Path,
    direction: Direction,
    config: &EnsembleConfig,
    seed: u64,
    device: &str,
) -> anyhow::Result<cobimo_store::Artifact> {
    let dataset = dataset_artifact(store, data)?;
    let seed = derive_seed(seed, &format!("dynamics/{}", direction.as_str()));
    let spec = Spec::new(
        "dynamics",
        DYNAMICS_SCHEMA,
        &json!({"direction": direction, "ensemble": config}),
        seed,
    )?
    .input(dataset.key());
    let dev = cobimo_nn::device(device)?;
    let (artifact, outcome) = store
        .get_or_make(&spec, |dir| -> anyhow::Result<serde_json::Value> {
            let ds = cobimo_data::read_parquet(&dataset.path(DATASET_FILE))?;
            let model = Ensemble::train(&ds, direction, config, seed, &dev)?;
            model.save(dir)?;
            let r = &model.report;
            Ok(json!({
                "epochs": r.epochs,
                "train_rows": r.train_rows,
                "holdout_rows": r.holdout_rows,
                "elites": model.elites,
                "model_error": r.model_error,
                "best_holdout_mse": r.best_holdout_mse,
                "final_holdout_nll": r.curve.last().map(|c| c.holdout_nll),
            }))
        })
        .with_context(|| format!("training the {} dynamics ensemble", direction.as_str()))?;
    report("dynamics", &artifact, outcome);
    Ok(artifact)
}

pub fn train_cvae(
    store: &Store,
    data: &Path,
    direction: Direction,
    config: &CvaeConfig,
    seed: u64,
    device: &str,
) -> anyhow::Result<cobimo_store::Artifact> {
    let dataset = dataset_artifact(store, data)?;
    let seed = derive_seed(seed, &format!("cvae/{}", direction.as_str()));
    let spec = Spec::new(
        "cvae",
        CVAE_SCHEMA,
        &json!({"direction": direction, "cvae": config}),
        seed,
    )?
    .input(dataset.key());
    let dev = cobimo_nn::device(device)?;
    let (artifact, outcome) = store.get_or_make(&spec, |dir| -> anyhow::Result<serde_json::Value> {
        let ds = cobimo_data::read_parquet(&dataset.path(DATASET_FILE))?;
        let model = Cvae::train(&ds, direction, config, seed, &dev)?;
        model.save(dir)?;
        Ok(json!({
            "iterations": model.report.iterations,
            "curve": model.report.curve,
            "reconstruction_mse": model.reconstruction_mse(
                match direction { Direction::Forward => &ds.observations, Direction::Backward => &ds.next_observations },
                &ds.actions,
            )?,
        }))
    })
    .with_context(|| format!("training the {} CVAE", direction.as_str()))?;
    report("cvae", &artifact, outcome);
    Ok(artifact)
}
