//! End-to-end tests of the `cobimo` binary: every command a user types, with its exit code
//! and what it prints, including the failures.

use std::path::Path;
#[cfg(feature = "hdf5")]
use std::path::PathBuf;
use std::process::{Command, Output};

use cobimo_store::{Spec, Store};
use serde_json::{Value, json};

fn cobimo(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_cobimo"))
        .args(args)
        .env_remove("COBIMO_STORE")
        .output()
        .expect("the cobimo binary runs")
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).to_string()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

/// A failure is a non-zero exit with one `error: …` line on stderr and no panic.
fn assert_clean_failure(o: &Output, needles: &[&str]) {
    let err = stderr(o);
    assert!(
        !o.status.success(),
        "expected failure, got success: {}",
        stdout(o)
    );
    assert!(
        !err.contains("panicked") && !err.contains("RUST_BACKTRACE"),
        "panic: {err}"
    );
    let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("error:")).collect();
    assert_eq!(lines.len(), 1, "expected one error line: {err}");
    for n in needles {
        assert!(lines[0].contains(n), "error line lacks {n:?}: {err}");
    }
}

#[cfg(feature = "hdf5")]
fn py_fixture(script: &str, args: &[&Path]) {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/py")
        .join(script);
    let out = Command::new("python3")
        .arg(path)
        .args(args)
        .output()
        .expect("python3 (cargo xtask setup)");
    assert!(
        out.status.success(),
        "{script}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[cfg(feature = "hdf5")]
#[test]
fn import_d4rl_then_info() {
    let dir = tempfile::tempdir().unwrap();
    let h5 = dir.path().join("hopper-medium-v2.hdf5");
    py_fixture("make_d4rl.py", &[&h5, &dir.path().join("expected.json")]);
    let out = dir.path().join("hopper.parquet");
    let o = cobimo(&[
        "data",
        "import",
        "--from",
        "d4rl",
        h5.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("imported 36 transitions"),
        "{}",
        stderr(&o)
    );

    let o = cobimo(&["data", "info", out.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let info: Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(info["rows"], 36);
    assert_eq!(info["obs_dim"], 3);
    assert_eq!(info["env"], "hopper-medium-v2");
    assert_eq!(info["terminals"], 2);
    assert_eq!(info["ref_max_score"], 3234.3);
    assert_eq!(info["extra_columns"]["qpos"], "float32[4]");
    assert!(info["normalized_return"]["mean"].is_number());

    let o = cobimo(&["data", "info", out.to_str().unwrap()]);
    let text = stdout(&o);
    assert!(
        text.contains("rows        36") && text.contains("normalised return"),
        "{text}"
    );
}

#[cfg(feature = "hdf5")]
#[test]
fn import_minari_then_info() {
    let dir = tempfile::tempdir().unwrap();
    let exp = dir.path().join("expected.json");
    py_fixture("make_minari.py", &[&dir.path().join("minari"), &exp]);
    let want: Value = serde_json::from_str(&std::fs::read_to_string(&exp).unwrap()).unwrap();
    let out = dir.path().join("pendulum.parquet");
    let o = cobimo(&[
        "data",
        "import",
        "--from",
        "minari",
        want["path"].as_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--env",
        "pendulum",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = cobimo(&["data", "info", out.to_str().unwrap(), "--json"]);
    let info: Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(info["rows"], 38);
    assert_eq!(info["episodes"], 4);
    assert_eq!(info["complete_episodes"], 4);
    assert_eq!(info["env"], "pendulum");
    assert_eq!(info["ref_min_score"], -1500.0);
}

#[cfg(feature = "hdf5")]
#[test]
fn failed_import_is_one_line_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.parquet");
    let missing = dir.path().join("nope.hdf5");
    let o = cobimo(&[
        "data",
        "import",
        "--from",
        "d4rl",
        missing.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_clean_failure(&o, &["nope.hdf5"]);
    let garbage = dir.path().join("garbage.hdf5");
    std::fs::write(&garbage, "not hdf5").unwrap();
    let o = cobimo(&[
        "data",
        "import",
        "--from",
        "d4rl",
        garbage.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_clean_failure(&o, &["garbage.hdf5", "HDF5"]);
    assert!(!out.exists());
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        1,
        "temporary files left behind"
    );
}

#[cfg(not(feature = "hdf5"))]
#[test]
fn import_without_hdf5_says_how_to_get_it() {
    let o = cobimo(&[
        "data",
        "import",
        "--from",
        "d4rl",
        "x.hdf5",
        "--out",
        "x.parquet",
    ]);
    assert_clean_failure(&o, &["--features hdf5"]);
}

#[test]
fn info_on_bad_files_is_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let cut = dir.path().join("cut.parquet");
    std::fs::write(&cut, b"PAR1 this is not really parquet").unwrap();
    assert_clean_failure(
        &cobimo(&["data", "info", cut.to_str().unwrap()]),
        &["cut.parquet"],
    );
    assert_clean_failure(
        &cobimo(&["data", "info", "/no/such/file.parquet"]),
        &["/no/such/file.parquet"],
    );
}

fn small_store(root: &Path) -> (Store, Vec<cobimo_store::Artifact>) {
    let store = Store::open(root).unwrap();
    let make = |text: &'static str| {
        move |dir: &Path| -> std::io::Result<Value> {
            std::fs::write(dir.join("weights.bin"), text)?;
            Ok(json!({"loss": 1.0}))
        }
    };
    let data = store
        .put(
            &Spec::new("dataset", 1, &json!({"n": 1}), 0).unwrap(),
            make("data"),
        )
        .unwrap();
    let model = store
        .put(
            &Spec::new("dynamics", 1, &json!({"e": 7}), 0)
                .unwrap()
                .input(data.key()),
            make("model"),
        )
        .unwrap();
    let orphan = store
        .put(
            &Spec::new("dynamics", 1, &json!({"e": 5}), 0).unwrap(),
            make("orphan"),
        )
        .unwrap();
    (store, vec![data, model, orphan])
}

#[test]
fn store_ls_show_verify_gc() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("store");
    let (_, arts) = small_store(&root);
    let s = root.to_str().unwrap();

    let o = cobimo(&["--store", s, "store", "ls"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("3 artifacts") && stdout(&o).contains("dynamics"),
        "{}",
        stdout(&o)
    );

    let prefix = &arts[1].key().to_string()[..10];
    let o = cobimo(&["--store", s, "store", "show", prefix]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains(&arts[0].key().to_string()),
        "show lists the inputs: {}",
        stdout(&o)
    );

    let o = cobimo(&["--store", s, "store", "verify"]);
    assert!(
        o.status.success() && stdout(&o).contains("0 problems"),
        "{}",
        stdout(&o)
    );

    std::fs::write(arts[1].path("weights.bin"), "tampered").unwrap();
    let o = cobimo(&["--store", s, "store", "verify"]);
    assert!(!o.status.success());
    assert!(
        stdout(&o).contains(&format!(
            "CORRUPT {}",
            arts[1].path("weights.bin").display()
        )),
        "{}",
        stdout(&o)
    );
    std::fs::write(arts[1].path("weights.bin"), "model").unwrap();

    let keep = arts[1].key().to_string();
    let o = cobimo(&["--store", s, "store", "gc", "--keep", &keep, "--dry-run"]);
    assert!(
        stdout(&o).contains("would remove 1 artifacts"),
        "{}",
        stdout(&o)
    );
    assert!(arts[2].dir.exists());
    let o = cobimo(&["--store", s, "store", "gc", "--keep", &keep]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!arts[2].dir.exists() && arts[0].dir.exists() && arts[1].dir.exists());

    assert_clean_failure(&cobimo(&["--store", s, "store", "show", "zzzz"]), &["zzzz"]);
    assert_clean_failure(
        &cobimo(&["--store", "/no/such/store", "store", "ls"]),
        &["/no/such/store"],
    );
}

#[test]
fn store_defaults_to_the_environment_variable() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("store");
    small_store(&root);
    let o = Command::new(env!("CARGO_BIN_EXE_cobimo"))
        .args(["store", "ls"])
        .env("COBIMO_STORE", &root)
        .output()
        .unwrap();
    assert!(stdout(&o).contains("3 artifacts"), "{}", stdout(&o));
}

#[test]
fn collect_then_info() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("umaze.parquet");
    let args = [
        "data",
        "collect",
        "--env",
        "pointmaze-umaze",
        "--policy",
        "controller",
        "--noise",
        "0.5",
        "--steps",
        "1500",
        "--seed",
        "3",
        "--out",
        out.to_str().unwrap(),
    ];
    let o = cobimo(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    let first = std::fs::read(&out).unwrap();
    assert!(cobimo(&args).status.success());
    assert_eq!(std::fs::read(&out).unwrap(), first, "same seed, same bytes");
    let o = cobimo(&["data", "info", out.to_str().unwrap(), "--json"]);
    let info: Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(info["rows"], 1500);
    assert_eq!(info["episodes"], 5);
    assert_eq!(info["timeouts"], 5);
    assert_eq!(info["ref_max_score"], 213.25);
    assert_eq!(info["extra_columns"]["state"], "float32[4]");

    assert_clean_failure(
        &cobimo(&[
            "data",
            "collect",
            "--env",
            "maze9",
            "--steps",
            "5",
            "--out",
            "x.parquet",
        ]),
        &["maze9"],
    );
    assert_clean_failure(
        &cobimo(&[
            "data",
            "collect",
            "--env",
            "pendulum",
            "--policy",
            "greedy",
            "--steps",
            "5",
            "--out",
            "x.parquet",
        ]),
        &["greedy"],
    );
    assert_clean_failure(
        &cobimo(&[
            "data",
            "collect",
            "--env",
            "pendulum",
            "--noise=-1",
            "--steps",
            "5",
            "--out",
            "x.parquet",
        ]),
        &["--noise"],
    );
}
