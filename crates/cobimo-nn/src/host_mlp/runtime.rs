//! Where host passes run: on the thread pool, on the CPU, over host slices of tensors.

use super::*;

/// Runs `f` on one of the thread pool's workers (directly when already on one): the
/// parallel sections inside it then split work among the workers without each being
/// handed over from, and waited on by, an outside thread — a step has a few dozen.
pub fn on_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    if rayon::current_thread_index().is_some() {
        f()
    } else {
        rayon::join(f, || ()).0
    }
}

/// Whether learners run their steps as host passes for tensors on `device`: on the CPU,
/// unless `COBIMO_UNFUSED` asks for stock candle ops (what other devices run).
pub fn host_path(device: &candle_core::Device) -> bool {
    device.is_cpu() && !crate::ops::unfused()
}

/// Runs `f` on the host values of `tensors` when all are contiguous f32 on the CPU (and
/// the fused path is not switched off), else returns `None`.
pub fn with_host_slices<R>(tensors: &[&Tensor], f: impl FnOnce(&[&[f32]]) -> R) -> Option<R> {
    if crate::ops::unfused() {
        return None;
    }
    if !tensors
        .iter()
        .all(|t| t.device().is_cpu() && t.dtype() == DType::F32 && t.is_contiguous())
    {
        return None;
    }
    let guards: Vec<_> = tensors.iter().map(|t| t.storage_and_layout()).collect();
    let mut slices = Vec::with_capacity(guards.len());
    for (storage, layout) in &guards {
        let Storage::Cpu(cpu) = &**storage else {
            return None;
        };
        let data = cpu.as_slice::<f32>().ok()?;
        let (a, b) = layout.contiguous_offsets()?;
        slices.push(&data[a..b]);
    }
    Some(f(&slices))
}
