//! What every end-to-end test of the binary shares: running it, reading its output, the
//! shape of a clean failure. Each test file uses some of it.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub fn cobimo(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_cobimo"))
        .args(args)
        .env_remove("COBIMO_STORE")
        .output()
        .expect("the cobimo binary runs")
}

/// `cobimo data collect` of `steps` rows of the U-maze (the controller, noise 0.5) into `out`.
pub fn collect_umaze(steps: usize, out: &str) -> Output {
    let steps = steps.to_string();
    cobimo(&[
        "data",
        "collect",
        "--env",
        "pointmaze-umaze",
        "--noise",
        "0.5",
        "--steps",
        &steps,
        "--out",
        out,
    ])
}

/// `cobimo data import --from FORMAT FILE --out OUT`.
pub fn import(format: &str, file: &str, out: &str) -> Output {
    cobimo(&["data", "import", "--from", format, file, "--out", out])
}

/// `cobimo --store STORE ARGS…`.
pub fn in_store(store: &str, args: &[&str]) -> Output {
    cobimo(&[&["--store", store][..], args].concat())
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).to_string()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

/// A failure is a non-zero exit with one `error: …` line on stderr and no panic.
pub fn assert_clean_failure(o: &Output, needles: &[&str]) {
    let err = stderr(o);
    assert!(
        !o.status.success(),
        "expected failure, got success: {}",
        stdout(o)
    );
    assert!(
        !err.contains("panicked") && !err.contains("RUST_BACKTRACE"),
        "panic: {err}"
    );
    let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("error:")).collect();
    assert_eq!(lines.len(), 1, "expected one error line: {err}");
    for n in needles {
        assert!(lines[0].contains(n), "error line lacks {n:?}: {err}");
    }
}

pub fn py_fixture(script: &str, args: &[&Path]) {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/py")
        .join(script);
    let out = Command::new("python3")
        .arg(path)
        .args(args)
        .output()
        .expect("python3 (cargo xtask setup)");
    assert!(
        out.status.success(),
        "{script}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

pub fn smoke_config() -> String {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../experiments/smoke.toml")
        .display()
        .to_string()
}
