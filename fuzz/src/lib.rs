//! What the fuzz targets share: a panic hook that aborts (a crash libFuzzer reports) except
//! inside cobimo-data's guard, where a decoder's panic becomes an error; and the input as a
//! file, since the readers take paths.

use std::path::PathBuf;

/// Installs the hook; call it from a target's `init`.
pub fn abort_on_unguarded_panics() {
    std::panic::set_hook(Box::new(|info| {
        if !cobimo_data::panic_is_guarded() {
            eprintln!("{info}");
            std::process::abort();
        }
    }));
}

/// `data` written to `name` in a fresh temporary folder (kept alive by the returned guard).
pub fn as_file(data: &[u8], name: &str) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().expect("a temporary folder");
    let path = dir.path().join(name);
    std::fs::write(&path, data).expect("the input is written");
    (dir, path)
}
