//! # cobimo-store
//!
//! A content-addressed artifact store. Every expensive thing cobimo makes (a dataset, a
//! trained ensemble, a CVAE, a rollout buffer, a policy) is an artifact: a folder
//! `<root>/<kind>/<key>/` with its files and a `manifest.json`. The key is a blake3 hash of
//! what determines the contents ([`Spec`]: kind, schema version, canonical config, input
//! keys, seed), so an ablation or a new k1/k2 finds everything upstream already made.
//!
//! - [`Store::put`] fills a temporary folder inside the store and renames it into place:
//!   a crash never leaves half an artifact under a real key, and two writers of one key
//!   both succeed.
//! - [`Store::get`] / [`Store::lookup`] re-hash every file; a mismatch is an error that
//!   names the file.
//! - [`Store::get_or_make`] takes a per-key file lock, so concurrent processes (a sweep)
//!   make each artifact once.
//! - [`Store::verify`] and [`Store::gc`] back `cobimo store verify | gc`; [`Listing`] and
//!   their reports print as those commands show them ([`display`]).
//!
//! ```no_run
//! use cobimo_store::{Spec, Store};
//! let store = Store::open("artifacts")?;
//! let spec = Spec::new("greeting", 1, &serde_json::json!({"text": "hi"}), 0)?;
//! let (artifact, _outcome) = store.get_or_make(&spec, |dir| {
//!     std::fs::write(dir.join("hello.txt"), "hi")?;
//!     Ok::<_, std::io::Error>(serde_json::json!({}))
//! })?;
//! println!("{}", artifact.key());
//! # Ok::<(), cobimo_store::StoreError>(())
//! ```

pub mod display;
pub mod error;
pub mod key;
pub mod manifest;
pub mod store;

pub use display::Listing;
pub use error::{Result, StoreError};
pub use key::{KEY_VERSION, Key, Spec, canonical_json, derive_seed};
pub use manifest::{FileEntry, MANIFEST, Manifest};
pub use store::{
    Artifact, CHECKSUMS_FILE, GcReport, KeyLock, Outcome, Problem, Store, VerifyReport,
    verify_checksums, write_atomic, write_checksums,
};
