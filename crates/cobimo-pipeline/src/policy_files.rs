//! Policies as folders: finding one by store key or path, the environment it belongs to,
//! and its acting network exported as ONNX.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use cobimo_store::Store;

use crate::artifacts::resolve;

/// A policy folder (`learner.json`, `learner.safetensors`) and the environment it records.
pub struct PolicyFolder {
    pub dir: PathBuf,
    /// The environment of its final evaluation (`summary.json`), else its dataset's.
    pub env: Option<String>,
}

/// The policy `text` names: a folder with `learner.json`, else a key (or prefix) in the store
/// at `root`.
pub fn locate_policy(root: &Path, text: &str) -> anyhow::Result<PolicyFolder> {
    if Path::new(text).join(cobimo_cql::META_FILE).exists() {
        let dir = PathBuf::from(text);
        let env = trained_env(&dir);
        return Ok(PolicyFolder { dir, env });
    }
    let store = Store::open(root)?;
    let key = resolve(&store, text)?;
    let artifact = store
        .get(&key)?
        .with_context(|| format!("no artifact {key}"))?;
    let dataset_env = artifact.manifest.inputs.first().and_then(|k| {
        let m = store.get(k).ok()??.manifest;
        Some(m.metrics.get("env")?.as_str()?.to_string())
    });
    let env = trained_env(&artifact.dir).or(dataset_env);
    Ok(PolicyFolder {
        dir: artifact.dir,
        env,
    })
}

/// The environment a policy folder's `summary.json` says it was evaluated in.
fn trained_env(dir: &Path) -> Option<String> {
    let text = std::fs::read_to_string(dir.join("summary.json")).ok()?;
    let summary: serde_json::Value = serde_json::from_str(&text).ok()?;
    Some(summary["final"]["env"].as_str()?.to_string())
}

/// Writes the policy's deterministic acting network as an ONNX model (`cobimo_onnx`), with
/// the algorithm, dimensions and environment as its metadata; an error names a learner
/// whose action is not one network.
pub fn export_onnx(policy: &PolicyFolder, out: &Path) -> anyhow::Result<cobimo_cql::Algo> {
    let learner = cobimo_cql::load(&policy.dir, &candle_core::Device::Cpu)?;
    let algo = learner.algo();
    let Some(graph) = learner.acting_graph()? else {
        bail!(
            "{}: {} acts by proposing actions with its VAE and picking one by its critic, \
             not by one network: ONNX export covers cql, td3bc, iql and bc",
            policy.dir.display(),
            algo.as_str()
        );
    };
    let (od, ad) = (graph.obs_dim.to_string(), graph.act_dim.to_string());
    let mut meta = vec![
        ("cobimo.algo", algo.as_str()),
        ("cobimo.obs_dim", od.as_str()),
        ("cobimo.act_dim", ad.as_str()),
    ];
    if let Some(env) = &policy.env {
        meta.push(("cobimo.env", env));
    }
    cobimo_onnx::write_onnx(&graph, &meta, out).with_context(|| format!("{}", out.display()))?;
    Ok(algo)
}
