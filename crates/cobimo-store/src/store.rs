//! The store itself: atomic puts, verified gets, locking makers, verify and gc.

use std::collections::{BTreeMap, BTreeSet};
use std::fs::{self, File, OpenOptions};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use serde_json::Value;

use crate::error::{IoContext, Result, StoreError};
use crate::key::{KEY_VERSION, Key, Spec, check_kind};
use crate::manifest::{FileEntry, MANIFEST, Manifest};

const TMP: &str = ".tmp";
const LOCKS: &str = ".locks";
const TRASH: &str = ".trash";
/// A temporary folder this old is abandoned whoever made it (other hosts' pids can't be checked).
const STALE_TMP_SECS: u64 = 24 * 3600;

/// A content-addressed store rooted at one folder: `<root>/<kind>/<key>/`.
#[derive(Debug, Clone)]
pub struct Store {
    root: PathBuf,
}

/// An artifact read back from the store, its files verified against its manifest.
#[derive(Debug, Clone)]
pub struct Artifact {
    pub dir: PathBuf,
    pub manifest: Manifest,
}

impl Artifact {
    pub fn key(&self) -> Key {
        self.manifest.key
    }
    /// Path of one of its files.
    pub fn path(&self, file: &str) -> PathBuf {
        self.dir.join(file)
    }
}

/// Whether `get_or_make` found the artifact or made it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    Cached,
    Made,
}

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
    pub problems: Vec<Problem>,
}

#[derive(Debug, Clone, Default)]
pub struct GcReport {
    pub kept: Vec<(String, Key)>,
    pub removed: Vec<(String, Key)>,
    /// Abandoned temporary folders and trashed artifacts.
    pub leftovers: Vec<PathBuf>,
    pub dry_run: bool,
}

static TMP_COUNTER: AtomicU64 = AtomicU64::new(0);

