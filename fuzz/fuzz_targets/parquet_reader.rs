//! Any bytes as a Parquet file: `read_parquet` and `read_parquet_meta` answer with a table
//! or an error, never a crash. A panic inside the decoder is caught by cobimo-data's guard
//! (and becomes an error), so the hook here aborts only on panics outside it.

#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(
    init: {
        std::panic::set_hook(Box::new(|info| {
            if !cobimo_data::panic_is_guarded() {
                eprintln!("{info}");
                std::process::abort();
            }
        }));
    },
    |data: &[u8]| {
        let dir = tempfile::tempdir().expect("a temporary folder");
        let path = dir.path().join("input.parquet");
        std::fs::write(&path, data).expect("the input is written");
        let _ = cobimo_data::read_parquet_meta(&path);
        let _ = cobimo_data::read_parquet(&path);
    }
);
