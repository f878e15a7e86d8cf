//! One maker per key: an advisory file lock under `.locks/`.

use std::fs::{File, OpenOptions};
use std::io::Write;

use crate::error::{IoContext, Result};
use crate::key::Key;

use super::files::*;
use super::*;

impl Store {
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
}

/// Held while making an artifact; dropping it releases the lock.
#[derive(Debug)]
pub struct KeyLock {
    _file: File,
}
