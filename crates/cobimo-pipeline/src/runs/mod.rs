//! Named run folders: what a finished run leaves for a person to find, beside the store's
//! hashes — `runs/<name>/` with the resolved config, the summary, every stage's artifact
//! (key and folder), and the learner's metrics as JSON lines, CSV and a TensorBoard event
//! file. A folder is written whole or not at all (into a scratch folder, then renamed);
//! while the learner trains, [`LiveFolder`] fills it line by line for TensorBoard, and
//! `run.json` comes only with the whole folder.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use anyhow::Context;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::config::RunConfig;
use crate::model_based::Method;
use crate::run::{Finished, RunSummary};

mod live;

pub use live::{LiveFolder, UnfinishedRun, list_unfinished, stopped_folder_of};

/// The run's record inside its folder.
pub const RUN_FILE: &str = "run.json";
/// The resolved run config (defaults and `--set` applied).
pub const CONFIG_FILE: &str = "config.json";
/// The learner's per-step metrics (and evaluations), copied from the policy artifact.
pub const METRICS_FILE: &str = "metrics.jsonl";
/// The same metrics as one CSV table.
pub const METRICS_CSV: &str = "metrics.csv";

/// One stage's artifact as the run folder names it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageLink {
    pub stage: String,
    pub kind: String,
    pub key: String,
    /// The artifact's folder in the store.
    pub dir: PathBuf,
    pub made_now: bool,
    pub wall_time_s: f64,
}

/// `run.json`: who the run is and what it gave.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunRecord {
    pub name: String,
    /// The experiment file the run was started from.
    pub config_file: PathBuf,
    pub seed: u64,
    pub finished_unix_s: u64,
    pub summary: RunSummary,
    pub stages: Vec<StageLink>,
}

/// Where run folders go by default: `runs/` beside the store (its parent, as `sweeps/`).
pub fn runs_beside(store: &Path) -> PathBuf {
    store.parent().unwrap_or(Path::new(".")).join("runs")
}

/// `<config stem>[-<method>]-s<seed>-<UTC date>-<time>`, e.g. `quickstart-s0-20261215-134207`
/// or `quickstart-mopo-s0-20261215-134207` (the method named where it is not COBiMO).
pub fn default_name(config: &Path, method: Method, seed: u64, at: SystemTime) -> String {
    let stem = config
        .file_stem()
        .map_or_else(|| "run".to_string(), |s| s.to_string_lossy().to_string());
    let secs = at.duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs());
    let method = match method {
        Method::Cobimo => String::new(),
        m => format!("-{}", m.as_str()),
    };
    format!("{stem}{method}-s{seed}-{}", utc_stamp(secs))
}

/// `name`, or where a folder of that name is already in `runs` (two runs ending within one
/// second), `name-2`, `name-3`, …: a default name never replaces an earlier run.
pub fn unused_name(runs: &Path, name: String) -> String {
    if !runs.join(&name).exists() {
        return name;
    }
    (2..)
        .map(|n| format!("{name}-{n}"))
        .find(|n| !runs.join(n).exists())
        .expect("some suffix is free")
}

/// `YYYYmmdd-HHMMSS` of a Unix time, in UTC (the civil calendar from days since 1970).
fn utc_stamp(secs: u64) -> String {
    let (days, rest) = ((secs / 86_400) as i64, secs % 86_400);
    // Howard Hinnant's days-to-civil algorithm.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + (month <= 2) as i64;
    format!(
        "{year:04}{month:02}{day:02}-{:02}{:02}{:02}",
        rest / 3600,
        rest / 60 % 60,
        rest % 60
    )
}

/// JSON lines of flat objects as one CSV table: `step` first, then every other key that
/// any line has, by name; a line's missing values are empty cells.
pub fn jsonl_to_csv(text: &str) -> anyhow::Result<String> {
    let rows: Vec<serde_json::Map<String, Value>> = text
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str(l).context("a metrics line is not a JSON object"))
        .collect::<anyhow::Result<_>>()?;
    let mut columns: Vec<String> = rows
        .iter()
        .flat_map(|r| r.keys().cloned())
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect();
    if let Some(i) = columns.iter().position(|c| c == "step") {
        let step = columns.remove(i);
        columns.insert(0, step);
    }
    let cell = |v: Option<&Value>| match v {
        None | Some(Value::Null) => String::new(),
        Some(Value::String(s)) => format!("\"{}\"", s.replace('"', "\"\"")),
        Some(v) => v.to_string(),
    };
    let mut out = columns.join(",");
    out.push('\n');
    for r in &rows {
        let line: Vec<String> = columns.iter().map(|c| cell(r.get(c))).collect();
        out.push_str(&line.join(","));
        out.push('\n');
    }
    Ok(out)
}

