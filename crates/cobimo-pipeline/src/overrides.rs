//! Config files and `--set` overrides: a TOML file and `key=value` overrides merged into one
//! TOML table, read once into a typed config, and every field's rule checked, so each error
//! is one line naming the field's dot path and where its value came from.

use std::path::Path;

use anyhow::{Context, bail};
use cobimo_check::{Origin, Validate, check};
use serde::Serialize;
use serde::de::DeserializeOwned;

/// A TOML file as `T`; a parse error is one line that names the file.
pub fn read_toml<T: DeserializeOwned>(path: &Path) -> anyhow::Result<T> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
    parse_toml(path, &text)
}

fn parse_toml<T: DeserializeOwned>(path: &Path, text: &str) -> anyhow::Result<T> {
    toml::from_str(text).map_err(|e| {
        anyhow::anyhow!(
            "{}: {}",
            path.display(),
            e.to_string().lines().collect::<Vec<_>>().join(" ")
        )
    })
}

/// A config file with `sets` applied on top, checked: the file's values keep their line
/// numbers in errors (NaN and infinities too, which a JSON round trip would lose).
pub fn read_config<T>(path: &Path, sets: &[String]) -> anyhow::Result<T>
where
    T: Serialize + DeserializeOwned + Validate<Context = ()>,
{
    let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
    let from_file: T = parse_toml(path, &text)?;
    let config = if sets.is_empty() {
        from_file
    } else {
        let mut table: toml::Table = parse_toml(path, &text)?;
        apply_sets(&mut table, &from_file, sets)?;
        from_table(table, sets)?
    };
    check(&config, &Origin::file(path, &text, sets))?;
    Ok(config)
}

/// A config a command built (its defaults and flags) with `key=value` overrides applied,
/// checked. `key` is a dot path into the config; `value` is a TOML value (`3`, `[64, 64]`,
/// `true`, `"text"`, `nan`), JSON for tables, `null` for the field's default, else a plain
/// string.
pub fn with_overrides<T>(config: &T, sets: &[String]) -> anyhow::Result<T>
where
    T: Clone + Serialize + DeserializeOwned + Validate<Context = ()>,
{
    let config: T = if sets.is_empty() {
        config.clone()
    } else {
        let mut table = toml::Table::try_from(config)?;
        apply_sets(&mut table, config, sets)?;
        from_table(table, sets)?
    };
    check(&config, &Origin::flags(sets))?;
    Ok(config)
}

/// `T` from a merged table; a type error names the field's path (and the overrides).
fn from_table<T: DeserializeOwned>(table: toml::Table, sets: &[String]) -> anyhow::Result<T> {
    serde_path_to_error::deserialize(toml::Value::Table(table)).map_err(|e| {
        let given = if sets.is_empty() {
            String::new()
        } else {
            format!(" (after --set {})", sets.join(" --set "))
        };
        // The TOML error's own lines repeat the path: its first line is the cause.
        let inner = e.inner().to_string();
        let cause = inner.lines().next().unwrap_or_default().trim().to_string();
        anyhow::anyhow!("{}: {cause}{given}", e.path())
    })
}

/// Applies each `key=value` to `table`; `known` is the config before them, whose JSON form
/// lists every field (an unset `Option` too, which the TOML form leaves out), so an
/// unknown field is an error naming the fields there are.
fn apply_sets<T: Serialize + DeserializeOwned>(
    table: &mut toml::Table,
    known: &T,
    sets: &[String],
) -> anyhow::Result<()> {
    let known = serde_json::to_value(known)?;
    for set in sets {
        let Some((path, raw)) = set.split_once('=') else {
            bail!("--set '{set}': expected key=value");
        };
        let value = parse_value(raw);
        let parts: Vec<&str> = path.split('.').collect();
        check_path::<T>(&known, table, &parts, &value)?;
        set_path(table, &parts, value)?;
    }
    Ok(())
}

/// Refuses a path that names no field. A field the JSON form leaves out while at its
/// default (`skip_serializing_if`) is known when `T` reads a table that sets it; below it
/// the typed read at the end names any field `T` lacks.
fn check_path<T: DeserializeOwned>(
    known: &serde_json::Value,
    table: &toml::Table,
    parts: &[&str],
    value: &Option<toml::Value>,
) -> anyhow::Result<()> {
    let path = parts.join(".");
    let mut fields = known;
    for (i, part) in parts.iter().enumerate() {
        let Some(obj) = fields.as_object() else {
            bail!("--set {path}: '{}' is not a section", parts[..i].join("."));
        };
        if let Some(next) = obj.get(*part) {
            fields = next;
            continue;
        }
        // Any value tells a missing field from a mistyped one.
        let mut probe = table.clone();
        let probe_value = value.clone().unwrap_or_else(|| "null".into());
        if set_path(&mut probe, parts, Some(probe_value)).is_ok() {
            match from_table::<T>(probe, &[]) {
                Err(e) if e.to_string().contains(&format!("unknown field `{part}`")) => {}
                Err(e) if e.to_string().contains("unknown field") => bail!("--set {path}: {e}"),
                _ => return Ok(()),
            }
        }
        let names: Vec<&String> = obj.keys().collect();
        bail!("--set {path}: unknown field '{part}' (known: {names:?})");
    }
    Ok(())
}

