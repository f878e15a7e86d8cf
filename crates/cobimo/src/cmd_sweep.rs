//! `cobimo sweep SWEEP.toml`: a grid of `cobimo run`s over seeds, variants, k1/k2,
//! learners or datasets, sharing one store so every upstream artifact is made once for the
//! whole grid (concurrent makers of one key wait on its lock). Results go to
//! `results.jsonl` (appended as runs finish) and `results.parquet` (rewritten from it).
//! `cargo xtask sweep` builds the release binary and runs this.
//!
//! A sweep file:
//!
//! ```toml
//! base = "../quickstart.toml"           # relative to the sweep file
//! [set]                                 # overrides for every run
//! "learner.steps" = 1000
//! [axes]                                # the grid: every combination is one run
//! seed = [0, 1, 2]
//! variant = ["cobimo", "bimo", "forward-only", "backward-only", "none"]
//! "rollout.k1" = [1, 5]
//! ```
//!
//! `seed` sets the run seed; `variant` sets `rollout.variant`, or with `none` trains the
//! learner on D alone (then the `rollout.*` axes do not apply and such runs are one run);
//! any other axis is a dot path of the run config (`learner.algo`, `data.collect.env`, …).

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode, Stdio};
use std::sync::{Arc, Mutex};

use anyhow::{Context, bail};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::cmd_run::load_config;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepFile {
    /// The run config every point of the grid starts from.
    pub base: PathBuf,
    /// Overrides applied to every run (dot paths, as `--set`).
    #[serde(default)]
    pub set: BTreeMap<String, toml::Value>,
    /// The grid.
    pub axes: BTreeMap<String, Vec<toml::Value>>,
}

/// One point of the grid.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RunPoint {
    /// blake3 of the base config's bytes, the fixed overrides and the axis values.
    pub run_id: String,
    /// Axis name → value (JSON); `seed` included.
    pub axes: BTreeMap<String, Value>,
}

/// A finished run, one line of `results.jsonl`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunResult {
    pub run_id: String,
    pub status: String,
    pub error: Option<String>,
    pub axes: BTreeMap<String, Value>,
    pub seed: u64,
    pub score: Option<f64>,
    pub score_std: Option<f64>,
    pub best_score: Option<f64>,
    #[serde(rename = "return")]
    pub mean_return: Option<f64>,
    pub wall_s: f64,
    pub stage_seconds: BTreeMap<String, f64>,
    pub keys: BTreeMap<String, String>,
}

fn to_json(v: &toml::Value) -> Value {
    serde_json::to_value(v).expect("TOML values are JSON values")
}

/// The sweep file and its resolved base config path.
pub fn read_sweep(path: &Path) -> anyhow::Result<(SweepFile, PathBuf)> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
    let sweep: SweepFile = toml::from_str(&text).map_err(|e| {
        anyhow::anyhow!(
            "{}: {}",
            path.display(),
            e.to_string().lines().collect::<Vec<_>>().join(" ")
        )
    })?;
    let base = if sweep.base.is_relative() {
        path.parent().unwrap_or(Path::new(".")).join(&sweep.base)
    } else {
        sweep.base.clone()
    };
    for (name, values) in &sweep.axes {
        if values.is_empty() {
            bail!("{}: axis '{name}' has no values", path.display());
        }
    }
    Ok((sweep, base))
}

/// Whether a point trains on D alone.
fn without_buffer(axes: &BTreeMap<String, Value>) -> bool {
    axes.get("variant").and_then(Value::as_str) == Some("none")
}

/// Every combination of the axes, in a stable order; `variant = none` points drop their
/// `rollout.*` values (shown as "-") and collapse into one.
pub fn expand(sweep: &SweepFile, base: &Path) -> anyhow::Result<Vec<RunPoint>> {
    let base_hash =
        blake3::hash(&std::fs::read(base).with_context(|| format!("{}", base.display()))?)
            .to_hex()
            .to_string();
    let mut points: Vec<BTreeMap<String, Value>> = vec![BTreeMap::new()];
    for (name, values) in &sweep.axes {
        points = points
            .into_iter()
            .flat_map(|p| {
                values.iter().map(move |v| {
                    let mut q = p.clone();
                    q.insert(name.clone(), to_json(v));
                    q
                })
            })
            .collect();
    }
    let fixed: BTreeMap<&String, Value> = sweep.set.iter().map(|(k, v)| (k, to_json(v))).collect();
    let mut seen = BTreeSet::new();
    let mut out = Vec::new();
    for mut axes in points {
        if without_buffer(&axes) {
            for (k, v) in axes.iter_mut() {
                if k.starts_with("rollout.") {
                    *v = json!("-");
                }
            }
        }
        let id = blake3::hash(
            serde_json::to_string(&json!({ "base": base_hash, "set": fixed, "axes": axes }))?
                .as_bytes(),
        )
        .to_hex()[..16]
            .to_string();
        if seen.insert(id.clone()) {
            out.push(RunPoint { run_id: id, axes });
        }
    }
    Ok(out)
}

