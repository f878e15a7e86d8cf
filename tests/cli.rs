//! End-to-end tests of the `cobimo` binary: every command a user types, with its exit code
//! and what it prints, including the failures.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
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

#[test]
fn train_components_once_then_cache_hits() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("umaze.parquet");
    let store = dir.path().join("store");
    let (d, s) = (data.to_str().unwrap(), store.to_str().unwrap());
    let o = cobimo(&[
        "data",
        "collect",
        "--env",
        "pointmaze-umaze",
        "--noise",
        "0.5",
        "--steps",
        "600",
        "--out",
        d,
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let dynamics = [
        "--store",
        s,
        "train",
        "dynamics",
        "--data",
        d,
        "--direction",
        "backward",
        "--set",
        "members=3",
        "--set",
        "elites=2",
        "--set",
        "hidden=[16,16]",
        "--set",
        "weight_decay=[0,0,0]",
        "--set",
        "max_epochs=2",
    ];
    let first = cobimo(&dynamics);
    assert!(first.status.success(), "{}", stderr(&first));
    assert!(
        stderr(&first).contains("dynamics: made"),
        "{}",
        stderr(&first)
    );
    let second = cobimo(&dynamics);
    assert!(
        stderr(&second).contains("dynamics: cached"),
        "{}",
        stderr(&second)
    );
    assert_eq!(stdout(&first), stdout(&second), "the same key both times");

    let cvae = [
        "--store",
        s,
        "train",
        "cvae",
        "--data",
        d,
        "--direction",
        "forward",
        "--set",
        "hidden=[16]",
        "--set",
        "iterations=20",
    ];
    let o = cobimo(&cvae);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&cobimo(&cvae)).contains("cvae: cached"));

    // One dataset, one ensemble, one CVAE; the ensemble's manifest names the dataset.
    let store = Store::open(&store).unwrap();
    let manifests = store.list().unwrap();
    let kinds: Vec<&str> = manifests.iter().map(|m| m.kind.as_str()).collect();
    assert_eq!(kinds, vec!["cvae", "dataset", "dynamics"]);
    let dataset = manifests.iter().find(|m| m.kind == "dataset").unwrap();
    let dyn_m = manifests.iter().find(|m| m.kind == "dynamics").unwrap();
    assert_eq!(dyn_m.inputs, vec![dataset.key]);
    assert_eq!(dyn_m.metrics["epochs"], 2);
    assert!(
        dyn_m.files.contains_key("model.safetensors") && dyn_m.files.contains_key("model.json")
    );

    assert_clean_failure(
        &cobimo(&[
            "--store",
            s,
            "train",
            "dynamics",
            "--data",
            d,
            "--direction",
            "forward",
            "--set",
            "widht=3",
        ]),
        &["widht"],
    );
    assert_clean_failure(
        &cobimo(&[
            "--store",
            s,
            "train",
            "dynamics",
            "--data",
            d,
            "--direction",
            "forward",
            "--set",
            "elites=9",
        ]),
        &["elites"],
    );
    assert_clean_failure(
        &cobimo(&[
            "--store",
            s,
            "train",
            "cvae",
            "--data",
            "/no/data.parquet",
            "--direction",
            "forward",
        ]),
        &["/no/data.parquet"],
    );
}

