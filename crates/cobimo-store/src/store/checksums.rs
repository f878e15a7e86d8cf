//! Folders outside the artifacts that must still be whole when read back (a learner's
//! checkpoints): a `checksums.json` of their files' blake3 hashes, written last and
//! checked before use and by `verify`.

use std::collections::BTreeMap;
use std::path::Path;

use crate::error::{Result, StoreError};

use super::files::{hash_file, write_atomic};

/// The file naming each checked file of a folder and its blake3 hash.
pub const CHECKSUMS_FILE: &str = "checksums.json";

/// Hashes `files` of `dir` into its `checksums.json` (atomically, after the files).
pub fn write_checksums(dir: &Path, files: &[&str]) -> Result<()> {
    let mut sums = BTreeMap::new();
    for f in files {
        let path = dir.join(f);
        let (hash, _) = hash_file(&path).map_err(|source| StoreError::Io { path, source })?;
        sums.insert(f.to_string(), hash);
    }
    let text = serde_json::to_string_pretty(&sums).expect("a map of strings serialises");
    write_atomic(&dir.join(CHECKSUMS_FILE), |w| {
        std::io::Write::write_all(w, text.as_bytes())
    })
}

/// Whether every file `checksums.json` names still has its hash; the reason where not.
pub fn verify_checksums(dir: &Path) -> std::result::Result<(), String> {
    let text = std::fs::read_to_string(dir.join(CHECKSUMS_FILE))
        .map_err(|e| format!("{CHECKSUMS_FILE}: {e}"))?;
    let sums: BTreeMap<String, String> =
        serde_json::from_str(&text).map_err(|e| format!("{CHECKSUMS_FILE}: {e}"))?;
    for (file, want) in &sums {
        let (got, _) = hash_file(&dir.join(file)).map_err(|e| format!("{file}: {e}"))?;
        if &got != want {
            return Err(format!("{file} does not match its hash"));
        }
    }
    Ok(())
}
