//! `cargo xtask <command>`: project automation that launches tools rather than linking the
//! numeric crates, so it builds in seconds.
//!
//! - `setup`: installs what a fresh machine lacks for the full build and test suite
//!   (Debian's libhdf5 for the `hdf5` feature; h5py, pyarrow and minari for the tests that
//!   write reference files with the real Python packages).
//! - `bench`: builds the release binary and runs `cobimo bench` (throughput per stage);
//!   `--torch` adds the PyTorch reference and the ratios.

mod bench;
mod setup;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "cargo xtask", about = "cobimo project automation")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Install system and Python packages the tests need (idempotent).
    Setup(setup::Setup),
    /// Benchmark every stage (release build): `--json FILE`, `--only NAME`, `--repeats N`.
    Bench(bench::Bench),
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Setup(cmd) => cmd.run(),
        Command::Bench(cmd) => cmd.run(),
    }
}