impl Store {
    /// Opens (creating if needed) the store at `root`.
    pub fn open(root: impl Into<PathBuf>) -> Result<Self> {
        let root = root.into();
        for sub in [TMP, LOCKS, TRASH] {
            let p = root.join(sub);
            fs::create_dir_all(&p).at(&p)?;
        }
        Ok(Store { root })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    fn dir_of(&self, kind: &str, key: &Key) -> PathBuf {
        self.root.join(kind).join(key.to_string())
    }

    /// The artifact a spec names, if it is in the store. A corrupted artifact is an error
    /// naming the bad file; use `get_or_make` to have it moved aside and made again.
    pub fn lookup(&self, spec: &Spec) -> Result<Option<Artifact>> {
        self.read_at(&self.dir_of(&spec.kind, &spec.key()))
    }

    /// The artifact with this key, whatever its kind.
    pub fn get(&self, key: &Key) -> Result<Option<Artifact>> {
        for kind in self.kinds()? {
            let dir = self.dir_of(&kind, key);
            if dir.exists() {
                return self.read_at(&dir);
            }
        }
        Ok(None)
    }

    /// Kinds present in the store (folders not starting with '.').
    pub fn kinds(&self) -> Result<Vec<String>> {
        let mut kinds = Vec::new();
        for entry in fs::read_dir(&self.root).at(&self.root)? {
            let entry = entry.at(&self.root)?;
            let name = entry.file_name().to_string_lossy().to_string();
            if entry.path().is_dir() && check_kind(&name).is_ok() {
                kinds.push(name);
            }
        }
        kinds.sort();
        Ok(kinds)
    }

    /// Every artifact's manifest (unverified, for listing), sorted by kind then time.
    pub fn list(&self) -> Result<Vec<Manifest>> {
        let mut out = Vec::new();
        for (_, dir) in self.artifact_dirs()? {
            if let Ok(m) = read_manifest(&dir) {
                out.push(m);
            }
        }
        out.sort_by(|a, b| (&a.kind, a.created_unix_s).cmp(&(&b.kind, b.created_unix_s)));
        Ok(out)
    }

    fn artifact_dirs(&self) -> Result<Vec<(String, PathBuf)>> {
        let mut out = Vec::new();
        for kind in self.kinds()? {
            let kdir = self.root.join(&kind);
            for entry in fs::read_dir(&kdir).at(&kdir)? {
                let entry = entry.at(&kdir)?;
                if entry.path().is_dir() {
                    out.push((kind.clone(), entry.path()));
                }
            }
        }
        out.sort();
        Ok(out)
    }

    fn read_at(&self, dir: &Path) -> Result<Option<Artifact>> {
        if !dir.exists() {
            return Ok(None);
        }
        let manifest = read_manifest(dir)?;
        check_files(dir, &manifest)?;
        Ok(Some(Artifact {
            dir: dir.to_path_buf(),
            manifest,
        }))
    }

    /// Makes an artifact: `make` fills a fresh temporary folder inside the store and returns
    /// its metrics; the folder is hashed, given its manifest, synced and renamed into place.
    /// A crash or an error leaves nothing under the real key. If another writer got there
    /// first, its artifact is returned and ours discarded: both writers succeed.
    pub fn put<E>(
        &self,
        spec: &Spec,
        make: impl FnOnce(&Path) -> std::result::Result<Value, E>,
    ) -> Result<Artifact>
    where
        E: Into<Box<dyn std::error::Error + Send + Sync>>,
    {
        check_kind(&spec.kind)?;
        let key = spec.key();
        let started = Instant::now();
        let tmp = TmpDir::create(&self.root.join(TMP), &key)?;
        let metrics = make(tmp.path()).map_err(|e| StoreError::Make {
            kind: spec.kind.clone(),
            source: e.into(),
        })?;
        if tmp.path().join(MANIFEST).exists() {
            return Err(StoreError::Make {
                kind: spec.kind.clone(),
                source: format!("the maker wrote its own {MANIFEST}").into(),
            });
        }
        let files = hash_tree(tmp.path())?;
        let manifest = Manifest {
            kind: spec.kind.clone(),
            key,
            key_version: KEY_VERSION,
            schema: spec.schema,
            config: spec.config.clone(),
            inputs: spec.inputs.clone(),
            seed: spec.seed,
            files,
            crate_version: env!("CARGO_PKG_VERSION").to_string(),
            created_unix_s: unix_now(),
            wall_time_s: started.elapsed().as_secs_f64(),
            metrics,
        };
        let mpath = tmp.path().join(MANIFEST);
        let text = serde_json::to_string_pretty(&manifest).expect("manifest serialises");
        write_synced(&mpath, text.as_bytes())?;
        sync_dir(tmp.path())?;

        let kind_dir = self.root.join(&spec.kind);
        fs::create_dir_all(&kind_dir).at(&kind_dir)?;
        let dest = kind_dir.join(key.to_string());
        for attempt in 0..2 {
            match fs::rename(tmp.path(), &dest) {
                Ok(()) => {
                    tmp.disarm();
                    sync_dir(&kind_dir)?;
                    return Ok(Artifact {
                        dir: dest,
                        manifest,
                    });
                }
                Err(_) if dest.exists() => match self.read_at(&dest) {
                    // Someone else finished the same artifact first: theirs is as good as ours.
                    Ok(Some(a)) => return Ok(a),
                    Ok(None) => continue,
                    Err(e) if attempt == 0 => {
                        tracing::warn!("replacing a corrupted artifact: {e}");
                        self.quarantine(&dest)?;
                    }
                    Err(e) => return Err(e),
                },
                Err(e) => return Err(e).at(&dest),
            }
        }
        Err(StoreError::Corrupt {
            key: key.to_string(),
            path: dest,
            what: "kept reappearing corrupted while being replaced".into(),
        })
    }

    /// Returns the artifact a spec names, making it if it is missing. Concurrent callers
    /// (threads or processes) wait on a lock file, so an artifact is made once. A corrupted
    /// artifact is a miss: it is moved to `.trash/` with a warning and made again.
    pub fn get_or_make<E>(
        &self,
        spec: &Spec,
        make: impl FnOnce(&Path) -> std::result::Result<Value, E>,
    ) -> Result<(Artifact, Outcome)>
    where
        E: Into<Box<dyn std::error::Error + Send + Sync>>,
    {
        let key = spec.key();
        let dest = self.dir_of(&spec.kind, &key);
        if let Some(a) = self.lookup_or_quarantine(&dest)? {
            return Ok((a, Outcome::Cached));
        }
        let _lock = self.lock(&key)?;
        if let Some(a) = self.lookup_or_quarantine(&dest)? {
            return Ok((a, Outcome::Cached));
        }
        let a = self.put(spec, make)?;
        Ok((a, Outcome::Made))
    }

    fn lookup_or_quarantine(&self, dest: &Path) -> Result<Option<Artifact>> {
        match self.read_at(dest) {
            Ok(a) => Ok(a),
            Err(e @ (StoreError::Corrupt { .. } | StoreError::Manifest { .. })) => {
                tracing::warn!("{e}; moving it aside and making it again");
                self.quarantine(dest)?;
                Ok(None)
            }
            Err(e) => Err(e),
        }
    }

    /// Takes the per-key lock, blocking until any other holder is done. The lock is an OS
    /// file lock (released by the kernel if the holder dies) on a file that also records its
    /// owner for people looking at a stuck sweep.
    pub fn lock(&self, key: &Key) -> Result<KeyLock> {
        let path = self.root.join(LOCKS).join(format!("{key}.lock"));
        let mut file = OpenOptions::new()
            .create(true)
            .truncate(false)
            .read(true)
            .write(true)
            .open(&path)
            .at(&path)?;
        file.lock().at(&path)?;
        let owner = format!(
            "pid {} on {} since {}\n",
            std::process::id(),
            hostname(),
            unix_now()
        );
        file.set_len(0).at(&path)?;
        file.write_all(owner.as_bytes()).at(&path)?;
        Ok(KeyLock { _file: file })
    }

    fn quarantine(&self, dir: &Path) -> Result<()> {
        let name = dir
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default();
        let to = self
            .root
            .join(TRASH)
            .join(format!("{name}-{}", unique_suffix()));
        match fs::rename(dir, &to) {
            Ok(()) => Ok(()),
            Err(_) if !dir.exists() => Ok(()),
            Err(e) => Err(e).at(dir),
        }
    }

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
                        what: e.to_string(),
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
        Ok(report)
    }

