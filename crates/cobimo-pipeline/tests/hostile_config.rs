//! Every field of the run config against hostile values: each is taken or refused with one
//! line that names the field (or a field its rule relates it to), and nothing panics. The
//! fields are read off the config itself, so a field added later is covered too.

use std::panic::{AssertUnwindSafe, catch_unwind};

use cobimo_pipeline::config::RunConfig;
use cobimo_pipeline::overrides::with_overrides;
use proptest::prelude::*;
use serde_json::Value;

/// A valid config (the default, with a data source).
fn valid() -> RunConfig {
    let mut cfg = RunConfig::default();
    cfg.data.path = Some("d.parquet".into());
    cfg
}

/// Every leaf of the config's JSON form with its dot path and value.
fn leaves() -> Vec<(String, Value)> {
    fn walk(prefix: &str, v: &Value, out: &mut Vec<(String, Value)>) {
        match v {
            Value::Object(m) => {
                for (k, x) in m {
                    let p = if prefix.is_empty() {
                        k.clone()
                    } else {
                        format!("{prefix}.{k}")
                    };
                    walk(&p, x, out);
                }
            }
            leaf => out.push((prefix.to_string(), leaf.clone())),
        }
    }
    let mut out = Vec::new();
    walk("", &serde_json::to_value(valid()).unwrap(), &mut out);
    out
}

const HOSTILE: [&str; 14] = [
    "0",
    "-1",
    "nan",
    "inf",
    "-inf",
    "1e300",
    "-1e-300",
    "abc",
    "[]",
    "[0]",
    "[-1, nan]",
    "true",
    r#"{"x": 1}"#,
    "18446744073709551615",
];

/// The outcome of overriding: Ok, or the one-line error; a panic fails the test.
fn apply(sets: &[String]) -> Result<RunConfig, String> {
    let cfg = valid();
    match catch_unwind(AssertUnwindSafe(|| with_overrides(&cfg, sets))) {
        Ok(r) => r.map_err(|e| format!("{e:#}")),
        Err(_) => panic!("--set {sets:?} panicked"),
    }
}

/// The parent section of a dot path ("" at the top).
fn parent(path: &str) -> &str {
    path.rsplit_once('.').map_or("", |(p, _)| p)
}

/// An error is about `path` if it names it, or a field of the same section (a relation:
/// members against elites), or a field inside it.
fn names(err: &str, path: &str) -> bool {
    let section = parent(path);
    let first = err.split(':').next().unwrap_or("");
    err.contains(path) || (parent(first) == section && !first.is_empty())
}

#[test]
fn every_field_takes_or_refuses_every_hostile_value_by_name() {
    let fields = leaves();
    assert!(fields.len() > 120, "{} fields", fields.len());
    for (path, _) in &fields {
        for raw in HOSTILE {
            let set = format!("{path}={raw}");
            if let Err(e) = apply(std::slice::from_ref(&set)) {
                assert!(!e.contains('\n'), "--set {set}: more than one line: {e}");
                assert!(
                    names(&e, path),
                    "--set {set}: the error names another field: {e}"
                );
            }
        }
    }
}

#[test]
fn the_rules_refuse_what_has_no_meaning() {
    let refused = |path: &str, raw: &str| apply(&[format!("{path}={raw}")]).is_err();
    for (path, value) in leaves() {
        let name = path.rsplit('.').next().unwrap();
        // Every float must be finite.
        if value.is_f64() {
            assert!(refused(&path, "nan"), "{path} takes NaN");
            assert!(refused(&path, "inf"), "{path} takes inf");
        }
        // Counts where zero means nothing.
        if [
            "batch_size",
            "steps",
            "iterations",
            "members",
            "candidates",
            "rows",
        ]
        .contains(&name)
            || name.ends_with("_samples")
            || name.ends_with("_episodes")
        {
            assert!(refused(&path, "0"), "{path} takes 0");
        }
        // Rates must be positive.
        if name.ends_with("_lr") || name == "lr" || name == "learning_rate" {
            assert!(refused(&path, "0"), "{path} takes 0");
            assert!(refused(&path, "-1e-4"), "{path} takes a negative rate");
        }
        // Layers must have units.
        if name.ends_with("hidden") {
            assert!(refused(&path, "[0]"), "{path} takes a layer of 0 units");
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(
        std::env::var("PROPTEST_CASES").ok().and_then(|c| c.parse().ok()).unwrap_or(256)
    ))]

    /// Random overrides of random fields with random values: taken, or refused naming one
    /// of them; never a panic.
    #[test]
    fn random_overrides_never_panic(
        picks in prop::collection::vec((any::<prop::sample::Index>(), prop_oneof![
            (-1e6f64..1e6).prop_map(|x| x.to_string()),
            (0u64..100).prop_map(|x| x.to_string()),
            prop::sample::select(HOSTILE.to_vec()).prop_map(str::to_string),
        ]), 1..4)
    ) {
        let fields = leaves();
        let sets: Vec<(String, String)> = picks
            .iter()
            .map(|(i, raw)| (fields[i.index(fields.len())].0.clone(), raw.clone()))
            .collect();
        let args: Vec<String> = sets.iter().map(|(p, v)| format!("{p}={v}")).collect();
        if let Err(e) = apply(&args) {
            prop_assert!(!e.contains('\n'), "{args:?}: {e}");
            prop_assert!(
                sets.iter().any(|(p, _)| names(&e, p)) || e.starts_with("data.path"),
                "{args:?}: {e}"
            );
        }
    }
}