#[test]
fn rollout_reuses_components_across_k1_and_variants() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("umaze.parquet");
    let buf = dir.path().join("buffer.parquet");
    let store = dir.path().join("store");
    let (d, s) = (data.to_str().unwrap(), store.to_str().unwrap());
    let o = cobimo(&[
        "data",
        "collect",
        "--env",
        "pointmaze-umaze",
        "--noise",
        "0.5",
        "--steps",
        "800",
        "--out",
        d,
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let tiny = [
        "--set",
        "dynamics.members=3",
        "--set",
        "dynamics.elites=2",
        "--set",
        "dynamics.hidden=[16,16]",
        "--set",
        "dynamics.weight_decay=[0,0,0]",
        "--set",
        "dynamics.max_epochs=2",
        "--set",
        "cvae.hidden=[16]",
        "--set",
        "cvae.iterations=20",
        "--set",
        "rollout.range_margin=1.0",
    ];
    let run = |extra: &[&str]| {
        let mut args = vec![
            "--store",
            s,
            "rollout",
            "--data",
            d,
            "--size",
            "300",
            "--candidates",
            "3",
        ];
        args.extend_from_slice(extra);
        args.extend_from_slice(&tiny);
        cobimo(&args)
    };
    let first = run(&["--k1", "2", "--k2", "2", "--out", buf.to_str().unwrap()]);
    assert!(first.status.success(), "{}", stderr(&first));
    let second = run(&["--k1", "3", "--k2", "2"]);
    assert!(second.status.success(), "{}", stderr(&second));
    let third = run(&["--k1", "3", "--k2", "2", "--variant", "forward-only"]);
    assert!(third.status.success(), "{}", stderr(&third));
    let again = run(&["--k1", "3", "--k2", "2"]);
    assert_eq!(stdout(&again), stdout(&second), "same buffer key");
    assert!(
        stderr(&again).contains("buffer: cached"),
        "{}",
        stderr(&again)
    );

    // The components were trained once: one dataset, two ensembles, two CVAEs, three buffers.
    let st = Store::open(&store).unwrap();
    let count = |k: &str| st.list().unwrap().iter().filter(|m| m.kind == k).count();
    assert_eq!(
        (
            count("dataset"),
            count("dynamics"),
            count("cvae"),
            count("buffer")
        ),
        (1, 2, 2, 3)
    );
    let m = st
        .list()
        .unwrap()
        .into_iter()
        .find(|m| m.kind == "buffer")
        .unwrap();
    assert_eq!(m.inputs.len(), 5);
    assert!(
        m.metrics["stats"]["forward"]["recon_error_chosen"]
            .as_f64()
            .unwrap()
            <= m.metrics["stats"]["forward"]["recon_error_all"]
                .as_f64()
                .unwrap()
                + 1e-9
    );

    // The copied buffer is a Parquet table of kind buffer with the provenance columns.
    let o = cobimo(&["data", "info", buf.to_str().unwrap(), "--json"]);
    let info: Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(info["kind"], "buffer");
    assert_eq!(info["rows"], 300);
    for col in [
        "direction",
        "offset",
        "origin",
        "candidate",
        "recon_error",
        "member",
        "trajectory",
    ] {
        assert!(
            info["extra_columns"][col].is_string(),
            "missing {col}: {info}"
        );
    }
    assert_clean_failure(&run(&["--variant", "sideways"]), &["sideways"]);
}

fn smoke_config() -> String {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../experiments/smoke.toml")
        .display()
        .to_string()
}

#[test]
fn run_smoke_twice_makes_nothing_the_second_time() {
    let dir = tempfile::tempdir().unwrap();
    let s = dir.path().join("store");
    let s = s.to_str().unwrap();
    let config = smoke_config();
    let metrics = dir.path().join("stages.jsonl");
    let m = metrics.to_str().unwrap();
    let first = cobimo(&["--store", s, "run", &config, "--metrics", m]);
    assert!(first.status.success(), "{}", stderr(&first));
    let stage_lines = |made: bool| {
        let text = std::fs::read_to_string(&metrics).unwrap();
        let lines: Vec<Value> = text
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(
            lines.len(),
            7,
            "dataset, 4 components, buffer, policy: {text}"
        );
        assert!(
            lines
                .iter()
                .all(|l| l["made_now"] == made && l["key"].is_string()),
            "{text}"
        );
        assert!(
            lines
                .iter()
                .any(|l| l["stage"] == "buffer" && l["metrics"]["stats"].is_object())
        );
    };
    stage_lines(true);
    assert!(
        stderr(&first).contains("normalised score"),
        "{}",
        stderr(&first)
    );
    let result: Value = serde_json::from_str(stdout(&first).lines().last().unwrap()).unwrap();
    assert!(result["score"].is_number());
    // The keys are pinned: a change that moves one needs a schema bump, and a refactor
    // must leave them as they are.
    assert_eq!(
        result["keys"],
        serde_json::json!({
            "dataset": "0936748591cd8e8f2072d6dd4c160e22059c54c285e8a06df9a751711dd695bf",
            "dynamics (forward)": "7edf4507ab2b46b7ab93e7b9ba117fe557de07c19dcf10b9acaf01245d397bbd",
            "dynamics (backward)": "3920a41a73cdc3dfd8268600516e4fdbaab3e008bfa1045a5b8e7a44efbc0b6d",
            "cvae (forward)": "5e396fbbc16d7c461a03ce599cd0c7cd62e36f75cfe08feaf69398d864e281c8",
            "cvae (backward)": "822cf42e91c2eeed45e4cfcf034bd4a41b7d1b272872ac0941af7496d6be2308",
            "buffer": "2f08a9e4c298d4f5297c1d612247231fa9c27863b88072dcf284cbd37ab01f1a",
            "policy": "0a900acb4a2667bdbed217f168a5dc1eeccf56090f83f59c90325d0ab8c3f473",
        }),
        "the smoke run's artifact keys moved"
    );
    let second = cobimo(&["--store", s, "run", &config, "--metrics", m]);
    assert!(second.status.success());
    stage_lines(false);
    // The plan: nothing to make now; a new k1 needs a buffer and a policy only.
    let plan = |extra: &[&str]| -> Value {
        let o = cobimo(&[&["--store", s, "run", &config, "--plan"][..], extra].concat());
        assert!(o.status.success(), "{}", stderr(&o));
        serde_json::from_str(stdout(&o).trim()).unwrap()
    };
    assert_eq!(plan(&[])["to_make"], 0);
    assert_eq!(plan(&["--set", "rollout.k1=1"])["to_make"], 2);
    assert!(
        !stderr(&second).contains("made"),
        "second run made something: {}",
        stderr(&second)
    );
    assert_eq!(stdout(&second), stdout(&first), "same score, same keys");
    // A new seed remakes everything downstream of the data recipe's seed.
    let third = cobimo(&["--store", s, "run", &config, "--seed", "1"]);
    assert!(stderr(&third).contains("policy: made"));
    // Bad configs are one-line errors naming the field.
    let bad = dir.path().join("bad.toml");
    std::fs::write(
        &bad,
        std::fs::read_to_string(&config)
            .unwrap()
            .replace("[rollout]", "[rollout]\nk3 = 1"),
    )
    .unwrap();
    assert_clean_failure(
        &cobimo(&["--store", s, "run", bad.to_str().unwrap()]),
        &["k3"],
    );
    assert_clean_failure(
        &cobimo(&["--store", s, "run", &config, "--set", "learner.stepz=3"]),
        &["stepz"],
    );
}

#[test]
fn every_learner_runs_on_the_same_components() {
    let dir = tempfile::tempdir().unwrap();
    let s = dir.path().join("store");
    let s = s.to_str().unwrap();
    let config = smoke_config();
    let first = cobimo(&["--store", s, "run", &config]);
    assert!(first.status.success(), "{}", stderr(&first));
    for (algo, sets) in [
        (
            "bcq",
            &[
                "learner.bcq.hidden=[32,32]",
                "learner.bcq.vae_hidden=[32,32]",
            ][..],
        ),
        (
            "bear",
            &[
                "learner.bear.hidden=[32,32]",
                "learner.bear.vae_hidden=[32,32]",
                "learner.bear.warmup_steps=20",
            ][..],
        ),
        ("bc", &["learner.bc.policy=gaussian"][..]),
        ("td3bc", &["learner.td3bc.hidden=[32,32]"][..]),
        (
            "iql",
            &[
                "learner.iql.hidden=[32,32]",
                "learner.iql.policy=deterministic",
            ][..],
        ),
    ] {
        let mut args = vec!["--store", s, "run", &config];
        let algo_set = format!("learner.algo={algo}");
        for set in std::iter::once(algo_set.as_str()).chain(sets.iter().copied()) {
            args.extend(["--set", set]);
        }
        let o = cobimo(&args);
        assert!(o.status.success(), "{algo}: {}", stderr(&o));
        let err = stderr(&o);
        // Only the learner is new: dataset, models, CVAEs and buffer come from the store.
        assert!(err.contains("policy: made"), "{algo}: {err}");
        for stage in ["dynamics", "cvae", "buffer"] {
            assert!(
                !err.contains(&format!("{stage}: made")),
                "{algo} remade {stage}: {err}"
            );
        }
        let result: Value = serde_json::from_str(stdout(&o).lines().last().unwrap()).unwrap();
        assert_eq!(result["algo"], algo);
        let key = result["policy"].as_str().unwrap().to_string();
        let e = cobimo(&[
            "--store",
            s,
            "eval",
            &key,
            "--env",
            "pointmaze-umaze",
            "--episodes",
            "2",
            "--json",
        ]);
        assert!(e.status.success(), "{algo}: {}", stderr(&e));
        let e: Value = serde_json::from_str(&stdout(&e)).unwrap();
        assert_eq!(e["episodes"], 2, "{algo}");
    }
    assert_clean_failure(
        &cobimo(&["--store", s, "run", &config, "--set", "learner.algo=sac"]),
        &["sac"],
    );
}

#[test]
fn a_sweep_shares_components_records_results_and_reports() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store");
    let out = dir.path().join("results");
    let sweep = dir.path().join("two-by-two.toml");
    std::fs::write(
        &sweep,
        format!(
            "base = {:?}\n[set]\n\"learner.eval_every\" = 20\n[axes]\nseed = [0, 1]\nvariant = [\"cobimo\", \"bimo\", \"none\"]\n[[also]]\nseed = [0, 1]\nvariant = [\"cobimo\"]\n\"learner.real_ratio\" = [0.5]\n",
            smoke_config()
        ),
    )
    .unwrap();
    let args = |extra: &[&str]| {
        let mut a = vec![
            "--store",
            store.to_str().unwrap(),
            "sweep",
            sweep.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ];
        a.extend_from_slice(extra);
        a.into_iter().map(String::from).collect::<Vec<_>>()
    };
    let run = |a: Vec<String>| cobimo(&a.iter().map(String::as_str).collect::<Vec<_>>());
    let o = run(args(&["--jobs", "2"]));
    assert!(o.status.success(), "{}", stderr(&o));

    // Each seed's four components were made exactly once, by one of its runs; the second
    // grid adds one run per seed and no buffer.
    let logs: String = std::fs::read_dir(out.join("logs"))
        .unwrap()
        .map(|e| std::fs::read_to_string(e.unwrap().path()).unwrap())
        .collect();
    for (stage, want) in [
        ("collect", 2),
        ("dynamics", 4),
        ("cvae", 4),
        ("buffer", 4),
        ("policy", 8),
    ] {
        let made = logs.matches(&format!("{stage}: made")).count();
        assert_eq!(made, want, "{stage} made {made} times:\n{logs}");
    }
    let st = Store::open(&store).unwrap();
    let kinds: Vec<String> = st.list().unwrap().into_iter().map(|m| m.kind).collect();
    for (kind, want) in [("dynamics", 4), ("cvae", 4), ("buffer", 4), ("policy", 8)] {
        assert_eq!(
            kinds.iter().filter(|k| *k == kind).count(),
            want,
            "{kind} in the store"
        );
    }

    // The results table: eight rows, every axis, scores and keys.
    let file = std::fs::File::open(out.join("results.parquet")).unwrap();
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
        .unwrap()
        .build()
        .unwrap();
    let batches: Vec<_> = reader.map(|b| b.unwrap()).collect();
    assert_eq!(batches.iter().map(|b| b.num_rows()).sum::<usize>(), 8);
    let schema = batches[0].schema();
    for col in [
        "run_id",
        "status",
        "seed",
        "axis.variant",
        "axis.seed",
        "score",
        "best_score",
        "key.policy",
        "seconds.policy",
    ] {
        assert!(schema.field_with_name(col).is_ok(), "no column {col}");
    }
    let status = batches[0]
        .column_by_name("status")
        .unwrap()
        .as_any()
        .downcast_ref::<arrow_array::StringArray>()
        .unwrap()
        .iter()
        .map(|s| s.unwrap().to_string())
        .collect::<Vec<_>>();
    assert!(status.iter().all(|s| s == "ok"), "{status:?}");

    // Again: everything is complete, nothing runs.
    let again = run(args(&[]));
    assert!(again.status.success(), "{}", stderr(&again));
    assert!(
        stderr(&again).contains("8 already complete, 0 to run"),
        "{}",
        stderr(&again)
    );

    // The report: the paper's layout with both variants, and the learning-curve plot.
    let o = cobimo(&[
        "--store",
        store.to_str().unwrap(),
        "report",
        sweep.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(
        md.contains("| dataset / setting | COBiMO | BiMO (no selection) |"),
        "{md}"
    );
    assert!(md.contains("| pointmaze-umaze |"), "{md}");
    assert!(md.contains("(2) |"), "two seeds per cell: {md}");
    // The study's statistics: intervals, paired comparisons (each variant against D alone,
    // COBiMO against the others, the real-ratio column among them), the IQM.
    for needle in [
        "## Intervals",
        "## Paired comparisons",
        "| pointmaze-umaze | COBiMO | D alone | 2 |",
        "| pointmaze-umaze | COBiMO | BiMO (no selection) | 2 |",
        "| pointmaze-umaze | cobimo, real 0.5 | D alone | 2 |",
        "## Across tasks",
    ] {
        assert!(md.contains(needle), "no {needle:?} in {md}");
    }
    let svg = std::fs::read_to_string(out.join("curves-pointmaze-umaze.svg")).unwrap();
    assert!(svg.contains("<polyline") && svg.contains("COBiMO"), "{svg}");

    // A bad axis fails before anything runs, naming the field.
    std::fs::write(
        &sweep,
        format!(
            "base = {:?}\n[axes]\n\"rollout.k9\" = [1]\n",
            smoke_config()
        ),
    )
    .unwrap();
    assert_clean_failure(&run(args(&[])), &["k9"]);
}

#[test]
fn fidelity_replays_every_rollout_kind_in_the_simulator() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store");
    let out = dir.path().join("fidelity");
    let config = smoke_config();
    let args = [
        "--store",
        store.to_str().unwrap(),
        "fidelity",
        &config,
        "--starts",
        "40",
        "--horizon",
        "3",
        "--max-horizon",
        "3",
        "--out",
        out.to_str().unwrap(),
    ];
    let o = cobimo(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    let all: Vec<Value> =
        serde_json::from_str(&std::fs::read_to_string(out.join("fidelity.json")).unwrap()).unwrap();
    let (rows, by_k): (Vec<Value>, Vec<Value>) =
        all.into_iter().partition(|r| r.get("rollout").is_some());
    // Against k = 1, 2, 3: up to four single-direction kinds at every k and two
    // bidirectional ones from k = 2 (a step each way); a kind the smoke run's tiny models
    // cannot extend at all is left out, not a failure.
    assert!(by_k.len() <= 4 + 6 + 6, "{by_k:?}");
    let has = |k: u64, kind: &str| by_k.iter().any(|r| r["k"] == k && r["kind"] == kind);
    for k in 1..=3 {
        assert!(has(k, "forward-only, C=3"), "{by_k:?}");
        assert_eq!(has(k, "COBiMO, C=3"), k >= 2, "{by_k:?}");
    }
    assert!(
        by_k.iter()
            .all(|r| r["mean_reward_error"].as_f64().unwrap() >= 0.0)
    );
    assert_eq!(
        rows.len(),
        6,
        "forward, backward, bidirectional; with and without selection"
    );
    for r in &rows {
        let per_step = r["mean_error_per_step"].as_array().unwrap();
        assert_eq!(per_step.len(), 3, "{r}");
        assert!(
            per_step
                .iter()
                .all(|e| e.as_f64().unwrap().is_finite() && e.as_f64().unwrap() >= 0.0)
        );
        assert!(r["trajectories"].as_u64().unwrap() > 0, "{r}");
        assert_eq!(r["mean_reward_error_per_step"].as_array().unwrap().len(), 3);
    }
    let md = std::fs::read_to_string(out.join("fidelity.md")).unwrap();
    assert!(
        md.contains("COBiMO k1=2 + k2=1, C=3") && md.contains("step 3"),
        "{md}"
    );
    assert!(
        md.contains("| COBiMO, C=3 | – |") && md.contains("reward error over the joined"),
        "{md}"
    );
    assert!(
        md.contains("## Intervals over start states at k = 3")
            && md.contains("| COBiMO, C=3 − BiMO, no selection |"),
        "{md}"
    );
    assert!(
        std::fs::read_to_string(out.join("fidelity.svg"))
            .unwrap()
            .contains("<polyline")
    );
    // The components came from (and stay in) the store: a second call trains nothing.
    let again = cobimo(&args);
    assert!(again.status.success());
    assert!(!stderr(&again).contains(": made"), "{}", stderr(&again));
}

#[test]
fn every_shipped_experiment_and_sweep_is_valid() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../experiments");
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store");
    let s = store.to_str().unwrap();
    let mut sweeps = 0;
    // Every sweep file: the ablations, the study and its paper-scale twin (their run
    // configs are named base.toml or <task>-base.toml).
    let files: Vec<PathBuf> = ["sweeps", "study", "study/paper-scale"]
        .iter()
        .flat_map(|d| std::fs::read_dir(root.join(d)).unwrap())
        .map(|e| e.unwrap().path())
        .filter(|p| {
            p.extension().is_some_and(|x| x == "toml")
                && !p.to_string_lossy().ends_with("base.toml")
        })
        .collect();
    for path in files {
        let out = dir.path().join(path.file_stem().unwrap());
        // --dry-run loads every point's config (so the paper's base configs too).
        let o = cobimo(&[
            "--store",
            s,
            "sweep",
            path.to_str().unwrap(),
            "--dry-run",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}: {}", path.display(), stderr(&o));
        assert!(stdout(&o).lines().count() > 1, "{}", path.display());
        sweeps += 1;
    }
    assert!(sweeps >= 10, "{sweeps} sweep files");
    for name in ["quickstart.toml", "smoke.toml"] {
        let o = cobimo(&[
            "--store",
            s,
            "run",
            root.join(name).to_str().unwrap(),
            "--plan",
        ]);
        assert!(o.status.success(), "{name}: {}", stderr(&o));
    }
}

/// The daemons of a single-node Slurm under a folder, stopped by pid when dropped (also
/// when the test fails).
struct Slurm {
    dir: PathBuf,
    conf: PathBuf,
}

impl Slurm {
    fn scripts() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../scripts")
    }

    fn up(dir: &Path) -> Slurm {
        let port = 20000 + (std::process::id() % 20000) as u16 * 2;
        let o = Command::new("bash")
            .arg(Self::scripts().join("slurm-up.sh"))
            .arg(dir)
            .arg(port.to_string())
            .output()
            .unwrap();
        let slurm = Slurm {
            dir: dir.to_path_buf(),
            conf: dir.join("slurm.conf"),
        };
        assert!(
            o.status.success(),
            "slurm-up: {}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
        slurm
    }
}

impl Drop for Slurm {
    fn drop(&mut self) {
        let _ = Command::new("bash")
            .arg(Self::scripts().join("slurm-down.sh"))
            .arg(&self.dir)
            .status();
    }
}

#[test]
fn a_slurm_sweep_matches_a_local_one() {
    if Command::new("slurmctld").arg("-V").output().is_err() {
        eprintln!("skipping: Slurm is not installed (cargo xtask setup installs it)");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let slurm = Slurm::up(&dir.path().join("slurm"));
    let sweep = dir.path().join("two-by-two.toml");
    std::fs::write(
        &sweep,
        format!(
            "base = {:?}\n[set]\n\"learner.eval_every\" = 20\n[axes]\nseed = [0, 1]\nvariant = [\"cobimo\", \"bimo\"]\n",
            smoke_config()
        ),
    )
    .unwrap();
    let sweep_cmd = |backend: &str, extra: &[&str]| {
        let store = dir.path().join(format!("store-{backend}"));
        let out = dir.path().join(format!("results-{backend}"));
        let mut c = Command::new(env!("CARGO_BIN_EXE_cobimo"));
        c.env("SLURM_CONF", &slurm.conf).args([
            "--store",
            store.to_str().unwrap(),
            "sweep",
            sweep.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        c.args(extra);
        (c.output().unwrap(), out)
    };
    let (local, local_out) = sweep_cmd("local", &[]);
    assert!(local.status.success(), "{}", stderr(&local));
    let (submitted, slurm_out) = sweep_cmd("slurm", &["--backend", "slurm", "--max-parallel", "2"]);
    assert!(submitted.status.success(), "{}", stderr(&submitted));
    // Watch it with --status until all four are done (or fail the test after 5 minutes).
    let started = std::time::Instant::now();
    loop {
        let (st, _) = sweep_cmd("slurm", &["--status"]);
        assert!(st.status.success(), "{}", stderr(&st));
        let counts: Value = serde_json::from_str(stdout(&st).trim()).unwrap();
        if counts["done"] == 4 {
            break;
        }
        assert_eq!(counts["failed"], 0, "{counts}");
        assert!(
            started.elapsed().as_secs() < 300,
            "Slurm sweep not done: {counts}"
        );
        std::thread::sleep(std::time::Duration::from_millis(500));
    }
    // Each seed's components were made once, by one of the array's tasks.
    let logs: String = std::fs::read_dir(slurm_out.join("logs"))
        .unwrap()
        .map(|e| std::fs::read_to_string(e.unwrap().path()).unwrap())
        .collect();
    for (stage, want) in [("dynamics", 4), ("cvae", 4), ("buffer", 4), ("policy", 4)] {
        assert_eq!(
            logs.matches(&format!("{stage}: made")).count(),
            want,
            "{stage}:\n{logs}"
        );
    }
    // Same runs, same artifact keys, same scores as the local backend.
    let results = |out: &Path| -> BTreeMap<String, (Value, Value)> {
        std::fs::read_dir(out.join("results.d"))
            .unwrap()
            .map(|e| {
                let r: Value =
                    serde_json::from_str(&std::fs::read_to_string(e.unwrap().path()).unwrap())
                        .unwrap();
                (
                    r["run_id"].as_str().unwrap().to_string(),
                    (r["keys"].clone(), r["score"].clone()),
                )
            })
            .collect()
    };
    let (a, b) = (results(&local_out), results(&slurm_out));
    assert_eq!(a.len(), 4);
    assert_eq!(a, b, "the Slurm sweep differs from the local one");
    // Nothing left to submit; the report renders from the Slurm results.
    let (again, _) = sweep_cmd("slurm", &["--backend", "slurm"]);
    assert!(
        stderr(&again).contains("nothing to submit"),
        "{}",
        stderr(&again)
    );
    let o = Command::new(env!("CARGO_BIN_EXE_cobimo"))
        .args([
            "--store",
            dir.path().join("store-slurm").to_str().unwrap(),
            "report",
        ])
        .arg(&sweep)
        .args(["--out", slurm_out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));

    // A run that fails (an environment nobody knows) is recorded as failed, reported by
    // --status, and --resubmit-failed submits it alone again.
    std::fs::write(
        &sweep,
        format!(
            "base = {:?}\n[axes]\n\"data.collect.env\" = [\"pointmaze-umaze\", \"no-such-env\"]\n",
            smoke_config()
        ),
    )
    .unwrap();
    let wait_settled = || loop {
        let (st, _) = sweep_cmd("slurm", &["--status"]);
        let counts: Value = serde_json::from_str(stdout(&st).trim()).unwrap();
        if counts["queued"] == 0 && counts["running"] == 0 && counts["not_started"] == 0 {
            return counts;
        }
        assert!(started.elapsed().as_secs() < 600, "{counts}");
        std::thread::sleep(std::time::Duration::from_millis(500));
    };
    let (o, _) = sweep_cmd("slurm", &["--backend", "slurm"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let counts = wait_settled();
    assert_eq!(
        (counts["done"].clone(), counts["failed"].clone()),
        (json!(1), json!(1)),
        "{counts}"
    );
    let (o, _) = sweep_cmd("slurm", &["--backend", "slurm", "--resubmit-failed"]);
    assert!(
        stderr(&o).contains("submitted job array") && stderr(&o).contains(": 1 runs"),
        "{}",
        stderr(&o)
    );
    let counts = wait_settled();
    assert_eq!(counts["failed"], 1, "{counts}");
    drop(slurm);
}

#[test]
fn a_killed_run_resumes_to_the_same_artifacts() {
    let dir = tempfile::tempdir().unwrap();
    let config = smoke_config();
    let long = [
        "--set",
        "learner.steps=400",
        "--set",
        "learner.checkpoint_every=40",
    ];
    let whole = dir.path().join("whole");
    let o = cobimo(
        &[
            &["--store", whole.to_str().unwrap(), "run", &config][..],
            &long[..],
        ]
        .concat(),
    );
    assert!(o.status.success(), "{}", stderr(&o));

    let killed = dir.path().join("killed");
    let mut child = Command::new(env!("CARGO_BIN_EXE_cobimo"))
        .args(
            [
                &["--store", killed.to_str().unwrap(), "run", &config][..],
                &long[..],
            ]
            .concat(),
        )
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Wait for the learner's first checkpoint, then SIGKILL mid-training.
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
    let has_checkpoint = || {
        std::fs::read_dir(killed.join(".checkpoints"))
            .map(|d| d.flatten().any(|e| e.path().join("latest").exists()))
            .unwrap_or(false)
    };
    while !has_checkpoint() {
        assert!(
            std::time::Instant::now() < deadline,
            "no checkpoint appeared"
        );
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run ended before it could be killed"
        );
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let st = Store::open(&killed).unwrap();
    assert!(
        st.list().unwrap().iter().all(|m| m.kind != "policy"),
        "no policy yet"
    );
    assert!(
        st.verify().unwrap().problems.is_empty(),
        "the kill left the store inconsistent"
    );

    let o = cobimo(
        &[
            &["--store", killed.to_str().unwrap(), "run", &config][..],
            &long[..],
        ]
        .concat(),
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("resuming the learner"),
        "{}",
        stderr(&o)
    );
    let policy = |root: &Path| {
        let st = Store::open(root).unwrap();
        let m = st
            .list()
            .unwrap()
            .into_iter()
            .find(|m| m.kind == "policy")
            .unwrap();
        (m.key, m.files["learner.safetensors"].blake3.clone())
    };
    assert_eq!(
        policy(&killed),
        policy(&whole),
        "resumed policy differs from the uninterrupted one"
    );
}

/// Every file hash of every artifact in a store, by kind and key, but for the learner's
/// logs (`metrics.jsonl`, `summary.json`), which record its speed.
fn artifact_hashes(root: &Path) -> BTreeMap<String, BTreeMap<String, String>> {
    let st = Store::open(root).unwrap();
    st.list()
        .unwrap()
        .into_iter()
        .map(|m| {
            let files = m
                .files
                .iter()
                .filter(|(name, _)| !["metrics.jsonl", "summary.json"].contains(&name.as_str()))
                .map(|(name, f)| (name.clone(), f.blake3.clone()))
                .collect();
            (format!("{} {}", m.kind, m.key), files)
        })
        .collect()
}

/// Off the CPU (CUDA) every layer runs the stock candle composition instead of the fused
/// CPU op, and every random draw still comes from the run seed's generators on the host
/// (nothing draws from a device RNG). `COBIMO_UNFUSED` puts the CPU on that same path: two
/// runs on it give identical bytes in every artifact.
#[test]
fn the_path_other_devices_take_is_seeded_too() {
    let dir = tempfile::tempdir().unwrap();
    let config = smoke_config();
    let run = |name: &str| {
        let store = dir.path().join(name);
        let o = Command::new(env!("CARGO_BIN_EXE_cobimo"))
            .args(["--store", store.to_str().unwrap(), "run", &config])
            .env_remove("COBIMO_STORE")
            .env("COBIMO_UNFUSED", "1")
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", stderr(&o));
        artifact_hashes(&store)
    };
    let (a, b) = (run("a"), run("b"));
    for kind in ["dataset", "dynamics", "cvae", "buffer", "policy"] {
        assert!(
            a.keys().any(|k| k.starts_with(kind)),
            "no {kind}: {:?}",
            a.keys()
        );
    }
    assert_eq!(a, b, "two unfused runs of one seed differ");
}

#[test]
fn a_behaviour_policy_is_trained_online_then_collects_data() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("behaviour");
    let o = cobimo(&[
        "data",
        "train-behaviour",
        "--env",
        "pendulum",
        "--steps",
        "600",
        "--checkpoint-every",
        "200",
        "--start-steps",
        "200",
        "--update-after",
        "100",
        "--eval-episodes",
        "2",
        "--set",
        "hidden=[16,16]",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let summary: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("behaviour.json")).unwrap())
            .unwrap();
    let steps: Vec<u64> = summary["checkpoints"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["step"].as_u64().unwrap())
        .collect();
    assert_eq!(steps, [200, 400, 600]);
    // 600 steps do not train a medium policy (a third of the way from the random return to
    // the best): that pick is null until one does; the best checkpoint is the "expert".
    assert_eq!(
        summary["expert"],
        summary["checkpoints"][summary["checkpoints"]
            .as_array()
            .unwrap()
            .iter()
            .enumerate()
            .max_by(|a, b| a.1["mean_return"]
                .as_f64()
                .partial_cmp(&b.1["mean_return"].as_f64())
                .unwrap())
            .unwrap()
            .0]["step"],
        "{summary}"
    );
    assert!(
        summary["medium"].is_u64() || summary["medium"].is_null(),
        "{summary}"
    );
    // The replay holds every step: the medium-replay data.
    let info = cobimo(&[
        "data",
        "info",
        out.join("replay.parquet").to_str().unwrap(),
        "--json",
    ]);
    let info: Value = serde_json::from_str(&stdout(&info)).unwrap();
    assert_eq!(info["rows"], 600, "{info}");

    // A checkpoint as the behaviour policy; the same seed gives the same bytes.
    let ckpt = format!("checkpoint:{}", out.join("step-600").display());
    let collect = |name: &str| {
        let file = dir.path().join(name);
        let o = cobimo(&[
            "data",
            "collect",
            "--env",
            "pendulum",
            "--policy",
            &ckpt,
            "--steps",
            "300",
            "--seed",
            "4",
            "--out",
            file.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        std::fs::read(file).unwrap()
    };
    assert_eq!(collect("a.parquet"), collect("b.parquet"));
    // A checkpoint of another environment's dimensions is refused, and nothing is written.
    let bad = dir.path().join("bad.parquet");
    let o = cobimo(&[
        "data",
        "collect",
        "--env",
        "pointmaze-umaze",
        "--policy",
        &ckpt,
        "--steps",
        "10",
        "--out",
        bad.to_str().unwrap(),
    ]);
    assert_clean_failure(&o, &["3-dim observations", "pointmaze-umaze"]);
    assert!(!bad.exists());
    // SAC only: a conservative weight is refused.
    let o = cobimo(&[
        "data",
        "train-behaviour",
        "--env",
        "pendulum",
        "--steps",
        "10",
        "--set",
        "cql_weight=5",
        "--out",
        dir.path().join("x").to_str().unwrap(),
    ]);
    assert_clean_failure(&o, &["cql_weight"]);
}

#[test]
fn d4rl_recipes_share_one_behaviour_run() {
    let dir = tempfile::tempdir().unwrap();
    let s = dir.path().join("store");
    let s = s.to_str().unwrap();
    let config = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../experiments/recipes/pendulum-expert.toml")
        .display()
        .to_string();
    let run = |kind: &str| {
        let o = cobimo(&[
            "--store",
            s,
            "run",
            &config,
            "--set",
            &format!("data.recipe.kind={kind}"),
        ]);
        assert!(o.status.success(), "{kind}: {}", stderr(&o));
        let result: Value = serde_json::from_str(stdout(&o).lines().last().unwrap()).unwrap();
        (
            stderr(&o),
            result["keys"]["dataset"].as_str().unwrap().to_string(),
        )
    };
    // The plan knows the behaviour run's and the recipe's keys (from their specs) before
    // anything is made, the dataset's only once its content exists.
    let plan = || {
        let o = cobimo(&["--store", s, "run", &config, "--plan"]);
        assert!(o.status.success(), "{}", stderr(&o));
        let to_make: Value = serde_json::from_str(stdout(&o).trim()).unwrap();
        (to_make["to_make"].as_u64().unwrap(), stderr(&o))
    };
    let (to_make, text) = plan();
    assert_eq!(to_make, 4, "behaviour, recipe, dataset, policy: {text}");
    let line = |name: &str| {
        text.lines()
            .find(|l| l.trim_start().starts_with(name))
            .unwrap_or_else(|| panic!("no {name} line: {text}"))
            .to_string()
    };
    assert!(!line("behaviour").contains("key known once"), "{text}");
    assert!(!line("recipe").contains("key known once"), "{text}");
    assert!(line("dataset").contains("key known once"), "{text}");
    let (first, expert) = run("expert");
    assert!(
        first.contains("behaviour: made") && first.contains("recipe: made"),
        "{first}"
    );
    assert_eq!(plan().0, 0, "all made");
    let (second, both) = run("medium-expert");
    assert!(
        second.contains("behaviour: cached"),
        "the behaviour run is shared: {second}"
    );
    assert!(second.contains("recipe: made"));
    assert_ne!(expert, both);
    let (third, _) = run("medium-replay");
    assert!(third.contains("behaviour: cached"));
    let (fourth, _) = run("random");
    assert!(
        !fourth.contains("behaviour"),
        "random data needs no behaviour policy: {fourth}"
    );
    // Every kind's dataset by rows: expert 400, medium-expert 800, medium-replay the replay
    // up to the medium checkpoint, random 400.
    let st = Store::open(Path::new(s)).unwrap();
    let mut rows: BTreeMap<String, usize> = BTreeMap::new();
    for m in st
        .list()
        .unwrap()
        .into_iter()
        .filter(|m| m.kind == "recipe")
    {
        let a = st.get(&m.key).unwrap().unwrap();
        let ds = cobimo_data::read_parquet(&a.path("data.parquet")).unwrap();
        assert!(
            ds.meta
                .ref_max_score
                .is_some_and(|m| (m + 172.369).abs() < 1e-3),
            "{}",
            ds.meta.source
        );
        rows.insert(ds.meta.source.clone(), ds.len());
    }
    assert_eq!(rows["recipe:expert"], 400, "{rows:?}");
    assert_eq!(rows["recipe:medium-expert"], 800, "{rows:?}");
    assert_eq!(rows["recipe:random"], 400, "{rows:?}");
    let replay = rows["recipe:medium-replay"];
    assert!(
        replay > 0 && replay <= 4000 && replay.is_multiple_of(500),
        "{rows:?}"
    );
    // A recipe and a path at once is refused, naming the section.
    assert_clean_failure(
        &cobimo(&["--store", s, "run", &config, "--set", "data.path=x.parquet"]),
        &["[data]", "recipe"],
    );
}

#[test]
fn output_into_a_closed_pipe_ends_quietly() {
    // `cobimo bench … | head -0`: the reader is gone before the first line is printed.
    use std::process::Stdio;
    let mut child = Command::new(env!("CARGO_BIN_EXE_cobimo"))
        .args([
            "--log-level",
            "warn",
            "bench",
            "--only",
            "env_steps_per_s/pendulum",
        ])
        .args(["--repeats", "1"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("internal error"), "{stderr}");
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        assert_eq!(
            out.status.signal(),
            Some(libc_sigpipe()),
            "{:?}",
            out.status
        );
    }
}

/// SIGPIPE's number (13 on Linux and the BSDs).
#[cfg(unix)]
fn libc_sigpipe() -> i32 {
    13
}
