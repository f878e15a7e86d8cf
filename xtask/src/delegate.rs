//! `cargo xtask sweep …` and `cargo xtask report …`: build the release `cobimo` binary and
//! hand it the arguments (`cobimo sweep`, `cobimo report`), so sweeps always run optimised
//! code and xtask itself links none of the numeric crates.

use std::path::PathBuf;
use std::process::Command;

use anyhow::{Context, bail};

/// Builds the release `cobimo` binary (with the MuJoCo tasks once `cargo xtask
/// setup-mujoco` has run); returns its path.
pub fn build_release() -> anyhow::Result<PathBuf> {
    let root = crate::wheels::root();
    let mut cmd = Command::new(env!("CARGO"));
    cmd.args(["build", "--release", "--quiet", "-p", "cobimo"]);
    if root.join(".mujoco/.complete").exists() {
        cmd.args(["--features", "mujoco"]);
    }
    let status = cmd.status().context("cargo build")?;
    if !status.success() {
        bail!("building the release binary failed");
    }
    Ok(root.join("target/release/cobimo"))
}

pub fn release_cobimo(subcommand: &str, args: &[String]) -> anyhow::Result<()> {
    let exe = build_release()?;
    let status = Command::new(exe)
        .arg(subcommand)
        .args(args)
        .status()
        .with_context(|| format!("running cobimo {subcommand}"))?;
    if !status.success() {
        bail!("cobimo {subcommand} failed");
    }
    Ok(())
}

/// Runs one of the repository's scripts/ with arguments.
pub fn script(name: &str, args: &[String]) -> anyhow::Result<()> {
    let path = crate::wheels::root().join("scripts").join(name);
    let status = Command::new("bash")
        .arg(&path)
        .args(args)
        .status()
        .with_context(|| format!("running {}", path.display()))?;
    if !status.success() {
        bail!("{name} failed");
    }
    Ok(())
}

/// The property tests over hostile input, release-built, with `cases` cases each; then,
/// given `libfuzzer` seconds, each libFuzzer target of fuzz/ for that long.
pub fn fuzz(cases: u32, libfuzzer: Option<u64>) -> anyhow::Result<()> {
    let root = crate::wheels::root();
    let status = Command::new(env!("CARGO"))
        .current_dir(&root)
        .env("PROPTEST_CASES", cases.to_string())
        .args(["test", "--release"])
        .args(["-p", "cobimo-data", "--test", "damaged_files"])
        .args(["-p", "cobimo-store", "--test", "damage"])
        .args(["-p", "cobimo-pipeline", "--test", "hostile_config"])
        .args(["-p", "cobimo-pipeline", "--test", "damaged_models"])
        .status()
        .context("cargo test")?;
    if !status.success() {
        bail!("a hostile-input property failed (proptest prints the smallest input)");
    }
    let Some(secs) = libfuzzer else {
        return Ok(());
    };
    let has_fuzz = Command::new(env!("CARGO"))
        .args(["fuzz", "--version"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !has_fuzz {
        bail!("--libfuzzer needs cargo-fuzz: cargo install cargo-fuzz");
    }
    // Seed corpora: one valid file per target to mutate from.
    let corpus = |target: &str| root.join("fuzz/corpus").join(target);
    let parquet = corpus("parquet_reader").join("seed.parquet");
    if !parquet.exists() {
        std::fs::create_dir_all(corpus("parquet_reader")).context("fuzz/corpus")?;
        let exe = build_release()?;
        let status = Command::new(exe)
            .args([
                "data",
                "collect",
                "--env",
                "pointmaze-umaze",
                "--steps",
                "60",
                "--out",
            ])
            .arg(&parquet)
            .status()
            .context("cobimo data collect")?;
        if !status.success() {
            bail!("writing the Parquet seed failed");
        }
    }
    let hdf5 = corpus("d4rl_hdf5").join("seed.hdf5");
    if !hdf5.exists() {
        std::fs::create_dir_all(corpus("d4rl_hdf5")).context("fuzz/corpus")?;
        let expected = std::env::temp_dir().join("cobimo-fuzz-expected.json");
        let status = Command::new("python3")
            .arg(root.join("tests/py/make_d4rl.py"))
            .arg(&hdf5)
            .arg(&expected)
            .status()
            .context("python3 tests/py/make_d4rl.py (h5py: cargo xtask setup)")?;
        if !status.success() {
            bail!("writing the HDF5 seed failed (h5py: cargo xtask setup)");
        }
    }
    // cargo-fuzz passes unstable compiler flags; RUSTC_BOOTSTRAP lets this stable toolchain
    // take them (no nightly can be fetched here), and `--sanitizer none` needs no sanitizer
    // runtime. The coverage instrumentation is libFuzzer's all the same.
    for target in ["parquet_reader", "d4rl_hdf5"] {
        let status = Command::new(env!("CARGO"))
            .current_dir(root.join("fuzz"))
            .env("RUSTC_BOOTSTRAP", "1")
            .args(["fuzz", "run", target, "--sanitizer", "none", "--"])
            .arg(format!("-max_total_time={secs}"))
            // A damaged file may declare any size up to the machine's memory (cobimo
            // refuses more itself); libFuzzer's 2 GB malloc limit would call that a crash.
            .arg("-rss_limit_mb=0")
            .status()
            .context("cargo fuzz run")?;
        if !status.success() {
            bail!("{target} found a crash: its input is in fuzz/artifacts/{target}/");
        }
    }
    Ok(())
}