    /// Removes every artifact not reachable from `roots` through manifests' inputs, and
    /// abandoned temporary folders and trash. With `roots = None` only the leftovers go.
    pub fn gc(&self, roots: Option<&BTreeSet<Key>>, dry_run: bool) -> Result<GcReport> {
        let mut report = GcReport {
            dry_run,
            ..Default::default()
        };
        if let Some(roots) = roots {
            let mut by_key: BTreeMap<Key, (String, PathBuf, Vec<Key>)> = BTreeMap::new();
            for (kind, dir) in self.artifact_dirs()? {
                let Some(key) = dir
                    .file_name()
                    .and_then(|n| n.to_str()?.parse::<Key>().ok())
                else {
                    continue;
                };
                let inputs = read_manifest(&dir).map(|m| m.inputs).unwrap_or_default();
                by_key.insert(key, (kind, dir, inputs));
            }
            let mut live = BTreeSet::new();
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

/// Held while making an artifact; dropping it releases the lock.
#[derive(Debug)]
pub struct KeyLock {
    _file: File,
}

/// A temporary folder that removes itself unless disarmed (after a successful rename),
/// so errors and panics in a maker leave nothing behind.
struct TmpDir {
    path: PathBuf,
    armed: std::cell::Cell<bool>,
}

impl TmpDir {
    fn create(base: &Path, key: &Key) -> Result<Self> {
        let path = base.join(format!(
            "{}-{}-{}",
            key.short(),
            hostname(),
            unique_suffix()
        ));
        fs::create_dir_all(&path).at(&path)?;
        Ok(TmpDir {
            path,
            armed: std::cell::Cell::new(true),
        })
    }
    fn path(&self) -> &Path {
        &self.path
    }
    fn disarm(&self) {
        self.armed.set(false);
    }
}

impl Drop for TmpDir {
    fn drop(&mut self) {
        if self.armed.get() {
            let _ = fs::remove_dir_all(&self.path);
        }
    }
}

/// `pid-nanos-counter`: unique within a host.
fn unique_suffix() -> String {
    let nanos = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    let n = TMP_COUNTER.fetch_add(1, Ordering::Relaxed);
    format!("{}-{nanos}-{n}", std::process::id())
}

/// A temporary folder is abandoned if its maker (same host) is no longer running, or if it
/// is older than a day.
fn tmp_is_abandoned(path: &Path) -> bool {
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

fn hostname() -> String {
    fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|s| s.trim().replace(['/', ' '], "_"))
        .unwrap_or_else(|_| "localhost".into())
}

fn unix_now() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}

fn read_manifest(dir: &Path) -> Result<Manifest> {
    let path = dir.join(MANIFEST);
    let text = fs::read_to_string(&path).at(&path)?;
    serde_json::from_str(&text).map_err(|source| StoreError::Manifest { path, source })
}

fn check_files(dir: &Path, m: &Manifest) -> Result<()> {
    match file_problems(dir, m).into_iter().next() {
        None => Ok(()),
        Some(p) => Err(StoreError::Corrupt {
            key: m.key.to_string(),
            path: p.path,
            what: p.what,
        }),
    }
}

fn file_problems(dir: &Path, m: &Manifest) -> Vec<Problem> {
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

fn hash_file(path: &Path) -> std::io::Result<(String, u64)> {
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
fn list_tree(dir: &Path) -> Result<Vec<String>> {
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
fn hash_tree(dir: &Path) -> Result<BTreeMap<String, FileEntry>> {
    let mut files = BTreeMap::new();
    for rel in list_tree(dir)? {
        let path = dir.join(&rel);
        File::open(&path).and_then(|f| f.sync_all()).at(&path)?;
        let (blake3, bytes) = hash_file(&path).at(&path)?;
        files.insert(rel, FileEntry { blake3, bytes });
    }
    Ok(files)
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = File::create(path).at(path)?;
    f.write_all(bytes).at(path)?;
    f.sync_all().at(path)
}

fn sync_dir(dir: &Path) -> Result<()> {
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
