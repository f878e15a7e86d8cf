//! Saving and loading tensors (safetensors) and configs (JSON), atomically.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{Device, Tensor};
use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::error::{NnError, Result};

fn io_err(path: &Path, e: cobimo_store::StoreError) -> NnError {
    match e {
        cobimo_store::StoreError::Io { path, source } => NnError::Io { path, source },
        other => NnError::File {
            path: path.to_path_buf(),
            what: other.to_string(),
        },
    }
}

/// Writes named tensors as one safetensors file. Names are sorted, so the same tensors give
/// the same bytes. A tensor with a NaN or an infinity is refused (nothing is written): a
/// diverged model or learner never reaches the store.
pub fn save_tensors(tensors: &BTreeMap<String, Tensor>, path: &Path) -> Result<()> {
    for (name, t) in tensors {
        let bad = t
            .flatten_all()?
            .to_dtype(candle_core::DType::F64)?
            .to_vec1::<f64>()?
            .into_iter()
            .filter(|x| !x.is_finite())
            .count();
        if bad > 0 {
            return Err(NnError::NotFinite {
                path: path.to_path_buf(),
                tensor: name.clone(),
                count: bad,
            });
        }
    }
    let bytes = safetensors::serialize(tensors.iter(), None).map_err(|e| NnError::File {
        path: path.to_path_buf(),
        what: format!("cannot serialise tensors: {e}"),
    })?;
    cobimo_store::write_atomic(path, |f| std::io::Write::write_all(f, &bytes))
        .map_err(|e| io_err(path, e))
}

/// Reads a safetensors file written by [`save_tensors`].
pub fn load_tensors(path: &Path, device: &Device) -> Result<HashMap<String, Tensor>> {
    if !path.exists() {
        return Err(NnError::Io {
            path: path.to_path_buf(),
            source: std::io::Error::from(std::io::ErrorKind::NotFound),
        });
    }
    candle_core::safetensors::load(path, device).map_err(|e| NnError::File {
        path: path.to_path_buf(),
        what: format!("not a readable safetensors file: {e}"),
    })
}

/// Takes one named tensor out of a loaded file, checking its shape.
pub fn take(
    map: &mut HashMap<String, Tensor>,
    path: &Path,
    name: &str,
    shape: &[usize],
) -> Result<Tensor> {
    let t = map.remove(name).ok_or_else(|| NnError::File {
        path: path.to_path_buf(),
        what: format!("no tensor '{name}'"),
    })?;
    if t.dims() != shape {
        return Err(NnError::File {
            path: path.to_path_buf(),
            what: format!(
                "tensor '{name}' has shape {:?}, expected {shape:?}",
                t.dims()
            ),
        });
    }
    Ok(t)
}

pub fn save_json(value: &impl Serialize, path: &Path) -> Result<()> {
    let text = serde_json::to_string_pretty(value).expect("serialisable");
    cobimo_store::write_atomic(path, |f| std::io::Write::write_all(f, text.as_bytes()))
        .map_err(|e| io_err(path, e))
}

pub fn load_json<T: DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|source| NnError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|e| NnError::File {
        path: path.to_path_buf(),
        what: format!("invalid JSON: {e}"),
    })
}
