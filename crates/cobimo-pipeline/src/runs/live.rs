//! The live view of a run folder: [`LiveFolder`] fills `runs/<name>/` line by line while
//! the learner trains, holding the folder's lock file so that `runs ls` tells a run still
//! training ([`list_unfinished`]) from one that stopped, and a resumed run finds the
//! folder its stopped run left ([`stopped_folder_of`]).

use std::path::{Path, PathBuf};
use std::time::UNIX_EPOCH;

use anyhow::Context;
use serde::Serialize;
use serde_json::Value;

use super::{METRICS_FILE, RUN_FILE, events_file_name, folders_in, unix_now};

/// A run folder filled while the learner trains: each metrics line is appended to
/// `metrics.jsonl` and, as a TensorBoard event stamped with the time it came, to the
/// folder's event file, so `tensorboard --logdir runs` follows the run as it goes. The
/// folder is made at the first line; until [`write_run_folder`](super::write_run_folder) completes it, it has no
/// `run.json`, so `runs ls` leaves it out (a failed run leaves it so, with its curves up to
/// the failure).
pub struct LiveFolder {
    dir: PathBuf,
    files: Option<LiveFiles>,
    /// The policy the run trains, recorded in the folder so that a resumed run finds it.
    policy: Option<String>,
}

struct LiveFiles {
    jsonl: std::fs::File,
    events: std::fs::File,
    events_path: PathBuf,
    /// Held locked while this process trains: the kernel lets go when it ends, however it
    /// ends, so a locked file means the run is alive.
    _lock: std::fs::File,
}

/// The lock file of a live run folder.
const LIVE_LOCK: &str = "live.lock";
/// What a live run folder records of its run: `{"policy": key}`.
const LIVE_FILE: &str = "live.json";

/// Whether the run that fills `dir` is still alive (it holds the folder's lock).
fn is_training(dir: &Path) -> bool {
    let Ok(file) = std::fs::File::open(dir.join(LIVE_LOCK)) else {
        return false;
    };
    matches!(file.try_lock(), Err(std::fs::TryLockError::WouldBlock))
}

impl LiveFolder {
    /// The live view of `runs/<name>/`. A folder there without `run.json`, what a run that
    /// did not end leaves, is cleared for it; a finished run's folder is kept until this
    /// run ends and replaces it, so there is no live view then (none is returned).
    pub fn unless_finished(runs: &Path, name: &str) -> anyhow::Result<Option<LiveFolder>> {
        let dir = runs.join(name);
        if dir.join(RUN_FILE).exists() {
            return Ok(None);
        }
        if is_training(&dir) {
            anyhow::bail!(
                "{}: a run of that name is still training; give this one another --name",
                dir.display()
            );
        }
        if dir.exists() {
            std::fs::remove_dir_all(&dir).with_context(|| format!("clearing {}", dir.display()))?;
        }
        Ok(Some(LiveFolder {
            dir,
            files: None,
            policy: None,
        }))
    }

    /// Whether the folder has been made (at the first line).
    pub fn started(&self) -> bool {
        self.files.is_some()
    }

    /// The key of the policy the run trains, recorded in the folder when it is made:
    /// [`stopped_folder_of`] finds the folder by it when the run is resumed.
    pub fn record_policy(&mut self, key: String) {
        self.policy = Some(key);
    }

    /// Appends one metrics line to both files (made, with the folder, at the first line).
    pub fn push(&mut self, line: &Value) -> anyhow::Result<()> {
        use std::io::Write;
        let record = crate::tensorboard::line_record(line, unix_now())?;
        let dir = &self.dir;
        let files = match &mut self.files {
            Some(f) => f,
            None => {
                if let Some(parent) = dir.parent() {
                    std::fs::create_dir_all(parent)
                        .with_context(|| format!("{}", parent.display()))?;
                }
                std::fs::create_dir(dir).with_context(|| format!("{}", dir.display()))?;
                let lock_path = dir.join(LIVE_LOCK);
                let lock = std::fs::File::create(&lock_path)
                    .with_context(|| format!("{}", lock_path.display()))?;
                lock.try_lock()
                    .with_context(|| format!("locking {}", lock_path.display()))?;
                if let Some(key) = &self.policy {
                    let path = dir.join(LIVE_FILE);
                    std::fs::write(&path, serde_json::json!({ "policy": key }).to_string())
                        .with_context(|| format!("{}", path.display()))?;
                }
                let now = unix_now();
                let events_path = dir.join(events_file_name(now));
                let mut events = std::fs::File::create(&events_path)
                    .with_context(|| format!("{}", events_path.display()))?;
                events
                    .write_all(&crate::tensorboard::version_record(now))
                    .with_context(|| format!("{}", events_path.display()))?;
                let jsonl_path = dir.join(METRICS_FILE);
                let jsonl = std::fs::File::create(&jsonl_path)
                    .with_context(|| format!("{}", jsonl_path.display()))?;
                self.files.insert(LiveFiles {
                    jsonl,
                    events,
                    events_path,
                    _lock: lock,
                })
            }
        };
        writeln!(files.jsonl, "{line}").with_context(|| format!("{}", dir.display()))?;
        files
            .events
            .write_all(&record)
            .with_context(|| format!("{}", files.events_path.display()))?;
        Ok(())
    }

