//! Parquet round trips and every kind of bad file.

mod common;

use std::process::Command;

use cobimo_data::{
    Column, DataError, Dataset, DatasetMeta, read_parquet, read_parquet_meta, write_parquet,
};
use common::sample;

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn round_trip_is_bit_exact() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("d.parquet");
    // More rows than one row group, to cover batch boundaries.
    let ds = sample(70_000);
    write_parquet(&ds, &path).unwrap();
    let back = read_parquet(&path).unwrap();
    assert_eq!(bits(&back.observations), bits(&ds.observations));
    assert_eq!(bits(&back.actions), bits(&ds.actions));
    assert_eq!(bits(&back.next_observations), bits(&ds.next_observations));
    assert_eq!(bits(&back.rewards), bits(&ds.rewards));
    assert_eq!(back, ds);
    let (meta, rows) = read_parquet_meta(&path).unwrap();
    assert_eq!((meta, rows), (ds.meta.clone(), 70_000));
    // Reference scores came from the D4RL table via the env id.
    assert_eq!(back.meta.ref_min_score, Some(-20.272305));
}

#[test]
fn pyarrow_sees_the_documented_columns_and_metadata() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("d.parquet");
    write_parquet(&sample(20), &path).unwrap();
    let script = "import sys, pyarrow.parquet as pq\n\
        t = pq.read_table(sys.argv[1]); md = pq.read_metadata(sys.argv[1]).metadata\n\
        print(t.schema.to_string(show_schema_metadata=False))\n\
        print({k.decode(): v.decode() for k, v in md.items() if k.startswith(b'cobimo.')})\n\
        print('rows', t.num_rows, 'first obs', t.column('observations')[0].as_py())";
    let out = Command::new("python3")
        .args(["-c", script])
        .arg(&path)
        .output()
        .expect("python3");
    assert!(
        out.status.success(),
        "pyarrow failed (run `cargo xtask setup`): {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    for want in [
        "observations: fixed_size_list<item: float not null>[3] not null",
        "actions: fixed_size_list<item: float not null>[2] not null",
        "next_observations: fixed_size_list<item: float not null>[3] not null",
        "rewards: float not null",
        "terminals: bool not null",
        "timeouts: bool not null",
        "episode: int64 not null",
        "step: int64 not null",
        "direction: string not null",
        "'cobimo.env': 'hopper-medium-v2'",
        "'cobimo.obs_dim': '3'",
        "'cobimo.kind': 'dataset'",
        "'cobimo.ref_max_score': '3234.3'",
        "'cobimo.extra.note': 'made in a test'",
        "rows 20 first obs [0.0, -0.0, 9.99994610111476e-41]",
    ] {
        assert!(
            text.contains(want),
            "pyarrow output lacks {want:?}:\n{text}"
        );
    }
}

#[test]
fn non_finite_values_are_refused_on_write_and_the_old_file_survives() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("d.parquet");
    let good = sample(10);
    write_parquet(&good, &path).unwrap();
    let before = std::fs::read(&path).unwrap();
    let mut bad = good.clone();
    bad.next_observations[3 * 4 + 1] = f32::NAN;
    let err = write_parquet(&bad, &path).unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("next_observations") && msg.contains("row 4") && msg.contains("NaN"),
        "{msg}"
    );
    assert_eq!(
        std::fs::read(&path).unwrap(),
        before,
        "failed write touched the old file"
    );
    let leftovers: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
    assert_eq!(leftovers.len(), 1, "temporary file left behind");
}

#[test]
fn inconsistent_lengths_are_refused() {
    let mut ds = sample(10);
    ds.actions.pop();
    let msg = ds.validate().unwrap_err().to_string();
    assert!(
        msg.contains("'actions'") && msg.contains("expected 20"),
        "{msg}"
    );
    let mut ds = sample(10);
    ds.extra.insert("member".into(), Column::I64(vec![1, 2]));
    assert!(ds.validate().unwrap_err().to_string().contains("'member'"));
}

