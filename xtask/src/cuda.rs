//! The CUDA build without a system toolkit.
//!
//! - `setup-cuda`: fetches NVIDIA's CUDA 13.0 wheels from PyPI into `.cuda/wheels`, unpacks
//!   their `nvidia/cu13` trees into one toolkit at `.cuda/toolkit` (nvcc, headers, the
//!   libraries candle links), adds the unversioned `libX.so` links the linker looks for, and
//!   writes a link stub `lib/stubs/libcuda.so` (PyPI ships no driver): one function per
//!   driver entry point of `cuda.h`, each returning CUDA_ERROR_UNKNOWN, with the soname
//!   `libcuda.so.1` so that the real driver is what loads on a GPU machine.
//!   `.cargo/config.toml` points candle's build at that toolkit, so afterwards
//!   `cargo build --release --features cuda` works.
//! - `check-cuda`: that build (into `target/cuda`, beside the CPU build), then starts the
//!   binary against the toolkit's libraries and the stub, so a broken link shows here, and
//!   writes the stripped, gzipped copy that travels to a GPU machine.
//! - `device-bench`: `scripts/device-bench.sh` with that binary (for trying the GPU script
//!   on this machine: `--device cpu`).
//!
//! Why 13.0: the GPU machines' driver 580 reads PTX up to ISA 9.0, and cudarc 0.19's build
//! script knows no newer toolkit than it was written for.

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context, bail};

use crate::wheels::{download, link_unversioned, root, run, unpack};

/// The wheels, pinned: compiler (nvcc, crt, nvvm), runtime and headers (cudart, cccl), and
/// the libraries candle links (nvrtc, curand, cublas with cublasLt).
const WHEELS: &[&str] = &[
    "nvidia-cuda-nvcc==13.0.88",
    "nvidia-cuda-crt==13.0.88",
    "nvidia-nvvm==13.0.88",
    "nvidia-cuda-runtime==13.0.96",
    "nvidia-cuda-cccl==13.0.85",
    "nvidia-cuda-nvrtc==13.0.88",
    "nvidia-curand==10.4.0.35",
    "nvidia-cublas==13.0.2.14",
];

fn toolkit() -> PathBuf {
    root().join(".cuda/toolkit")
}

/// Written last by `setup-cuda`: the wheel list the toolkit was made from.
fn marker() -> PathBuf {
    toolkit().join(".complete")
}

#[derive(clap::Args)]
pub struct SetupCuda {
    /// Remake the toolkit even if it is complete.
    #[arg(long)]
    force: bool,
}

impl SetupCuda {
    pub fn run(self) -> anyhow::Result<()> {
        let want = WHEELS.join("\n");
        if !self.force && std::fs::read_to_string(marker()).is_ok_and(|m| m == want) {
            println!("setup-cuda: {} is complete", toolkit().display());
            return Ok(());
        }
        let wheels = root().join(".cuda/wheels");
        download(WHEELS, &wheels)?;
        let tk = toolkit();
        if tk.exists() {
            std::fs::remove_dir_all(&tk).with_context(|| format!("{}", tk.display()))?;
        }
        unpack(&wheels, &["nvidia_"], "nvidia/cu13/", &[], &tk)?;
        check_unpacked(&tk)?;
        link_unversioned(&tk.join("lib"))?;
        driver_stub(&tk)?;
        std::fs::write(marker(), want)?;
        println!(
            "setup-cuda: toolkit in {}; now `cargo build --release --features cuda`",
            tk.display()
        );
        Ok(())
    }
}

/// Checks that the unpacked wheels gave the tools the build runs.
fn check_unpacked(dest: &Path) -> anyhow::Result<()> {
    for tool in ["bin/nvcc", "nvvm/bin/cicc", "lib/libcudart.so.13"] {
        if !dest.join(tool).exists() {
            bail!("setup-cuda: the wheels gave no {tool}");
        }
    }
    Ok(())
}

