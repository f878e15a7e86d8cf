//! How the pipeline's stages become store artifacts: schema versions, file names, datasets
//! by content, key prefixes resolved, and what was cached or made logged.

use std::path::Path;

use anyhow::{Context, bail};
use cobimo_store::{Artifact, Key, Outcome, Spec, Store};
use serde_json::Value;

/// Schema versions of the artifacts the pipeline makes; bump one when its files change.
pub const DATASET_SCHEMA: u32 = 1;
/// 2: trained by the host pass, which rounds differently from autograd.
pub const DYNAMICS_SCHEMA: u32 = 2;
pub const CVAE_SCHEMA: u32 = 1;
/// 2: swish's polynomial exp uses fused multiply-adds.
pub const BUFFER_SCHEMA: u32 = 2;
/// 7: the metrics of every learner with a critic split by the rows' origin (`q1_data`,
/// `q1_model`; TD3+BC's `q_pi_*` and `bc_*`); 6: TD3+BC's, IQL's and BCQ's updates by
/// host passes; 5: CQL's Lagrange multiplier steps on −½ α′ Σ(penalty − threshold) (its
/// gradient had an extra factor α′); 4: CQL's update by host passes.
pub const POLICY_SCHEMA: u32 = 7;
pub const COLLECT_SCHEMA: u32 = 1;

/// What an artifact is: the `kind` of its spec and manifest.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ArtifactKind {
    /// A dataset collected by a `[data.collect]` recipe.
    Collect,
    /// A D4RL-style dataset made by a `[data.recipe]`.
    Recipe,
    /// An online SAC behaviour run (checkpoints and replay).
    Behaviour,
    /// A dataset file put in by its content.
    Dataset,
    /// A forward or backward dynamics ensemble.
    Dynamics,
    /// A forward or backward CVAE rollout policy.
    Cvae,
    /// A model buffer.
    Buffer,
    /// A trained offline learner with its evaluation.
    Policy,
}

impl ArtifactKind {
    pub const ALL: [ArtifactKind; 8] = [
        ArtifactKind::Collect,
        ArtifactKind::Recipe,
        ArtifactKind::Behaviour,
        ArtifactKind::Dataset,
        ArtifactKind::Dynamics,
        ArtifactKind::Cvae,
        ArtifactKind::Buffer,
        ArtifactKind::Policy,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            ArtifactKind::Collect => "collect",
            ArtifactKind::Recipe => "recipe",
            ArtifactKind::Behaviour => "behaviour",
            ArtifactKind::Dataset => "dataset",
            ArtifactKind::Dynamics => "dynamics",
            ArtifactKind::Cvae => "cvae",
            ArtifactKind::Buffer => "buffer",
            ArtifactKind::Policy => "policy",
        }
    }

    /// The kind of a stored artifact (none for a kind this crate does not make).
    pub fn of(artifact: &Artifact) -> Option<ArtifactKind> {
        Self::ALL
            .into_iter()
            .find(|k| k.as_str() == artifact.manifest.kind)
    }
}

/// The labels each stage's seed is derived under (`derive_seed(parent, label)`), in one
/// list so that no two stages draw from one stream by accident. Changing one moves keys.
pub mod seed_label {
    use cobimo_data::Direction;

    /// Under the run seed: the collected or recipe dataset.
    pub const DATA: &str = "data";
    /// Under the run seed (or `behaviour_seed`): the online SAC run; under the dataset's
    /// seed: the collecting policy's samples.
    pub const BEHAVIOUR: &str = "behaviour";
    /// Under the dataset's seed: medium-expert's expert half.
    pub const EXPERT: &str = "expert";
    /// Under the run seed: the model buffer.
    pub const ROLLOUT: &str = "rollout";
    /// Under the run seed: the offline learner.
    pub const LEARNER: &str = "learner";
    /// Under the learner's seed: its evaluation episodes.
    pub const EVAL: &str = "eval";
    /// Under the run seed: `fidelity`'s start states and rollouts.
    pub const FIDELITY: &str = "fidelity";
    /// Under the run seed: `fidelity --actions`'s start rows; `action-fit/<direction>`,
    /// each CVAE's draws.
    pub const ACTION_FIT: &str = "action-fit";