/// Sets (or, for none, removes) the field at `parts` in `table`, making sections on the way.
fn set_path(
    table: &mut toml::Table,
    parts: &[&str],
    value: Option<toml::Value>,
) -> anyhow::Result<()> {
    let (last, sections) = parts.split_last().expect("a path has a field");
    let mut cur = table;
    for (i, part) in sections.iter().enumerate() {
        let entry = cur
            .entry(part.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        let Some(sub) = entry.as_table_mut() else {
            bail!(
                "--set {}: '{}' is not a section",
                parts.join("."),
                parts[..=i].join(".")
            );
        };
        cur = sub;
    }
    match value {
        Some(v) => cur.insert(last.to_string(), v),
        None => cur.remove(*last),
    };
    Ok(())
}

/// A `--set` value: TOML, else a JSON table, else a plain string; `null` (none: the default).
fn parse_value(raw: &str) -> Option<toml::Value> {
    if raw == "null" {
        return None;
    }
    if let Ok(mut t) = format!("v = {raw}").parse::<toml::Table>()
        && let Some(v) = t.remove("v")
    {
        return Some(v);
    }
    if let Ok(j @ serde_json::Value::Object(_)) = serde_json::from_str::<serde_json::Value>(raw)
        && let Ok(v) = toml::Value::try_from(j)
    {
        return Some(v);
    }
    Some(toml::Value::String(raw.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::RunConfig;

    /// The default config with a data source (the default has none, which is invalid).
    fn config() -> RunConfig {
        let mut cfg = RunConfig::default();
        cfg.data.path = Some("d.parquet".into());
        cfg
    }

    #[test]
    fn values_parse_as_toml_then_json_then_strings() {
        assert_eq!(parse_value("3"), Some(toml::Value::Integer(3)));
        assert!(parse_value("nan").unwrap().as_float().unwrap().is_nan());
        assert_eq!(
            parse_value("[64,64]"),
            Some(toml::Value::Array(vec![64.into(), 64.into()]))
        );
        assert_eq!(parse_value("medium"), Some("medium".into()));
        assert_eq!(parse_value("\"a b\""), Some("a b".into()));
        assert!(parse_value(r#"{"a": 1}"#).unwrap().is_table());
        assert_eq!(parse_value("null"), None);
    }

    #[test]
    fn overrides_reach_nested_fields_and_null_restores_the_default() {
        let mut cfg = config();
        cfg.rollout.size = Some(7);
        let sets = [
            "rollout.k1=3".to_string(),
            "learner.cql.hidden=[8, 8]".into(),
        ];
        let got = with_overrides(&cfg, &sets).unwrap();
        assert_eq!((got.rollout.k1, got.rollout.size), (3, Some(7)));
        assert_eq!(got.learner.cql.hidden, [8, 8]);
        let got = with_overrides(&cfg, &["rollout.size=null".into()]).unwrap();
        assert_eq!(got.rollout.size, None);
    }

    #[test]
    fn bad_overrides_name_the_field() {
        let cfg = config();
        let err = |set: &str| {
            with_overrides(&cfg, &[set.to_string()])
                .unwrap_err()
                .to_string()
        };
        let e = err("rollout.k1=abc");
        assert!(e.starts_with("rollout.k1: invalid type"), "{e}");
        assert!(e.contains("--set rollout.k1=abc"), "{e}");
        let e = err("rollout.kk=1");
        assert!(e.contains("unknown field 'kk'"), "{e}");
        let e = err("rollout.noise=nan");
        assert!(e.contains("unknown field 'noise'"), "{e}");
        let e = err("rollout.range_margin=nan");
        assert_eq!(
            e,
            "rollout.range_margin: must be finite, got NaN (--set rollout.range_margin=nan)"
        );
        let e = err("seed.x=1");
        assert!(e.contains("'seed' is not a section"), "{e}");
        // Fields left out of the JSON form at their defaults are still known, and so are
        // their own fields.
        let e = err("learner.cql.actor_lr_cosine.epochz=3");
        assert!(e.contains("unknown field `epochz`"), "{e}");
        let e = err("learner.cql.policy_eval_startt=3");
        assert!(e.contains("unknown field 'policy_eval_startt'"), "{e}");
    }

    #[test]
    fn fields_left_out_at_their_defaults_can_be_set() {
        let sets = [
            "learner.cql.policy_eval_start=40".to_string(),
            "learner.cql.actor_lr_cosine.epochs=3".into(),
            "learner.cql.actor_lr_cosine.epoch_updates=10".into(),
        ];
        let got = with_overrides(&config(), &sets).unwrap();
        assert_eq!(got.learner.cql.policy_eval_start, 40);
        let cosine = got.learner.cql.actor_lr_cosine.unwrap();
        assert_eq!((cosine.epochs, cosine.epoch_updates), (3, 10));
        let got = with_overrides(&config(), &["rollout.rewards=simulator".into()]).unwrap();
        assert_eq!(got.rollout.rewards, cobimo_rollout::RewardSource::Simulator);
        let back = with_overrides(&got, &["rollout.rewards=null".into()]).unwrap();
        assert!(back.rollout.rewards.is_model());
    }

    #[test]
    fn a_file_value_is_named_by_its_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("run.toml");
        std::fs::write(
            &path,
            "seed = 1\n\n[data.collect]\nenv = \"pendulum\"\npolicy = \"random\"\nnoise = nan\nsteps = 10\n",
        )
        .unwrap();
        let e = read_config::<RunConfig>(&path, &[])
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            format!(
                "data.collect.noise: must be finite, got NaN ({}:6)",
                path.display()
            )
        );
        // The same NaN survives an unrelated override.
        let e = read_config::<RunConfig>(&path, &["rollout.k1=2".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains(&format!("({}:6)", path.display())), "{e}");
        let cfg = read_config::<RunConfig>(&path, &["data.collect.noise=0.5".into()]).unwrap();
        assert_eq!(cfg.data.collect.unwrap().noise, 0.5);
    }
}
