//! `cobimo store ls | show | verify | gc`.

use std::collections::BTreeSet;
use std::path::Path;
use std::process::ExitCode;

use anyhow::{Context, bail};
use clap::Subcommand;
use cobimo_pipeline::artifacts::resolve;
use cobimo_store::{Key, Store};

#[derive(Subcommand)]
pub enum StoreCmd {
    /// List artifacts: kind, key, age, size, wall time.
    #[command(after_help = "Examples:
  cobimo store ls
  cobimo store ls --json")]
    Ls,
    /// Print one artifact's manifest (a key or a unique key prefix).
    #[command(after_help = "Examples:
  cobimo store show 3f9c2a")]
    Show {
        /// An artifact key or a unique prefix of one.
        key: String,
    },
    /// Re-hash every file of every artifact; exits non-zero naming each corrupted file.
    #[command(after_help = "Examples:
  cobimo store verify")]
    Verify,
    /// Delete artifacts not reachable from the kept keys, abandoned temporary folders, stray
    /// folders without a manifest, and checkpoints of finished (or, with --keep, unkept)
    /// policies.
    #[command(after_help = "Examples:
  cobimo store gc --dry-run
  cobimo store gc --keep 3f9c2a")]
    Gc {
        /// Keep this artifact and everything it was made from (repeatable). Without any,
        /// only leftovers are removed (temporary folders, trash, strays, finished
        /// policies' checkpoints).
        #[arg(long = "keep")]
        keep: Vec<String>,
        /// Say what would be deleted, delete nothing.
        #[arg(long)]
        dry_run: bool,
    },
}

impl StoreCmd {
    pub fn run(self, root: &Path, json: bool) -> anyhow::Result<ExitCode> {
        if !root.is_dir() {
            bail!(
                "{}: no artifact store here (pass --store DIR or set COBIMO_STORE)",
                root.display()
            );
        }
        let store = Store::open(root)?;
        match self {
            StoreCmd::Ls => {
                let manifests = store.list()?;
                for m in &manifests {
                    if json {
                        println!("{}", serde_json::to_string(m)?);
                    } else {
                        let bytes: u64 = m.files.values().map(|f| f.bytes).sum();
                        println!(
                            "{:<12} {}  {:>10}  {:>8.1}s  {}",
                            m.kind,
                            m.key.short(),
                            human_bytes(bytes),
                            m.wall_time_s,
                            age(m.created_unix_s)
                        );
                    }
                }
                let strays = store.strays()?;
                if !json {
                    for dir in &strays {
                        println!(
                            "stray        {}  (no readable manifest.json: not an artifact; remade by the next run that needs it, removed by `store gc`)",
                            dir.display()
                        );
                    }
                    let also = match strays.len() {
                        0 => String::new(),
                        n => format!(" and {n} stray folders"),
                    };
                    println!("{} artifacts{also} in {}", manifests.len(), root.display());
                }
            }
            StoreCmd::Show { key } => {
                let key = resolve(&store, &key)?;
                let a = store
                    .get(&key)?
                    .with_context(|| format!("no artifact {key}"))?;
                println!("{}", serde_json::to_string_pretty(&a.manifest)?);
                if !json {
                    println!("folder: {}", a.dir.display());
                }
            }
            StoreCmd::Verify => {
                let report = store.verify()?;
                for p in &report.problems {
                    println!("CORRUPT {}: {}", p.path.display(), p.what);
                }
                println!(
                    "{} artifacts, {} files and {} checkpoints checked, {} problems",
                    report.artifacts,
                    report.files,
                    report.checkpoints,
                    report.problems.len()
                );
                if !report.problems.is_empty() {
                    eprintln!(
                        "error: {} corrupted files in {}; `cobimo store gc` keeps them until they are remade",
                        report.problems.len(),
                        root.display()
                    );
                    return Ok(ExitCode::FAILURE);
                }
            }
            StoreCmd::Gc { keep, dry_run } => {
                let roots = keep
                    .iter()
                    .map(|k| resolve(&store, k))
                    .collect::<anyhow::Result<BTreeSet<Key>>>()?;
                let report = store.gc((!roots.is_empty()).then_some(&roots), dry_run)?;
                let verb = if dry_run { "would remove" } else { "removed" };
                for (kind, key) in &report.removed {
                    println!("{verb} {kind} {key}");
                }
                for p in &report.leftovers {
                    println!("{verb} {}", p.display());
                }
                println!(
                    "{verb} {} artifacts and {} leftovers; kept {}",
                    report.removed.len(),
                    report.leftovers.len(),
                    if roots.is_empty() {
                        "all artifacts (no --keep given)".to_string()
                    } else {
                        format!("{} artifacts", report.kept.len())
                    }
                );
            }
        }
        Ok(ExitCode::SUCCESS)
    }
}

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

fn age(created: u64) -> String {
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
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
