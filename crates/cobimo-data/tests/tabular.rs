//! Tables other tools wrote (pandas, pyarrow, `np.savez_compressed`) with D4RL's names:
//! the raw layout gives exactly what the D4RL importer gives for the same arrays in HDF5,
//! the qlearning layout keeps its rows, and each hostile table is refused naming its field.
#![cfg(feature = "hdf5")]

mod common;

use cobimo_data::{
    D4rlOptions, DataError, TableOptions, import_d4rl, import_npz, import_parquet_table,
};
use common::{bools, f32s, python, read_json, same_rows};

fn opts() -> TableOptions {
    TableOptions {
        env: Some("hopper-medium-v2".into()),
        max_episode_steps: None,
    }
}

#[test]
fn pandas_parquet_and_npz_import_as_d4rl_does() {
    let dir = tempfile::tempdir().unwrap();
    python("make_tables.py", &[dir.path()]);
    let d4rl = import_d4rl(
        &dir.path().join("raw.hdf5"),
        &D4rlOptions {
            env: Some("hopper-medium-v2".into()),
            max_episode_steps: None,
        },
    )
    .unwrap();
    assert_eq!(d4rl.len(), 36, "40 rows less the last and three timeouts");
    let parquet = import_parquet_table(&dir.path().join("raw.parquet"), &opts()).unwrap();
    same_rows(&parquet, &d4rl);
    assert_eq!(parquet.meta.source, "parquet:raw.parquet");
    assert_eq!(parquet.meta.ref_max_score, Some(3234.3));
    let npz = import_npz(&dir.path().join("raw.npz"), &opts()).unwrap();
    same_rows(&npz, &d4rl);
    assert_eq!(npz.meta.source, "npz:raw.npz");

    // A table cobimo wrote reads back as it is, metadata or not.
    let ours = dir.path().join("ours.parquet");
    cobimo_data::write_parquet(&parquet, &ours).unwrap();
    same_rows(
        &import_parquet_table(&ours, &TableOptions::default()).unwrap(),
        &parquet,
    );
}

#[test]
fn a_qlearning_layout_keeps_every_row() {
    let dir = tempfile::tempdir().unwrap();
    python("make_tables.py", &[dir.path()]);
    let want = read_json(&dir.path().join("qlearning.json"));
    let ds = import_parquet_table(
        &dir.path().join("qlearning.parquet"),
        &TableOptions::default(),
    )
    .unwrap();
    assert_eq!(ds.len(), 40);
    assert_eq!(
        ds.meta.env, "qlearning",
        "the file name without its extension"
    );
    assert_eq!(ds.observations, f32s(&want["observations"]));
    assert_eq!(ds.next_observations, f32s(&want["next_observations"]));
    assert_eq!(ds.terminals, bools(&want["terminals"]));
    assert!(ds.timeouts.iter().all(|t| !t));
    // Episodes end at the terminals of rows 6 and 21.
    let ep = ds.episode.as_ref().unwrap();
    assert_eq!((ep[6], ep[7], ep[21], ep[22], ep[39]), (0, 1, 1, 2, 2));
    assert_eq!(ds.step.as_ref().unwrap()[7], 0);
}

#[test]
fn hostile_tables_are_refused_naming_the_field() {
    let dir = tempfile::tempdir().unwrap();
    python("make_tables.py", &[dir.path()]);
    for (file, field, needle) in [
        (
            "ragged.parquet",
            "observations",
            "row 17 has 4 values, the first row 3",
        ),
        (
            "bad_flag.parquet",
            "terminals",
            "row 9 is 2, expected a flag",
        ),
        ("null.parquet", "rewards", "1 null values"),
        ("no_actions.parquet", "actions", "missing"),
    ] {
        let err = import_parquet_table(&dir.path().join(file), &opts()).unwrap_err();
        match &err {
            DataError::Field { field: f, what, .. } => {
                assert_eq!(f, field, "{file}: {err}");
                assert!(what.contains(needle), "{file}: {err}");
            }
            other => panic!("{file}: {other}"),
        }
        assert!(err.to_string().contains(file), "{err}");
    }
    let not_zip = dir.path().join("raw.parquet");
    let err = import_npz(&not_zip, &opts()).unwrap_err();
    assert!(err.to_string().contains("not an npz (zip) file"), "{err}");
}
