//! `cargo xtask setup`: Debian and PyPI packages for the `hdf5` feature, the Slurm test and
//! the Python-side tests, mdBook for the manual's build test, and `.mujoco/` for the
//! `mujoco` feature (`setup-mujoco`). Skips whatever is already present, so it is cheap to
//! run before every test run.

use std::process::Command;

use crate::wheels::run;

/// Debian packages: the HDF5 C library (read by the `hdf5-metno` crate) and pkg-config,
/// which its build script uses to find it; a single-node Slurm for the Slurm backend's
/// integration test (scripts/slurm-up.sh).
const APT: &[&str] = &[
    "libhdf5-dev",
    "pkg-config",
    "slurmctld",
    "slurmd",
    "munge",
    "slurm-client",
];

/// mdBook, which builds the manual (`docs/`, checked by cobimo-pipeline's docs test): a
/// crates.io binary (Debian has no package), built without its `serve` and `watch` parts.
const MDBOOK: &str = "0.5.4";

/// Python packages the tests use to write reference inputs with the real tools, each with
/// the Python statement that proves it is there: h5py for D4RL-layout files, minari for
/// Minari datasets, pyarrow to read our Parquet back, pandas to write tables as its users do, onnx and onnxruntime to check and run exported policies, pytest for the Python package's suite, tensorboard to read the event files back (minari's HDF5 storage imports PIL, so
/// pillow comes along); gymnasium and mujoco 3.17.0 (the C library our `mujoco` feature
/// links) for the MuJoCo conformance test, and imageio, which Gymnasium's MuJoCo classes
/// import.
const PIP: &[(&str, &str)] = &[
    ("h5py", "import h5py"),
    ("pyarrow", "import pyarrow"),
    ("pandas", "import pandas"),
    ("onnx", "import onnx"),
    ("onnxruntime", "import onnxruntime"),
    ("pytest", "import pytest"),
    (
        "tensorboard",
        "from tensorboard.backend.event_processing import event_accumulator",
    ),
    ("minari", "import minari"),
    ("pillow", "import PIL"),
    (
        crate::mujoco::GYMNASIUM,
        "import gymnasium; assert gymnasium.__version__ == '1.4.0'",
    ),
    (
        crate::mujoco::MUJOCO,
        "import mujoco; assert mujoco.__version__ == '3.17.0'",
    ),
    ("imageio", "import imageio"),
];

#[derive(clap::Args)]
pub struct Setup {
    /// Only report what is missing.
    #[arg(long)]
    check: bool,
}

impl Setup {
    pub fn run(self) -> anyhow::Result<()> {
        let missing_apt: Vec<&str> = APT.iter().copied().filter(|p| !dpkg_has(p)).collect();
        let missing_pip: Vec<&str> = PIP
            .iter()
            .filter(|(_, check)| !python_has(check))
            .map(|(pkg, _)| *pkg)
            .collect();
        let mdbook = Command::new("mdbook")
            .arg("--version")
            .output()
            .is_ok_and(|o| o.status.success());
        if self.check {
            println!("missing Debian packages: {missing_apt:?}");
            println!("missing Python packages: {missing_pip:?}");
            println!("mdbook: {}", if mdbook { "installed" } else { "missing" });
            return Ok(());
        }
        if !missing_apt.is_empty() {
            println!("setup: apt-get install {}", missing_apt.join(" "));
            run(Command::new("apt-get").args(["update", "-qq"]))?;
            run(Command::new("apt-get")
                .args(["install", "-y", "-qq", "--no-install-recommends"])
                .args(&missing_apt)
                .env("DEBIAN_FRONTEND", "noninteractive"))?;
        }
        if !missing_pip.is_empty() {
            println!("setup: pip install {}", missing_pip.join(" "));
            run(Command::new("python3")
                .args(["-m", "pip", "install", "-q", "--disable-pip-version-check"])
                .args(&missing_pip))?;
        }
        if !mdbook {
            println!("setup: cargo install mdbook {MDBOOK}");
            run(
                Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()))
                    .args([
                        "install",
                        "--locked",
                        "--quiet",
                        "mdbook",
                        "--version",
                        MDBOOK,
                    ])
                    .args(["--no-default-features", "--features", "search"]),
            )?;
        }
        // MuJoCo's C library and model files for the `mujoco` feature.
        crate::mujoco::SetupMujoco { force: false }.run()?;
        println!("setup: everything is installed");
        Ok(())
    }
}

pub fn dpkg_has(package: &str) -> bool {
    Command::new("dpkg-query")
        .args(["-W", "-f=${Status}", package])
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).contains("install ok installed"))
        .unwrap_or(false)
}

fn python_has(check: &str) -> bool {
    Command::new("python3")
        .args(["-c", check])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false)
}
