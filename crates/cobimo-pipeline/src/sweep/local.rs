//! The local backend: `jobs` runs at a time, each a `cobimo run` process, from one queue.

use std::collections::VecDeque;
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::Mutex;

use anyhow::{Context, bail};
use serde_json::Value;

use super::results::record;
use super::{RunPoint, RunResult, RunStatus, SweepFile, run_args};
use crate::run::RunSummary;

/// Threads for each of `jobs` concurrent runs: the cores this process may use, shared out
/// (at least one), so that the runs do not oversubscribe the machine. `RAYON_NUM_THREADS`
/// set by the caller wins.
pub fn threads_per_run(jobs: usize) -> Option<usize> {
    if std::env::var_os("RAYON_NUM_THREADS").is_some() {
        return None;
    }
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    Some((cores / jobs.max(1)).max(1))
}

/// Runs one point as a `cobimo run` process of `exe` (its log in `logs/<run>.json`) and
/// reads its summary line.
pub fn run_one(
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
    let mut result = RunResult::not_yet_run(point.run_id.clone(), point.axes.clone(), seed);
    let outcome = (|| -> anyhow::Result<RunSummary> {
        let log =
            std::fs::File::create(&log_path).with_context(|| format!("{}", log_path.display()))?;
        let mut cmd = Command::new(exe);
        if let Some(n) = threads {
            cmd.env("RAYON_NUM_THREADS", n.to_string());
        }
        let out = cmd
            .arg("--store")
            .arg(store)
            .args(["--log-level", "info", "--json", "run"])
            .arg(base)
            .args(run_args(sweep, point))
            .arg("--runs")
            .arg(dir.join("runs"))
            .args(["--name", &point.run_id])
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
            result.status = RunStatus::Ok;
            result.score = summary.score;
            result.score_std = summary.score_std;
            result.best_score = summary.best_score;
            result.mean_return = summary.mean_return;
            result.stage_seconds = summary.stage_seconds;
            result.keys = summary.keys;
        }
        Err(e) => result.error = Some(format!("{e:#}")),
    }
    result
}

/// Runs `todo` with `exe`, `jobs` at a time, recording each result in `dir` as it ends and
/// telling `progress` (runs ended so far, the point, its result). Returns how many failed.
#[allow(clippy::too_many_arguments)]
pub fn run_local(
    exe: &Path,
    store: &Path,
    base: &Path,
    sweep: &SweepFile,
    todo: VecDeque<RunPoint>,
    dir: &Path,
    jobs: usize,
    progress: &(dyn Fn(usize, &RunPoint, &RunResult) + Sync),
) -> anyhow::Result<usize> {
    let queue = Mutex::new(todo);
    let counts = Mutex::new((0usize, 0usize));
    let threads = threads_per_run(jobs);
    std::thread::scope(|scope| -> anyhow::Result<()> {
        let workers: Vec<_> = (0..jobs.max(1))
            .map(|_| {
                scope.spawn(|| -> anyhow::Result<()> {
                    loop {
                        let Some(point) = queue.lock().expect("queue").pop_front() else {
                            return Ok(());
                        };
                        let result = run_one(exe, store, base, sweep, &point, dir, threads);
                        let mut c = counts.lock().expect("results");
                        c.0 += 1;
                        c.1 += (result.status != RunStatus::Ok) as usize;
                        progress(c.0, &point, &result);
                        record(dir, &result)?;
                    }
                })
            })
            .collect();
        for w in workers {
            w.join().expect("a sweep worker panicked")?;
        }
        Ok(())
    })?;
    let (_, failed) = *counts.lock().expect("results");
    Ok(failed)
}
