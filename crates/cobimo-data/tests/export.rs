//! Export and back: import → export → import gives the same rows for D4RL's layout and
//! Minari's, and the real minari package loads what cobimo wrote.
#![cfg(feature = "hdf5")]

mod common;

use cobimo_data::{
    D4rlExport, D4rlOptions, MinariExport, MinariOptions, export_d4rl, export_minari, import_d4rl,
    import_minari,
};
use common::{python, read_json, same_rows};

#[test]
fn d4rl_round_trip_keeps_every_row() {
    let dir = tempfile::tempdir().unwrap();
    let h5 = dir.path().join("hopper-medium-v2.hdf5");
    python("make_d4rl.py", &[&h5, &dir.path().join("expected.json")]);
    let first = import_d4rl(&h5, &D4rlOptions::default()).unwrap();
    let out = dir.path().join("out.hdf5");
    export_d4rl(&first, &out, &D4rlExport::default()).unwrap();
    let opts = D4rlOptions {
        env: Some("hopper-medium-v2".into()),
        max_episode_steps: None,
    };
    let again = import_d4rl(&out, &opts).unwrap();
    // The dropped timeouts' episode boundaries survive as breaks in s' → s.
    same_rows(&again, &first);
    assert!(
        dir.path()
            .read_dir()
            .unwrap()
            .all(|e| { !e.unwrap().file_name().to_string_lossy().contains("partial") })
    );
}

#[test]
fn minari_round_trip_and_minari_loads_it() {
    let dir = tempfile::tempdir().unwrap();
    let src_root = dir.path().join("src");
    python(
        "make_minari.py",
        &[&src_root, &dir.path().join("expected.json")],
    );
    let first = import_minari(
        &src_root.join("pendulum/cobimo-test-v0"),
        &MinariOptions::default(),
    )
    .unwrap();
    let root = dir.path().join("out");
    let folder = root.join("cobimo/export-v0");
    std::fs::create_dir_all(folder.parent().unwrap()).unwrap();
    let opts = MinariExport {
        dataset_id: Some("cobimo/export-v0".into()),
    };
    export_minari(&first, &folder, &opts).unwrap();
    let mut again = import_minari(&folder, &MinariOptions::default()).unwrap();
    again.meta.env = first.meta.env.clone();
    same_rows(&again, &first);
    assert_eq!(
        (again.meta.ref_min_score, again.meta.ref_max_score),
        (Some(-1500.0), Some(-100.0))
    );
    // A second export into the same folder is refused and leaves it whole.
    let err = export_minari(&first, &folder, &opts).unwrap_err();
    assert!(err.to_string().contains("already exists"), "{err}");

    let loaded = dir.path().join("loaded.json");
    python(
        "load_minari.py",
        &[&root, std::path::Path::new("cobimo/export-v0"), &loaded],
    );
    let got = read_json(&loaded);
    assert_eq!(got["total_steps"], 38);
    assert_eq!(got["total_episodes"], 4);
    let eps = got["episodes"].as_array().unwrap();
    let steps: Vec<u64> = eps.iter().map(|e| e["steps"].as_u64().unwrap()).collect();
    assert_eq!(steps, [12, 5, 12, 9]);
    assert!(
        eps.iter()
            .all(|e| e["obs_rows"].as_u64() == e["steps"].as_u64().map(|s| s + 1))
    );
    assert_eq!(eps[1]["terminated"], true);
}