    /// The event file written so far, if any line came.
    pub fn events_file(&self) -> Option<&Path> {
        self.files.as_ref().map(|f| f.events_path.as_path())
    }
}

/// The name of the folder a stopped run of `policy` left under `runs` (no `run.json`, no
/// live process; the latest of them if several), for its resumed run to continue.
pub fn stopped_folder_of(runs: &Path, policy: &str) -> anyhow::Result<Option<String>> {
    let mut found: Option<(std::time::SystemTime, String)> = None;
    for dir in folders_in(runs)? {
        let Ok(text) = std::fs::read_to_string(dir.join(LIVE_FILE)) else {
            continue;
        };
        let recorded: Value = serde_json::from_str(&text).unwrap_or(Value::Null);
        if recorded["policy"] != policy || dir.join(RUN_FILE).exists() || is_training(&dir) {
            continue;
        }
        let modified = std::fs::metadata(dir.join(LIVE_FILE))
            .and_then(|m| m.modified())
            .unwrap_or(UNIX_EPOCH);
        let name = dir
            .file_name()
            .map_or(String::new(), |n| n.to_string_lossy().into());
        if found.as_ref().is_none_or(|(t, _)| modified > *t) {
            found = Some((modified, name));
        }
    }
    Ok(found.map(|(_, name)| name))
}

/// A run folder without `run.json`: a run still training, or one that stopped before its
/// end; what its live view holds so far.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct UnfinishedRun {
    pub name: String,
    /// The last metrics line's step.
    pub step: u64,
    /// The last evaluation's normalised score (its return where the task has none).
    pub eval_figure: Option<f64>,
    /// When its metrics last grew (seconds since the epoch).
    pub updated_unix_s: u64,
    /// Whether its process is alive (holds the folder's lock); else it stopped before
    /// its end (killed, or failed).
    pub training: bool,
}

