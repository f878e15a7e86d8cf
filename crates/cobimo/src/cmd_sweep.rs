//! `cobimo sweep SWEEP.toml`: a grid of `cobimo run`s over seeds, variants, k1/k2,
//! learners or datasets, sharing one store so every upstream artifact is made once for the
//! whole grid (concurrent makers of one key wait on its lock). Runs go locally, `--jobs` at
//! a time, or to Slurm as one job array (`--backend slurm`); `--status` counts what is
//! done, failed, queued and running. Each result is a file `results.d/<run>.json`, also
//! appended to the `results.jsonl` log, and `results.parquet` is rewritten from them.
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
    /// More grids (`[[also]]` tables of axes) whose points join the first: a study's
    /// comparisons need not be one full cross product.
    #[serde(default)]
    pub also: Vec<BTreeMap<String, Vec<toml::Value>>>,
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
    /// When the run ended (orders the table).
    #[serde(default)]
    pub finished_unix_s: u64,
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
    for (name, values) in std::iter::once(&sweep.axes).chain(&sweep.also).flatten() {
        if values.is_empty() {
            bail!("{}: axis '{name}' has no values", path.display());
        }
    }
    Ok((sweep, base))
}

/// The points that share their upstream artifacts (dataset, ensembles, CVAEs: every axis
/// but the variant's, the rollout's and the learner's) form a group; the order takes one
/// point of each group in turn, so that concurrent jobs make different groups' components
/// instead of waiting on one another's locks. Order within a group is kept.
fn interleave_upstream(points: Vec<RunPoint>) -> VecDeque<RunPoint> {
    let mut groups: Vec<(BTreeMap<String, Value>, VecDeque<RunPoint>)> = Vec::new();
    for p in points {
        let key: BTreeMap<String, Value> = p
            .axes
            .iter()
            .filter(|(k, _)| {
                !(k.as_str() == "variant" || k.starts_with("rollout.") || k.starts_with("learner."))
            })
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        match groups.iter_mut().find(|(g, _)| *g == key) {
            Some((_, q)) => q.push_back(p),
            None => groups.push((key, VecDeque::from([p]))),
        }
    }
    let mut out = VecDeque::new();
    while groups.iter().any(|(_, q)| !q.is_empty()) {
        for (_, q) in groups.iter_mut() {
            if let Some(p) = q.pop_front() {
                out.push_back(p);
            }
        }
    }
    out
}

/// Whether a point trains on D alone (then its `rollout.*` and `learner.real_ratio` values
/// do not apply).
fn without_buffer(axes: &BTreeMap<String, Value>) -> bool {
    axes.get("variant").and_then(Value::as_str) == Some("none")
}

