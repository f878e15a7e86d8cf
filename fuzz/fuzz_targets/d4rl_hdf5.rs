//! Any bytes as a D4RL HDF5 file: `import_d4rl` answers with a table or an error. A panic
//! on the Rust side is caught by cobimo-data's guard; a crash inside the HDF5 C library is
//! what this target exists to find.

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
        let path = dir.path().join("hopper-medium-v2.hdf5");
        std::fs::write(&path, data).expect("the input is written");
        let _ = cobimo_data::import_d4rl(&path, &cobimo_data::D4rlOptions::default());
    }
);
