//! End-to-end tests of the `cobimo` binary: `cobimo sweep` and `report`: a grid on one store,
//! locally and on a single-node Slurm.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use cobimo_store::Store;
use serde_json::{Value, json};

use common::{assert_clean_failure, cobimo, smoke_config, stderr, stdout};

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
    // `cobimo sweep` or `report` of a grid and the results folder, then `extra`.
    let on = |grid: &Path, command: &str, extra: &[&str]| {
        let mut a = vec![
            "--store",
            store.to_str().unwrap(),
            command,
            grid.to_str().unwrap(),
            "--results",
            out.to_str().unwrap(),
        ];
        a.extend_from_slice(extra);
        a.into_iter().map(String::from).collect::<Vec<_>>()
    };
    let on_grid = |command: &str, extra: &[&str]| on(&sweep, command, extra);
    let run = |a: Vec<String>| cobimo(&a.iter().map(String::as_str).collect::<Vec<_>>());
    let args = |extra: &[&str]| on_grid("sweep", extra);
    let report = |extra: &[&str]| run(on_grid("report", extra));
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
    let o = report(&[]);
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

    // `--compare A B` adds a pair the report does not make on its own; a name that is no
    // column is refused, naming it, and the report already written is left as it was.
    let pair = "| pointmaze-umaze | cobimo, real 0.5 | BiMO (no selection) | 2 |";
    assert!(!md.contains(pair), "{md}");
    let o = report(&["--compare", "cobimo, real 0.5", "bimo"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains(pair), "{md}");
    let o = report(&["--compare", "cobimo, real 0.7", "bimo"]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("no column 'cobimo, real 0.7'"),
        "{}",
        stderr(&o)
    );
    assert_eq!(std::fs::read_to_string(out.join("report.md")).unwrap(), md);

    // `--last N` scores each run by its last N evaluations during training; more than a
    // run logged is refused, naming the run, and the report is left as it was.
    let o = report(&["--last", "1000"]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("--last 1000: run ") && stderr(&o).contains("evaluations during"),
        "{}",
        stderr(&o)
    );
    assert_eq!(std::fs::read_to_string(out.join("report.md")).unwrap(), md);
    assert!(!report(&["--last", "0"]).status.success());
    let o = report(&["--last", "2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let last = std::fs::read_to_string(out.join("report.md")).unwrap();
    for needle in [
        "## Mean of the last 2 evaluations",
        "the mean difference in mean of the last 2 evaluations",
        "| pointmaze-umaze | COBiMO | D alone | 2 |",
    ] {
        assert!(last.contains(needle), "no {needle:?} in {last}");
    }
    assert!(!last.contains("## Final score"), "{last}");

    // `plot` draws any logged metric of the sweep: a band per variant with its run count.
    let chart = dir.path().join("critic.svg");
    let plot = |metric: &str| {
        cobimo(&[
            "--store",
            store.to_str().unwrap(),
            "plot",
            sweep.to_str().unwrap(),
            "--results",
            out.to_str().unwrap(),
            "--metric",
            metric,
            "--out",
            chart.to_str().unwrap(),
        ])
    };
    let o = plot("critic_loss");
    assert!(o.status.success(), "{}", stderr(&o));
    let svg = std::fs::read_to_string(&chart).unwrap();
    for legend in [
        "COBiMO (n = 2)",
        "BiMO (no selection) (n = 2)",
        "cobimo, real 0.5 (n = 2)",
        "learner on D alone (n = 2)",
    ] {
        assert!(svg.contains(legend), "no {legend:?} in {svg}");
    }
    std::fs::remove_file(&chart).unwrap();
    assert_clean_failure(&plot("nope"), &["no run's learner logged 'nope'"]);
    assert!(!chart.exists());

    // A grid of the first seed's points on the same folder (as when a results folder
    // starts from another grid's log) counts and reports its own runs, not the others.
    let first_seed = dir.path().join("first-seed.toml");
    std::fs::write(
        &first_seed,
        std::fs::read_to_string(&sweep)
            .unwrap()
            .replace("seed = [0, 1]", "seed = [0]"),
    )
    .unwrap();
    let on_first = |command: &str| run(on(&first_seed, command, &[]));
    let o = on_first("sweep");
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("4 of 4 runs complete"),
        "{}",
        stderr(&o)
    );
    let o = on_first("report");
    assert!(o.status.success(), "{}", stderr(&o));
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("4 runs complete, 0 failed"), "{md}");
    assert!(md.contains("4 more runs in the results folder"), "{md}");
    assert!(
        md.contains("(1) |") && !md.contains("(2) |"),
        "one seed per cell: {md}"
    );

    // A grid that names that folder in `reuse` runs none of the points it shares: a dry
    // run counts them and writes nothing; the sweep records them in its own folder.
    let reusing = dir.path().join("reusing.toml");
    std::fs::write(
        &reusing,
        format!(
            "reuse = [{:?}]\n{}",
            out,
            std::fs::read_to_string(&first_seed).unwrap()
        ),
    )
    .unwrap();
    let out2 = dir.path().join("reusing");
    let sweep_into = |grid: &Path, results: &Path, extra: &[&str]| {
        let mut a = vec![
            "--store",
            store.to_str().unwrap(),
            "sweep",
            grid.to_str().unwrap(),
            "--results",
            results.to_str().unwrap(),
        ];
        a.extend_from_slice(extra);
        cobimo(&a)
    };
    let o = sweep_into(&reusing, &out2, &["--dry-run"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(
        err.contains("4 runs of this grid kept from its reuse folders")
            && err.contains("4 already complete, 0 to run"),
        "{err}"
    );
    assert!(!out2.exists(), "a dry run writes nothing");
    let o = sweep_into(&reusing, &out2, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let ids = |d: &Path| -> std::collections::BTreeSet<String> {
        std::fs::read_to_string(d.join("results.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str::<Value>(l).unwrap()["run_id"].to_string())
            .collect()
    };
    let (mine, theirs) = (ids(&out2), ids(&out));
    assert_eq!(mine.len(), 4);
    assert!(mine.is_subset(&theirs), "{mine:?} of {theirs:?}");
    // Each kept run's folder comes along: its metrics, byte for byte.
    for id in &mine {
        let id = id.trim_matches('"');
        let metrics = |d: &Path| std::fs::read(d.join("runs").join(id).join("metrics.jsonl"));
        assert_eq!(metrics(&out2).unwrap(), metrics(&out).unwrap(), "run {id}");
    }
    let o = sweep_into(&reusing, &out2, &[]);
    assert!(
        !stderr(&o).contains("kept from its reuse folders")
            && stderr(&o).contains("4 already complete, 0 to run"),
        "{}",
        stderr(&o)
    );
    assert_eq!(ids(&out2), mine, "recorded once");
    // A kept run recorded without its folder gets it back from the reuse folder.
    let id = mine.iter().next().unwrap().trim_matches('"').to_string();
    std::fs::remove_dir_all(out2.join("runs").join(&id)).unwrap();
    let o = sweep_into(&reusing, &out2, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let metrics = |d: &Path| std::fs::read(d.join("runs").join(&id).join("metrics.jsonl"));
    assert_eq!(metrics(&out2).unwrap(), metrics(&out).unwrap(), "run {id}");
    // A reuse folder without results fails before anything runs, naming the field.
    let nowhere = dir.path().join("nowhere.toml");
    std::fs::write(
        &nowhere,
        format!(
            "reuse = [\"no-such-results\"]\n{}",
            std::fs::read_to_string(&first_seed).unwrap()
        ),
    )
    .unwrap();
    assert_clean_failure(
        &sweep_into(&nowhere, &out2, &[]),
        &["reuse", "no-such-results"],
    );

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
            "--results",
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
        let (st, _) = sweep_cmd("slurm", &["--status", "--json"]);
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
        .args(["--results", slurm_out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));

    // A run that fails (the controller policy has no controller for hopper: a config that
    // passes its checks, then fails while collecting) is recorded as failed, reported by
    // --status, and --resubmit-failed submits it alone again.
    std::fs::write(
        &sweep,
        format!(
            "base = {:?}\n[axes]\n\"data.collect.env\" = [\"pointmaze-umaze\", \"hopper\"]\n",
            smoke_config()
        ),
    )
    .unwrap();
    let wait_settled = || loop {
        let (st, _) = sweep_cmd("slurm", &["--status", "--json"]);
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

/// The study's scripts (`experiments/study/diagnostics.py`'s `label_of`) name each run
/// as the report heads its column: every axis that makes a column of its own, from a
/// grid's dry run and a results log written for it, read by both sides.
#[test]
fn the_study_scripts_label_runs_as_the_report_heads_them() {
    let dir = tempfile::tempdir().unwrap();
    let grid = dir.path().join("columns.toml");
    let out = dir.path().join("results");
    let blocks = [
        r#""rollout.source" = ["data", "behaviour"]"#,
        r#""rollout.rewards" = ["simulator", "task"]"#,
        "\"rollout.rewards\" = [\"simulator\"]\n\"rollout.successors\" = [\"simulator\"]",
        "\"rollout.rewards\" = [\"simulator\"]\n\"rollout.forward_dynamics\" = [\"simulator\"]",
        r#""learner.real_ratio" = [0.5, 0.9]"#,
        "\"learner.td3bc.clone_rows\" = [\"data\"]\n\"learner.td3bc.actor_rows\" = [\"data\"]",
        "\"learner.td3bc.actor_batch\" = [\"data\"]\n\"cvae.latent_clip\" = [10.0]",
        r#""cvae.iterations" = [50000]"#,
    ];
    let mut toml = format!(
        "base = {:?}\n[axes]\nseed = [0, 1]\nvariant = [\"cobimo\", \"none\"]\n",
        smoke_config()
    );
    for (i, b) in blocks.iter().enumerate() {
        let variant = if i == 0 { "forward-only" } else { "cobimo" };
        toml += &format!("[[also]]\nseed = [0, 1]\nvariant = [{variant:?}]\n{b}\n");
    }
    std::fs::write(&grid, toml).unwrap();
    let (grid_s, out_s) = (grid.to_str().unwrap(), out.to_str().unwrap());
    let store = dir.path().join("store");
    let o = cobimo(&[
        "--json",
        "--store",
        store.to_str().unwrap(),
        "sweep",
        grid_s,
        "--results",
        out_s,
        "--dry-run",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let points: Vec<Value> = stdout(&o)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(points.len(), 2 * (2 + 11));
    std::fs::create_dir_all(&out).unwrap();
    let log: String = points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let r = json!({
                "run_id": p["run_id"], "status": "ok", "error": null, "axes": p["axes"],
                "seed": p["axes"]["seed"], "score": i as f64, "score_std": 0.0,
                "best_score": i as f64, "return": 0.0, "wall_s": 1.0, "stage_seconds": {},
                "keys": {}, "finished_unix_s": i,
            });
            format!("{r}\n")
        })
        .collect();
    std::fs::write(out.join("results.jsonl"), log).unwrap();
    let o = cobimo(&["report", grid_s, "--results", out_s]);
    assert!(o.status.success(), "{}", stderr(&o));
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    let header = report
        .lines()
        .find(|l| l.starts_with("| dataset / setting |"))
        .unwrap();
    let mut columns: Vec<String> = header
        .trim_matches('|')
        .split('|')
        .skip(1)
        .map(|c| match c.trim() {
            // The two columns the report heads by name rather than by variant key.
            "learner on D alone" => "none".to_string(),
            "COBiMO" => "cobimo".to_string(),
            other => other.to_string(),
        })
        .collect();
    columns.sort();

    // The scripts read results.parquet's `axis.<name>` columns; give label_of the same.
    let rows: Vec<Value> = points
        .iter()
        .map(|p| {
            let axes = p["axes"].as_object().unwrap();
            Value::Object(
                axes.iter()
                    .map(|(k, v)| (format!("axis.{k}"), v.clone()))
                    .collect(),
            )
        })
        .collect();
    let study = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../experiments/study");
    let script = "import json, sys\nfrom diagnostics import label_of\n\
                  rows = json.loads(sys.stdin.read())\n\
                  print(json.dumps(sorted({label_of(r) for r in rows})))";
    let mut child = Command::new("python3")
        .args(["-c", script])
        .current_dir(&study)
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("python3 with pyarrow (cargo xtask setup)");
    use std::io::Write;
    child
        .stdin
        .take()
        .unwrap()
        .write_all(Value::Array(rows).to_string().as_bytes())
        .unwrap();
    let o = child.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let labels: Vec<String> = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(labels, columns, "label_of against the report's columns");
}
