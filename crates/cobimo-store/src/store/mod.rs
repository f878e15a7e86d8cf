//! The store itself: `<root>/<kind>/<key>/` folders, read back verified. Here: opening,
//! reading and listing; `put.rs` atomic puts and `get_or_make`; `lock.rs` the makers'
//! locks; `maintain.rs` verify and gc; `files.rs` hashing and durable writes.

mod checksums;
mod files;
mod lock;
mod maintain;
mod put;

pub use checksums::{CHECKSUMS_FILE, verify_checksums, write_checksums};
pub use files::write_atomic;
pub use lock::KeyLock;
pub use maintain::{GcReport, Problem, VerifyReport};

use std::fs;
use std::path::{Path, PathBuf};

use crate::error::{IoContext, Result};
use crate::key::{Key, Spec, check_kind};
use crate::manifest::Manifest;

use files::*;

const TMP: &str = ".tmp";
const LOCKS: &str = ".locks";
const TRASH: &str = ".trash";
/// Learners' checkpoints, one folder per policy key: `<root>/.checkpoints/<key>/`.
const CHECKPOINTS: &str = ".checkpoints";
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

    /// The checkpoint folder of the policy with this key (made by its learner as needed).
    pub fn checkpoint_dir(&self, key: &Key) -> PathBuf {
        self.root.join(CHECKPOINTS).join(key.to_string())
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

    /// Folders under a kind that are no artifact: no manifest, or one that does not parse
    /// (an interrupted copy, a deleted manifest). The next maker of the key moves one aside
    /// and makes the artifact again; `gc` removes them.
    pub fn strays(&self) -> Result<Vec<PathBuf>> {
        Ok(self
            .artifact_dirs()?
            .into_iter()
            .filter(|(_, dir)| read_manifest(dir).is_err())
            .map(|(_, dir)| dir)
            .collect())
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
        // The folder is <kind>/<key>: a manifest naming another is not this artifact's.
        let name = |p: Option<&Path>| {
            p.and_then(Path::file_name)
                .map(|n| n.to_string_lossy().to_string())
        };
        let (kind, key) = (name(dir.parent()), name(Some(dir)));
        if key.as_deref() != Some(manifest.key.to_string().as_str())
            || kind.as_deref() != Some(manifest.kind.as_str())
        {
            return Err(crate::error::StoreError::Corrupt {
                key: key.unwrap_or_default(),
                path: dir.join(crate::manifest::MANIFEST),
                what: format!(
                    "the manifest names {}/{}, not this folder",
                    manifest.kind, manifest.key
                ),
            });
        }
        check_files(dir, &manifest)?;
        Ok(Some(Artifact {
            dir: dir.to_path_buf(),
            manifest,
        }))
    }
}
