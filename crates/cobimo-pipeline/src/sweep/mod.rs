//! Sweeps: a grid of `cobimo run`s over seeds, variants, k1/k2, learners or datasets,
//! sharing one store so every upstream artifact is made once for the whole grid
//! (concurrent makers of one key wait on its lock). Runs go locally, some at a time
//! ([`local`]), or to Slurm as one job array ([`slurm`]). Each result is a file
//! `results.d/<run>.json`, also appended to the `results.jsonl` log, and `results.parquet`
//! is rewritten from them ([`results`]).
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
//! # reuse = ["../other-grid-results"]  # results folders whose shared points are done
//! ```
//!
//! `seed` sets the run seed; `variant` sets `rollout.variant`, or with `none` trains the
//! learner on D alone, or with `mopo` / `mobile` / `combo` sets `method` (then the `rollout.*` axes do
//! not apply and such runs are one run);
//! any other axis is a dot path of the run config (`learner.algo`, `data.collect.env`, …).

pub mod local;
pub mod results;
pub mod slurm;

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

pub use results::{RunResult, RunStatus, read_results, write_table};

use crate::config::load_config;
use crate::overrides::read_toml;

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
    /// Results folders of other grids (relative to the sweep file) whose finished runs of
    /// this grid's points count as done here: before anything runs they are recorded in
    /// this grid's folder, so grids that share points run them once.
    #[serde(default)]
    pub reuse: Vec<PathBuf>,
}

/// One point of the grid.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RunPoint {
    /// blake3 of the base config's bytes, the fixed overrides and the axis values.
    pub run_id: String,
    /// Axis name → value (JSON); `seed` included.
    pub axes: BTreeMap<String, Value>,
}

fn to_json(v: &toml::Value) -> Value {
    serde_json::to_value(v).expect("TOML values are JSON values")
}

/// The sweep file and its resolved base config path.
pub fn read_sweep(path: &Path) -> anyhow::Result<(SweepFile, PathBuf)> {
    let sweep: SweepFile = read_toml(path)?;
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

/// A sweep file read, its grid expanded and every point's config checked.
#[derive(Debug)]
pub struct Sweep {
    pub file: SweepFile,
    /// The base run config, resolved against the sweep file's folder.
    pub base: PathBuf,
    /// The `reuse` folders, resolved against the sweep file's folder.
    pub reuse: Vec<PathBuf>,
    pub points: Vec<RunPoint>,
}

/// Reads and expands the sweep at `path`; every point's config must load before anything
/// runs, so a typo fails the sweep at once.
pub fn load_sweep(path: &Path) -> anyhow::Result<Sweep> {
    let (file, base) = read_sweep(path)?;
    let points = expand(&file, &base)?;
    let folder = path.parent().unwrap_or(Path::new("."));
    let reuse: Vec<PathBuf> = file.reuse.iter().map(|d| folder.join(d)).collect();
    for d in &reuse {
        if !d.join("results.jsonl").is_file() && !d.join("results.d").is_dir() {
            bail!(
                "{}: reuse: '{}' holds no results (no results.jsonl or results.d/)",
                path.display(),
                d.display()
            );
        }
    }
    for p in &points {
        let args = run_args(&file, p);
        let (sets, seed) = split_args(&args);
        load_config(&base, &sets, seed)
            .with_context(|| format!("run {} ({})", p.run_id, label(&p.axes)))?;
    }
    Ok(Sweep {
        file,
        base,
        reuse,
        points,
    })
}

/// A finished run that a `reuse` folder holds: the folder and the run's result.
pub struct Kept {
    pub from: PathBuf,
    pub result: RunResult,
}

/// The finished runs of `points` that a `reuse` folder holds and `dir` lacks, in the
/// order they were found; [`adopt`] records them.
pub fn reusable(points: &[RunPoint], dir: &Path, reuse: &[PathBuf]) -> anyhow::Result<Vec<Kept>> {
    let ids: BTreeSet<&str> = points.iter().map(|p| p.run_id.as_str()).collect();
    let mut have: BTreeSet<String> = read_results(dir)?
        .into_iter()
        .filter(|r| r.status == RunStatus::Ok)
        .map(|r| r.run_id)
        .collect();
    let mut found = Vec::new();
    for other in reuse.iter().filter(|d| !same_folder(d, dir)) {
        for r in read_results(other).with_context(|| format!("reuse: {}", other.display()))? {
            if r.status == RunStatus::Ok
                && ids.contains(r.run_id.as_str())
                && have.insert(r.run_id.clone())
            {
                found.push(Kept {
                    from: other.clone(),
                    result: r,
                });
            }
        }
    }
    Ok(found)
}

/// Records `runs` (from [`reusable`]) in `dir`, as if they had run there, each with its
/// run folder (`runs/<id>/`: metrics, config, events) where its reuse folder has one, so
/// that the report draws its curves without the store that made it.
pub fn adopt(dir: &Path, runs: &[Kept]) -> anyhow::Result<()> {
    for k in runs {
        let id = &k.result.run_id;
        crate::runs::copy_run_folder(&k.from.join("runs"), &dir.join("runs"), id)?;
        results::record(dir, &k.result)?;
    }
    Ok(())
}

/// Copies into `dir` the run folder of each finished run of `points` that `dir` records
/// without one, from the first `reuse` folder that has it (runs kept by a sweep that did
/// not bring folders along); how many it copied.
pub fn fill_run_folders(
    points: &[RunPoint],
    dir: &Path,
    reuse: &[PathBuf],
) -> anyhow::Result<usize> {
    let ids: BTreeSet<&str> = points.iter().map(|p| p.run_id.as_str()).collect();
    let mut copied = 0;
    for r in read_results(dir)? {
        if r.status != RunStatus::Ok || !ids.contains(r.run_id.as_str()) {
            continue;
        }
        for other in reuse.iter().filter(|d| !same_folder(d, dir)) {
            let runs = dir.join("runs");
            if crate::runs::copy_run_folder(&other.join("runs"), &runs, &r.run_id)? {
                copied += 1;
            }
            if runs.join(&r.run_id).exists() {
                break;
            }
        }
    }
    Ok(copied)
}

fn same_folder(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    }
}

