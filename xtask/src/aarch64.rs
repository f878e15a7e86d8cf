//! `cargo xtask test-aarch64`: the numeric crates' tests built for aarch64 and run under
//! qemu-user, so the baseline (NEON) paths are checked on a machine without an ARM CPU.
//! Installs the cross linker, qemu and the Rust target when they are missing.

use std::process::Command;

use crate::wheels::run;

/// The crate that holds the code paths that differ by architecture (the vector levels,
/// gemm, the host passes). The model crates' tests train models and take tens of minutes
/// under emulation; `-p` adds them.
const DEFAULT_CRATES: &[&str] = &["cobimo-nn"];

#[derive(clap::Args)]
pub struct TestAarch64 {
    /// Crates to test (default: cobimo-nn).
    #[arg(short, long = "package")]
    packages: Vec<String>,
}

impl TestAarch64 {
    pub fn run(self) -> anyhow::Result<()> {
        let missing: Vec<&str> = [
            "gcc-aarch64-linux-gnu",
            "libc6-dev-arm64-cross",
            "qemu-user",
        ]
        .into_iter()
        .filter(|p| !crate::setup::dpkg_has(p))
        .collect();
        if !missing.is_empty() {
            run(Command::new("apt-get")
                .args(["install", "-y", "-qq", "--no-install-recommends"])
                .args(&missing)
                .env("DEBIAN_FRONTEND", "noninteractive"))?;
        }
        run(Command::new("rustup").args(["target", "add", "aarch64-unknown-linux-gnu"]))?;
        let packages: Vec<String> = if self.packages.is_empty() {
            DEFAULT_CRATES.iter().map(|s| s.to_string()).collect()
        } else {
            self.packages
        };
        let mut test = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()));
        test.args(["test", "--target", "aarch64-unknown-linux-gnu"])
            .env(
                "CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER",
                "aarch64-linux-gnu-gcc",
            )
            .env(
                "CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER",
                "qemu-aarch64 -L /usr/aarch64-linux-gnu",
            )
            .env("CC_aarch64_unknown_linux_gnu", "aarch64-linux-gnu-gcc");
        for p in &packages {
            test.args(["-p", p]);
        }
        run(&mut test)
    }
}