/// Names of the driver API in `cuda.h`: the declared `cuX(` functions before and after the
/// preprocessor (which maps e.g. `cuCtxCreate` to `cuCtxCreate_v4`).
fn driver_functions(header_text: &str, preprocessed: &str) -> Vec<String> {
    let mut names = std::collections::BTreeSet::new();
    for text in [header_text, preprocessed] {
        let bytes = text.as_bytes();
        let mut i = 0;
        while let Some(pos) = text[i..].find("cu") {
            let start = i + pos;
            i = start + 2;
            let boundary = start == 0 || {
                let c = bytes[start - 1];
                !(c.is_ascii_alphanumeric() || c == b'_')
            };
            if !boundary || !bytes.get(start + 2).is_some_and(u8::is_ascii_uppercase) {
                continue;
            }
            let end = start
                + text[start..]
                    .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
                    .unwrap_or(text.len() - start);
            if text[end..].trim_start().starts_with('(') {
                names.insert(text[start..end].to_string());
            }
            i = end;
        }
    }
    names.into_iter().collect()
}

/// `lib/stubs/libcuda.so` (soname `libcuda.so.1`, with that name linked beside it).
fn driver_stub(tk: &Path) -> anyhow::Result<()> {
    let header = tk.join("include/cuda.h");
    let text = std::fs::read_to_string(&header).with_context(|| format!("{}", header.display()))?;
    let pre = Command::new("gcc")
        .args(["-E", "-P", "-I"])
        .arg(tk.join("include"))
        .arg(&header)
        .output()
        .context("running gcc -E on cuda.h (is gcc installed?)")?;
    if !pre.status.success() {
        bail!(
            "gcc -E cuda.h failed: {}",
            String::from_utf8_lossy(&pre.stderr)
        );
    }
    let names = driver_functions(&text, &String::from_utf8_lossy(&pre.stdout));
    if names.len() < 100 {
        bail!(
            "setup-cuda: found only {} driver functions in cuda.h",
            names.len()
        );
    }
    let stubs = tk.join("lib/stubs");
    std::fs::create_dir_all(&stubs)?;
    let src: String = names
        .iter()
        .map(|n| format!("int {n}(void) {{ return 999; }}\n"))
        .collect();
    std::fs::write(stubs.join("libcuda_stub.c"), src)?;
    run(Command::new("gcc")
        .args(["-shared", "-fPIC", "-Wl,-soname,libcuda.so.1", "-o"])
        .arg(stubs.join("libcuda.so"))
        .arg(stubs.join("libcuda_stub.c")))?;
    let one = stubs.join("libcuda.so.1");
    if !one.exists() {
        std::os::unix::fs::symlink("libcuda.so", one)?;
    }
    println!("setup-cuda: driver stub with {} functions", names.len());
    Ok(())
}

/// Where the CUDA binary finds its libraries here: the toolkit's, and the stub driver
/// unless this machine has a real one (which the stub must not shadow).
fn local_libs() -> String {
    let tk = toolkit();
    let has_driver = Command::new("ldconfig")
        .arg("-p")
        .output()
        .is_ok_and(|o| String::from_utf8_lossy(&o.stdout).contains("libcuda.so.1"));
    let mut libs = tk.join("lib").display().to_string();
    if !has_driver {
        libs = format!("{libs}:{}", tk.join("lib/stubs").display());
    }
    libs
}

/// The CUDA release binary `check-cuda` builds.
fn cuda_binary() -> PathBuf {
    root().join("target/cuda/release/cobimo")
}

/// The same, stripped and gzipped to travel: the GPU machine takes 64 MiB with the checkout,
/// and the stripped binary alone is about 70 MiB (candle's kernels for sm_90a).
fn travelling_binary() -> PathBuf {
    root().join("target/cuda/cobimo-cuda.gz")
}

#[derive(clap::Args)]
pub struct CheckCuda {}

