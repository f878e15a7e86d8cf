//! End-to-end tests of the `cobimo` binary: `cobimo data`: import, collect, info, online
//! behaviour policies and D4RL recipes.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use cobimo_store::Store;
use serde_json::{Value, json};

use common::{assert_clean_failure, cobimo, in_store, stderr, stdout};
#[cfg(feature = "hdf5")]
use common::{import, py_fixture};

#[cfg(feature = "hdf5")]
#[test]
fn import_d4rl_then_info() {
    let dir = tempfile::tempdir().unwrap();
    let h5 = dir.path().join("hopper-medium-v2.hdf5");
    py_fixture("make_d4rl.py", &[&h5, &dir.path().join("expected.json")]);
    let out = dir.path().join("hopper.parquet");
    let o = import("d4rl", h5.to_str().unwrap(), out.to_str().unwrap());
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
    let o = import("d4rl", missing.to_str().unwrap(), out.to_str().unwrap());
    assert_clean_failure(&o, &["nope.hdf5"]);
    let garbage = dir.path().join("garbage.hdf5");
    std::fs::write(&garbage, "not hdf5").unwrap();
    let o = import("d4rl", garbage.to_str().unwrap(), out.to_str().unwrap());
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
        &["noise", "-1"],
    );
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
        let o = in_store(
            s,
            &[
                "--json",
                "run",
                &config,
                "--set",
                &format!("data.recipe.kind={kind}"),
            ],
        );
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
        let o = in_store(s, &["--json", "run", &config, "--plan"]);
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
        &in_store(
            s,
            &["--json", "run", &config, "--set", "data.path=x.parquet"],
        ),
        &["[data]", "recipe"],
    );
}

/// A D4RL-style table saved by pandas (no cobimo metadata) or np.savez is refused by the
/// readers with a pointer to the importer, imports with `--from parquet` / `--from npz`
/// to the rows it was made from, and trains a policy with `cobimo run`.
#[test]
fn a_pandas_table_imports_and_trains_a_policy() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    let o = common::collect_umaze(1500, &p("ours.parquet"));
    assert!(o.status.success(), "{}", stderr(&o));
    common::py_fixture(
        "to_pandas.py",
        &[
            &dir.path().join("ours.parquet"),
            &dir.path().join("pandas.parquet"),
            &dir.path().join("numpy.npz"),
        ],
    );
    let o = cobimo(&["data", "info", &p("pandas.parquet")]);
    assert_clean_failure(&o, &["pandas.parquet", "--from parquet"]);
    let info = |file: &str| -> Value {
        let o = cobimo(&["data", "info", file, "--json"]);
        assert!(o.status.success(), "{}", stderr(&o));
        serde_json::from_str(&stdout(&o)).unwrap()
    };
    let ours = info(&p("ours.parquet"));
    for (format, file) in [("parquet", "pandas.parquet"), ("npz", "numpy.npz")] {
        let out = p(&format!("{format}.imported.parquet"));
        let o = cobimo(&[
            "data",
            "import",
            "--from",
            format,
            &p(file),
            "--env",
            "pointmaze-umaze",
            "--out",
            &out,
        ]);
        assert!(o.status.success(), "{format}: {}", stderr(&o));
        let got = info(&out);
        for field in ["rows", "obs_dim", "act_dim", "env", "terminals", "episodes"] {
            assert_eq!(got[field], ours[field], "{format}: {field}");
        }
    }
    let data = format!("data.path=\"{}\"", p("parquet.imported.parquet"));
    let o = in_store(
        &p("store"),
        &[
            "run",
            &common::smoke_config(),
            "--set",
            "data.collect=null",
            "--set",
            &data,
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("normalised score"), "{}", stderr(&o));
}