    /// Under the run seed: a component, `<kind>/<direction>` (`dynamics/forward`).
    pub fn component(kind: &str, direction: Direction) -> String {
        format!("{kind}/{}", direction.as_str())
    }
}

/// The file name of a model buffer inside its artifact.
pub const BUFFER_FILE: &str = "buffer.parquet";

/// The file name of a dataset inside its artifact.
pub const DATASET_FILE: &str = "data.parquet";

/// A dataset file's spec: its content hash, nothing else.
pub fn dataset_spec(bytes: &[u8]) -> anyhow::Result<Spec> {
    let hash = blake3::hash(bytes).to_hex().to_string();
    Ok(Spec::new(
        ArtifactKind::Dataset.as_str(),
        DATASET_SCHEMA,
        &serde_json::json!({ "blake3": hash }),
        0,
    )?)
}

/// Puts a Parquet dataset into the store under the blake3 of its bytes (so two copies of
/// one file are one artifact), after checking that it reads as a dataset.
pub fn dataset_artifact(store: &Store, path: &Path) -> anyhow::Result<Artifact> {
    dataset_artifact_from(store, path, None)
}

/// As [`dataset_artifact`], recording the artifact that made the file (a collection or a
/// recipe) so that `store gc` keeps it with the dataset.
pub fn dataset_artifact_from(
    store: &Store,
    path: &Path,
    source: Option<&Artifact>,
) -> anyhow::Result<Artifact> {
    let bytes = std::fs::read(path).with_context(|| format!("{}", path.display()))?;
    let mut spec = dataset_spec(&bytes)?;
    if let Some(s) = source {
        spec = spec.made_from(s.key());
    }
    let (artifact, _) = store.get_or_make(&spec, |dir| -> anyhow::Result<Value> {
        let ds = cobimo_data::read_parquet(path)?;
        let copy = dir.join(DATASET_FILE);
        std::fs::write(&copy, &bytes).with_context(|| format!("{}", copy.display()))?;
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

/// Logs whether an artifact was found or made.
pub fn log_outcome(kind: &str, artifact: &Artifact, outcome: Outcome) {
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
    match ArtifactKind::of(artifact) {
        Some(ArtifactKind::Buffer) => artifact.path(BUFFER_FILE),
        _ => artifact.path(DATASET_FILE),
    }
}

/// A full key, or a prefix that names exactly one artifact.
pub fn resolve(store: &Store, text: &str) -> anyhow::Result<Key> {
    if let Ok(k) = text.parse::<Key>() {
        return Ok(k);
    }
    if text.len() < 4 || !text.bytes().all(|b| b.is_ascii_hexdigit()) {
        bail!("'{text}' is not an artifact key or a key prefix of at least 4 hex digits");
    }
    let matches: Vec<Key> = store
        .list()?
        .into_iter()
        .map(|m| m.key)
        .filter(|k| k.to_string().starts_with(&text.to_ascii_lowercase()))
        .collect();
    match matches.as_slice() {
        [k] => Ok(*k),
        [] => bail!("no artifact key starts with '{text}'"),
        _ => bail!(
            "'{text}' matches {} artifacts; give more digits",
            matches.len()
        ),
    }
}

/// The Parquet table `source` names: a path, else a dataset or buffer key (or prefix) in the
/// store at `root`.
pub fn table_path(root: &Path, source: &str) -> anyhow::Result<std::path::PathBuf> {
    if Path::new(source).exists() {
        return Ok(source.into());
    }
    let store = Store::open(root)?;
    let key = resolve(&store, source)?;
    let dir = store
        .get(&key)?
        .with_context(|| format!("no artifact {key}"))?
        .dir;
    [BUFFER_FILE, DATASET_FILE]
        .iter()
        .map(|f| dir.join(f))
        .find(|p| p.exists())
        .with_context(|| format!("{}: neither a dataset nor a buffer", dir.display()))
}
