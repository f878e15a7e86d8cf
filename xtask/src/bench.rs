//! `cargo xtask bench [--json FILE] [--only NAME] [--repeats N]`: builds the release
//! `cobimo` binary and runs `cobimo bench`, so benchmarks always measure optimised code.

use std::process::Command;

use anyhow::{Context, bail};

#[derive(clap::Args)]
pub struct Bench {
    /// Write the figures as JSON (one object per figure) here.
    #[arg(long)]
    json: Option<String>,
    /// Only figures whose name contains this.
    #[arg(long)]
    only: Option<String>,
    #[arg(long, default_value_t = 5)]
    repeats: usize,
}

impl Bench {
    pub fn run(self) -> anyhow::Result<()> {
        let status = Command::new(env!("CARGO"))
            .args(["build", "--release", "--quiet", "-p", "cobimo"])
            .status()
            .context("cargo build")?;
        if !status.success() {
            bail!("building the release binary failed");
        }
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let mut cmd = Command::new(root.join("target/release/cobimo"));
        cmd.args([
            "--log-level",
            "warn",
            "bench",
            "--repeats",
            &self.repeats.to_string(),
        ]);
        if let Some(j) = &self.json {
            cmd.args(["--json", j]);
        }
        if let Some(o) = &self.only {
            cmd.args(["--only", o]);
        }
        let status = cmd.status().context("running cobimo bench")?;
        if !status.success() {
            bail!("cobimo bench failed");
        }
        Ok(())
    }
}
