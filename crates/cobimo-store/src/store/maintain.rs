//! Keeping a store sound: `verify` re-hashes every file, `gc` removes what the kept keys
//! do not reach and what makers abandoned.

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::path::{Path, PathBuf};

use crate::error::{IoContext, Result, StoreError};
use crate::key::Key;
use crate::manifest::MANIFEST;

use super::files::*;
use super::*;

/// One problem `verify` found.
#[derive(Debug, Clone, PartialEq)]
pub struct Problem {
    pub path: PathBuf,
    pub what: String,
}

#[derive(Debug, Clone, Default)]
pub struct VerifyReport {
    pub artifacts: usize,
    pub files: usize,
    /// Learners' checkpoints checked against their hashes.
    pub checkpoints: usize,
    pub problems: Vec<Problem>,
}

#[derive(Debug, Clone, Default)]
pub struct GcReport {
    pub kept: Vec<(String, Key)>,
    pub removed: Vec<(String, Key)>,
    /// Abandoned temporary folders, trashed artifacts, folders without a manifest, and
    /// checkpoints whose policy is made (or, with kept keys, not kept).
    pub leftovers: Vec<PathBuf>,
    pub dry_run: bool,
    /// Whether kept keys were given (without them every artifact is kept).
    pub rooted: bool,
}

impl Store {
    /// Re-hashes every file of every artifact; each problem names its file.
    pub fn verify(&self) -> Result<VerifyReport> {
        let mut report = VerifyReport::default();
        for (kind, dir) in self.artifact_dirs()? {
            report.artifacts += 1;
            let manifest = match read_manifest(&dir) {
                Ok(m) => m,
                Err(e) => {
                    report.problems.push(Problem {
                        path: dir.join(MANIFEST),
                        what: match e {
                            StoreError::NoManifest { .. } => "no manifest.json: not an artifact (remade by the next run that needs it; `store gc` removes it)".into(),
                            e => e.to_string(),
                        },
                    });
                    continue;
                }
            };
            let expected_dir = dir
                .file_name()
                .map(|n| n.to_string_lossy() == manifest.key.to_string());
            if manifest.kind != kind || expected_dir != Some(true) {
                report.problems.push(Problem {
                    path: dir.join(MANIFEST),
                    what: format!(
                        "manifest names {}/{}, not this folder",
                        manifest.kind, manifest.key
                    ),
                });
            }
            report.files += manifest.files.len();
            report.problems.extend(file_problems(&dir, &manifest));
        }
        for (_, dir) in self.checkpoint_dirs()? {
            let Ok(name) = fs::read_to_string(dir.join("latest")) else {
                continue;
            };
            report.checkpoints += 1;
            let step = dir.join(name.trim());
            if let Err(what) = verify_checksums(&step) {
                report.problems.push(Problem {
                    path: step,
                    what: format!("checkpoint: {what} (the next run drops it and trains the learner from the start)"),
                });
            }
        }
        Ok(report)
    }

    /// Every checkpoint folder, with the policy key its name is.
    fn checkpoint_dirs(&self) -> Result<Vec<(Option<Key>, PathBuf)>> {
        let base = self.root.join(CHECKPOINTS);
        let mut out = Vec::new();
        if let Ok(entries) = fs::read_dir(&base) {
            for entry in entries {
                let path = entry.at(&base)?.path();
                if path.is_dir() {
                    let key = path.file_name().and_then(|n| n.to_str()?.parse().ok());
                    out.push((key, path));
                }
            }
        }
        out.sort();
        Ok(out)
    }

    /// Removes every artifact not reachable from `roots` through manifests' inputs, and
    /// abandoned temporary folders and trash. With `roots = None` only the leftovers go.
    pub fn gc(&self, roots: Option<&BTreeSet<Key>>, dry_run: bool) -> Result<GcReport> {
        let mut report = GcReport {
            dry_run,
            rooted: roots.is_some(),
            ..Default::default()
        };
        let mut made = BTreeSet::new();
        let mut live = BTreeSet::new();
        if let Some(roots) = roots {
            let mut by_key: BTreeMap<Key, (String, PathBuf, Vec<Key>)> = BTreeMap::new();
            for (kind, dir) in self.artifact_dirs()? {
                let Some(key) = dir
                    .file_name()
                    .and_then(|n| n.to_str()?.parse::<Key>().ok())
                else {
                    continue;
                };
                let Ok(m) = read_manifest(&dir) else {
                    continue;
                };
                let inputs = m.inputs.iter().chain(&m.made_from).copied().collect();
                by_key.insert(key, (kind, dir, inputs));
            }
            let mut stack: Vec<Key> = roots.iter().copied().collect();
            while let Some(k) = stack.pop() {
                if live.insert(k)
                    && let Some((_, _, inputs)) = by_key.get(&k)
                {
                    stack.extend(inputs.iter().copied());
                }
            }
            for (key, (kind, dir, _)) in by_key {
                if live.contains(&key) {
                    report.kept.push((kind, key));
                } else {
                    if !dry_run {
                        fs::remove_dir_all(&dir).at(&dir)?;
                    }
                    report.removed.push((kind, key));
                }
            }
        }
        for (_, dir) in self.artifact_dirs()? {
            match read_manifest(&dir) {
                Ok(m) => {
                    made.insert(m.key);
                }
                Err(StoreError::NoManifest { .. } | StoreError::Manifest { .. }) => {
                    if !dry_run {
                        fs::remove_dir_all(&dir).at(&dir)?;
                    }
                    report.leftovers.push(dir);
                }
                Err(_) => {}
            }
        }
        // A finished policy's checkpoints are left over; with kept keys, so are those of
        // policies not kept (a run resumed later starts its learner over).
        for (key, dir) in self.checkpoint_dirs()? {
            let orphan = match key {
                Some(k) => made.contains(&k) || (roots.is_some() && !live.contains(&k)),
                None => true,
            };
            if orphan {
                if !dry_run {
                    fs::remove_dir_all(&dir).at(&dir)?;
                }
                report.leftovers.push(dir);
            }
        }
        for sub in [TMP, TRASH] {
            let base = self.root.join(sub);
            for entry in fs::read_dir(&base).at(&base)? {
                let path = entry.at(&base)?.path();
                if sub == TRASH || tmp_is_abandoned(&path) {
                    if !dry_run {
                        fs::remove_dir_all(&path).at(&path)?;
                    }
                    report.leftovers.push(path);
                }
            }
        }
        Ok(report)
    }
}

/// A temporary folder is abandoned if its maker (same host) is no longer running, or if it
/// is older than a day.
pub(super) fn tmp_is_abandoned(path: &Path) -> bool {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    // <key12>-<host>-<pid>-<nanos>-<n>; the host may itself contain '-'.
    let parts: Vec<&str> = name.split('-').collect();
    if parts.len() >= 5 {
        let host = parts[1..parts.len() - 3].join("-");
        if host == hostname()
            && let Ok(pid) = parts[parts.len() - 3].parse::<u32>()
        {
            return pid != std::process::id() && !Path::new(&format!("/proc/{pid}")).exists();
        }
    }
    let age = fs::metadata(path)
        .and_then(|m| m.modified())
        .ok()
        .and_then(|t| t.elapsed().ok())
        .map(|d| d.as_secs());
    age.is_none_or(|a| a > STALE_TMP_SECS)
}