/// The `cobimo run` arguments of a point: `--set` for the fixed overrides and each axis.
fn run_args(sweep: &SweepFile, point: &RunPoint) -> Vec<String> {
    let mut args = Vec::new();
    for (k, v) in &sweep.set {
        args.extend(["--set".into(), format!("{k}={}", to_json(v))]);
    }
    for (k, v) in &point.axes {
        match k.as_str() {
            "seed" => args.extend(["--seed".into(), v.to_string()]),
            "variant" if v == "none" => args.extend(["--set".into(), "use_buffer=false".into()]),
            "variant" => args.extend(["--set".into(), format!("rollout.variant={v}")]),
            _ if v == "-" => {}
            _ => args.extend(["--set".into(), format!("{k}={v}")]),
        }
    }
    args
}

/// Where a sweep's results live: `--out`, or `sweeps/<file stem>/` under the store's parent.
pub fn sweep_dir(sweep_path: &Path, store: &Path, out: Option<&Path>) -> PathBuf {
    match out {
        Some(o) => o.to_path_buf(),
        None => {
            let stem = sweep_path
                .file_stem()
                .map(|s| s.to_string_lossy().to_string())
                .unwrap_or_else(|| "sweep".into());
            store
                .parent()
                .unwrap_or(Path::new("."))
                .join("sweeps")
                .join(stem)
        }
    }
}

/// The results recorded so far (the last line per run wins).
pub fn read_results(dir: &Path) -> anyhow::Result<Vec<RunResult>> {
    let path = dir.join("results.jsonl");
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e).with_context(|| format!("{}", path.display())),
    };
    let mut by_id: BTreeMap<String, (usize, RunResult)> = BTreeMap::new();
    for (i, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        // A line cut short by a kill is the only kind that can fail; it is skipped.
        if let Ok(r) = serde_json::from_str::<RunResult>(line) {
            by_id.insert(r.run_id.clone(), (i, r));
        }
    }
    let mut rows: Vec<(usize, RunResult)> = by_id.into_values().collect();
    rows.sort_by_key(|(i, _)| *i);
    Ok(rows.into_iter().map(|(_, r)| r).collect())
}

#[derive(clap::Args)]
pub struct SweepCmd {
    /// The sweep file, e.g. experiments/sweeps/ablation-pointmaze.toml.
    sweep: PathBuf,
    /// Runs at a time (each a `cobimo run` process).
    #[arg(long, default_value_t = 1)]
    jobs: usize,
    /// Results folder (default: `sweeps/<sweep name>/` beside the store).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print the grid and what is already done, run nothing.
    #[arg(long)]
    dry_run: bool,
}

