//! The machine a benchmark ran on: the CPU's model, the vector extensions it has, and which
//! kernels cobimo's code picks there at run time (gemm's, and the hand-vectorised
//! element-wise loops'). Every bench figure carries it, so no figure travels without its
//! CPU.

use serde::Serialize;

#[derive(Debug, Clone, Serialize)]
pub struct Machine {
    /// The model name the OS reports (`/proc/cpuinfo`), or the architecture.
    pub cpu: String,
    /// The extensions the kernels below choose between, those present.
    pub features: Vec<&'static str>,
    /// gemm's kernels here: `avx512f`, `fma` (AVX2 + FMA), `neon` or `scalar`.
    pub gemm_kernels: &'static str,
    /// The level the hand-vectorised loops (activations, e^x, Adam, Polyak) run at:
    /// `avx512`, `avx2` or `baseline` (`COBIMO_SIMD` caps it).
    pub loop_kernels: &'static str,
}

impl Machine {
    pub fn detect() -> Machine {
        let cpu = std::fs::read_to_string("/proc/cpuinfo")
            .ok()
            .and_then(|t| {
                t.lines()
                    .find(|l| l.starts_with("model name"))
                    .and_then(|l| l.split_once(':'))
                    .map(|(_, v)| v.trim().to_string())
            })
            .unwrap_or_else(|| std::env::consts::ARCH.to_string());
        let features = detected_features();
        let has = |f: &str| features.contains(&f);
        // gemm is built with its AVX-512 kernels (the workspace's `x86-v4`) and picks by
        // these same tests; it does not read COBIMO_SIMD.
        let gemm_kernels = if has("avx512f") {
            "avx512f"
        } else if has("fma") {
            "fma"
        } else if has("neon") {
            "neon"
        } else {
            "scalar"
        };
        let loop_kernels = cobimo_nn::simd::Level::active().as_str();
        Machine {
            cpu,
            features,
            gemm_kernels,
            loop_kernels,
        }
    }
}

impl std::fmt::Display for Machine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "CPU: {} ({}); gemm kernels: {}; element-wise loops: {}",
            self.cpu,
            self.features.join(" "),
            self.gemm_kernels,
            self.loop_kernels
        )
    }
}

#[cfg(target_arch = "x86_64")]
fn detected_features() -> Vec<&'static str> {
    let mut v = Vec::new();
    if std::arch::is_x86_feature_detected!("avx512f") {
        v.push("avx512f");
    }
    if std::arch::is_x86_feature_detected!("avx2") {
        v.push("avx2");
    }
    if std::arch::is_x86_feature_detected!("fma") {
        v.push("fma");
    }
    v
}

#[cfg(target_arch = "aarch64")]
fn detected_features() -> Vec<&'static str> {
    if std::arch::is_aarch64_feature_detected!("neon") {
        vec!["neon"]
    } else {
        Vec::new()
    }
}

#[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
fn detected_features() -> Vec<&'static str> {
    Vec::new()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_kernels_follow_the_features() {
        let m = Machine::detect();
        assert!(!m.cpu.is_empty());
        let has = |f: &str| m.features.contains(&f);
        match m.gemm_kernels {
            "avx512f" => assert!(has("avx512f")),
            "fma" => assert!(has("fma") && !has("avx512f")),
            "neon" => assert!(has("neon")),
            other => assert_eq!(other, "scalar"),
        }
        let level = cobimo_nn::simd::Level::active();
        assert_eq!(m.loop_kernels, level.as_str());
        assert!(level <= cobimo_nn::simd::Level::detected());
        let line = m.to_string();
        assert!(
            line.contains(&m.cpu) && line.contains(m.gemm_kernels),
            "{line}"
        );
    }
}