/// Every run folder under `runs` that has metrics but no `run.json`, by name.
pub fn list_unfinished(runs: &Path) -> anyhow::Result<Vec<UnfinishedRun>> {
    let mut out = Vec::new();
    for dir in folders_in(runs)? {
        let metrics = dir.join(METRICS_FILE);
        // Hidden folders are the scratch of a folder being written whole.
        let hidden = dir
            .file_name()
            .is_some_and(|n| n.to_string_lossy().starts_with('.'));
        if hidden || dir.join(RUN_FILE).exists() || !metrics.is_file() {
            continue;
        }
        let text = std::fs::read_to_string(&metrics).unwrap_or_default();
        let lines: Vec<Value> = text
            .lines()
            .filter_map(|l| serde_json::from_str(l).ok())
            .collect();
        let updated = std::fs::metadata(&metrics)
            .and_then(|m| m.modified())
            .ok()
            .and_then(|t| t.duration_since(UNIX_EPOCH).ok())
            .map_or(0, |d| d.as_secs());
        out.push(UnfinishedRun {
            name: dir
                .file_name()
                .map_or(String::new(), |n| n.to_string_lossy().into()),
            step: lines.last().and_then(|l| l["step"].as_u64()).unwrap_or(0),
            eval_figure: lines.iter().rev().find_map(|l| l["eval_figure"].as_f64()),
            updated_unix_s: updated,
            training: is_training(&dir),
        });
    }
    out.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_live_folder_appears_at_the_first_line_and_keeps_every_line() {
        let dir = tempfile::tempdir().unwrap();
        let runs = dir.path().join("runs");
        std::fs::create_dir_all(runs.join("finished")).unwrap();
        std::fs::write(runs.join("finished").join(RUN_FILE), "{}").unwrap();
        assert!(
            LiveFolder::unless_finished(&runs, "finished")
                .unwrap()
                .is_none()
        );
        // What a killed run left is cleared; the folder comes back with the first line.
        std::fs::create_dir_all(runs.join("new")).unwrap();
        std::fs::write(runs.join("new").join(METRICS_FILE), "{\"step\":99}\n").unwrap();
        let mut live = LiveFolder::unless_finished(&runs, "new").unwrap().unwrap();
        live.record_policy("k1".into());
        assert!(!runs.join("new").exists() && live.events_file().is_none());
        let lines = [
            serde_json::json!({ "step": 10, "critic_loss": 1.5 }),
            serde_json::json!({ "step": 20, "critic_loss": 1.0, "eval_score": 3.0 }),
        ];
        for l in &lines {
            live.push(l).unwrap();
        }
        let text = std::fs::read_to_string(runs.join("new").join(METRICS_FILE)).unwrap();
        let kept: Vec<Value> = text
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(kept, lines);
        let events = live.events_file().unwrap();
        let name = events.file_name().unwrap().to_str().unwrap();
        assert!(
            name.starts_with(crate::tensorboard::EVENTS_PREFIX),
            "{name}"
        );
        // The version record, then one record per line, each framed as TFRecord.
        let bytes = std::fs::read(events).unwrap();
        let mut at = 0;
        let mut records = 0;
        while at < bytes.len() {
            let len = u64::from_le_bytes(bytes[at..at + 8].try_into().unwrap()) as usize;
            let data = &bytes[at + 12..at + 12 + len];
            let crc = u32::from_le_bytes(bytes[at + 12 + len..at + 16 + len].try_into().unwrap());
            assert_eq!(crc, crate::tensorboard::masked_crc(data));
            at += 16 + len;
            records += 1;
        }
        assert_eq!((at, records), (bytes.len(), 3));
        assert!(
            live.push(&serde_json::json!([1])).is_err(),
            "a line is an object"
        );
        // While it trains, the folder is listed as training and no run takes its name;
        // once its process lets go, it is a stopped run, cleared for the next.
        let listed = |runs: &Path| list_unfinished(runs).unwrap()[0].training;
        assert!(listed(&runs));
        let e = LiveFolder::unless_finished(&runs, "new").err().unwrap();
        assert!(e.to_string().contains("still training"), "{e}");
        assert!(runs.join("new").join(METRICS_FILE).exists());
        assert_eq!(
            stopped_folder_of(&runs, "k1").unwrap(),
            None,
            "still training"
        );
        drop(live);
        assert!(!listed(&runs));
        // Stopped, the folder is found by its policy's key, and by no other.
        assert_eq!(
            stopped_folder_of(&runs, "k1").unwrap().as_deref(),
            Some("new")
        );
        assert_eq!(stopped_folder_of(&runs, "k2").unwrap(), None);
        assert!(LiveFolder::unless_finished(&runs, "new").unwrap().is_some());
        assert!(!runs.join("new").exists());
    }

    #[test]
    fn unfinished_folders_give_their_last_step_and_evaluation() {
        let dir = tempfile::tempdir().unwrap();
        let mk = |name: &str, metrics: &str, finished: bool| {
            let d = dir.path().join(name);
            std::fs::create_dir_all(&d).unwrap();
            std::fs::write(d.join(METRICS_FILE), metrics).unwrap();
            if finished {
                std::fs::write(d.join(RUN_FILE), "{}").unwrap();
            }
        };
        mk(
            "b",
            "{\"step\":10,\"eval_figure\":2.5}\n{\"step\":20,\"eval_figure\":1.5}\n{\"step\":30}\n",
            false,
        );
        mk("a", "{\"step\":5}\n", false);
        mk("done", "{\"step\":5}\n", true);
        mk(".b.partial-1", "{\"step\":5}\n", false);
        let u = list_unfinished(dir.path()).unwrap();
        let got: Vec<(&str, u64, Option<f64>)> = u
            .iter()
            .map(|r| (r.name.as_str(), r.step, r.eval_figure))
            .collect();
        assert_eq!(got, [("a", 5, None), ("b", 30, Some(1.5))]);
        assert!(
            list_unfinished(&dir.path().join("none"))
                .unwrap()
                .is_empty()
        );
    }
}
