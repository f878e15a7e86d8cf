//! How the store's listings and reports read to a person (`cobimo store ls | verify | gc`).

use std::fmt;
use std::path::PathBuf;
use std::time::{SystemTime, UNIX_EPOCH};

use crate::manifest::Manifest;
use crate::store::{GcReport, VerifyReport};

/// Every artifact of a store and its stray folders, one line each, then a count.
#[derive(Debug, Clone)]
pub struct Listing {
    pub root: PathBuf,
    pub manifests: Vec<Manifest>,
    /// Folders under a kind without a readable manifest.
    pub strays: Vec<PathBuf>,
}

impl fmt::Display for Listing {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for m in &self.manifests {
            let bytes: u64 = m.files.values().map(|e| e.bytes).sum();
            writeln!(
                f,
                "{:<12} {}  {:>10}  {:>8.1}s  {}",
                m.kind,
                m.key.short(),
                human_bytes(bytes),
                m.wall_time_s,
                age(m.created_unix_s)
            )?;
        }
        for dir in &self.strays {
            writeln!(
                f,
                "stray        {}  (no readable manifest.json: not an artifact; remade by the next run that needs it, removed by `store gc`)",
                dir.display()
            )?;
        }
        let also = match self.strays.len() {
            0 => String::new(),
            n => format!(" and {n} stray folders"),
        };
        writeln!(
            f,
            "{} artifacts{also} in {}",
            self.manifests.len(),
            self.root.display()
        )
    }
}

impl fmt::Display for VerifyReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for p in &self.problems {
            writeln!(f, "CORRUPT {}: {}", p.path.display(), p.what)?;
        }
        writeln!(
            f,
            "{} artifacts, {} files and {} checkpoints checked, {} problems",
            self.artifacts,
            self.files,
            self.checkpoints,
            self.problems.len()
        )
    }
}

impl fmt::Display for GcReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let verb = if self.dry_run {
            "would remove"
        } else {
            "removed"
        };
        for (kind, key) in &self.removed {
            writeln!(f, "{verb} {kind} {key}")?;
        }
        for p in &self.leftovers {
            writeln!(f, "{verb} {}", p.display())?;
        }
        let kept = if self.rooted {
            format!("{} artifacts", self.kept.len())
        } else {
            "all artifacts (no --keep given)".to_string()
        };
        writeln!(
            f,
            "{verb} {} artifacts and {} leftovers; kept {kept}",
            self.removed.len(),
            self.leftovers.len()
        )
    }
}

/// Bytes in the largest binary unit that keeps the figure at least 1.
fn human_bytes(b: u64) -> String {
    let units = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut v = b as f64;
    let mut i = 0;
    while v >= 1024.0 && i + 1 < units.len() {
        v /= 1024.0;
        i += 1;
    }
    if i == 0 {
        format!("{b} B")
    } else {
        format!("{v:.1} {}", units[i])
    }
}

/// How long ago a Unix time was, in its largest whole unit.
fn age(created: u64) -> String {
    let now = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(created);
    let s = now.saturating_sub(created);
    match s {
        0..60 => format!("{s}s ago"),
        60..3600 => format!("{}m ago", s / 60),
        3600..86400 => format!("{}h ago", s / 3600),
        _ => format!("{}d ago", s / 86400),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bytes_take_the_largest_unit_that_keeps_one() {
        assert_eq!(human_bytes(0), "0 B");
        assert_eq!(human_bytes(1023), "1023 B");
        assert_eq!(human_bytes(1536), "1.5 KiB");
        assert_eq!(human_bytes(3 << 30), "3.0 GiB");
    }

    #[test]
    fn gc_report_says_what_it_kept() {
        let mut r = GcReport {
            leftovers: vec![PathBuf::from("tmp/x")],
            dry_run: true,
            ..Default::default()
        };
        assert_eq!(
            r.to_string(),
            "would remove tmp/x\nwould remove 0 artifacts and 1 leftovers; kept all artifacts (no --keep given)\n"
        );
        r.rooted = true;
        r.dry_run = false;
        assert!(
            r.to_string()
                .ends_with("removed 0 artifacts and 1 leftovers; kept 0 artifacts\n")
        );
    }
}