/// `data export` of a collected dataset (D4RL's layout, its MuJoCo-style state split into
/// qpos and qvel) and of a model buffer by its store key (Minari, loaded by minari itself);
/// `data import` reads both back to the same transitions.
#[cfg(feature = "hdf5")]
#[test]
fn export_then_import_gives_the_same_transitions() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    let o = common::collect_umaze(1500, &p("d.parquet"));
    assert!(o.status.success(), "{}", stderr(&o));
    let o = cobimo(&[
        "data",
        "export",
        &p("d.parquet"),
        "--to",
        "d4rl",
        &p("d.hdf5"),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    // As h5py sees it: D4RL's names, shapes and types.
    let shapes = dir.path().join("shapes.json");
    py_fixture("read_d4rl.py", &[&dir.path().join("d.hdf5"), &shapes]);
    let shapes: Value = serde_json::from_str(&std::fs::read_to_string(&shapes).unwrap()).unwrap();
    assert_eq!(shapes["observations"], json!([[1500, 4], "float32"]));
    assert_eq!(shapes["actions"], json!([[1500, 2], "float32"]));
    assert_eq!(shapes["rewards"], json!([[1500], "float32"]));
    assert_eq!(shapes["terminals"], json!([[1500], "bool"]));
    assert_eq!(shapes["infos/qpos"], json!([[1500, 2], "float32"]));
    assert_eq!(shapes["infos/qvel"], json!([[1500, 2], "float32"]));
    let o = cobimo(&[
        "data",
        "import",
        "--from",
        "d4rl",
        &p("d.hdf5"),
        "--env",
        "pointmaze-umaze",
        "--out",
        &p("back.parquet"),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let (a, b) = (
        cobimo_data::read_parquet(&dir.path().join("d.parquet")).unwrap(),
        cobimo_data::read_parquet(&dir.path().join("back.parquet")).unwrap(),
    );
    assert_eq!(a.observations, b.observations);
    assert_eq!(a.next_observations, b.next_observations);
    assert_eq!((&a.actions, &a.rewards), (&b.actions, &b.rewards));
    assert_eq!(
        (&a.terminals, &a.timeouts, &a.episode),
        (&b.terminals, &b.timeouts, &b.episode)
    );
    let (state, qpos) = match (&a.extra["state"], &b.extra["qpos"]) {
        (
            cobimo_data::Column::F32 { dim: 4, values: s },
            cobimo_data::Column::F32 { dim: 2, values: q },
        ) => (s, q),
        other => panic!("state and qpos: {other:?}"),
    };
    assert!(
        state
            .chunks_exact(4)
            .zip(qpos.chunks_exact(2))
            .all(|(s, q)| s[..2] == *q)
    );

    // A buffer by its key, to Minari.
    let store = p("store");
    let o = in_store(&store, &["--json", "run", &common::smoke_config()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let run: Value = serde_json::from_str(stdout(&o).lines().last().unwrap()).unwrap();
    let buffer = run["keys"]["buffer"].as_str().unwrap();
    let root = dir.path().join("minari");
    std::fs::create_dir_all(root.join("cobimo")).unwrap();
    let folder = root.join("cobimo/buffer-v0");
    let o = in_store(
        &store,
        &[
            "data",
            "export",
            &buffer[..12],
            "--to",
            "minari",
            folder.to_str().unwrap(),
            "--id",
            "cobimo/buffer-v0",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let loaded = dir.path().join("loaded.json");
    py_fixture(
        "load_minari.py",
        &[&root, Path::new("cobimo/buffer-v0"), &loaded],
    );
    let got: Value = serde_json::from_str(&std::fs::read_to_string(&loaded).unwrap()).unwrap();
    let rows = cobimo_data::read_parquet(
        &Store::open(Path::new(&store))
            .unwrap()
            .get(&buffer.parse().unwrap())
            .unwrap()
            .unwrap()
            .dir
            .join("buffer.parquet"),
    )
    .unwrap()
    .len();
    assert_eq!(got["total_steps"], rows as u64);
    let o = cobimo(&[
        "data",
        "import",
        "--from",
        "minari",
        folder.to_str().unwrap(),
        "--out",
        &p("b.parquet"),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        cobimo_data::read_parquet(&dir.path().join("b.parquet"))
            .unwrap()
            .len(),
        rows
    );
}
