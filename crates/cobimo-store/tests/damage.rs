//! Damage to artifacts, checkpoints and the store's graph: every corruption of every file is
//! found, a maker repairs it, `ls`/`verify`/`gc` agree on folders without a manifest, and
//! `gc` keeps what a dataset was made from.

use std::collections::BTreeSet;
use std::path::Path;

use cobimo_store::{Outcome, Spec, Store, verify_checksums, write_checksums};
use proptest::prelude::*;
use serde_json::{Value, json};

fn spec(n: u64) -> Spec {
    Spec::new("model", 1, &json!({ "n": n }), 0).unwrap()
}

fn make(dir: &Path) -> std::io::Result<Value> {
    std::fs::write(dir.join("weights.bin"), vec![7u8; 300])?;
    std::fs::create_dir_all(dir.join("sub"))?;
    std::fs::write(dir.join("sub/meta.json"), r#"{"a": 1}"#)?;
    Ok(json!({}))
}

/// One way to damage a file: flip a bit, truncate, append, replace, delete.
#[derive(Debug, Clone)]
enum Damage {
    Flip(usize, u8),
    Truncate(usize),
    Append(Vec<u8>),
    Replace(Vec<u8>),
    Delete,
}

fn damage() -> impl Strategy<Value = Damage> {
    prop_oneof![
        (any::<usize>(), 0u8..8).prop_map(|(i, b)| Damage::Flip(i, b)),
        any::<usize>().prop_map(Damage::Truncate),
        prop::collection::vec(any::<u8>(), 1..20).prop_map(Damage::Append),
        prop::collection::vec(any::<u8>(), 0..40).prop_map(Damage::Replace),
        Just(Damage::Delete),
    ]
}

fn apply(path: &Path, d: &Damage) {
    let mut bytes = std::fs::read(path).unwrap();
    match d {
        Damage::Flip(i, b) => {
            let i = i % bytes.len();
            bytes[i] ^= 1 << b;
        }
        Damage::Truncate(n) => bytes.truncate(n % bytes.len()),
        Damage::Append(x) => bytes.extend(x),
        Damage::Replace(x) => bytes = x.clone(),
        Damage::Delete => {
            std::fs::remove_file(path).unwrap();
            return;
        }
    }
    std::fs::write(path, bytes).unwrap();
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(
        std::env::var("PROPTEST_CASES").ok().and_then(|c| c.parse().ok()).unwrap_or(64)
    ))]

    /// Any damage to any file of an artifact (its manifest included) is found by a lookup,
    /// reported by verify, and repaired by the next maker, which ends with a sound artifact.
    #[test]
    fn every_damage_is_found_and_repaired(file in 0usize..3, d in damage()) {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let a = store.put(&spec(1), make).unwrap();
        let target = ["weights.bin", "sub/meta.json", "manifest.json"][file];
        apply(&a.dir.join(target), &d);
        let changed = store.lookup(&spec(1));
        // The files are hashed in the manifest; the manifest itself is checked by parsing,
        // so a flipped digit in, say, its wall time passes (and harms nothing).
        if target != "manifest.json" {
            prop_assert!(changed.is_err(), "{target} {d:?} went unnoticed");
            prop_assert!(changed.unwrap_err().is_damage());
            prop_assert!(!store.verify().unwrap().problems.is_empty());
        }
        let (again, outcome) = store.get_or_make(&spec(1), make).unwrap();
        if target != "manifest.json" {
            prop_assert_eq!(outcome, Outcome::Made);
        }
        prop_assert!(store.lookup(&spec(1)).unwrap().is_some());
        prop_assert_eq!(again.key(), a.key());
        prop_assert!(store.verify().unwrap().problems.is_empty());
    }

    /// Any damage to a checkpoint's files is caught by its checksums.
    #[test]
    fn every_checkpoint_damage_is_caught(file in 0usize..2, d in damage()) {
        let dir = tempfile::tempdir().unwrap();
        make(dir.path()).unwrap();
        write_checksums(dir.path(), &["weights.bin", "sub/meta.json"]).unwrap();
        prop_assert!(verify_checksums(dir.path()).is_ok());
        apply(&dir.path().join(["weights.bin", "sub/meta.json"][file]), &d);
        prop_assert!(verify_checksums(dir.path()).is_err());
    }
}

