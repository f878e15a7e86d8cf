//! Which vector unit the hand-vectorised loops run on. Each loop is written once as plain
//! Rust and compiled once per [`Level`] (the crate's `multiversion!` macro); the widest level the
//! CPU has is picked at run time, so one binary serves every x86-64 CPU.
//!
//! The loops use no reassociation and round every step as IEEE f32 does (their `mul_add`s
//! are correctly rounded fused operations on every level), so every level gives the same
//! bits: `elementwise`'s tests check it on each level the machine has. gemm picks its own
//! kernels by the same CPU tests (the workspace builds its AVX-512 ones); those sum in a
//! different order per kernel width, which is where bytes differ between CPU families.
//!
//! `COBIMO_SIMD=baseline|avx2|avx512` caps the level (tests and comparisons); gemm does not
//! read it.

use std::sync::OnceLock;

/// A vector level, narrowest first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Level {
    /// The target's baseline: SSE2 on x86-64, NEON on aarch64 (both always present).
    Baseline,
    /// AVX2 with FMA (x86-64-v3).
    Avx2,
    /// AVX-512F (x86-64-v4).
    Avx512,
}

/// The environment variable that caps [`Level::active`].
pub const LEVEL_VAR: &str = "COBIMO_SIMD";

impl Level {
    pub const ALL: [Level; 3] = [Level::Baseline, Level::Avx2, Level::Avx512];

    /// The widest level this CPU has.
    pub fn detected() -> Level {
        static DETECTED: OnceLock<Level> = OnceLock::new();
        *DETECTED.get_or_init(|| {
            #[cfg(target_arch = "x86_64")]
            {
                if std::arch::is_x86_feature_detected!("avx512f") {
                    return Level::Avx512;
                }
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    return Level::Avx2;
                }
            }
            Level::Baseline
        })
    }

    /// The level the loops use: [`Level::detected`], capped by `COBIMO_SIMD` where it names
    /// a level (an unusable value leaves the detected level; [`Level::requested`] reports
    /// it, and the `cobimo` binary refuses to start with one).
    pub fn active() -> Level {
        static ACTIVE: OnceLock<Level> = OnceLock::new();
        *ACTIVE.get_or_init(|| match Level::requested() {
            Ok(Some(l)) => l,
            _ => Level::detected(),
        })
    }

    /// The level `COBIMO_SIMD` asks for, if set; an error names a value that is not a
    /// level or is wider than this CPU.
    pub fn requested() -> Result<Option<Level>, String> {
        let Some(v) = std::env::var_os(LEVEL_VAR) else {
            return Ok(None);
        };
        let v = v.to_string_lossy();
        let level: Level = v.parse()?;
        if level > Level::detected() {
            return Err(format!(
                "{LEVEL_VAR}={v}: this CPU's widest level is {}",
                Level::detected()
            ));
        }
        Ok(Some(level))
    }

    /// Every level this CPU can run, narrowest first.
    pub fn available() -> Vec<Level> {
        Level::ALL
            .into_iter()
            .filter(|l| *l <= Level::detected())
            .collect()
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Level::Baseline => "baseline",
            Level::Avx2 => "avx2",
            Level::Avx512 => "avx512",
        }
    }

    /// What the baseline is on this target: `sse2`, `neon` or `scalar`.
    pub fn baseline_name() -> &'static str {
        if cfg!(target_arch = "x86_64") {
            "sse2"
        } else if cfg!(target_arch = "aarch64") {
            "neon"
        } else {
            "scalar"
        }
    }
}

impl std::fmt::Display for Level {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Level::Baseline => write!(f, "baseline ({})", Level::baseline_name()),
            other => f.write_str(other.as_str()),
        }
    }
}

impl std::str::FromStr for Level {
    type Err = String;
    fn from_str(s: &str) -> Result<Level, String> {
        Level::ALL
            .into_iter()
            .find(|l| l.as_str() == s.trim().to_ascii_lowercase())
            .ok_or_else(|| format!("{LEVEL_VAR}={s}: not a level (baseline, avx2 or avx512)"))
    }
}

/// `fn name(level, args…) -> R`: the `#[inline(always)]` function (or path) `body` compiled
/// for each [`Level`] and called at `level`, or the widest level the CPU has below it (so a
/// level the CPU lacks is never run).
macro_rules! multiversion {
    ($(#[$attr:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? = $body:expr;) => {
        $(#[$attr])*
        $vis fn $name(level: $crate::simd::Level, $($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                fn avx512($($arg: $ty),*) $(-> $ret)? { $body($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                fn avx2($($arg: $ty),*) $(-> $ret)? { $body($($arg),*) }
                match level.min($crate::simd::Level::detected()) {
                    // SAFETY: the CPU has every feature of the level (capped just above).
                    $crate::simd::Level::Avx512 => return unsafe { avx512($($arg),*) },
                    // SAFETY: as above.
                    $crate::simd::Level::Avx2 => return unsafe { avx2($($arg),*) },
                    $crate::simd::Level::Baseline => {}
                }
            }
            #[cfg(not(target_arch = "x86_64"))]
            let _ = level;
            $body($($arg),*)
        }
    };
}
pub(crate) use multiversion;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn levels_parse_order_and_cap() {
        assert_eq!("avx2".parse::<Level>(), Ok(Level::Avx2));
        assert_eq!(" AVX512 ".parse::<Level>(), Ok(Level::Avx512));
        let bad = "sse4".parse::<Level>().unwrap_err();
        assert!(
            bad.contains("COBIMO_SIMD=sse4") && bad.contains("baseline"),
            "{bad}"
        );
        assert!(Level::Baseline < Level::Avx2 && Level::Avx2 < Level::Avx512);
        let available = Level::available();
        assert_eq!(available[0], Level::Baseline);
        assert_eq!(*available.last().unwrap(), Level::detected());
        assert!(Level::active() <= Level::detected());
        #[cfg(target_arch = "x86_64")]
        assert_eq!(
            Level::detected() >= Level::Avx2,
            std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
        );
    }
}
