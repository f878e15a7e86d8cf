//! Decoders that panic on damaged input (parquet's byte-stream-split decoder indexes past
//! the end of a corrupted page) are called under a guard, as are the HDF5 importers, so a
//! damaged file is an error that names it. The process's panic hook asks [`panic_is_guarded`] to stay quiet for
//! these.

use std::cell::Cell;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::Path;

use crate::error::{DataError, Result};

thread_local! {
    static GUARDED: Cell<bool> = const { Cell::new(false) };
}

/// Whether this thread is inside a guarded decoder call (a panic hook stays quiet then:
/// the panic becomes an error).
pub fn panic_is_guarded() -> bool {
    GUARDED.with(Cell::get)
}

/// `read` of `path`, with a panic inside turned into an error naming the file.
pub(crate) fn guarded<T>(path: &Path, read: impl FnOnce() -> Result<T>) -> Result<T> {
    let was = GUARDED.with(|g| g.replace(true));
    let out = catch_unwind(AssertUnwindSafe(read));
    GUARDED.with(|g| g.set(was));
    out.unwrap_or_else(|_| {
        Err(DataError::NotOurs {
            path: path.to_path_buf(),
            what: "the file is damaged: its decoder failed on it".into(),
        })
    })
}
