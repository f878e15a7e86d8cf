//! Config files and `--set` overrides: a TOML file read into a typed config with a one-line
//! error naming the file, and `key=value` overrides applied through the config's JSON form.

use std::path::Path;

use anyhow::{Context, bail};
use serde::Serialize;
use serde::de::DeserializeOwned;
use serde_json::Value;

/// A TOML file as `T`; a parse error is one line that names the file.
pub fn read_toml<T: DeserializeOwned>(path: &Path) -> anyhow::Result<T> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
    toml::from_str(&text).map_err(|e| {
        anyhow::anyhow!(
            "{}: {}",
            path.display(),
            e.to_string().lines().collect::<Vec<_>>().join(" ")
        )
    })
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
