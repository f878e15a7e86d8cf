//! The Slurm backend: one job array per submission, each task a `cobimo sweep --slurm-task`
//! that runs one point exactly as the local backend does and records its result file. The
//! store must be on storage every node shares; concurrent makers of one artifact wait on
//! its lock in the store, so shared components are made once.

use std::collections::{BTreeMap, BTreeSet};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context, bail};
use serde::Serialize;

use super::local::run_one;
use super::results::record;
use super::{RunPoint, RunResult, RunStatus, SweepFile, read_results, write_table};

/// The job array's resources, and whether to resubmit what failed.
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

/// What a submission did.
#[derive(Debug, Clone, PartialEq)]
pub enum Submission {
    /// Every run is complete.
    Nothing { complete: usize },
    /// Job array `job` holds `runs` runs.
    Submitted {
        job: String,
        runs: usize,
        complete: usize,
    },
}

/// Submits every run of `points` not done and not queued as one job array whose tasks run
/// `exe`.
pub fn submit(
    exe: &Path,
    store: &Path,
    sweep_path: &Path,
    dir: &Path,
    points: &[RunPoint],
    opts: &Options,
) -> anyhow::Result<Submission> {
    let results = read_results(dir)?;
    let done: BTreeSet<&String> = results
        .iter()
        .filter(|r| r.status == RunStatus::Ok)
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
        return Ok(Submission::Nothing {
            complete: done.len(),
        });
    }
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
         exec {} --store {} sweep {} --results {} --slurm-task \"$SLURM_ARRAY_TASK_ID\" --points \"$points\"\n",
        quote(&sdir),
        quote(exe),
        quote(&store),
        quote(&sweep_abs),
        quote(&dir_abs),
    ));
    let script_path = sdir.join(format!("submit-{stamp}.sh"));
    std::fs::write(&script_path, &script).with_context(|| format!("{}", script_path.display()))?;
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
    Ok(Submission::Submitted {
        job,
        runs: todo.len(),
        complete: done.len(),
    })
}

/// One array task: the run at index `i` of the submission's points file, run with `exe`
/// and recorded.
#[allow(clippy::too_many_arguments)]
pub fn task(
    exe: &Path,
    store: &Path,
    base: &Path,
    sweep: &SweepFile,
    points: &[RunPoint],
    dir: &Path,
    points_file: &Path,
    i: usize,
) -> anyhow::Result<(RunPoint, RunResult)> {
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
    let result = run_one(exe, store, base, sweep, point, dir, None);
    record(dir, &result)?;
    Ok((point.clone(), result))
}

/// How many runs of a sweep are in each state.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct SweepCounts {
    pub runs: usize,
    pub done: usize,
    pub failed: usize,
    pub running: usize,
    pub queued: usize,
    pub not_started: usize,
}

/// Done, failed, queued, running and not started, from the result files and squeue (the
/// results table is rewritten on the way).
pub fn status(points: &[RunPoint], dir: &Path) -> anyhow::Result<SweepCounts> {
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
            (None, Some(r)) if r.status == RunStatus::Ok => "done",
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
    Ok(SweepCounts {
        runs: points.len(),
        done: get("done"),
        failed: get("failed"),
        running: get("running"),
        queued: get("queued"),
        not_started: get("not started"),
    })
}
