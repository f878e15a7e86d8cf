//! The learned components of a dataset, into the store: forward and backward dynamics
//! ensembles (paper §3.1, Algorithm 2) and CVAE rollout policies (Algorithm 3), each keyed
//! by its config, the dataset's key and a seed derived as `<kind>/<direction>`.

use std::path::Path;

use anyhow::Context;
use cobimo_cvae::{Cvae, CvaeConfig};
use cobimo_data::Direction;
use cobimo_models::{Ensemble, EnsembleConfig};
use cobimo_store::{Artifact, Spec, Store, derive_seed};
use serde_json::json;

use crate::artifacts::{
    ArtifactKind, CVAE_SCHEMA, DATASET_FILE, DYNAMICS_SCHEMA, log_outcome, seed_label,
};

/// A component of the dataset artifact `dataset`, of the spec `spec` makes from the
/// dataset's key; `make` trains it on the dataset (with the spec's seed) into a folder.
fn component(
    store: &Store,
    dataset: &Artifact,
    direction: Direction,
    device: &str,
    spec: impl FnOnce(cobimo_store::Key) -> anyhow::Result<Spec>,
    make: impl FnOnce(
        &cobimo_data::Dataset,
        u64,
        &candle_core::Device,
        &Path,
    ) -> anyhow::Result<serde_json::Value>,
) -> anyhow::Result<Artifact> {
    let spec = spec(dataset.key())?;
    let (kind, seed) = (spec.kind.clone(), spec.seed);
    let dev = cobimo_nn::device(device)?;
    let (artifact, outcome) = store
        .get_or_make(&spec, |dir| -> anyhow::Result<serde_json::Value> {
            let ds = cobimo_data::read_parquet(&dataset.path(DATASET_FILE))?;
            make(&ds, seed, &dev, dir)
        })
        .with_context(|| format!("training the {} {kind}", direction.as_str()))?;
    log_outcome(&kind, &artifact, outcome);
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
    let seed = derive_seed(seed, &seed_label::component(kind, direction));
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
        (ArtifactKind::Dynamics.as_str(), DYNAMICS_SCHEMA),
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
    component_spec(
        (ArtifactKind::Cvae.as_str(), CVAE_SCHEMA),
        &keyed,
        direction,
        seed,
        dataset,
    )
}

pub fn train_dynamics(
    store: &Store,
    dataset: &Artifact,
    direction: Direction,
    config: &EnsembleConfig,
    seed: u64,
    device: &str,
) -> anyhow::Result<Artifact> {
    component(
        store,
        dataset,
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
    dataset: &Artifact,
    direction: Direction,
    config: &CvaeConfig,
    seed: u64,
    device: &str,
) -> anyhow::Result<Artifact> {
    component(
        store,
        dataset,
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
