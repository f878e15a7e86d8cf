//! Public behaviour of the store: keys, verified reads, atomic and concurrent writes, gc.

use std::collections::BTreeSet;
use std::fs;
use std::path::Path;
use std::process::Command;

use cobimo_store::{Key, Outcome, Spec, Store, StoreError, canonical_json};
use serde_json::{Value, json};

fn spec(config: Value, seed: u64) -> Spec {
    Spec::new("thing", 1, &config, seed).unwrap()
}

fn write_two(dir: &Path) -> std::io::Result<Value> {
    fs::write(dir.join("a.bin"), b"alpha")?;
    fs::create_dir(dir.join("sub"))?;
    fs::write(dir.join("sub/b.txt"), b"beta")?;
    Ok(json!({"loss": 0.5}))
}

#[test]
fn field_order_does_not_change_the_key() {
    let a: Value =
        serde_json::from_str(r#"{"lr": 0.001, "net": {"width": 200, "depth": 4}, "name": "x"}"#)
            .unwrap();
    let b: Value =
        serde_json::from_str(r#"{"name": "x", "net": {"depth": 4, "width": 200}, "lr": 0.001}"#)
            .unwrap();
    assert_eq!(canonical_json(&a), canonical_json(&b));
    assert_eq!(
        canonical_json(&a),
        r#"{"lr":0.001,"name":"x","net":{"depth":4,"width":200}}"#
    );
    assert_eq!(spec(a, 7).key(), spec(b, 7).key());
}

#[test]
fn every_field_input_and_seed_changes_the_key() {
    let base = spec(json!({"lr": 0.001, "depth": 4}), 1);
    let input_a = spec(json!({"dataset": "a"}), 0).key();
    let input_b = spec(json!({"dataset": "b"}), 0).key();
    let variants = [
        spec(json!({"lr": 0.002, "depth": 4}), 1),
        spec(json!({"lr": 0.001, "depth": 5}), 1),
        spec(json!({"lr": 0.001, "depth": 4, "extra": null}), 1),
        spec(json!({"lr": 0.001, "depth": 4}), 2),
        Spec::new("other", 1, &json!({"lr": 0.001, "depth": 4}), 1).unwrap(),
        Spec::new("thing", 2, &json!({"lr": 0.001, "depth": 4}), 1).unwrap(),
        base.clone().input(input_a),
        base.clone().input(input_b),
    ];
    let mut keys: BTreeSet<Key> = variants.iter().map(|s| s.key()).collect();
    keys.insert(base.key());
    assert_eq!(
        keys.len(),
        variants.len() + 1,
        "some change left the key unchanged"
    );
    // Input order does not matter.
    let ab = base.clone().input(input_a).input(input_b);
    let ba = base.clone().input(input_b).input(input_a);
    assert_eq!(ab.key(), ba.key());
}

#[test]
fn key_round_trips_through_hex() {
    let k = spec(json!({}), 0).key();
    let s = k.to_string();
    assert_eq!(s.len(), 64);
    assert_eq!(s.parse::<Key>().unwrap(), k);
    assert!(matches!("xyz".parse::<Key>(), Err(StoreError::BadKey(_))));
}

#[test]
fn put_then_get_verifies_and_records_the_manifest() {
    let tmp = tempfile::tempdir().unwrap();
    let store = Store::open(tmp.path()).unwrap();
    let s = spec(json!({"n": 1}), 3);
    let a = store.put(&s, write_two).unwrap();
    assert_eq!(a.dir, tmp.path().join("thing").join(s.key().to_string()));
    let got = store.get(&s.key()).unwrap().expect("present");
    assert_eq!(got.manifest, a.manifest);
    assert_eq!(got.manifest.files.len(), 2);
    assert_eq!(
        got.manifest.files["a.bin"].blake3,
        blake3::hash(b"alpha").to_hex().to_string()
    );
    assert_eq!(got.manifest.seed, 3);
    assert_eq!(got.manifest.metrics, json!({"loss": 0.5}));
    assert_eq!(fs::read(got.path("sub/b.txt")).unwrap(), b"beta");
    assert!(
        store
            .get(&spec(json!({"n": 2}), 3).key())
            .unwrap()
            .is_none()
    );
}

#[test]
fn corrupted_file_is_detected_by_get_and_verify() {
    let tmp = tempfile::tempdir().unwrap();
    let store = Store::open(tmp.path()).unwrap();
    let s = spec(json!({"n": 1}), 0);
    let good = store.put(&spec(json!({"n": 2}), 0), write_two).unwrap();
    let a = store.put(&s, write_two).unwrap();
    fs::write(a.path("sub/b.txt"), b"bent").unwrap();

    let err = store.get(&s.key()).unwrap_err();
    match &err {
        StoreError::Corrupt { path, .. } => assert!(path.ends_with("sub/b.txt"), "{err}"),
        other => panic!("expected Corrupt, got {other}"),
    }
    let report = store.verify().unwrap();
    assert_eq!(report.artifacts, 2);
    assert_eq!(report.problems.len(), 1, "{:?}", report.problems);
    assert!(report.problems[0].path.ends_with("sub/b.txt"));
    assert!(store.get(&good.key()).unwrap().is_some());

    // A stray file is a problem too; a removed one as well.
    fs::write(good.path("stray"), b"?").unwrap();
    fs::remove_file(good.path("a.bin")).unwrap();
    let report = store.verify().unwrap();
    assert_eq!(report.problems.len(), 3, "{:?}", report.problems);

    // get_or_make treats corruption as a miss: moved aside, made again, verified.
    let (again, outcome) = store.get_or_make(&s, write_two).unwrap();
    assert_eq!(outcome, Outcome::Made);
    assert_eq!(fs::read(again.path("sub/b.txt")).unwrap(), b"beta");
}

#[test]
fn failed_or_panicking_maker_leaves_nothing_under_the_key() {
    let tmp = tempfile::tempdir().unwrap();
    let store = Store::open(tmp.path()).unwrap();
    let s = spec(json!({"n": 1}), 0);
    let err = store
        .put(&s, |dir| {
            fs::write(dir.join("first.bin"), b"half")?;
            Err::<Value, _>(std::io::Error::other("killed after one file"))
        })
        .unwrap_err();
    assert!(err.to_string().contains("killed after one file"), "{err}");
    let panicked = std::panic::catch_unwind(|| {
        store
            .put(&s, |dir| -> std::io::Result<Value> {
                fs::write(dir.join("first.bin"), b"half").unwrap();
                panic!("maker crashed");
            })
            .ok()
    });
    assert!(panicked.is_err());
    assert!(store.get(&s.key()).unwrap().is_none());
    assert!(!tmp.path().join("thing").join(s.key().to_string()).exists());
    assert_eq!(fs::read_dir(tmp.path().join(".tmp")).unwrap().count(), 0);
    assert_eq!(store.verify().unwrap().problems, vec![]);
}

#[test]
fn abandoned_temporary_folder_is_invisible_and_collected() {
    let tmp = tempfile::tempdir().unwrap();
    let store = Store::open(tmp.path()).unwrap();
    let s = spec(json!({"n": 1}), 0);
    // What a SIGKILLed maker leaves: a half-filled folder from a pid that no longer runs.
    let host = fs::read_to_string("/proc/sys/kernel/hostname")
        .unwrap()
        .trim()
        .to_string();
    let dead = tmp.path().join(".tmp").join(format!(
        "{}-{host}-999999999-1-0",
        &s.key().to_string()[..12]
    ));
    fs::create_dir_all(&dead).unwrap();
    fs::write(dead.join("first.bin"), b"half").unwrap();
    assert!(store.get(&s.key()).unwrap().is_none());
    assert_eq!(store.verify().unwrap().artifacts, 0);
    let dry = store.gc(None, true).unwrap();
    assert_eq!(dry.leftovers, vec![dead.clone()]);
    assert!(dead.exists());
    store.gc(None, false).unwrap();
    assert!(!dead.exists());
}

#[test]
fn gc_keeps_what_roots_reach() {
    let tmp = tempfile::tempdir().unwrap();
    let store = Store::open(tmp.path()).unwrap();
    let data = store.put(&spec(json!({"d": 1}), 0), write_two).unwrap();
    let model = store
        .put(&spec(json!({"m": 1}), 0).input(data.key()), write_two)
        .unwrap();
    let orphan = store.put(&spec(json!({"o": 1}), 0), write_two).unwrap();
    let roots: BTreeSet<Key> = [model.key()].into();
    let dry = store.gc(Some(&roots), true).unwrap();
    assert_eq!(dry.removed.len(), 1);
    assert!(
        store.get(&orphan.key()).unwrap().is_some(),
        "dry run removed something"
    );
    let report = store.gc(Some(&roots), false).unwrap();
    assert_eq!(report.removed, vec![("thing".to_string(), orphan.key())]);
    assert_eq!(report.kept.len(), 2);
    assert!(store.get(&orphan.key()).unwrap().is_none());
    assert!(store.get(&data.key()).unwrap().is_some());
}

#[test]
fn second_get_or_make_is_a_cache_hit() {
    let tmp = tempfile::tempdir().unwrap();
    let store = Store::open(tmp.path()).unwrap();
    let s = spec(json!({"n": 1}), 0);
    let (a, first) = store.get_or_make(&s, write_two).unwrap();
    let (b, second) = store
        .get_or_make(&s, |_| {
            Err::<Value, _>(std::io::Error::other("must not run"))
        })
        .unwrap();
    assert_eq!((first, second), (Outcome::Made, Outcome::Cached));
    assert_eq!(a.manifest, b.manifest);
}

/// Child mode for the two-process tests below: the test binary re-runs itself with
/// `COBIMO_STORE_CHILD=<root>:<mode>` and performs one write.
fn child_write() -> bool {
    let Ok(arg) = std::env::var("COBIMO_STORE_CHILD") else {
        return false;
    };
    let (root, mode) = arg.rsplit_once(':').unwrap();
    let store = Store::open(root).unwrap();
    let s = spec(json!({"shared": true}), 0);
    let slow = |dir: &Path| -> std::io::Result<Value> {
        for i in 0..5 {
            fs::write(dir.join(format!("part{i}.bin")), vec![i as u8; 4096])?;
            std::thread::sleep(std::time::Duration::from_millis(60));
        }
        Ok(json!({}))
    };
    match mode {
        "put" => {
            store.put(&s, slow).unwrap();
            println!("CHILD-RESULT put");
        }
        _ => {
            let (_, outcome) = store.get_or_make(&s, slow).unwrap();
            println!("CHILD-RESULT {outcome:?}");
        }
    }
    true
}

fn run_two_children(test_name: &str, mode: &str) -> Vec<String> {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("store");
    Store::open(&root).unwrap();
    let exe = std::env::current_exe().unwrap();
    let children: Vec<_> = (0..2)
        .map(|_| {
            Command::new(&exe)
                .args(["--exact", test_name, "--nocapture", "--test-threads=1"])
                .env("COBIMO_STORE_CHILD", format!("{}:{mode}", root.display()))
                .stdout(std::process::Stdio::piped())
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    let mut results = Vec::new();
    for c in children {
        let out = c.wait_with_output().unwrap();
        assert!(
            out.status.success(),
            "a child writer failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let text = String::from_utf8_lossy(&out.stdout).to_string();
        // The harness prints "test NAME ... " before the test's own output, on the same line.
        let at = text.find("CHILD-RESULT").expect("child reported");
        let line = text[at..].lines().next().unwrap().to_string();
        results.push(line);
    }
    let store = Store::open(&root).unwrap();
    let report = store.verify().unwrap();
    assert_eq!(report.artifacts, 1);
    assert!(report.problems.is_empty(), "{:?}", report.problems);
    assert!(
        store
            .get(&spec(json!({"shared": true}), 0).key())
            .unwrap()
            .is_some()
    );
    results
}

#[test]
fn two_processes_putting_one_key_both_succeed() {
    if child_write() {
        return;
    }
    let results = run_two_children("two_processes_putting_one_key_both_succeed", "put");
    assert_eq!(results, vec!["CHILD-RESULT put"; 2]);
}

#[test]
fn two_processes_get_or_make_one_key_make_it_once() {
    if child_write() {
        return;
    }
    let mut results = run_two_children(
        "two_processes_get_or_make_one_key_make_it_once",
        "get_or_make",
    );
    results.sort();
    assert_eq!(results, vec!["CHILD-RESULT Cached", "CHILD-RESULT Made"]);
}