impl CheckCuda {
    pub fn run(self) -> anyhow::Result<()> {
        SetupCuda { force: false }.run()?;
        run(
            Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()))
                .current_dir(root())
                .args(["build", "--release", "--features", "cuda", "-p", "cobimo"])
                .args(["--target-dir", "target/cuda"]),
        )?;
        let exe = cuda_binary();
        let libs = local_libs();
        // It starts (every library resolves), and asking for a GPU through the stub driver
        // fails with an error, not a crash.
        let out = Command::new(&exe)
            .arg("--version")
            .env("LD_LIBRARY_PATH", &libs)
            .output()
            .with_context(|| format!("starting {}", exe.display()))?;
        if !out.status.success() {
            bail!(
                "{} does not start: {}",
                exe.display(),
                String::from_utf8_lossy(&out.stderr)
            );
        }
        let gpu = Command::new(&exe)
            .args([
                "--log-level",
                "error",
                "bench",
                "--device",
                "cuda:0",
                "--only",
                "none",
            ])
            .env("LD_LIBRARY_PATH", &libs)
            .output()?;
        let said = String::from_utf8_lossy(&gpu.stderr);
        println!(
            "check-cuda: {} starts; cuda:0 through the stub driver: {}",
            exe.display(),
            said.lines().last().unwrap_or("(no message)")
        );
        let stripped = root().join("target/cuda/cobimo-stripped");
        run(Command::new("strip").arg("-o").arg(&stripped).arg(&exe))?;
        let gz = travelling_binary();
        let file = std::fs::File::create(&gz).with_context(|| format!("{}", gz.display()))?;
        run(Command::new("gzip")
            .args(["-9", "-c"])
            .arg(&stripped)
            .stdout(file))?;
        let mib = |p: &Path| std::fs::metadata(p).map_or(0.0, |m| m.len() as f64 / 1048576.0);
        println!(
            "check-cuda: {} ({:.1} MiB; stripped {:.1} MiB) is what travels to a GPU machine",
            gz.display(),
            mib(&gz),
            mib(&stripped)
        );
        if gpu.status.success() {
            println!("check-cuda: a GPU answered; this machine has a real driver");
        } else if gpu.status.code().is_none() {
            bail!("the CUDA binary crashed when asked for a GPU: {said}");
        }
        Ok(())
    }
}

#[derive(clap::Args)]
pub struct DeviceBench {
    /// cuda:N on a GPU machine; cpu tries the script here.
    #[arg(long, default_value = "cuda:0")]
    device: String,
    /// Shrink every stage to a trial of the script itself (figures not meaningful).
    #[arg(long)]
    quick: bool,
    /// The binary, or its .gz (default: the one check-cuda builds).
    #[arg(long)]
    binary: Option<PathBuf>,
}

impl DeviceBench {
    pub fn run(self) -> anyhow::Result<()> {
        let exe = self.binary.unwrap_or_else(travelling_binary);
        let mut cmd = Command::new("bash");
        cmd.arg(root().join("scripts/device-bench.sh"))
            .arg(&exe)
            .env("DEVICE", &self.device);
        if self.quick {
            cmd.env("QUICK", "1");
        }
        if exe == travelling_binary() && std::env::var_os("COBIMO_CUDA_LIBS").is_none() {
            cmd.env("COBIMO_CUDA_LIBS", local_libs());
        }
        run(&mut cmd)
    }
}

#[cfg(test)]
mod tests {
    use super::driver_functions;

    #[test]
    fn driver_names_come_from_declarations_and_their_macros() {
        let header = "#define cuCtxCreate cuCtxCreate_v4\n\
                      CUresult CUDAAPI cuCtxCreate(CUcontext *c, unsigned int f);\n\
                      CUresult CUDAAPI cuInit (unsigned int flags);\n\
                      typedef CUresult (*PFN_cuInit)(unsigned int);\n\
                      /* see ::cuMemAlloc */ int decuFoo(void);";
        let pre = "CUresult cuCtxCreate_v4(CUcontext *c, unsigned int f);";
        assert_eq!(
            driver_functions(header, pre),
            ["cuCtxCreate", "cuCtxCreate_v4", "cuInit"]
        );
    }
}
