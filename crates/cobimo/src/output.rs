//! What commands print on stdout: human text, or with the global `--json` one JSON document
//! (JSON lines for lists); the shapes are in the manual's commands chapter.

use cobimo_store::Artifact;
use serde_json::json;

/// An artifact a command made or found: `KIND KEY (FOLDER)`, or with `--json`
/// `{"kind", "key", "dir"}`.
pub fn artifact(kind: &str, a: &Artifact, json: bool) {
    if json {
        println!(
            "{}",
            json!({ "kind": kind, "key": a.key().to_string(), "dir": a.dir })
        );
    } else {
        println!("{kind} {} ({})", a.key(), a.dir.display());
    }
}