/// The runs of `points` recorded as done in `dir`, and the rest in the order to run them
/// `jobs` at a time.
pub fn pending(
    points: &[RunPoint],
    dir: &Path,
    jobs: usize,
) -> anyhow::Result<(BTreeSet<String>, VecDeque<RunPoint>)> {
    let done: BTreeSet<String> = read_results(dir)?
        .into_iter()
        .filter(|r| r.status == RunStatus::Ok)
        .map(|r| r.run_id)
        .collect();
    let todo = interleave_upstream(
        points
            .iter()
            .filter(|p| !done.contains(&p.run_id))
            .cloned()
            .collect(),
        jobs,
    );
    Ok((done, todo))
}

/// The points that share their upstream artifacts (dataset, ensembles, CVAEs: every axis
/// but the variant's, the rollout's and the learner's) form a group. Groups are taken
/// `jobs` at a time, and within those the order takes one point of each group in turn: so
/// concurrent jobs make different groups' components instead of waiting on one another's
/// locks, and a sweep stopped early has whole groups (every variant of a seed: its pairs)
/// rather than one run of every group. Order within a group is kept.
fn interleave_upstream(points: Vec<RunPoint>, jobs: usize) -> VecDeque<RunPoint> {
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
    for wave in groups.chunks_mut(jobs.max(1)) {
        while wave.iter().any(|(_, q)| !q.is_empty()) {
            for (_, q) in wave.iter_mut() {
                if let Some(p) = q.pop_front() {
                    out.push_back(p);
                }
            }
        }
    }
    out
}

/// Whether a point trains on D alone (then its `rollout.*` and `learner.real_ratio` values
/// do not apply).
/// A point without COBiMO's buffer: the learner alone (`none`) or a model-based method
/// (`mopo`, `mobile`, `combo`), whose rollouts are its own.
fn without_buffer(axes: &BTreeMap<String, Value>) -> bool {
    matches!(
        axes.get("variant").and_then(Value::as_str),
        Some("none" | "mopo" | "mobile" | "combo")
    ) || axes
        .get("method")
        .and_then(Value::as_str)
        .is_some_and(|m| m != "cobimo")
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

/// The sweep's fixed overrides (its `[set]` table) as `--set` values, `path=json`.
pub fn fixed_sets(sweep: &SweepFile) -> Vec<String> {
    sweep
        .set
        .iter()
        .map(|(k, v)| format!("{k}={}", to_json(v)))
        .collect()
}

/// The `cobimo run` arguments of a point: `--set` for the fixed overrides and each axis.
pub fn run_args(sweep: &SweepFile, point: &RunPoint) -> Vec<String> {
    let mut args = Vec::new();
    for set in fixed_sets(sweep) {
        args.extend(["--set".into(), set]);
    }
    for (k, v) in &point.axes {
        match k.as_str() {
            "seed" => args.extend(["--seed".into(), v.to_string()]),
            "variant" if v == "none" => args.extend(["--set".into(), "use_buffer=false".into()]),
            "variant" if matches!(v.as_str(), Some("mopo" | "mobile" | "combo")) => {
                args.extend(["--set".into(), format!("method={v}")])
            }
            "variant" => args.extend(["--set".into(), format!("rollout.variant={v}")]),
            _ if v == "-" => {}
            _ => args.extend(["--set".into(), format!("{k}={v}")]),
        }
    }
    args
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

/// Where a sweep's results live: `--results`, or `sweeps/<file stem>/` under the store's parent.
pub fn sweep_dir(sweep_path: &Path, store: &Path, results: Option<&Path>) -> PathBuf {
    match results {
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

#[cfg(test)]
mod tests {
    use super::*;

    fn point(seed: u64, variant: &str) -> RunPoint {
        RunPoint {
            run_id: format!("{seed}-{variant}"),
            axes: BTreeMap::from([
                ("seed".to_string(), Value::from(seed)),
                ("variant".to_string(), Value::from(variant)),
            ]),
        }
    }

    /// Two at a time: two seeds' groups interleaved, both finished before the next two,
    /// so a sweep stopped early has whole pairs.
    #[test]
    fn groups_run_jobs_at_a_time_each_finished_before_the_next() {
        let points: Vec<RunPoint> = (0..5)
            .flat_map(|s| [point(s, "cobimo"), point(s, "none")])
            .collect();
        let order: Vec<String> = interleave_upstream(points.clone(), 2)
            .into_iter()
            .map(|p| p.run_id)
            .collect();
        assert_eq!(
            order,
            [
                "0-cobimo", "1-cobimo", "0-none", "1-none", "2-cobimo", "3-cobimo", "2-none",
                "3-none", "4-cobimo", "4-none"
            ]
        );
        let one: Vec<String> = interleave_upstream(points, 1)
            .into_iter()
            .map(|p| p.run_id)
            .collect();
        assert_eq!(&one[..4], ["0-cobimo", "0-none", "1-cobimo", "1-none"]);
    }
}
