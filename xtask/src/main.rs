//! `cargo xtask <command>`: project automation that launches tools rather than linking the
//! numeric crates, so it builds in seconds.
//!
//! - `setup`: installs what a fresh machine lacks for the full build and test suite
//!   (Debian's libhdf5 for the `hdf5` feature; h5py, pyarrow and minari for the tests that
//!   write reference files with the real Python packages).
//! - `bench`: builds the release binary and runs `cobimo bench` (throughput per stage);
//!   `--torch` adds the PyTorch reference and the ratios.
//! - `sweep`, `report`: the release `cobimo sweep` / `cobimo report` (grids of runs, and
//!   their tables and plots).
//! - `slurm-up`, `slurm-down`: a single-node Slurm for trying the Slurm backend.
//! - `setup-mujoco`: MuJoCo's C library and Gymnasium's model files for the `mujoco` feature.
//! - `fuzz`: the damaged-file and random-config properties for many more cases than CI
//!   runs (`--cases N`, default 20000), release-built; `--libfuzzer SECS` adds the
//!   coverage-guided targets of `fuzz/` (cargo-fuzz).
//! - `test-aarch64`: the numeric crates' tests cross-built for aarch64 and run under
//!   qemu-user (`aarch64.rs`).
//! - `setup-cuda`, `check-cuda`, `device-bench`: the CUDA build from PyPI's toolkit, its
//!   check, and the GPU machine's benchmark script (`cuda.rs`).

mod aarch64;
mod bench;
mod cuda;
mod delegate;
mod mujoco;
mod setup;
mod wheels;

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
    /// Benchmark every stage (release build): `--out FILE`, `--only NAME`, `--repeats N`,
    /// `--torch`, `--rounds N` (ours and the reference alternated N times).
    Bench(bench::Bench),
    /// `cobimo sweep SWEEP.toml [--jobs N] [--results DIR] [--dry-run]` on the release build
    /// (global flags such as `--store` go first: `cargo xtask sweep --store S SWEEP.toml`).
    Sweep {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// Start a single-node Slurm under DIR (`scripts/slurm-up.sh DIR [PORT]`); prints the
    /// SLURM_CONF to export.
    SlurmUp { dir: String, port: Option<u16> },
    /// Stop the Slurm that slurm-up started under DIR (scripts/slurm-down.sh DIR).
    SlurmDown { dir: String },
    /// Fetch MuJoCo 3.17.0 and Gymnasium's model files from PyPI into .mujoco/ for
    /// `cargo build --features mujoco`.
    SetupMujoco(mujoco::SetupMujoco),
    /// Fetch CUDA 13.0 from PyPI into .cuda/ for `cargo build --release --features cuda`.
    SetupCuda(cuda::SetupCuda),
    /// Build the CUDA binary (target/cuda/release/cobimo) and check that it starts.
    CheckCuda(cuda::CheckCuda),
    /// Run scripts/device-bench.sh (GPU benchmarks, PyTorch on the GPU, a paper-scale run).
    DeviceBench(cuda::DeviceBench),
    /// The hostile-input properties (damaged Parquet files, artifacts and models, random
    /// config overrides) for `--cases` cases each, release-built; with `--libfuzzer SECS`,
    /// then the libFuzzer targets of fuzz/ for that long each (needs `cargo install
    /// cargo-fuzz`). Not part of CI.
    Fuzz {
        #[arg(long, default_value_t = 20_000)]
        cases: u32,
        #[arg(long, value_name = "SECS")]
        libfuzzer: Option<u64>,
    },
    /// The numeric crates' tests for aarch64 under qemu-user (installs the cross linker,
    /// qemu and the Rust target if missing). Not part of CI.
    TestAarch64(aarch64::TestAarch64),
    /// `cobimo report SWEEP.toml [--results DIR] [--out DIR]` on the release build.
    Report {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Setup(cmd) => cmd.run(),
        Command::Bench(cmd) => cmd.run(),
        Command::Sweep { args } => delegate::release_cobimo("sweep", &args),
        Command::SetupMujoco(cmd) => cmd.run(),
        Command::SetupCuda(cmd) => cmd.run(),
        Command::CheckCuda(cmd) => cmd.run(),
        Command::DeviceBench(cmd) => cmd.run(),
        Command::TestAarch64(cmd) => cmd.run(),
        Command::Report { args } => delegate::release_cobimo("report", &args),
        Command::Fuzz { cases, libfuzzer } => delegate::fuzz(cases, libfuzzer),
        Command::SlurmUp { dir, port } => {
            let mut args = vec![dir];
            args.extend(port.map(|p| p.to_string()));
            delegate::script("slurm-up.sh", &args)
        }
        Command::SlurmDown { dir } => delegate::script("slurm-down.sh", &[dir]),
    }
}