#[test]
fn truncated_and_foreign_files_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("d.parquet");
    write_parquet(&sample(100), &path).unwrap();
    let bytes = std::fs::read(&path).unwrap();

    let cut = dir.path().join("cut.parquet");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let err = read_parquet(&cut).unwrap_err();
    assert!(matches!(err, DataError::Parquet { .. }), "{err}");
    assert!(
        err.to_string().contains("cut.parquet") && err.to_string().contains("truncated"),
        "{err}"
    );

    let text = dir.path().join("notes.parquet");
    std::fs::write(&text, "hello").unwrap();
    assert!(matches!(
        read_parquet(&text).unwrap_err(),
        DataError::Parquet { .. }
    ));

    let missing = dir.path().join("missing.parquet");
    let err = read_parquet(&missing).unwrap_err();
    assert!(matches!(err, DataError::Io { .. }) && err.to_string().contains("missing.parquet"));

    // A Parquet file from another tool: same columns, none of our metadata.
    let foreign = dir.path().join("foreign.parquet");
    let script = "import sys, pyarrow as pa, pyarrow.parquet as pq\n\
        pq.write_table(pa.table({'observations': [[1.0, 2.0]], 'rewards': [1.0]}), sys.argv[1])";
    let ok = Command::new("python3")
        .args(["-c", script])
        .arg(&foreign)
        .status()
        .unwrap();
    assert!(ok.success(), "pyarrow needed (cargo xtask setup)");
    let err = read_parquet(&foreign).unwrap_err();
    assert!(matches!(err, DataError::NotOurs { .. }), "{err}");
    assert!(err.to_string().contains("cobimo.schema_version"), "{err}");
}

#[test]
fn schema_that_disagrees_with_metadata_shows_both() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("d.parquet");
    write_parquet(&sample(10), &path).unwrap();
    // Rewrite the metadata to claim 5-dim observations with pyarrow.
    let script = "import sys, pyarrow.parquet as pq\n\
        t = pq.read_table(sys.argv[1]); md = dict(pq.read_metadata(sys.argv[1]).metadata)\n\
        md[b'cobimo.obs_dim'] = b'5'\n\
        pq.write_table(t.replace_schema_metadata(md), sys.argv[1])";
    assert!(
        Command::new("python3")
            .args(["-c", script])
            .arg(&path)
            .status()
            .unwrap()
            .success()
    );
    let err = read_parquet(&path).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, DataError::Schema { .. }), "{msg}");
    assert!(
        msg.contains("column 'observations'")
            && msg.contains("expected:")
            && msg.contains("found:"),
        "{msg}"
    );
}

#[test]
fn nulls_are_refused_on_read() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("d.parquet");
    write_parquet(&sample(10), &path).unwrap();
    let script = "import sys, pyarrow as pa, pyarrow.parquet as pq\n\
        t = pq.read_table(sys.argv[1]); md = pq.read_metadata(sys.argv[1]).metadata\n\
        r = t.column('rewards').to_pylist(); r[2] = None\n\
        i = t.schema.get_field_index('rewards')\n\
        t = t.set_column(i, pa.field('rewards', pa.float32()), pa.array(r, pa.float32()))\n\
        pq.write_table(t.replace_schema_metadata(md), sys.argv[1])";
    assert!(
        Command::new("python3")
            .args(["-c", script])
            .arg(&path)
            .status()
            .unwrap()
            .success()
    );
    let msg = read_parquet(&path).unwrap_err().to_string();
    assert!(msg.contains("'rewards'") && msg.contains("null"), "{msg}");
}

#[test]
fn empty_dataset_is_refused_on_read() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("d.parquet");
    write_parquet(&Dataset::empty(DatasetMeta::new("x", 2, 1, "test")), &path).unwrap();
    assert!(matches!(
        read_parquet(&path).unwrap_err(),
        DataError::Empty { .. }
    ));
}

#[test]
fn episodes_follow_the_episode_column_or_the_flags() {
    let mut ds = Dataset::empty(DatasetMeta::new("x", 1, 1, "test"));
    for (r, term, timeout) in [
        (1.0, false, false),
        (2.0, true, false),
        (3.0, false, false),
        (4.0, false, true),
        (5.0, false, false),
    ] {
        ds.push(&[0.0], &[0.0], r, &[0.0], term, timeout);
    }
    let eps = ds.episodes();
    let got: Vec<(f64, usize, bool)> = eps.iter().map(|e| (e.ret, e.len, e.complete)).collect();
    assert_eq!(got, vec![(3.0, 2, true), (7.0, 2, true), (5.0, 1, false)]);
    ds.episode = Some(vec![0, 0, 0, 1, 1]);
    ds.terminals = vec![false; 5];
    ds.timeouts = vec![false; 5];
    let got: Vec<(f64, usize)> = ds.episodes().iter().map(|e| (e.ret, e.len)).collect();
    assert_eq!(got, vec![(6.0, 3), (9.0, 2)]);
}
