//! With the `mujoco` feature: checks that `cargo xtask setup-mujoco` has run (one clear
//! message instead of mujoco-rs's), and adds MuJoCo's library folder as an rpath of this
//! crate's tests, so they run without `LD_LIBRARY_PATH`.

fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    println!("cargo::rerun-if-env-changed=COBIMO_MUJOCO_ASSETS");
    if std::env::var_os("CARGO_FEATURE_MUJOCO").is_none() {
        return;
    }
    let lib = std::env::var("MUJOCO_DYNAMIC_LINK_DIR").unwrap_or_default();
    let assets = std::env::var("COBIMO_MUJOCO_ASSETS").unwrap_or_default();
    let lib_ok = std::path::Path::new(&lib).join("libmujoco.so").is_file();
    let assets_ok = std::path::Path::new(&assets).join("hopper.xml").is_file();
    if !lib_ok || !assets_ok {
        panic!(
            "the mujoco feature needs MuJoCo's library in MUJOCO_DYNAMIC_LINK_DIR ('{lib}') and \
             Gymnasium's model files in COBIMO_MUJOCO_ASSETS ('{assets}'): run `cargo xtask setup-mujoco`"
        );
    }
    println!("cargo::rustc-link-arg-tests=-Wl,-rpath,{lib}");
}
