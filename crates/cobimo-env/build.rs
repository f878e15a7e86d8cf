//! With the `mujoco` feature: checks that `cargo xtask setup-mujoco` has run (one clear
//! message instead of mujoco-rs's), and copies MuJoCo's library into this build's output
//! folder, a link-search path inside the target directory — which `cargo test` and
//! `cargo run` put on the library path of every binary that links this crate, tests of
//! other crates included. (The `cobimo` binary itself has an rpath: cobimo's build.rs.)

fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    println!("cargo::rerun-if-env-changed=COBIMO_MUJOCO_ASSETS");
    if std::env::var_os("CARGO_FEATURE_MUJOCO").is_none() {
        return;
    }
    let lib = std::env::var("MUJOCO_DYNAMIC_LINK_DIR").unwrap_or_default();
    let assets = std::env::var("COBIMO_MUJOCO_ASSETS").unwrap_or_default();
    let so = std::path::Path::new(&lib).join("libmujoco.so.3.17.0");
    let assets_ok = std::path::Path::new(&assets).join("hopper.xml").is_file();
    if !so.is_file() || !assets_ok {
        panic!(
            "the mujoco feature needs MuJoCo's library in MUJOCO_DYNAMIC_LINK_DIR ('{lib}') and \
             Gymnasium's model files in COBIMO_MUJOCO_ASSETS ('{assets}'): run `cargo xtask setup-mujoco`"
        );
    }
    println!("cargo::rerun-if-changed={}", so.display());
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR").expect("cargo sets OUT_DIR"));
    std::fs::copy(&so, out.join("libmujoco.so.3.17.0")).expect("copying libmujoco into OUT_DIR");
    println!("cargo::rustc-link-search=native={}", out.display());
}
