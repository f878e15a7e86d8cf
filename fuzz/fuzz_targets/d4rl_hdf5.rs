//! Any bytes as a D4RL HDF5 file: `import_d4rl` answers with a table or an error. A crash
//! inside the HDF5 C library is what this target exists to find.

#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(
    init: cobimo_fuzz::abort_on_unguarded_panics(),
    |data: &[u8]| {
        let (_dir, path) = cobimo_fuzz::as_file(data, "hopper-medium-v2.hdf5");
        let _ = cobimo_data::import_d4rl(&path, &cobimo_data::D4rlOptions::default());
    }
);
