//! `cargo xtask setup-mujoco`: MuJoCo's C library and Gymnasium's model files from PyPI, for
//! the `mujoco` feature.
//!
//! The `mujoco==3.17.0` wheel ships `mujoco/libmujoco.so.3.17.0` (the version mujoco-rs 7
//! binds); the `gymnasium` wheel ships the locomotion models under
//! `gymnasium/envs/mujoco/assets/`. Both go to `.mujoco/` (ignored): `lib/` with the
//! library and a `libmujoco.so` link for the linker, `assets/` with the XML files.
//! `.cargo/config.toml` points mujoco-rs at `lib/` (`MUJOCO_DYNAMIC_LINK_DIR`) and
//! cobimo-env at `assets/` (`COBIMO_MUJOCO_ASSETS`, whose files it embeds, so the binary
//! needs no files at run time); the build scripts of cobimo-env and cobimo add `lib/` as an
//! rpath, so the binary and the tests find the library without `LD_LIBRARY_PATH`.

use anyhow::bail;

use crate::wheels::{download, link_unversioned, root, unpack};

/// Pinned: the C library mujoco-rs 7 expects, and the Gymnasium release whose v4 classes and
/// model files the conformance test compares against.
pub const MUJOCO: &str = "mujoco==3.17.0";
pub const GYMNASIUM: &str = "gymnasium==1.4.0";

#[derive(clap::Args)]
pub struct SetupMujoco {
    /// Remake `.mujoco/` even if it is complete.
    #[arg(long)]
    pub force: bool,
}

impl SetupMujoco {
    pub fn run(self) -> anyhow::Result<()> {
        let dir = root().join(".mujoco");
        let marker = dir.join(".complete");
        let want = format!("{MUJOCO}\n{GYMNASIUM}");
        if !self.force && std::fs::read_to_string(&marker).is_ok_and(|m| m == want) {
            println!("setup-mujoco: {} is complete", dir.display());
            return Ok(());
        }
        let wheels = dir.join("wheels");
        download(&[MUJOCO, GYMNASIUM], &wheels)?;
        for sub in ["lib", "assets"] {
            let p = dir.join(sub);
            if p.exists() {
                std::fs::remove_dir_all(&p)?;
            }
        }
        let lib = dir.join("lib");
        let assets = dir.join("assets");
        unpack(
            &wheels,
            &["mujoco-3.17.0"],
            "mujoco/",
            &["libmujoco.so.3.17.0"],
            &lib,
        )?;
        if !lib.join("libmujoco.so.3.17.0").exists() {
            bail!("setup-mujoco: the mujoco wheel gave no libmujoco.so.3.17.0");
        }
        link_unversioned(&lib)?;
        unpack(
            &wheels,
            &["gymnasium-"],
            "gymnasium/envs/mujoco/assets/",
            &[],
            &assets,
        )?;
        for model in ["hopper.xml", "walker2d.xml", "half_cheetah.xml"] {
            if !assets.join(model).exists() {
                bail!("setup-mujoco: the gymnasium wheel gave no {model}");
            }
        }
        std::fs::write(&marker, want)?;
        println!(
            "setup-mujoco: {} ready; now `cargo build --features mujoco`",
            dir.display()
        );
        Ok(())
    }
}