/// Refuses a run name that is not one folder's name.
pub fn check_name(name: &str) -> anyhow::Result<()> {
    anyhow::ensure!(
        !name.is_empty() && !name.contains(['/', '\\']) && name != "." && name != "..",
        "run name '{name}': a folder name, without slashes"
    );
    Ok(())
}

pub(super) fn unix_now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// `events.out.tfevents.<seconds>.cobimo`: TensorBoard finds event files by the prefix.
pub(super) fn events_file_name(unix_s: f64) -> String {
    format!(
        "{}.{}.cobimo",
        crate::tensorboard::EVENTS_PREFIX,
        unix_s as u64
    )
}

/// Writes the folder of a finished run as `runs/<name>/` (replacing a folder of that name)
/// and returns its path. `live`, the folder's live view during training, gives its event
/// file, kept as it is (same name, each event with the time it came), so that TensorBoard
/// reading it on does not see the run twice.
pub fn write_run_folder(
    runs: &Path,
    name: &str,
    config_file: &Path,
    cfg: &RunConfig,
    finished: &Finished,
    live: Option<&LiveFolder>,
) -> anyhow::Result<PathBuf> {
    check_name(name)?;
    write_whole(runs, name, |scratch| {
        let record = RunRecord {
            name: name.to_string(),
            config_file: std::path::absolute(config_file).unwrap_or(config_file.to_path_buf()),
            seed: cfg.seed,
            finished_unix_s: SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .map_or(0, |d| d.as_secs()),
            summary: finished.summary.clone(),
            stages: finished
                .stages
                .iter()
                .map(|s| StageLink {
                    stage: s.name.clone(),
                    kind: s.artifact.manifest.kind.clone(),
                    key: s.artifact.key().to_string(),
                    dir: s.artifact.dir.clone(),
                    made_now: s.made_now,
                    wall_time_s: s.artifact.manifest.wall_time_s,
                })
                .collect(),
        };
        std::fs::write(
            scratch.join(RUN_FILE),
            serde_json::to_string_pretty(&record)?,
        )?;
        std::fs::write(
            scratch.join(CONFIG_FILE),
            serde_json::to_string_pretty(cfg)?,
        )?;
        let metrics = finished.policy.path(METRICS_FILE);
        let text =
            std::fs::read_to_string(&metrics).with_context(|| format!("{}", metrics.display()))?;
        std::fs::write(scratch.join(METRICS_FILE), &text)?;
        std::fs::write(scratch.join(METRICS_CSV), jsonl_to_csv(&text)?)?;
        match live.and_then(LiveFolder::events_file) {
            Some(events) => {
                let name = events.file_name().expect("an event file's name");
                std::fs::copy(events, scratch.join(name))
                    .with_context(|| format!("{}", events.display()))?;
            }
            None => {
                let now = unix_now();
                std::fs::write(
                    scratch.join(events_file_name(now)),
                    crate::tensorboard::events_from_jsonl(&text, now)?,
                )?;
            }
        }
        Ok(())
    })
}

