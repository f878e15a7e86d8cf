//! Random damage to a Parquet file: the reader answers with the table or an error naming
//! the file, never a panic. `cargo xtask fuzz` runs the same property for longer
//! (`PROPTEST_CASES`); CI runs the default count.

mod common;

use std::panic::{AssertUnwindSafe, catch_unwind};

use cobimo_data::{read_parquet, read_parquet_meta, write_parquet};
use common::sample;
use proptest::prelude::*;

/// Flips, overwrites, truncations and insertions, each at a random place.
#[derive(Debug, Clone)]
enum Edit {
    Flip(usize, u8),
    Overwrite(usize, Vec<u8>),
    Truncate(usize),
    Insert(usize, Vec<u8>),
}

fn edit() -> impl Strategy<Value = Edit> {
    prop_oneof![
        (any::<usize>(), 0u8..8).prop_map(|(i, b)| Edit::Flip(i, b)),
        (any::<usize>(), prop::collection::vec(any::<u8>(), 1..16))
            .prop_map(|(i, x)| Edit::Overwrite(i, x)),
        any::<usize>().prop_map(Edit::Truncate),
        (any::<usize>(), prop::collection::vec(any::<u8>(), 1..16))
            .prop_map(|(i, x)| Edit::Insert(i, x)),
    ]
}

fn apply(bytes: &mut Vec<u8>, e: &Edit) {
    let n = bytes.len();
    match e {
        Edit::Flip(i, b) => bytes[i % n] ^= 1 << b,
        Edit::Overwrite(i, x) => {
            for (k, v) in x.iter().enumerate() {
                let at = (i + k) % n;
                bytes[at] = *v;
            }
        }
        Edit::Truncate(i) => bytes.truncate(i % n),
        Edit::Insert(i, x) => {
            let at = i % n;
            bytes.splice(at..at, x.iter().copied());
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(
        std::env::var("PROPTEST_CASES").ok().and_then(|c| c.parse().ok()).unwrap_or(96)
    ))]

    #[test]
    fn a_damaged_parquet_file_never_panics_the_reader(edits in prop::collection::vec(edit(), 1..4)) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("d.parquet");
        write_parquet(&sample(64), &path).unwrap();
        let mut bytes = std::fs::read(&path).unwrap();
        for e in &edits {
            if bytes.is_empty() {
                break;
            }
            apply(&mut bytes, e);
        }
        std::fs::write(&path, &bytes).unwrap();
        let read = catch_unwind(AssertUnwindSafe(|| read_parquet(&path)));
        prop_assert!(read.is_ok(), "{edits:?}: read_parquet panicked");
        if let Ok(Err(e)) = read {
            prop_assert!(e.to_string().contains("d.parquet"), "{e}");
        }
        let meta = catch_unwind(AssertUnwindSafe(|| read_parquet_meta(&path)));
        prop_assert!(meta.is_ok(), "{edits:?}: read_parquet_meta panicked");
    }
}
