//! End-to-end tests of the `cobimo` binary: `cobimo run`: the whole pipeline, its plan and
//! pinned keys, resume after a kill, seeding on every path, and every shipped config.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use cobimo_store::Store;
use serde_json::Value;

use common::{assert_clean_failure, cobimo, in_store, smoke_config, stderr, stdout};

#[test]
fn run_smoke_twice_makes_nothing_the_second_time() {
    let dir = tempfile::tempdir().unwrap();
    let s = dir.path().join("store");
    let s = s.to_str().unwrap();
    let config = smoke_config();
    let metrics = dir.path().join("stages.jsonl");
    let m = metrics.to_str().unwrap();
    let first = in_store(s, &["--json", "run", &config, "--metrics", m]);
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
            "policy": "993a385b7832b24e88a693a064162c86f9d0b94c2d115bd0c508bf0febcab10e",
        }),
        "the smoke run's artifact keys moved"
    );
    let second = in_store(s, &["--json", "run", &config, "--metrics", m]);
    assert!(second.status.success());
    stage_lines(false);
    // The plan: nothing to make now; a new k1 needs a buffer and a policy only.
    let plan = |extra: &[&str]| -> Value {
        let o = cobimo(
            &[
                &["--store", s, "--json", "run", &config, "--plan"][..],
                extra,
            ]
            .concat(),
        );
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
    let third = in_store(s, &["--json", "run", &config, "--seed", "1"]);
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
        &in_store(s, &["--json", "run", bad.to_str().unwrap()]),
        &["k3"],
    );
    assert_clean_failure(
        &in_store(s, &["--json", "run", &config, "--set", "learner.stepz=3"]),
        &["stepz"],
    );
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
        let o = in_store(
            s,
            &[
                "sweep",
                path.to_str().unwrap(),
                "--dry-run",
                "--results",
                out.to_str().unwrap(),
            ],
        );
        assert!(o.status.success(), "{}: {}", path.display(), stderr(&o));
        assert!(stdout(&o).lines().count() > 1, "{}", path.display());
        sweeps += 1;
    }
    assert!(sweeps >= 10, "{sweeps} sweep files");
    for name in ["quickstart.toml", "smoke.toml"] {
        let o = in_store(
            s,
            &["--json", "run", root.join(name).to_str().unwrap(), "--plan"],
        );
        assert!(o.status.success(), "{name}: {}", stderr(&o));
    }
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
            &["--store", whole.to_str().unwrap(), "--json", "run", &config][..],
            &long[..],
        ]
        .concat(),
    );
    assert!(o.status.success(), "{}", stderr(&o));

    let killed = dir.path().join("killed");
    let mut child = Command::new(env!("CARGO_BIN_EXE_cobimo"))
        .args(
            [
                &[
                    "--store",
                    killed.to_str().unwrap(),
                    "--json",
                    "run",
                    &config,
                ][..],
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
    // While it trains, `runs ls` marks its folder as training.
    let unfinished = || -> Option<Value> {
        let ls = cobimo(&["--store", killed.to_str().unwrap(), "runs", "ls", "--json"]);
        stdout(&ls)
            .lines()
            .map(|l| serde_json::from_str::<Value>(l).unwrap())
            .find_map(|l| l.get("unfinished").cloned())
    };
    let live = loop {
        if let Some(u) = unfinished() {
            break u;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "no live folder appeared"
        );
        assert!(child.try_wait().unwrap().is_none(), "the run ended early");
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    assert_eq!(live["training"], true, "{live}");
    child.kill().unwrap();
    child.wait().unwrap();
    // Its run folder was filled as it trained: the lines so far, as JSON and as TensorBoard
    // events that TensorBoard's reader takes; without run.json, `runs ls` leaves it out.
    let runs = dir.path().join("runs");
    let partial: Vec<PathBuf> = std::fs::read_dir(&runs)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| !p.join("run.json").exists())
        .collect();
    assert_eq!(partial.len(), 1, "{partial:?}");
    let lines = std::fs::read_to_string(partial[0].join("metrics.jsonl")).unwrap();
    assert!(lines.lines().count() >= 2, "{lines}");
    let scalars = dir.path().join("live.json");
    common::py_fixture("read_tensorboard.py", &[&partial[0], &scalars]);
    let scalars: Value = serde_json::from_str(&std::fs::read_to_string(&scalars).unwrap()).unwrap();
    let loss = scalars["train/critic_loss"].as_array().unwrap();
    assert_eq!(loss.len(), lines.lines().count(), "{scalars}");
    let st = Store::open(&killed).unwrap();
    assert!(
        st.list().unwrap().iter().all(|m| m.kind != "policy"),
        "no policy yet"
    );
    assert!(
        st.verify().unwrap().problems.is_empty(),
        "the kill left the store inconsistent"
    );

    // `runs ls`: the finished run, then the killed one's folder as stopped, at the step of
    // its last line.
    let ls = |root: &Path| -> Vec<Value> {
        let o = cobimo(&["--store", root.to_str().unwrap(), "runs", "ls", "--json"]);
        stdout(&o)
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    };
    let listed = ls(&killed);
    assert_eq!(listed.len(), 2, "{listed:?}");
    assert!(listed[0]["summary"].is_object());
    let last: Value = serde_json::from_str(lines.lines().last().unwrap()).unwrap();
    let u = &listed[1]["unfinished"];
    assert_eq!(u["step"], last["step"], "{u}");
    assert_eq!(
        u["training"], false,
        "the killed process holds no lock: {u}"
    );
    let killed_name = partial[0].file_name().unwrap().to_str().unwrap();
    assert_eq!(u["name"].as_str(), Some(killed_name));
    let table = cobimo(&["--store", killed.to_str().unwrap(), "runs", "ls"]);
    assert!(
        stdout(&table).contains(&format!(
            "stopped (killed or failed) at step {}",
            last["step"]
        )),
        "{}",
        stdout(&table)
    );

    let o = cobimo(
        &[
            &[
                "--store",
                killed.to_str().unwrap(),
                "--json",
                "run",
                &config,
            ][..],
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
    // The resumed run continued the stopped run's folder: two finished runs, nothing
    // unfinished, and the folder holds every line of the whole run.
    assert!(
        stderr(&o).contains(&format!(
            "continuing the run folder of the stopped run: {killed_name}"
        )),
        "{}",
        stderr(&o)
    );
    let listed = ls(&killed);
    assert_eq!(listed.len(), 2, "{listed:?}");
    assert!(
        listed.iter().all(|r| r["summary"].is_object()),
        "{listed:?}"
    );
    assert!(
        listed.iter().any(|r| r["name"] == killed_name),
        "{listed:?}"
    );
    let whole_lines = std::fs::read_to_string(
        listed
            .iter()
            .map(|r| runs.join(r["name"].as_str().unwrap()).join("metrics.jsonl"))
            .find(|p| !p.starts_with(&partial[0]))
            .unwrap(),
    )
    .unwrap();
    let resumed_lines = std::fs::read_to_string(partial[0].join("metrics.jsonl")).unwrap();
    assert_eq!(resumed_lines.lines().count(), whole_lines.lines().count());
    assert!(!partial[0].join("live.lock").exists());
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
            .args(["--store", store.to_str().unwrap(), "--json", "run", &config])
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
fn a_run_leaves_a_named_folder_that_runs_ls_lists() {
    let dir = tempfile::tempdir().unwrap();
    let s = dir.path().join("store");
    let s = s.to_str().unwrap();
    let config = smoke_config();
    let first = in_store(s, &["--json", "run", &config, "--name", "first"]);
    assert!(first.status.success(), "{}", stderr(&first));
    let folder = dir.path().join("runs").join("first");
    let record: Value =
        serde_json::from_str(&std::fs::read_to_string(folder.join("run.json")).unwrap()).unwrap();
    let summary: Value = serde_json::from_str(stdout(&first).lines().last().unwrap()).unwrap();
    assert_eq!(
        record["summary"], summary,
        "run.json holds the printed summary"
    );
    assert_eq!(record["stages"].as_array().unwrap().len(), 7);
    for s in record["stages"].as_array().unwrap() {
        assert!(
            std::path::Path::new(s["dir"].as_str().unwrap())
                .join("manifest.json")
                .exists(),
            "{s}"
        );
    }
    let config_json: Value =
        serde_json::from_str(&std::fs::read_to_string(folder.join("config.json")).unwrap())
            .unwrap();
    assert_eq!(config_json["rollout"]["k1"], 2, "the resolved config");
    // The learner's metrics as a table: a header with `step` first, a row per logged step.
    let csv = std::fs::read_to_string(folder.join("metrics.csv")).unwrap();
    let jsonl = std::fs::read_to_string(folder.join("metrics.jsonl")).unwrap();
    assert!(csv.starts_with("step,"), "{csv}");
    assert_eq!(csv.lines().count(), jsonl.lines().count() + 1);
    // And as a TensorBoard event file that TensorBoard's own reader takes.
    let scalars = dir.path().join("scalars.json");
    common::py_fixture("read_tensorboard.py", &[&folder, &scalars]);
    let scalars: Value = serde_json::from_str(&std::fs::read_to_string(&scalars).unwrap()).unwrap();
    let lines: Vec<Value> = jsonl
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let loss = scalars["train/critic_loss"].as_array().unwrap();
    assert_eq!(loss.len(), lines.len());
    for (point, line) in loss.iter().zip(&lines) {
        assert_eq!(point[0], line["step"]);
        let (tb, ours) = (
            point[1].as_f64().unwrap(),
            line["critic_loss"].as_f64().unwrap(),
        );
        assert!(
            (tb - ours).abs() <= 1e-6 * ours.abs().max(1.0),
            "{tb} vs {ours}"
        );
    }
    // A second run under the default name; `runs ls` lists both, oldest first.
    let second = in_store(s, &["run", &config]);
    assert!(second.status.success(), "{}", stderr(&second));
    // Without --json the result is a line of text: score, policy, folder.
    let line = stdout(&second);
    assert!(
        line.starts_with("score ") && line.contains("policy ") && line.contains("run folder "),
        "{line}"
    );
    assert!(
        stderr(&second).contains("run folder:"),
        "{}",
        stderr(&second)
    );
    let ls = in_store(s, &["runs", "ls", "--json"]);
    assert!(ls.status.success(), "{}", stderr(&ls));
    let names: Vec<String> = stdout(&ls)
        .lines()
        .map(|l| {
            serde_json::from_str::<Value>(l).unwrap()["name"]
                .as_str()
                .unwrap()
                .to_string()
        })
        .collect();
    assert_eq!(names.len(), 2, "{names:?}");
    assert!(names.contains(&"first".to_string()), "{names:?}");
    assert!(
        names.iter().any(|n| n.starts_with("smoke-s0-")),
        "{names:?}"
    );
    // One metric of both runs as a chart; a metric no run logged names the ones they did.
    let svg = dir.path().join("loss.svg");
    let other = names.iter().find(|n| *n != "first").unwrap();
    let o = in_store(
        s,
        &[
            "plot",
            "first",
            other,
            "--metric",
            "critic_loss",
            "--out",
            svg.to_str().unwrap(),
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let chart = std::fs::read_to_string(&svg).unwrap();
    assert!(
        chart.starts_with("<svg") && chart.matches("<polyline").count() >= 2,
        "{chart}"
    );
    assert!(chart.contains("first"), "the legend names the runs");
    // The same chart as PNG, by the extension: a PNG of the SVG's size; any other
    // extension is refused and writes nothing.
    let png = dir.path().join("loss.png");
    let run_plot = |out: &str| {
        in_store(
            s,
            &["plot", "first", "--metric", "critic_loss", "--out", out],
        )
    };
    let o = run_plot(png.to_str().unwrap());
    assert!(o.status.success(), "{}", stderr(&o));
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    let dim = |at: usize| u32::from_be_bytes(bytes[at..at + 4].try_into().unwrap());
    assert_eq!((dim(16), dim(20)), (820, 460), "IHDR width and height");
    let txt = dir.path().join("loss.txt");
    let o = run_plot(txt.to_str().unwrap());
    assert_clean_failure(&o, &["loss.txt: a chart is written as .svg or .png"]);
    assert!(!txt.exists());
    let o = in_store(s, &["plot", "first", "--metric", "nope", "--out", "x.svg"]);
    assert_clean_failure(&o, &["no run logged 'nope'", "critic_loss"]);
    let table = in_store(s, &["runs", "ls"]);
    assert!(stdout(&table).lines().count() == 3, "{}", stdout(&table));
    // A name with a slash is refused before anything is written.
    let bad = in_store(s, &["--json", "run", &config, "--name", "a/b"]);
    assert!(!bad.status.success());
    assert!(!dir.path().join("runs").join("a").exists());
}

/// Where the run folder cannot be written, training goes on without its live view and
/// the policy is kept; the run then fails with one line naming the folder.
#[test]
fn an_unwritable_run_folder_loses_no_policy() {
    let dir = tempfile::tempdir().unwrap();
    let s = dir.path().join("store");
    let blocked = dir.path().join("not-a-folder");
    std::fs::write(&blocked, "a file where the runs folder would go").unwrap();
    let config = smoke_config();
    let o = cobimo(&[
        "--store",
        s.to_str().unwrap(),
        "run",
        &config,
        "--runs",
        blocked.to_str().unwrap(),
    ]);
    assert!(
        stderr(&o).contains("live view stops here"),
        "{}",
        stderr(&o)
    );
    assert_clean_failure(&o, &["not-a-folder"]);
    let st = Store::open(&s).unwrap();
    assert!(
        st.list().unwrap().iter().any(|m| m.kind == "policy"),
        "the trained policy is in the store"
    );
}

/// The hand-vectorised loops give the same bits at every vector level (`COBIMO_SIMD`), so a
/// run capped at the baseline makes the same artifacts, byte for byte, as one at the widest
/// level this CPU has (gemm, which does not read the variable, picks the same kernels in
/// both); a level that is not one is refused before anything runs.
#[test]
fn every_vector_level_makes_the_same_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let config = smoke_config();
    let run = |name: &str, level: Option<&str>| {
        let store = dir.path().join(name);
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_cobimo"));
        cmd.args(["--store", store.to_str().unwrap(), "--json", "run", &config])
            .env_remove("COBIMO_STORE")
            .env_remove("COBIMO_SIMD");
        if let Some(l) = level {
            cmd.env("COBIMO_SIMD", l);
        }
        let o = cmd.output().unwrap();
        (o, store)
    };
    let (o, widest) = run("widest", None);
    assert!(o.status.success(), "{}", stderr(&o));
    let (o, baseline) = run("baseline", Some("baseline"));
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        artifact_hashes(&widest),
        artifact_hashes(&baseline),
        "the baseline level made other bytes"
    );
    let (o, bad) = run("bad", Some("sse9"));
    assert_clean_failure(&o, &["COBIMO_SIMD=sse9: not a level"]);
    assert!(!bad.exists(), "a refused run made its store");
}
