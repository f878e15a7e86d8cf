//! Artifact keys: a framed blake3 over everything that determines an artifact's contents.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Deserializer, Serialize, Serializer};
use serde_json::Value;

use crate::error::{Result, StoreError};

/// Domain tag that opens every key's hash input, so keys never collide with other blake3 uses.
const DOMAIN: &[u8] = b"cobimo-store/artifact-key";

/// Version of what goes into a key. Bump it when the framing or the canonical form changes:
/// every old key then misses instead of being misread.
pub const KEY_VERSION: u32 = 1;

/// A 32-byte blake3 digest naming one artifact, written as 64 lower-case hex digits.
#[derive(Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Key([u8; 32]);

impl Key {
    pub fn as_bytes(&self) -> &[u8; 32] {
        &self.0
    }

    /// The first 12 hex digits, for logs and tables.
    pub fn short(&self) -> String {
        self.to_string()[..12].to_string()
    }
}

impl fmt::Display for Key {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for b in self.0 {
            write!(f, "{b:02x}")?;
        }
        Ok(())
    }
}

impl fmt::Debug for Key {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Key({})", self.short())
    }
}

impl FromStr for Key {
    type Err = StoreError;
    fn from_str(s: &str) -> Result<Self> {
        let bad = || StoreError::BadKey(s.to_string());
        if s.len() != 64 {
            return Err(bad());
        }
        let mut out = [0u8; 32];
        for (i, byte) in out.iter_mut().enumerate() {
            *byte = u8::from_str_radix(&s[2 * i..2 * i + 2], 16).map_err(|_| bad())?;
        }
        Ok(Key(out))
    }
}

impl Serialize for Key {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.serialize_str(&self.to_string())
    }
}

impl<'de> Deserialize<'de> for Key {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// What an artifact is made from: its kind, the schema version of its files, its config,
/// the keys of the artifacts it reads, and its seed. Two equal specs name the same artifact.
#[derive(Debug, Clone, PartialEq)]
pub struct Spec {
    pub kind: String,
    /// Version of the maker's output format; bump it when the same config would now give
    /// different files.
    pub schema: u32,
    pub config: Value,
    /// Sorted and deduplicated on construction, so input order never changes the key.
    pub inputs: Vec<Key>,
    pub seed: u64,
    /// Artifacts this one was made from that are not part of its key (a dataset is keyed by
    /// its content, yet came from a recipe): `gc` keeps them with it.
    pub made_from: Vec<Key>,
}

impl Spec {
    /// A spec from any serialisable config. Fields that do not change the result (log level,
    /// thread count, progress bars) must not be in `config`.
    pub fn new(kind: &str, schema: u32, config: &impl Serialize, seed: u64) -> Result<Self> {
        check_kind(kind)?;
        let config = serde_json::to_value(config).map_err(|e| StoreError::Config {
            kind: kind.to_string(),
            what: e.to_string(),
        })?;
        Ok(Spec {
            kind: kind.to_string(),
            schema,
            config,
            inputs: Vec::new(),
            seed,
            made_from: Vec::new(),
        })
    }

    /// Adds an input artifact.
    pub fn input(mut self, key: Key) -> Self {
        self.inputs.push(key);
        self.inputs.sort();
        self.inputs.dedup();
        self
    }

    /// Records an artifact this one was made from, outside the key.
    pub fn made_from(mut self, key: Key) -> Self {
        self.made_from.push(key);
        self.made_from.sort();
        self.made_from.dedup();
        self
    }

    /// The key: blake3 over the domain tag, key version, kind, schema, canonical config,
    /// sorted inputs and seed, each length-framed so no two field splits hash alike.
    pub fn key(&self) -> Key {
        let mut h = blake3::Hasher::new();
        frame(&mut h, DOMAIN);
        h.update(&KEY_VERSION.to_le_bytes());
        frame(&mut h, self.kind.as_bytes());
        h.update(&self.schema.to_le_bytes());
        frame(&mut h, canonical_json(&self.config).as_bytes());
        let mut inputs = self.inputs.clone();
        inputs.sort();
        inputs.dedup();
        h.update(&(inputs.len() as u64).to_le_bytes());
        for k in &inputs {
            h.update(k.as_bytes());
        }
        h.update(&self.seed.to_le_bytes());
        Key(*h.finalize().as_bytes())
    }
}

fn frame(h: &mut blake3::Hasher, bytes: &[u8]) {
    h.update(&(bytes.len() as u64).to_le_bytes());
    h.update(bytes);
}

pub(crate) fn check_kind(kind: &str) -> Result<()> {
    let ok = !kind.is_empty()
        && kind
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-')
        && !kind.starts_with('-');
    if ok {
        Ok(())
    } else {
        Err(StoreError::BadKind(kind.to_string()))
    }
}

/// Canonical JSON: object keys sorted bytewise, no whitespace, numbers as serde_json prints
/// them (integers exactly, floats in ryu's shortest round-trip form). Sorting is done here
/// rather than trusted to the map type, since a dependency may switch serde_json's map to
/// insertion order.
pub fn canonical_json(v: &Value) -> String {
    let mut out = String::new();
    write_canonical(v, &mut out);
    out
}

fn write_canonical(v: &Value, out: &mut String) {
    match v {
        Value::Object(map) => {
            let mut entries: Vec<_> = map.iter().collect();
            entries.sort_by(|a, b| a.0.as_bytes().cmp(b.0.as_bytes()));
            out.push('{');
            for (i, (k, v)) in entries.into_iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                out.push_str(&Value::String(k.clone()).to_string());
                out.push(':');
                write_canonical(v, out);
            }
            out.push('}');
        }
        Value::Array(items) => {
            out.push('[');
            for (i, v) in items.iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                write_canonical(v, out);
            }
            out.push(']');
        }
        other => out.push_str(&other.to_string()),
    }
}

/// A seed for one component derived from the run seed and a label ("dynamics/forward",
/// "rollout", …), so every random stream of a run is independent and reproducible.
/// blake3 of a domain tag, the seed and the label; the first 8 bytes, little-endian.
pub fn derive_seed(seed: u64, label: &str) -> u64 {
    let mut h = blake3::Hasher::new();
    frame(&mut h, b"cobimo/derive-seed");
    h.update(&seed.to_le_bytes());
    frame(&mut h, label.as_bytes());
    let bytes = h.finalize();
    u64::from_le_bytes(bytes.as_bytes()[..8].try_into().expect("8 bytes"))
}
