//! Any bytes as a Parquet file: `read_parquet` and `read_parquet_meta` answer with a table
//! or an error, never a crash.

#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(
    init: cobimo_fuzz::abort_on_unguarded_panics(),
    |data: &[u8]| {
        let (_dir, path) = cobimo_fuzz::as_file(data, "input.parquet");
        let _ = cobimo_data::read_parquet_meta(&path);
        let _ = cobimo_data::read_parquet(&path);
    }
);
