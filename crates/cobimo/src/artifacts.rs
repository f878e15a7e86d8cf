//! How the binary's stages become store artifacts: datasets by content, components by
//! (config, dataset key, seed), and `--set` overrides of configs.

use std::path::Path;

use anyhow::{Context, bail};
use cobimo_store::{Artifact, Outcome, Spec, Store};
use serde::Serialize;
use serde::de::DeserializeOwned;
use serde_json::Value;

/// Schema versions of the artifacts the binary makes; bump one when its files change.
pub const DATASET_SCHEMA: u32 = 1;
/// 2: trained by the host pass, which rounds differently from autograd.
pub const DYNAMICS_SCHEMA: u32 = 2;
pub const CVAE_SCHEMA: u32 = 1;
/// 2: swish's polynomial exp uses fused multiply-adds.
pub const BUFFER_SCHEMA: u32 = 2;
/// 6: TD3+BC's, IQL's and BCQ's updates by host passes; 5: CQL's Lagrange multiplier steps
/// on −½ α′ Σ(penalty − threshold) (its gradient had an extra factor α′); 4: CQL's update
/// by host passes.
pub const POLICY_SCHEMA: u32 = 6;
pub const COLLECT_SCHEMA: u32 = 1;

/// The file name of a model buffer inside its artifact.
pub const BUFFER_FILE: &str = "buffer.parquet";

/// The file name of a dataset inside its artifact.
pub const DATASET_FILE: &str = "data.parquet";

/// Puts a Parquet dataset into the store under the blake3 of its bytes (so two copies of
/// one file are one artifact), after checking that it reads as a dataset.
/// A dataset file's spec: its content hash, nothing else.
pub fn dataset_spec(bytes: &[u8]) -> anyhow::Result<Spec> {
    let hash = blake3::hash(bytes).to_hex().to_string();
    Ok(Spec::new(
        "dataset",
        DATASET_SCHEMA,
        &serde_json::json!({ "blake3": hash }),
        0,
    )?)
}

pub fn dataset_artifact(store: &Store, path: &Path) -> anyhow::Result<Artifact> {
    let bytes = std::fs::read(path).with_context(|| format!("{}", path.display()))?;
    let spec = dataset_spec(&bytes)?;
    let (artifact, _) = store.get_or_make(&spec, |dir| -> anyhow::Result<Value> {
        let ds = cobimo_data::read_parquet(path)?;
        std::fs::write(dir.join(DATASET_FILE), &bytes)?;
        Ok(serde_json::json!({
            "rows": ds.len(),
            "env": ds.meta.env,
            "obs_dim": ds.obs_dim(),
            "act_dim": ds.act_dim(),
            "source": path.display().to_string(),
        }))
    })?;
    Ok(artifact)
}

/// The flags every training stage shares.
#[derive(clap::Args, Debug, Clone)]
pub struct StageArgs {
    /// Override a config field (a dot-separated path): `--set hidden=[64,64]`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Run seed; each component's own seed is derived from it.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// cpu or cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: String,
}

/// Applies `key=value` overrides to a config: `key` is a dot-separated path into the JSON,
/// `value` is JSON (`3`, `[64,64]`, `true`, `null`) or else a plain string. The result must
/// deserialise back into `T`, so unknown fields and wrong types are errors naming them.
pub fn with_overrides<T: Serialize + DeserializeOwned>(
    config: &T,
    sets: &[String],
) -> anyhow::Result<T> {
    let mut v = serde_json::to_value(config)?;
    for set in sets {
        let Some((path, raw)) = set.split_once('=') else {
            bail!("--set '{set}': expected key=value");
        };
        let value: Value =
            serde_json::from_str(raw).unwrap_or_else(|_| Value::String(raw.to_string()));
        let mut cur = &mut v;
        let parts: Vec<&str> = path.split('.').collect();
        for (i, part) in parts.iter().enumerate() {
            let Some(obj) = cur.as_object_mut() else {
                bail!("--set {path}: '{}' is not a section", parts[..i].join("."));
            };
            if !obj.contains_key(*part) {
                let known: Vec<&String> = obj.keys().collect();
                bail!("--set {path}: unknown field '{part}' (known: {known:?})");
            }
            if i + 1 == parts.len() {
                obj.insert(part.to_string(), value.clone());
                break;
            }
            cur = obj.get_mut(*part).expect("checked above");
        }
    }
    serde_json::from_value(v).map_err(|e| anyhow::anyhow!("config after --set: {e}"))
}

/// Logs whether an artifact was found or made.
pub fn report(kind: &str, artifact: &Artifact, outcome: Outcome) {
    match outcome {
        Outcome::Cached => tracing::info!("{kind}: cached {}", artifact.key()),
        Outcome::Made => tracing::info!(
            "{kind}: made {} in {:.1}s",
            artifact.key(),
            artifact.manifest.wall_time_s
        ),
    }
}

/// The Parquet table inside a dataset, collect or buffer artifact.
pub fn table_file(artifact: &Artifact) -> std::path::PathBuf {
    match artifact.manifest.kind.as_str() {
        "buffer" => artifact.path(BUFFER_FILE),
        _ => artifact.path(DATASET_FILE),
    }
}