impl SweepCmd {
    pub fn run(self, store: &Path) -> anyhow::Result<ExitCode> {
        let (sweep, base) = read_sweep(&self.sweep)?;
        let points = expand(&sweep, &base)?;
        // Every point's config must load before anything runs: a typo fails the sweep now.
        for p in &points {
            let args = run_args(&sweep, p);
            let (sets, seed) = split_args(&args);
            load_config(&base, &sets, seed)
                .with_context(|| format!("run {} ({})", p.run_id, label(&p.axes)))?;
        }
        let dir = sweep_dir(&self.sweep, store, self.out.as_deref());
        std::fs::create_dir_all(dir.join("logs")).with_context(|| format!("{}", dir.display()))?;
        let done: BTreeSet<String> = read_results(&dir)?
            .into_iter()
            .filter(|r| r.status == "ok")
            .map(|r| r.run_id)
            .collect();
        let todo: VecDeque<RunPoint> = points
            .iter()
            .filter(|p| !done.contains(&p.run_id))
            .cloned()
            .collect();
        eprintln!(
            "sweep {}: {} runs, {} already complete, {} to run, {} at a time; results in {}",
            self.sweep.display(),
            points.len(),
            points.len() - todo.len(),
            todo.len(),
            self.jobs.max(1),
            dir.display()
        );
        if self.dry_run {
            for p in &points {
                let state = if done.contains(&p.run_id) {
                    "done"
                } else {
                    "to run"
                };
                println!("{}  {state:<7} {}", p.run_id, label(&p.axes));
            }
            return Ok(ExitCode::SUCCESS);
        }
        let total = todo.len();
        let queue = Arc::new(Mutex::new(todo));
        let log = Arc::new(Mutex::new((0usize, 0usize)));
        let exe = std::env::current_exe().context("locating the cobimo binary")?;
        std::thread::scope(|scope| {
            for _ in 0..self.jobs.max(1) {
                scope.spawn(|| -> anyhow::Result<()> {
                    loop {
                        let Some(point) = queue.lock().expect("queue").pop_front() else {
                            return Ok(());
                        };
                        let result = run_one(&exe, store, &base, &sweep, &point, &dir);
                        let mut counts = log.lock().expect("results");
                        counts.0 += 1;
                        counts.1 += (result.status != "ok") as usize;
                        eprintln!(
                            "[{}/{total}] {} {}: {}",
                            counts.0,
                            point.run_id,
                            label(&point.axes),
                            match &result.error {
                                Some(e) => format!("failed: {e}"),
                                None => format!(
                                    "score {} in {:.0}s",
                                    result.score.map_or("-".into(), |s| format!("{s:.2}")),
                                    result.wall_s
                                ),
                            }
                        );
                        record(&dir, &result)?;
                    }
                });
            }
        });
        let (_, failed) = *log.lock().expect("results");
        let results = read_results(&dir)?;
        write_table(&dir.join("results.parquet"), &results)?;
        eprintln!(
            "{} of {} runs complete ({} failed now); results: {}",
            results.iter().filter(|r| r.status == "ok").count(),
            points.len(),
            failed,
            dir.join("results.parquet").display()
        );
        Ok(if failed > 0 {
            ExitCode::FAILURE
        } else {
            ExitCode::SUCCESS
        })
    }
}

/// `--set` values and the seed back out of a point's arguments (to validate in-process).
fn split_args(args: &[String]) -> (Vec<String>, Option<u64>) {
    let (mut sets, mut seed) = (Vec::new(), None);
    for pair in args.chunks(2) {
        match pair[0].as_str() {
            "--seed" => seed = pair[1].parse().ok(),
            _ => sets.push(pair[1].clone()),
        }
    }
    (sets, seed)
}

/// "variant=cobimo seed=1 rollout.k1=5".
pub fn label(axes: &BTreeMap<String, Value>) -> String {
    axes.iter()
        .map(|(k, v)| format!("{k}={}", v.as_str().map_or(v.to_string(), String::from)))
        .collect::<Vec<_>>()
        .join(" ")
}

fn run_one(
    exe: &Path,
    store: &Path,
    base: &Path,
    sweep: &SweepFile,
    point: &RunPoint,
    dir: &Path,
) -> RunResult {
    let started = std::time::Instant::now();
    let log_path = dir.join("logs").join(format!("{}.log", point.run_id));
    let seed = point.axes.get("seed").and_then(Value::as_u64).unwrap_or(0);
    let mut result = RunResult {
        run_id: point.run_id.clone(),
        status: "failed".into(),
        error: None,
        axes: point.axes.clone(),
        seed,
        score: None,
        score_std: None,
        best_score: None,
        mean_return: None,
        wall_s: 0.0,
        stage_seconds: BTreeMap::new(),
        keys: BTreeMap::new(),
    };
    let outcome = (|| -> anyhow::Result<Value> {
        let log =
            std::fs::File::create(&log_path).with_context(|| format!("{}", log_path.display()))?;
        let out = Command::new(exe)
            .arg("--store")
            .arg(store)
            .args(["--log-level", "info", "run"])
            .arg(base)
            .args(run_args(sweep, point))
            .env("NO_COLOR", "1")
            .stdin(Stdio::null())
            .stderr(log)
            .output()
            .context("starting cobimo run")?;
        if !out.status.success() {
            let text = std::fs::read_to_string(&log_path).unwrap_or_default();
            let last = text
                .lines()
                .rev()
                .find(|l| l.contains("error"))
                .unwrap_or("cobimo run failed (no error line)");
            bail!("{}", last.trim());
        }
        let stdout = String::from_utf8_lossy(&out.stdout);
        let line = stdout
            .lines()
            .last()
            .context("cobimo run printed no summary")?;
        Ok(serde_json::from_str(line)?)
    })();
    result.wall_s = started.elapsed().as_secs_f64();
    match outcome {
        Ok(summary) => {
            result.status = "ok".into();
            result.score = summary["score"].as_f64();
            result.score_std = summary["score_std"].as_f64();
            result.best_score = summary["best_score"].as_f64();
            result.mean_return = summary["return"].as_f64();
            for (name, map) in [("stage_seconds", 0), ("keys", 1)] {
                if let Some(obj) = summary[name].as_object() {
                    for (k, v) in obj {
                        if map == 0 {
                            result
                                .stage_seconds
                                .insert(k.clone(), v.as_f64().unwrap_or(0.0));
                        } else {
                            result
                                .keys
                                .insert(k.clone(), v.as_str().unwrap_or("").to_string());
                        }
                    }
                }
            }
        }
        Err(e) => result.error = Some(format!("{e:#}")),
    }
    result
}