/// Writes the folder `runs/<name>/` whole or not at all: `fill` fills a scratch folder
/// beside it (hidden, so listings skip it), which then replaces any folder of that name.
fn write_whole(
    runs: &Path,
    name: &str,
    fill: impl FnOnce(&Path) -> anyhow::Result<()>,
) -> anyhow::Result<PathBuf> {
    std::fs::create_dir_all(runs).with_context(|| format!("{}", runs.display()))?;
    let dir = runs.join(name);
    let scratch = runs.join(format!(".{name}.partial-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&scratch);
    std::fs::create_dir_all(&scratch).with_context(|| format!("{}", scratch.display()))?;
    if let Err(e) = fill(&scratch) {
        let _ = std::fs::remove_dir_all(&scratch);
        return Err(e.context(format!("writing the run folder {}", dir.display())));
    }
    if dir.exists() {
        std::fs::remove_dir_all(&dir).with_context(|| format!("replacing {}", dir.display()))?;
    }
    std::fs::rename(&scratch, &dir).with_context(|| format!("{}", dir.display()))?;
    Ok(dir)
}

/// Copies the run folder `from/<name>/` to `to/<name>/` (its plain files; whole or not at
/// all) where `from` has it and `to` does not; whether it copied.
pub fn copy_run_folder(from: &Path, to: &Path, name: &str) -> anyhow::Result<bool> {
    check_name(name)?;
    let src = from.join(name);
    if !src.is_dir() || to.join(name).exists() {
        return Ok(false);
    }
    write_whole(to, name, |scratch| {
        for entry in std::fs::read_dir(&src).with_context(|| format!("{}", src.display()))? {
            let path = entry?.path();
            if path.is_file() {
                let file = path.file_name().expect("a file's name");
                std::fs::copy(&path, scratch.join(file))
                    .with_context(|| format!("{}", path.display()))?;
            }
        }
        Ok(())
    })?;
    Ok(true)
}

/// Every run folder under `runs` (oldest first); a folder without a readable `run.json` is
/// skipped.
pub fn list_runs(runs: &Path) -> anyhow::Result<Vec<RunRecord>> {
    let mut out = Vec::new();
    for dir in folders_in(runs)? {
        let path = dir.join(RUN_FILE);
        if let Ok(text) = std::fs::read_to_string(&path)
            && let Ok(r) = serde_json::from_str::<RunRecord>(&text)
        {
            out.push(r);
        }
    }
    out.sort_by(|a, b| (a.finished_unix_s, &a.name).cmp(&(b.finished_unix_s, &b.name)));
    Ok(out)
}

/// The entries of `runs` (none where it does not exist).
pub(super) fn folders_in(runs: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let entries = match std::fs::read_dir(runs) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e).with_context(|| format!("{}", runs.display())),
    };
    entries
        .map(|e| Ok(e.with_context(|| format!("{}", runs.display()))?.path()))
        .collect()
}

/// A line chart (SVG) of one metric of the learner over its steps, one line per run
/// folder named in `names` under `runs`; an unknown run or a metric no run logged is an
/// error that names what there is.
pub fn plot_runs(runs: &Path, names: &[String], metric: &str) -> anyhow::Result<String> {
    let mut series = Vec::new();
    let mut seen = BTreeSet::new();
    for name in names {
        let path = runs.join(name).join(METRICS_FILE);
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("run '{name}': {}", path.display()))?;
        let mut points = Vec::new();
        for line in text.lines().filter(|l| !l.trim().is_empty()) {
            let row: serde_json::Map<String, Value> =
                serde_json::from_str(line).context("a metrics line is not a JSON object")?;
            seen.extend(row.keys().cloned());
            if let (Some(x), Some(y)) = (
                row.get("step").and_then(Value::as_f64),
                row.get(metric).and_then(Value::as_f64),
            ) {
                points.push((x, y));
            }
        }
        series.push((name.clone(), points));
    }
    if series.iter().all(|(_, p)| p.is_empty()) {
        seen.remove("step");
        anyhow::bail!(
            "no run logged '{metric}' (they logged: {})",
            seen.into_iter().collect::<Vec<_>>().join(", ")
        );
    }
    crate::charts::line_chart(metric, "step", metric, &series)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_stamps_match_the_calendar() {
        assert_eq!(utc_stamp(0), "19700101-000000");
        // 2000-02-29 12:34:56 (a leap day) and 2026-12-15 13:42:07.
        assert_eq!(utc_stamp(951_827_696), "20000229-123456");
        assert_eq!(utc_stamp(1_797_342_127), "20261215-134207");
        let at = UNIX_EPOCH + std::time::Duration::from_secs(0);
        let config = Path::new("experiments/quickstart.toml");
        let name = default_name(config, Method::Cobimo, 3, at);
        assert_eq!(name, "quickstart-s3-19700101-000000");
        let name = default_name(config, Method::Mopo, 3, at);
        assert_eq!(name, "quickstart-mopo-s3-19700101-000000");
    }

    #[test]
    fn a_default_name_never_takes_an_existing_folder() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(unused_name(dir.path(), "a".into()), "a");
        std::fs::create_dir(dir.path().join("a")).unwrap();
        std::fs::create_dir(dir.path().join("a-2")).unwrap();
        assert_eq!(unused_name(dir.path(), "a".into()), "a-3");
    }

    #[test]
    fn metrics_become_one_table_with_step_first() {
        let csv = jsonl_to_csv(
            "{\"loss\":1.5,\"step\":10}\n{\"step\":20,\"loss\":1.0,\"eval_score\":3.0}\n",
        )
        .unwrap();
        assert_eq!(csv, "step,eval_score,loss\n10,,1.5\n20,3.0,1.0\n");
        assert!(jsonl_to_csv("[1]\n").is_err());
    }
}
