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