/// Appends one result (a whole line, flushed and synced) and rewrites the Parquet table.
fn record(dir: &Path, result: &RunResult) -> anyhow::Result<()> {
    let path = dir.join("results.jsonl");
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)
        .with_context(|| format!("{}", path.display()))?;
    writeln!(f, "{}", serde_json::to_string(result)?)?;
    f.sync_all()?;
    write_table(&dir.join("results.parquet"), &read_results(dir)?)
}

/// "dynamics (forward)" → "dynamics_forward".
fn column_name(stage: &str) -> String {
    stage
        .replace(" (", "_")
        .replace(')', "")
        .replace([' ', '-'], "_")
}

/// The results as one Parquet table: run_id, status, error, seed, `axis.<name>` (text),
/// score, score_std, best_score, return, wall_s, `seconds.<stage>`, `key.<stage>`.
pub fn write_table(path: &Path, rows: &[RunResult]) -> anyhow::Result<()> {
    use arrow_array::{ArrayRef, Float64Array, Int64Array, RecordBatch, StringArray};
    use std::sync::Arc;
    let axes: BTreeSet<&String> = rows.iter().flat_map(|r| r.axes.keys()).collect();
    let stages: BTreeSet<&String> = rows
        .iter()
        .flat_map(|r| r.stage_seconds.keys().chain(r.keys.keys()))
        .collect();
    let text = |f: &dyn Fn(&RunResult) -> Option<String>| -> ArrayRef {
        Arc::new(StringArray::from(rows.iter().map(f).collect::<Vec<_>>()))
    };
    let num = |f: &dyn Fn(&RunResult) -> Option<f64>| -> ArrayRef {
        Arc::new(Float64Array::from(rows.iter().map(f).collect::<Vec<_>>()))
    };
    let mut cols: Vec<(String, ArrayRef)> = vec![
        ("run_id".into(), text(&|r| Some(r.run_id.clone()))),
        ("status".into(), text(&|r| Some(r.status.clone()))),
        ("error".into(), text(&|r| r.error.clone())),
        (
            "seed".into(),
            Arc::new(Int64Array::from(
                rows.iter().map(|r| r.seed as i64).collect::<Vec<_>>(),
            )),
        ),
    ];
    for a in &axes {
        cols.push((
            format!("axis.{a}"),
            text(&|r| {
                r.axes
                    .get(*a)
                    .map(|v| v.as_str().map_or(v.to_string(), String::from))
            }),
        ));
    }
    cols.push(("score".into(), num(&|r| r.score)));
    cols.push(("score_std".into(), num(&|r| r.score_std)));
    cols.push(("best_score".into(), num(&|r| r.best_score)));
    cols.push(("return".into(), num(&|r| r.mean_return)));
    cols.push(("wall_s".into(), num(&|r| Some(r.wall_s))));
    for s in &stages {
        cols.push((
            format!("seconds.{}", column_name(s)),
            num(&|r| r.stage_seconds.get(*s).copied()),
        ));
    }
    for s in &stages {
        cols.push((
            format!("key.{}", column_name(s)),
            text(&|r| r.keys.get(*s).cloned()),
        ));
    }
    let batch = RecordBatch::try_from_iter(cols)?;
    cobimo_store::write_atomic(path, |f| {
        let mut w = parquet::arrow::ArrowWriter::try_new(f, batch.schema(), None)
            .map_err(std::io::Error::other)?;
        w.write(&batch).map_err(std::io::Error::other)?;
        w.close().map_err(std::io::Error::other)?;
        Ok(())
    })?;
    Ok(())
}
