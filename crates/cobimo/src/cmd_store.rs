//! `cobimo store ls | show | verify | gc`.

use std::collections::BTreeSet;
use std::path::Path;
use std::process::ExitCode;

use anyhow::{Context, bail};
use clap::Subcommand;
use cobimo_pipeline::artifacts::resolve;
use cobimo_store::{Key, Listing, Store};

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
                let listing = Listing {
                    root: root.to_path_buf(),
                    manifests: store.list()?,
                    strays: store.strays()?,
                };
                if json {
                    for m in &listing.manifests {
                        println!("{}", serde_json::to_string(m)?);
                    }
                } else {
                    print!("{listing}");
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
                print!("{report}");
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
                print!(
                    "{}",
                    store.gc((!roots.is_empty()).then_some(&roots), dry_run)?
                );
            }
        }
        Ok(ExitCode::SUCCESS)
    }
}
