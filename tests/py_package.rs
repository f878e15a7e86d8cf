//! The Python package (`crates/cobimo-py`): takes the extension module this test build made,
//! puts it beside the package's Python files and runs the package's pytest suite against it, with
//! the smoke config and this build's `cobimo` binary.

use std::path::PathBuf;
use std::process::Command;

mod common;

#[test]
fn the_python_package_passes_its_pytest_suite() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    // cobimo-py is this crate's dev-dependency, so its cdylib lies in this test's deps/.
    let deps = std::env::current_exe()
        .unwrap()
        .parent()
        .unwrap()
        .to_path_buf();
    let extension = deps.join("lib_cobimo.so");
    assert!(
        extension.is_file(),
        "{}: not built (cobimo-py is a dev-dependency of cobimo; run through cargo test)",
        extension.display()
    );
    let site = tempfile::tempdir().unwrap();
    let package = site.path().join("cobimo");
    std::fs::create_dir(&package).unwrap();
    std::fs::copy(
        root.join("crates/cobimo-py/python/cobimo/__init__.py"),
        package.join("__init__.py"),
    )
    .unwrap();
    std::fs::copy(&extension, package.join("_cobimo.so")).unwrap();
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
