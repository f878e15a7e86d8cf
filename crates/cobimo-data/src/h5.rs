//! Small helpers over the `hdf5` crate: read a named array as `f32` or as flags, with the
//! file and field in every error.

use std::path::Path;

use hdf5::Group;

use crate::error::{DataError, Result};

pub(crate) fn open(path: &Path) -> Result<hdf5::File> {
    if !path.exists() {
        return Err(DataError::Io {
            path: path.to_path_buf(),
            source: std::io::Error::from(std::io::ErrorKind::NotFound),
        });
    }
    hdf5::File::open(path).map_err(|e| DataError::Hdf5 {
        path: path.to_path_buf(),
        what: format!("cannot open as HDF5 (not an HDF5 file, or truncated): {e}"),
    })
}

pub(crate) fn field_err(path: &Path, field: &str, what: impl Into<String>) -> DataError {
    DataError::Field {
        path: path.to_path_buf(),
        field: field.to_string(),
        what: what.into(),
    }
}

/// Refuses an array whose declared size this machine cannot hold: a damaged header can
/// declare terabytes, and the allocation would abort the process. (A compressed file may
/// hold more than its own size, so the bound is the memory, not the file.)
fn check_size(path: &Path, name: &str, shape: &[usize], bytes_per_value: u64) -> Result<()> {
    crate::memory::check_declared(path, name, shape, bytes_per_value)
}

/// A float (or integer) array, converted to `f32`, with its shape.
pub(crate) fn floats(path: &Path, group: &Group, name: &str) -> Result<(Vec<f32>, Vec<usize>)> {
    let ds = group
        .dataset(name)
        .map_err(|_| field_err(path, name, "missing (no such dataset in the file)"))?;
    let shape = ds.shape();
    check_size(path, name, &shape, 4)?;
    let values = ds
        .read_raw::<f32>()
        .map_err(|e| field_err(path, name, format!("cannot be read as numbers: {e}")))?;
    Ok((values, shape))
}

/// A boolean array, stored as HDF5 booleans (h5py's enum) or as numbers (non-zero = true).
pub(crate) fn flags(path: &Path, group: &Group, name: &str) -> Result<(Vec<bool>, Vec<usize>)> {
    let ds = group
        .dataset(name)
        .map_err(|_| field_err(path, name, "missing (no such dataset in the file)"))?;
    let shape = ds.shape();
    check_size(path, name, &shape, 4)?;
    if let Ok(v) = ds.read_raw::<bool>() {
        return Ok((v, shape));
    }
    let v = ds
        .read_raw::<f32>()
        .map_err(|e| field_err(path, name, format!("cannot be read as flags: {e}")))?;
    Ok((v.into_iter().map(|x| x != 0.0).collect(), shape))
}

/// Rows and row width of an `(N,)`, `(N, 1)` or `(N, D)` array.
pub(crate) fn rows_and_width(path: &Path, name: &str, shape: &[usize]) -> Result<(usize, usize)> {
    match shape {
        [n] => Ok((*n, 1)),
        [n, d] => Ok((*n, *d)),
        other => Err(field_err(
            path,
            name,
            format!("has shape {other:?}, expected (N,) or (N, D)"),
        )),
    }
}
