//! `manifest.json`: what an artifact is, what it was made from and what its files hash to.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::key::Key;

/// Name of the manifest inside every artifact folder.
pub const MANIFEST: &str = "manifest.json";

/// One file of an artifact.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileEntry {
    /// blake3 of the file's bytes, hex.
    pub blake3: String,
    pub bytes: u64,
}

/// The manifest written beside an artifact's files.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub kind: String,
    pub key: Key,
    pub key_version: u32,
    pub schema: u32,
    pub config: Value,
    pub inputs: Vec<Key>,
    /// What it was made from outside its key (see `Spec::made_from`); `gc` keeps these too.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub made_from: Vec<Key>,
    pub seed: u64,
    /// Relative paths ('/'-separated) to their hashes.
    pub files: BTreeMap<String, FileEntry>,
    /// Version of the crate that made it (the maker passes its own).
    pub crate_version: String,
    pub created_unix_s: u64,
    pub wall_time_s: f64,
    /// Whatever the maker reports about its making: losses, counts, statistics.
    pub metrics: Value,
}
