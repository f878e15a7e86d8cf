//! Device choice from a config string.

use candle_core::Device;

use crate::error::{NnError, Result};

/// `cpu` or `cuda:N`. A CUDA device needs candle's `cuda` feature.
pub fn device(spec: &str) -> Result<Device> {
    match spec {
        "cpu" => Ok(Device::Cpu),
        s if s.starts_with("cuda") => {
            let ordinal: usize = match s.strip_prefix("cuda").unwrap_or_default() {
                "" => 0,
                rest => rest
                    .strip_prefix(':')
                    .and_then(|n| n.parse().ok())
                    .ok_or_else(|| NnError::BadDevice(s.to_string()))?,
            };
            if !candle_core::utils::cuda_is_available() {
                return Err(NnError::NoCuda(s.to_string()));
            }
            Device::new_cuda(ordinal).map_err(|e| NnError::DeviceOpen {
                spec: s.to_string(),
                cause: without_backtrace(e).to_string(),
            })
        }
        other => Err(NnError::BadDevice(other.to_string())),
    }
}

/// The error itself, without the backtrace candle attaches when `RUST_BACKTRACE` is set
/// (a device that cannot be opened is the user's one-line error, not a crash report).
fn without_backtrace(e: candle_core::Error) -> candle_core::Error {
    match e {
        candle_core::Error::WithBacktrace { inner, .. } => without_backtrace(*inner),
        e => e,
    }
}
