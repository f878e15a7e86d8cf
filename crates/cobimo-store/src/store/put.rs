//! Atomic puts: a maker writes into a temporary folder that becomes the artifact by one
//! rename, and `get_or_make`, which waits on the key's lock and remakes a corrupted artifact.

use std::fs;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde_json::Value;

use crate::error::{IoContext, Result, StoreError};
use crate::key::{KEY_VERSION, Key, Spec, check_kind};
use crate::manifest::{MANIFEST, Manifest};

use super::files::*;
use super::*;

impl Store {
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
            made_from: spec.made_from.clone(),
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

    pub(super) fn lookup_or_quarantine(&self, dest: &Path) -> Result<Option<Artifact>> {
        match self.read_at(dest) {
            Ok(a) => Ok(a),
            Err(e) if e.is_damage() => {
                tracing::warn!("{e}; moving it aside and making it again");
                self.quarantine(dest)?;
                Ok(None)
            }
            Err(e) => Err(e),
        }
    }

    pub(super) fn quarantine(&self, dir: &Path) -> Result<()> {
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
}

/// A temporary folder that removes itself unless disarmed (after a successful rename),
/// so errors and panics in a maker leave nothing behind.
pub(super) struct TmpDir {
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