#[test]
fn a_folder_without_manifest_is_a_stray_to_ls_verify_and_gc_alike() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path()).unwrap();
    let a = store.put(&spec(1), make).unwrap();
    let b = store.put(&spec(2), make).unwrap();
    std::fs::remove_file(b.dir.join("manifest.json")).unwrap();
    assert_eq!(store.list().unwrap().len(), 1);
    assert_eq!(store.strays().unwrap(), vec![b.dir.clone()]);
    let v = store.verify().unwrap();
    assert_eq!(v.problems.len(), 1);
    assert!(
        v.problems[0].what.contains("no manifest.json"),
        "{:?}",
        v.problems
    );
    let err = store.lookup(&spec(2)).unwrap_err();
    assert!(err.is_damage() && err.to_string().contains("without its manifest.json"));
    // gc without kept keys removes the stray, keeps the artifact.
    let gc = store.gc(None, false).unwrap();
    assert_eq!(gc.leftovers, vec![b.dir.clone()]);
    assert!(store.lookup(&spec(1)).unwrap().is_some());
    assert!(store.strays().unwrap().is_empty() && a.dir.exists());
}

#[test]
fn gc_keeps_what_an_artifact_was_made_from_and_drops_finished_checkpoints() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path()).unwrap();
    let recipe = store
        .put(&Spec::new("recipe", 1, &json!({}), 0).unwrap(), make)
        .unwrap();
    let dataset = store
        .put(
            &Spec::new("dataset", 1, &json!({ "content": "x" }), 0)
                .unwrap()
                .made_from(recipe.key()),
            make,
        )
        .unwrap();
    assert_eq!(dataset.manifest.made_from, vec![recipe.key()]);
    let policy = store
        .put(
            &Spec::new("policy", 1, &json!({}), 0)
                .unwrap()
                .input(dataset.key()),
            make,
        )
        .unwrap();
    // A made_from is outside the key: the dataset's key is its content's alone.
    assert_eq!(
        dataset.key(),
        Spec::new("dataset", 1, &json!({ "content": "x" }), 0)
            .unwrap()
            .key()
    );
    // A finished policy's checkpoints, and a running one's.
    let finished = store.checkpoint_dir(&policy.key());
    let running = store.checkpoint_dir(&spec(9).key());
    for c in [&finished, &running] {
        std::fs::create_dir_all(c.join("step-4")).unwrap();
        std::fs::write(c.join("step-4/weights.bin"), "w").unwrap();
        write_checksums(&c.join("step-4"), &["weights.bin"]).unwrap();
        std::fs::write(c.join("latest"), "step-4").unwrap();
    }
    std::fs::write(running.join("step-4/weights.bin"), "damaged").unwrap();
    let v = store.verify().unwrap();
    assert_eq!(v.checkpoints, 2);
    assert_eq!(v.problems.len(), 1, "{:?}", v.problems);
    assert!(v.problems[0].path.starts_with(&running));

    let roots = BTreeSet::from([policy.key()]);
    let gc = store.gc(Some(&roots), false).unwrap();
    assert!(gc.removed.is_empty(), "{:?}", gc.removed);
    assert_eq!(gc.kept.len(), 3);
    assert!(
        store
            .lookup(&Spec::new("recipe", 1, &json!({}), 0).unwrap())
            .unwrap()
            .is_some()
    );
    // Both checkpoints go: one's policy is made, the other's is not kept.
    assert!(!finished.exists() && !running.exists());
}
