//! A sweep's results: one file per run under `results.d/`, the `results.jsonl` log, and the
//! `results.parquet` table rewritten from them.

use std::collections::{BTreeMap, BTreeSet};
use std::io::Write;
use std::path::Path;

use anyhow::Context;
use serde::{Deserialize, Serialize};
use serde_json::Value;

/// How a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RunStatus {
    Ok,
    Failed,
}

impl RunStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            RunStatus::Ok => "ok",
            RunStatus::Failed => "failed",
        }
    }
}

/// A finished run, one line of `results.jsonl`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunResult {
    pub run_id: String,
    pub status: RunStatus,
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

impl RunResult {
    /// A run with its identity and nothing yet measured: failed until it reports.
    pub fn not_yet_run(run_id: String, axes: BTreeMap<String, Value>, seed: u64) -> RunResult {
        RunResult {
            run_id,
            status: RunStatus::Failed,
            error: None,
            axes,
            seed,
            score: None,
            score_std: None,
            best_score: None,
            mean_return: None,
            wall_s: 0.0,
            stage_seconds: BTreeMap::new(),
            keys: BTreeMap::new(),
            finished_unix_s: 0,
        }
    }

    /// "score 12.34 in 56s", or `failed: <cause>`: what a sweep prints as a run ends.
    pub fn outcome(&self) -> String {
        match &self.error {
            Some(e) => format!("failed: {e}"),
            None => format!(
                "score {} in {:.0}s",
                self.score.map_or("-".into(), |s| format!("{s:.2}")),
                self.wall_s
            ),
        }
    }
}

/// The results recorded so far: one file per run under `results.d/` (written atomically
/// by whichever process ran it, on this host or a Slurm node), and for runs without a file
/// (a sweep resumed where only the log was kept, as a committed results folder is) the
/// log's last line; in the order they finished.
pub fn read_results(dir: &Path) -> anyhow::Result<Vec<RunResult>> {
    let mut by_id: BTreeMap<String, RunResult> = results_from_log(dir)?
        .into_iter()
        .map(|r| (r.run_id.clone(), r))
        .collect();
    let d = dir.join("results.d");
    let entries = match std::fs::read_dir(&d) {
        Ok(e) => Some(e),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
        Err(e) => return Err(e).with_context(|| format!("{}", d.display())),
    };
    for e in entries.into_iter().flatten() {
        let path = e?.path();
        if path.extension().is_some_and(|x| x == "json") {
            let text =
                std::fs::read_to_string(&path).with_context(|| format!("{}", path.display()))?;
            let r: RunResult = serde_json::from_str(&text)
                .with_context(|| format!("{}: not a run result", path.display()))?;
            by_id.insert(r.run_id.clone(), r);
        }
    }
    let mut rows: Vec<RunResult> = by_id.into_values().collect();
    rows.sort_by(|a, b| (a.finished_unix_s, &a.run_id).cmp(&(b.finished_unix_s, &b.run_id)));
    Ok(rows)
}

/// The results in the `results.jsonl` log: the last line per run wins; a line cut short by
/// a kill is skipped.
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

/// Records one result: `results.d/<run_id>.json` (atomically), a line appended to the
/// `results.jsonl` log, and the Parquet table rewritten from every result.
pub fn record(dir: &Path, result: &RunResult) -> anyhow::Result<()> {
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
        (
            "status".into(),
            text(&|r| Some(r.status.as_str().to_string())),
        ),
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

#[cfg(test)]
mod tests {
    use super::*;

    fn result(id: &str, score: f64, at: u64) -> RunResult {
        RunResult {
            status: RunStatus::Ok,
            score: Some(score),
            wall_s: 1.0,
            finished_unix_s: at,
            ..RunResult::not_yet_run(id.into(), BTreeMap::new(), 0)
        }
    }

    /// A resumed sweep whose folder kept only the log (result files are not committed):
    /// the table holds the log's runs and the new ones, a run's own file winning.
    #[test]
    fn results_merge_the_log_and_the_result_files() {
        let dir = tempfile::tempdir().unwrap();
        let log: String = [result("a", 1.0, 10), result("b", 2.0, 20)]
            .iter()
            .map(|r| serde_json::to_string(r).unwrap() + "\n")
            .collect();
        std::fs::write(dir.path().join("results.jsonl"), log).unwrap();
        record(dir.path(), &result("c", 3.0, 30)).unwrap();
        record(dir.path(), &result("b", 2.5, 40)).unwrap();
        let got: Vec<(String, f64)> = read_results(dir.path())
            .unwrap()
            .into_iter()
            .map(|r| (r.run_id, r.score.unwrap()))
            .collect();
        assert_eq!(
            got,
            [("a".into(), 1.0), ("c".into(), 3.0), ("b".into(), 2.5)]
        );
    }
}
