//! With the `mujoco` feature: MuJoCo's library folder (from `cargo xtask setup-mujoco`) as an
//! rpath of the binary and its tests, so `cobimo` runs without `LD_LIBRARY_PATH`.

fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if std::env::var_os("CARGO_FEATURE_MUJOCO").is_some()
        && let Ok(lib) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR")
    {
        println!("cargo::rustc-link-arg-bins=-Wl,-rpath,{lib}");
        println!("cargo::rustc-link-arg-tests=-Wl,-rpath,{lib}");
    }
}
