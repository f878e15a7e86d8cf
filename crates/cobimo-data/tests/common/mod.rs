//! Helpers shared by the data crate's integration tests. The Python fixtures live in the
//! workspace's tests/py/, shared with the end-to-end tests of the binary.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;

use cobimo_data::{Column, Dataset, DatasetMeta};

/// Runs one of `tests/py/*.py` with python3. The Python packages come from
/// `cargo xtask setup`; a missing one fails the test with that advice.
pub fn python(script: &str, args: &[&Path]) {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/py")
        .join(script);
    let out = Command::new("python3")
        .arg(&path)
        .args(args)
        .output()
        .expect("python3 is needed for this test (run `cargo xtask setup`)");
    assert!(
        out.status.success(),
        "{script} failed (run `cargo xtask setup` for h5py/minari/pyarrow):\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

pub fn read_json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

pub fn f32s(v: &serde_json::Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

pub fn bools(v: &serde_json::Value) -> Vec<bool> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_bool().unwrap())
        .collect()
}

/// A small dataset with every kind of column, and awkward floats.
pub fn sample(rows: usize) -> Dataset {
    let mut meta = DatasetMeta::new("hopper-medium-v2", 3, 2, "test");
    meta.extra.insert("note".into(), "made in a test".into());
    let mut ds = Dataset::empty(meta);
    let special = [
        0.0f32,
        -0.0,
        1e-40,
        f32::MAX,
        f32::MIN_POSITIVE,
        -3.25,
        1.0 / 3.0,
    ];
    for i in 0..rows {
        // Signs flip by row rather than adding an offset, which would turn -0.0 into 0.0.
        let sign = if i % 2 == 0 { 1.0 } else { -1.0 };
        let v = |k: usize| special[(i * 3 + k) % special.len()] * sign;
        ds.push(
            &[v(0), v(1), v(2)],
            &[v(3), -v(4)],
            v(5),
            &[v(6), v(0), -v(1)],
            i % 7 == 6,
            i % 11 == 10,
        );
    }
    ds.episode = Some((0..rows as i64).map(|i| i / 5).collect());
    ds.step = Some((0..rows as i64).map(|i| i % 5).collect());
    ds.extra.insert(
        "qpos".into(),
        Column::F32 {
            dim: 4,
            values: (0..rows * 4).map(|x| x as f32 * 0.1).collect(),
        },
    );
    ds.extra.insert(
        "recon_error".into(),
        Column::F32 {
            dim: 0,
            values: (0..rows).map(|x| x as f32).collect(),
        },
    );
    ds.extra.insert(
        "member".into(),
        Column::I64((0..rows as i64).map(|i| i % 7).collect()),
    );
    ds.extra.insert(
        "direction".into(),
        Column::Utf8(
            (0..rows)
                .map(|i| if i % 2 == 0 { "forward" } else { "backward" }.to_string())
                .collect(),
        ),
    );
    ds
}

/// Everything but where the rows came from.
pub fn same_rows(a: &cobimo_data::Dataset, b: &cobimo_data::Dataset) {
    assert_eq!(a.len(), b.len());
    assert_eq!(a.observations, b.observations);
    assert_eq!(a.actions, b.actions);
    assert_eq!(a.rewards, b.rewards);
    assert_eq!(a.next_observations, b.next_observations);
    assert_eq!((&a.terminals, &a.timeouts), (&b.terminals, &b.timeouts));
    assert_eq!((&a.episode, &a.step), (&b.episode, &b.step));
    assert_eq!(a.extra, b.extra);
    assert_eq!(
        (&a.meta.env, a.meta.obs_dim, a.meta.act_dim),
        (&b.meta.env, b.meta.obs_dim, b.meta.act_dim)
    );
}
