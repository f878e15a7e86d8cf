//! Files under an artifact: its manifest read and checked, hashing, durable writes.

use std::collections::BTreeMap;
use std::fs::{self, File};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{SystemTime, UNIX_EPOCH};

use crate::error::{IoContext, Result, StoreError};
use crate::manifest::{FileEntry, MANIFEST, Manifest};

use super::maintain::Problem;

pub(super) fn read_manifest(dir: &Path) -> Result<Manifest> {
    let path = dir.join(MANIFEST);
    if !path.exists() && dir.is_dir() {
        return Err(StoreError::NoManifest {
            path: dir.to_path_buf(),
        });
    }
    // Bytes, not text: a manifest that is no longer UTF-8 is damage, not an I/O failure.
    let bytes = fs::read(&path).at(&path)?;
    serde_json::from_slice(&bytes).map_err(|source| StoreError::Manifest { path, source })
}

pub(super) fn check_files(dir: &Path, m: &Manifest) -> Result<()> {
    match file_problems(dir, m).into_iter().next() {
        None => Ok(()),
        Some(p) => Err(StoreError::Corrupt {
            key: m.key.to_string(),
            path: p.path,
            what: p.what,
        }),
    }
}

pub(super) fn hash_file(path: &Path) -> std::io::Result<(String, u64)> {
    let mut f = File::open(path)?;
    let mut h = blake3::Hasher::new();
    let mut buf = vec![0u8; 1 << 16];
    let mut total = 0u64;
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        total += n as u64;
        h.update(&buf[..n]);
    }
    Ok((h.finalize().to_hex().to_string(), total))
}

/// Relative '/'-separated paths of every regular file below `dir`.
pub(super) fn list_tree(dir: &Path) -> Result<Vec<String>> {
    let mut out = Vec::new();
    let mut stack = vec![PathBuf::new()];
    while let Some(rel) = stack.pop() {
        let abs = dir.join(&rel);
        for entry in fs::read_dir(&abs).at(&abs)? {
            let entry = entry.at(&abs)?;
            let child = rel.join(entry.file_name());
            let ft = entry.file_type().at(entry.path())?;
            if ft.is_dir() {
                stack.push(child);
            } else {
                out.push(child.to_string_lossy().replace('\\', "/"));
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Hashes and fsyncs every file the maker wrote.
pub(super) fn hash_tree(dir: &Path) -> Result<BTreeMap<String, FileEntry>> {
    let mut files = BTreeMap::new();
    for rel in list_tree(dir)? {
        let path = dir.join(&rel);
        File::open(&path).and_then(|f| f.sync_all()).at(&path)?;
        let (blake3, bytes) = hash_file(&path).at(&path)?;
        files.insert(rel, FileEntry { blake3, bytes });
    }
    Ok(files)
}

pub(super) fn write_synced(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = File::create(path).at(path)?;
    f.write_all(bytes).at(path)?;
    f.sync_all().at(path)
}

pub(super) fn sync_dir(dir: &Path) -> Result<()> {
    File::open(dir).and_then(|f| f.sync_all()).at(dir)
}

/// Writes a file atomically: to a temporary sibling, synced, then renamed over `path`, so a
/// reader never sees half a file and a crash leaves the old one (or none).
pub fn write_atomic(
    path: &Path,
    write: impl FnOnce(&mut File) -> std::io::Result<()>,
) -> Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp-{}", unique_suffix()));
    let result = (|| {
        let mut f = File::create(&tmp).at(&tmp)?;
        write(&mut f).at(&tmp)?;
        f.sync_all().at(&tmp)?;
        fs::rename(&tmp, path).at(path)
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

pub(super) static TMP_COUNTER: AtomicU64 = AtomicU64::new(0);

pub(super) fn file_problems(dir: &Path, m: &Manifest) -> Vec<Problem> {
    let mut problems = Vec::new();
    for (name, entry) in &m.files {
        let path = dir.join(name);
        match hash_file(&path) {
            Ok((hash, bytes)) if hash == entry.blake3 && bytes == entry.bytes => {}
            Ok((_, bytes)) => problems.push(Problem {
                path,
                what: format!(
                    "content does not match its manifest ({bytes} bytes, manifest says {})",
                    entry.bytes
                ),
            }),
            Err(e) => problems.push(Problem {
                path,
                what: format!("cannot be read: {e}"),
            }),
        }
    }
    if let Ok(found) = list_tree(dir) {
        for rel in found {
            if rel != MANIFEST && !m.files.contains_key(&rel) {
                problems.push(Problem {
                    path: dir.join(&rel),
                    what: "not listed in the manifest".into(),
                });
            }
        }
    }
    problems
}

/// `pid-nanos-counter`: unique within a host.
pub(super) fn unique_suffix() -> String {
    let nanos = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    let n = TMP_COUNTER.fetch_add(1, Ordering::Relaxed);
    format!("{}-{nanos}-{n}", std::process::id())
}

pub(super) fn hostname() -> String {
    fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|s| s.trim().replace(['/', ' '], "_"))
        .unwrap_or_else(|_| "localhost".into())
}

pub(super) fn unix_now() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}