/// Every combination of the axes of each grid, in a stable order; `variant = none` points
/// drop their `rollout.*` and `learner.real_ratio` values (shown as "-") and collapse into
/// one, as do points that two grids share.
pub fn expand(sweep: &SweepFile, base: &Path) -> anyhow::Result<Vec<RunPoint>> {
    let base_hash =
        blake3::hash(&std::fs::read(base).with_context(|| format!("{}", base.display()))?)
            .to_hex()
            .to_string();
    let mut points: Vec<BTreeMap<String, Value>> = Vec::new();
    for grid in std::iter::once(&sweep.axes).chain(&sweep.also) {
        let mut grid_points: Vec<BTreeMap<String, Value>> = vec![BTreeMap::new()];
        for (name, values) in grid {
            grid_points = grid_points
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
        points.extend(grid_points);
    }
    let fixed: BTreeMap<&String, Value> = sweep.set.iter().map(|(k, v)| (k, to_json(v))).collect();
    let mut seen = BTreeSet::new();
    let mut out = Vec::new();
    for mut axes in points {
        if without_buffer(&axes) {
            for (k, v) in axes.iter_mut() {
                if k.starts_with("rollout.") || k == "learner.real_ratio" {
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

/// The results recorded so far: one file per run under `results.d/` (written atomically
/// by whichever process ran it, on this host or a Slurm node), in the order they finished.
pub fn read_results(dir: &Path) -> anyhow::Result<Vec<RunResult>> {
    let d = dir.join("results.d");
    let entries = match std::fs::read_dir(&d) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return results_from_log(dir),
        Err(e) => return Err(e).with_context(|| format!("{}", d.display())),
    };
    let mut rows = Vec::new();
    for e in entries {
        let path = e?.path();
        if path.extension().is_some_and(|x| x == "json") {
            let text =
                std::fs::read_to_string(&path).with_context(|| format!("{}", path.display()))?;
            let r: RunResult = serde_json::from_str(&text)
                .with_context(|| format!("{}: not a run result", path.display()))?;
            rows.push(r);
        }
    }
    rows.sort_by(|a, b| (a.finished_unix_s, &a.run_id).cmp(&(b.finished_unix_s, &b.run_id)));
    Ok(rows)
}

/// The results of a sweep that has only the `results.jsonl` log (made before result files
/// existed): the last line per run wins; a line cut short by a kill is skipped.
fn results_from_log(dir: &Path) -> anyhow::Result<Vec<RunResult>> {
    let path = dir.join("results.jsonl");
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e).with_context(|| format!("{}", path.display())),
    };
    let mut by_id: BTreeMap<String, (usize, RunResult)> = BTreeMap::new();
    for (i, line) in text.lines().enumerate() {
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
    /// local (run here, `--jobs` at a time) or slurm (submit a job array, one task per
    /// run, and return).
    #[arg(long, value_enum, default_value = "local")]
    backend: Backend,
    /// Slurm: the partition, generic resources (e.g. gpu:1) and time limit per task.
    #[arg(long)]
    partition: Option<String>,
    #[arg(long)]
    gres: Option<String>,
    #[arg(long)]
    time: Option<String>,
    /// Slurm: at most this many tasks of the array at once (`--array=…%N`).
    #[arg(long)]
    max_parallel: Option<usize>,
    /// How many runs are done, failed, queued, running and not started; runs nothing.
    #[arg(long)]
    status: bool,
    /// Slurm: submit only the runs that failed or never finished (none may be queued).
    #[arg(long)]
    resubmit_failed: bool,
    /// Internal: run task I of a submitted array (its run list in --points).
    #[arg(long, hide = true, requires = "points")]
    slurm_task: Option<usize>,
    #[arg(long, hide = true)]
    points: Option<PathBuf>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Backend {
    Local,
    Slurm,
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
        if let Some(i) = self.slurm_task {
            let points_file = self.points.as_deref().expect("clap requires --points");
            return slurm::task(store, &base, &sweep, &points, &dir, points_file, i);
        }
        if self.status {
            return slurm::status(&points, &dir);
        }
        let done: BTreeSet<String> = read_results(&dir)?
            .into_iter()
            .filter(|r| r.status == "ok")
            .map(|r| r.run_id)
            .collect();
        let todo: VecDeque<RunPoint> = interleave_upstream(
            points
                .iter()
                .filter(|p| !done.contains(&p.run_id))
                .cloned()
                .collect(),
        );
        let how = match self.backend {
            Backend::Local => format!("{} at a time", self.jobs.max(1)),
            Backend::Slurm => "as a Slurm job array".to_string(),
        };
        eprintln!(
            "sweep {}: {} runs, {} already complete, {} to run {how}; results in {}",
            self.sweep.display(),
            points.len(),
            points.len() - todo.len(),
            todo.len(),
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
        if self.backend == Backend::Slurm {
            let opts = slurm::Options {
                partition: self.partition.clone(),
                gres: self.gres.clone(),
                time: self.time.clone(),
                max_parallel: self.max_parallel,
                resubmit_failed: self.resubmit_failed,
            };
            return slurm::submit(store, &self.sweep, &dir, &points, &opts);
        }
        let total = todo.len();
        let queue = Arc::new(Mutex::new(todo));
        let log = Arc::new(Mutex::new((0usize, 0usize)));
        let exe = std::env::current_exe().context("locating the cobimo binary")?;
        let threads = threads_per_run(self.jobs);
        std::thread::scope(|scope| {
            for _ in 0..self.jobs.max(1) {
                scope.spawn(|| -> anyhow::Result<()> {
                    loop {
                        let Some(point) = queue.lock().expect("queue").pop_front() else {
                            return Ok(());
                        };
                        let result = run_one(&exe, store, &base, &sweep, &point, &dir, threads);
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

/// The Slurm backend: one job array per submission, each task a `cobimo sweep --slurm-task`
/// that runs one point exactly as the local backend does and records its result file. The
/// store must be on storage every node shares; concurrent makers of one artifact wait on
/// its lock in the store, so shared components are made once.
mod slurm {
    use super::*;

    pub struct Options {
        pub partition: Option<String>,
        pub gres: Option<String>,
        pub time: Option<String>,
        pub max_parallel: Option<usize>,
        pub resubmit_failed: bool,
    }

    fn absolute(p: &Path) -> anyhow::Result<PathBuf> {
        std::path::absolute(p).with_context(|| format!("{}", p.display()))
    }

    fn jobs_file(dir: &Path) -> PathBuf {
        dir.join("slurm").join("jobs.json")
    }

    /// Job ids of this sweep's submissions.
    fn jobs(dir: &Path) -> anyhow::Result<Vec<String>> {
        match std::fs::read_to_string(jobs_file(dir)) {
            Ok(t) => Ok(serde_json::from_str(&t)?),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Vec::new()),
            Err(e) => Err(e.into()),
        }
    }

    /// (run id → Slurm state) of this sweep's tasks still in the queue.
    fn queued(dir: &Path) -> anyhow::Result<BTreeMap<String, String>> {
        let ids = jobs(dir)?;
        let mut out = BTreeMap::new();
        if ids.is_empty() {
            return Ok(out);
        }
        let q = Command::new("squeue")
            .args(["-h", "-r", "-o", "%i %t", "-j", &ids.join(",")])
            .output()
            .context("running squeue (is Slurm installed and SLURM_CONF set?)")?;
        // squeue fails once none of the jobs is known any more: nothing is queued then.
        let text = String::from_utf8_lossy(&q.stdout);
        for line in text.lines() {
            let mut parts = line.split_whitespace();
            let (Some(id), Some(state)) = (parts.next(), parts.next()) else {
                continue;
            };
            // "<job>_<task>" → the run at that index of the job's points file.
            let Some((job, task)) = id.split_once('_') else {
                continue;
            };
            let list: Vec<String> =
                std::fs::read_to_string(dir.join("slurm").join(format!("points-{job}.json")))
                    .ok()
                    .and_then(|t| serde_json::from_str(&t).ok())
                    .unwrap_or_default();
            if let Some(run) = task.parse::<usize>().ok().and_then(|t| list.get(t)) {
                out.insert(run.clone(), state.to_string());
            } else if task.starts_with('[') {
                // A pending range such as "[2-3%2]": every run it covers is queued.
                let inner = task.trim_matches(|c| c == '[' || c == ']');
                let range = inner.split('%').next().unwrap_or("");
                for part in range.split(',') {
                    let (a, b) = part.split_once('-').unwrap_or((part, part));
                    if let (Ok(a), Ok(b)) = (a.parse::<usize>(), b.parse::<usize>()) {
                        for t in a..=b {
                            if let Some(run) = list.get(t) {
                                out.insert(run.clone(), state.to_string());
                            }
                        }
                    }
                }
            }
        }
        Ok(out)
    }

    pub fn submit(
        store: &Path,
        sweep_path: &Path,
        dir: &Path,
        points: &[RunPoint],
        opts: &Options,
    ) -> anyhow::Result<ExitCode> {
        let results = read_results(dir)?;
        let done: BTreeSet<&String> = results
            .iter()
            .filter(|r| r.status == "ok")
            .map(|r| &r.run_id)
            .collect();
        let queue = queued(dir)?;
        if !queue.is_empty() && !opts.resubmit_failed {
            bail!(
                "{} runs of this sweep are still queued or running; see --status",
                queue.len()
            );
        }
        let todo: Vec<&RunPoint> = points
            .iter()
            .filter(|p| !done.contains(&p.run_id) && !queue.contains_key(&p.run_id))
            .collect();
        if todo.is_empty() {
            eprintln!("nothing to submit: {} runs complete", done.len());
            return Ok(ExitCode::SUCCESS);
        }
        let exe = std::env::current_exe().context("locating the cobimo binary")?;
        let (store, sweep_abs, dir_abs) = (absolute(store)?, absolute(sweep_path)?, absolute(dir)?);
        let sdir = dir_abs.join("slurm");
        std::fs::create_dir_all(&sdir).with_context(|| format!("{}", sdir.display()))?;
        let ids: Vec<&String> = todo.iter().map(|p| &p.run_id).collect();
        // The points file is named by the job id once sbatch has given one; until then it
        // waits under a provisional name the script is told about.
        let stamp = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        let pending = sdir.join(format!("points-pending-{stamp}.json"));
        cobimo_store::write_atomic(&pending, |f| {
            f.write_all(serde_json::to_string(&ids).expect("strings").as_bytes())
        })?;
        let quote = |p: &Path| format!("'{}'", p.display().to_string().replace('\'', "'\\''"));
        let mut script = String::from("#!/bin/bash\n");
        let array = match opts.max_parallel {
            Some(n) => format!("0-{}%{n}", todo.len() - 1),
            None => format!("0-{}", todo.len() - 1),
        };
        script.push_str(&format!(
            "#SBATCH --job-name=cobimo-sweep\n#SBATCH --array={array}\n"
        ));
        script.push_str(&format!("#SBATCH --output={}/%A_%a.out\n", sdir.display()));
        for (flag, v) in [
            ("partition", &opts.partition),
            ("gres", &opts.gres),
            ("time", &opts.time),
        ] {
            if let Some(v) = v {
                script.push_str(&format!("#SBATCH --{flag}={v}\n"));
            }
        }
        script.push_str(&format!(
            "points={}/points-\"$SLURM_ARRAY_JOB_ID\".json\n\
             exec {} --store {} sweep {} --out {} --slurm-task \"$SLURM_ARRAY_TASK_ID\" --points \"$points\"\n",
            quote(&sdir),
            quote(&exe),
            quote(&store),
            quote(&sweep_abs),
            quote(&dir_abs),
        ));
        let script_path = sdir.join(format!("submit-{stamp}.sh"));
        std::fs::write(&script_path, &script)
            .with_context(|| format!("{}", script_path.display()))?;
        // Held until the points file carries the job id, then released.
        let out = Command::new("sbatch")
            .args(["--parsable", "--hold"])
            .arg(&script_path)
            .output()
            .context("running sbatch (is Slurm installed and SLURM_CONF set?)")?;
        if !out.status.success() {
            bail!("sbatch: {}", String::from_utf8_lossy(&out.stderr).trim());
        }
        let job = String::from_utf8_lossy(&out.stdout)
            .trim()
            .split(';')
            .next()
            .unwrap_or("")
            .to_string();
        std::fs::rename(&pending, sdir.join(format!("points-{job}.json")))?;
        let mut all = jobs(dir)?;
        all.push(job.clone());
        cobimo_store::write_atomic(&jobs_file(dir), |f| {
            f.write_all(serde_json::to_string(&all).expect("strings").as_bytes())
        })?;
        let release = Command::new("scontrol").args(["release", &job]).output()?;
        if !release.status.success() {
            bail!(
                "scontrol release {job}: {}",
                String::from_utf8_lossy(&release.stderr).trim()
            );
        }
        eprintln!(
            "submitted job array {job}: {} runs ({} already complete); watch with --status",
            todo.len(),
            done.len()
        );
        println!("{job}");
        Ok(ExitCode::SUCCESS)
    }

    /// One array task: the run at index `i` of the submission's points file.
    pub fn task(
        store: &Path,
        base: &Path,
        sweep: &SweepFile,
        points: &[RunPoint],
        dir: &Path,
        points_file: &Path,
        i: usize,
    ) -> anyhow::Result<ExitCode> {
        let text = std::fs::read_to_string(points_file)
            .with_context(|| format!("{}", points_file.display()))?;
        let ids: Vec<String> = serde_json::from_str(&text)?;
        let id = ids
            .get(i)
            .with_context(|| format!("{}: no task {i}", points_file.display()))?;
        let point = points
            .iter()
            .find(|p| &p.run_id == id)
            .with_context(|| format!("run {id} is not in the sweep any more"))?;
        let exe = std::env::current_exe().context("locating the cobimo binary")?;
        let result = run_one(&exe, store, base, sweep, point, dir, None);
        record(dir, &result)?;
        eprintln!("{} {}: {}", point.run_id, label(&point.axes), result.status);
        Ok(if result.status == "ok" {
            ExitCode::SUCCESS
        } else {
            ExitCode::FAILURE
        })
    }

    /// Done, failed, queued, running and not started, from the result files and squeue.
    pub fn status(points: &[RunPoint], dir: &Path) -> anyhow::Result<ExitCode> {
        let results: BTreeMap<String, RunResult> = read_results(dir)?
            .into_iter()
            .map(|r| (r.run_id.clone(), r))
            .collect();
        let queue = queued(dir).unwrap_or_default();
        let mut counts: BTreeMap<&str, usize> = BTreeMap::new();
        for p in points {
            let state = match (
                queue.get(&p.run_id).map(String::as_str),
                results.get(&p.run_id),
            ) {
                (Some("R" | "CG"), _) => "running",
                (Some(_), _) => "queued",
                (None, Some(r)) if r.status == "ok" => "done",
                (None, Some(_)) => "failed",
                (None, None) => "not started",
            };
            *counts.entry(state).or_default() += 1;
        }
        if !results.is_empty() {
            write_table(
                &dir.join("results.parquet"),
                &results.into_values().collect::<Vec<_>>(),
            )?;
        }
        let get = |k: &str| counts.get(k).copied().unwrap_or(0);
        println!(
            "{}",
            json!({
                "runs": points.len(),
                "done": get("done"),
                "failed": get("failed"),
                "running": get("running"),
                "queued": get("queued"),
                "not_started": get("not started"),
            })
        );
        eprintln!(
            "{} runs: {} done, {} failed, {} running, {} queued, {} not started",
            points.len(),
            get("done"),
            get("failed"),
            get("running"),
            get("queued"),
            get("not started")
        );
        Ok(ExitCode::SUCCESS)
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

/// Threads for each of `jobs` concurrent runs: the cores this process may use, shared out
/// (at least one), so that the runs do not oversubscribe the machine. `RAYON_NUM_THREADS`
/// set by the caller wins.
fn threads_per_run(jobs: usize) -> Option<usize> {
    if std::env::var_os("RAYON_NUM_THREADS").is_some() {
        return None;
    }
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    Some((cores / jobs.max(1)).max(1))
}

fn run_one(
    exe: &Path,
    store: &Path,
    base: &Path,
    sweep: &SweepFile,
    point: &RunPoint,
    dir: &Path,
    threads: Option<usize>,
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
        finished_unix_s: 0,
    };
    let outcome = (|| -> anyhow::Result<Value> {
        let log =
            std::fs::File::create(&log_path).with_context(|| format!("{}", log_path.display()))?;
        let mut cmd = Command::new(exe);
        if let Some(n) = threads {
            cmd.env("RAYON_NUM_THREADS", n.to_string());
        }
        let out = cmd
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
    result.finished_unix_s = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    match outcome {
        Ok(summary) => {
            result.status = "ok".into();
            result.score = summary["score"].as_f64();
            result.score_std = summary["score_std"].as_f64();
            result.best_score = summary["best_score"].as_f64();
            result.mean_return = summary["return"].as_f64();
            // Both maps are JSON objects of plain values in the summary line.
            result.stage_seconds =
                serde_json::from_value(summary["stage_seconds"].clone()).unwrap_or_default();
            result.keys = serde_json::from_value(summary["keys"].clone()).unwrap_or_default();
        }
        Err(e) => result.error = Some(format!("{e:#}")),
    }
    result
}

/// Records one result: `results.d/<run_id>.json` (atomically), a line appended to the
/// `results.jsonl` log, and the Parquet table rewritten from every result.
fn record(dir: &Path, result: &RunResult) -> anyhow::Result<()> {
    let d = dir.join("results.d");
    std::fs::create_dir_all(&d).with_context(|| format!("{}", d.display()))?;
    let text = serde_json::to_string(result)?;
    cobimo_store::write_atomic(&d.join(format!("{}.json", result.run_id)), |f| {
        f.write_all(text.as_bytes())
    })?;
    let path = dir.join("results.jsonl");
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)
        .with_context(|| format!("{}", path.display()))?;
    writeln!(f, "{text}")?;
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
