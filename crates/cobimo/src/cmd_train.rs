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

/// A component of the dataset at `data` in the store, of the spec `spec` makes from the
/// dataset's key; `make` trains it on the dataset (with the spec's seed) into a folder.
fn component(
    store: &Store,
    data: &Path,
    direction: Direction,
    device: &str,
    spec: impl FnOnce(cobimo_store::Key) -> anyhow::Result<Spec>,
    make: impl FnOnce(
        &cobimo_data::Dataset,
        u64,
        &candle_core::Device,
        &Path,
    ) -> anyhow::Result<serde_json::Value>,
) -> anyhow::Result<cobimo_store::Artifact> {
    let dataset = dataset_artifact(store, data)?;
    let spec = spec(dataset.key())?;
    let (kind, seed) = (spec.kind.clone(), spec.seed);
    let dev = cobimo_nn::device(device)?;
    let (artifact, outcome) = store
        .get_or_make(&spec, |dir| -> anyhow::Result<serde_json::Value> {
            let ds = cobimo_data::read_parquet(&dataset.path(DATASET_FILE))?;
            make(&ds, seed, &dev, dir)
        })
        .with_context(|| format!("training the {} {kind}", direction.as_str()))?;
    report(&kind, &artifact, outcome);
    Ok(artifact)
}

/// A component's spec: kind, schema, keyed config, the seed derived as
/// `<kind>/<direction>`, and the dataset.
fn component_spec(
    (kind, schema): (&str, u32),
    config: &serde_json::Value,
    direction: Direction,
    seed: u64,
    dataset: cobimo_store::Key,
) -> anyhow::Result<Spec> {
    let seed = derive_seed(seed, &format!("{kind}/{}", direction.as_str()));
    Ok(Spec::new(kind, schema, config, seed)?.input(dataset))
}

pub fn dynamics_spec(
    dataset: cobimo_store::Key,
    direction: Direction,
    config: &EnsembleConfig,
    seed: u64,
) -> anyhow::Result<Spec> {
    let keyed = json!({"direction": direction, "ensemble": config});
    component_spec(
        ("dynamics", DYNAMICS_SCHEMA),
        &keyed,
        direction,
        seed,
        dataset,
    )
}

pub fn cvae_spec(
    dataset: cobimo_store::Key,
    direction: Direction,
    config: &CvaeConfig,
    seed: u64,
) -> anyhow::Result<Spec> {
    let keyed = json!({"direction": direction, "cvae": config});
    component_spec(("cvae", CVAE_SCHEMA), &keyed, direction, seed, dataset)
}

pub fn train_dynamics(
    store: &Store,
    data: &Path,
    direction: Direction,
    config: &EnsembleConfig,
    seed: u64,
    device: &str,
) -> anyhow::Result<cobimo_store::Artifact> {
    component(
        store,
        data,
        direction,
        device,
        |k| dynamics_spec(k, direction, config, seed),
        |ds, seed, dev, dir| {
            let started = std::time::Instant::now();
            let model = Ensemble::train(ds, direction, config, seed, dev)?;
            let secs = started.elapsed().as_secs_f64();
            model.save(dir)?;
            let r = &model.report;
            // One Adam step per batch of every member's epoch (holdout passes included in the time).
            let steps = r.epochs
                * r.train_rows
                    .div_ceil(config.batch_size.min(r.train_rows).max(1));
            Ok(json!({
                "epochs": r.epochs,
                "gradient_steps": steps,
                "gradient_steps_per_s": steps as f64 / secs,
                "train_rows": r.train_rows,
                "holdout_rows": r.holdout_rows,
                "elites": model.elites,
                "model_error": r.model_error,
                "best_holdout_mse": r.best_holdout_mse,
                "final_holdout_nll": r.curve.last().map(|c| c.holdout_nll),
            }))
        },
    )
}

pub fn train_cvae(
    store: &Store,
    data: &Path,
    direction: Direction,
    config: &CvaeConfig,
    seed: u64,
    device: &str,
) -> anyhow::Result<cobimo_store::Artifact> {
    component(
        store,
        data,
        direction,
        device,
        |k| cvae_spec(k, direction, config, seed),
        |ds, seed, dev, dir| {
            let started = std::time::Instant::now();
            let model = Cvae::train(ds, direction, config, seed, dev)?;
            let secs = started.elapsed().as_secs_f64();
            model.save(dir)?;
            let cond = match direction {
                Direction::Forward => &ds.observations,
                Direction::Backward => &ds.next_observations,
            };
            Ok(json!({
                "iterations": model.report.iterations,
                "steps_per_s": model.report.iterations as f64 / secs,
                "curve": model.report.curve,
                "reconstruction_mse": model.reconstruction_mse(cond, &ds.actions)?,
            }))
        },
    )
}
