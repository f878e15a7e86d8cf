//! Native libraries from PyPI wheels (CUDA's toolkit, MuJoCo's C library): download pinned
//! wheels, unpack one folder of them, add the unversioned `.so` names the linker asks for.

use std::path::Path;
use std::process::Command;

use anyhow::{Context, bail};

/// The repository root (where `.cuda/`, `.mujoco/` and `target/` are): the one every task
/// resolves paths against.
pub fn root() -> std::path::PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    root.canonicalize().unwrap_or(root)
}

/// Runs `cmd`; an error names it and its exit status.
pub fn run(cmd: &mut Command) -> anyhow::Result<()> {
    let status = cmd
        .status()
        .with_context(|| format!("could not start {cmd:?}"))?;
    if !status.success() {
        bail!("{cmd:?} failed with {status}");
    }
    Ok(())
}

/// `pip download` of exactly these wheels (no dependencies) into `dir`.
pub fn download(specs: &[&str], dir: &Path) -> anyhow::Result<()> {
    println!("pip download {}", specs.join(" "));
    run(Command::new("python3")
        .args(["-m", "pip", "download", "-q", "--disable-pip-version-check"])
        .args(["--no-deps", "--only-binary=:all:", "-d"])
        .arg(dir)
        .args(specs))
}

/// Every member under `prefix` (or, if `only` names any, those of them) of the wheels in
/// `wheels` whose file name starts with one of `names`, written to `dest` without the
/// prefix, executable bits kept.
pub fn unpack(
    wheels: &Path,
    names: &[&str],
    prefix: &str,
    only: &[&str],
    dest: &Path,
) -> anyhow::Result<()> {
    const UNPACK: &str = r#"
import glob, os, sys, zipfile
wheels, prefix, dest = sys.argv[1], sys.argv[2], sys.argv[3]
names, only = sys.argv[4].split(","), [o for o in sys.argv[5].split(",") if o]
for path in sorted(glob.glob(os.path.join(wheels, "*.whl"))):
    if not any(os.path.basename(path).startswith(n) for n in names):
        continue
    with zipfile.ZipFile(path) as z:
        for m in z.infolist():
            if not m.filename.startswith(prefix) or m.is_dir():
                continue
            if only and m.filename[len(prefix):] not in only:
                continue
            out = os.path.join(dest, m.filename[len(prefix):])
            os.makedirs(os.path.dirname(out), exist_ok=True)
            with z.open(m) as src, open(out, "wb") as dst:
                dst.write(src.read())
            mode = (m.external_attr >> 16) & 0o777
            if mode:
                os.chmod(out, mode)
"#;
    run(Command::new("python3")
        .args(["-c", UNPACK])
        .arg(wheels)
        .arg(prefix)
        .arg(dest)
        .arg(names.join(","))
        .arg(only.join(",")))
}

/// `libX.so` → `libX.so.N…` for every versioned library in `lib` (the linker asks for `-lX`).
pub fn link_unversioned(lib: &Path) -> anyhow::Result<()> {
    for entry in std::fs::read_dir(lib).with_context(|| format!("{}", lib.display()))? {
        let name = entry?.file_name().to_string_lossy().into_owned();
        if let Some((base, _)) = name.split_once(".so.") {
            let link = lib.join(format!("{base}.so"));
            if !link.exists() {
                std::os::unix::fs::symlink(&name, &link)?;
            }
        }
    }
    Ok(())
}
