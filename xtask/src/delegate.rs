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

/// The property tests over hostile input, release-built, with `cases` cases each.
pub fn fuzz(cases: u32) -> anyhow::Result<()> {
    let status = Command::new(env!("CARGO"))
        .current_dir(crate::wheels::root())
        .env("PROPTEST_CASES", cases.to_string())
        .args(["test", "--release"])
        .args(["-p", "cobimo-data", "--test", "damaged_files"])
        .args(["-p", "cobimo-store", "--test", "damage"])
        .args(["-p", "cobimo-pipeline", "--test", "hostile_config"])
        .status()
        .context("cargo test")?;
    if !status.success() {
        bail!("a hostile-input property failed (proptest prints the smallest input)");
    }
    Ok(())
}
