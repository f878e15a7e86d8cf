//! The Python package (`crates/cobimo-py`): builds its extension module with cargo, puts it
//! beside the package's Python files and runs the package's pytest suite against it, with
//! the smoke config and this build's `cobimo` binary.

use std::path::PathBuf;
use std::process::Command;

mod common;

#[test]
fn the_python_package_passes_its_pytest_suite() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    // The same features as this test's build, so that the shared crates are not rebuilt.
    let mut features = Vec::new();
    if cfg!(feature = "hdf5") {
        features.push("cobimo/hdf5");
    }
    if cfg!(feature = "mujoco") {
        features.push("cobimo/mujoco");
    }
    let mut build = Command::new(&cargo);
    build
        .current_dir(&root)
        .args(["build", "-q", "-p", "cobimo-py", "-p", "cobimo"]);
    if !features.is_empty() {
        build.args(["--features", &features.join(",")]);
    }
    let o = build.output().expect("cargo runs");
    assert!(
        o.status.success(),
        "building the extension: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    // target/debug, beside this test's own deps/ folder.
    let target = std::env::current_exe()
        .unwrap()
        .parent()
        .and_then(|p| p.parent())
        .unwrap()
        .to_path_buf();
    let site = tempfile::tempdir().unwrap();
    let package = site.path().join("cobimo");
    std::fs::create_dir(&package).unwrap();
    std::fs::copy(
        root.join("crates/cobimo-py/python/cobimo/__init__.py"),
        package.join("__init__.py"),
    )
    .unwrap();
    std::fs::copy(target.join("lib_cobimo.so"), package.join("_cobimo.so")).unwrap();
    let o = Command::new("python3")
        .args(["-m", "pytest", "-q", "-p", "no:cacheprovider"])
        .arg(root.join("crates/cobimo-py/tests_py"))
        .env("PYTHONPATH", site.path())
        .env("COBIMO_SMOKE", common::smoke_config())
        .env("COBIMO_BIN", env!("CARGO_BIN_EXE_cobimo"))
        .env_remove("COBIMO_STORE")
        .output()
        .expect("python3 with pytest (cargo xtask setup)");
    assert!(
        o.status.success(),
        "pytest:\n{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}
