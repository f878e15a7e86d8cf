//! D4RL and Minari import against files written by h5py and the real minari package.
#![cfg(feature = "hdf5")]

mod common;

use std::path::Path;
use std::process::Command;

use cobimo_data::{Column, D4rlOptions, DataError, MinariOptions, import_d4rl, import_minari};
use common::{bools, f32s, python, read_json};

#[test]
fn d4rl_file_imports_like_qlearning_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let (h5, exp) = (
        dir.path().join("hopper-medium-v2.hdf5"),
        dir.path().join("expected.json"),
    );
    python("make_d4rl.py", &[&h5, &exp]);
    let want = read_json(&exp);
    let ds = import_d4rl(&h5, &D4rlOptions::default()).unwrap();
    // 40 rows: the last is dropped and so are the three timeouts before it → 36.
    assert_eq!(ds.len(), want["rows"].as_u64().unwrap() as usize);
    assert_eq!(ds.len(), 36);
    assert_eq!(ds.observations, f32s(&want["observations"]));
    assert_eq!(ds.next_observations, f32s(&want["next_observations"]));
    assert_eq!(ds.actions, f32s(&want["actions"]));
    assert_eq!(ds.rewards, f32s(&want["rewards"]));
    assert_eq!(ds.terminals, bools(&want["terminals"]));
    assert!(ds.timeouts.iter().all(|t| !t));
    assert_eq!(ds.meta.env, "hopper-medium-v2");
    assert_eq!((ds.meta.obs_dim, ds.meta.act_dim), (3, 2));
    assert_eq!(ds.meta.ref_max_score, Some(3234.3));
    match &ds.extra["qpos"] {
        Column::F32 { dim, values } => {
            assert_eq!(*dim, 4);
            assert_eq!(values, &f32s(&want["qpos"]));
        }
        other => panic!("qpos is {other:?}"),
    }
    assert!(ds.extra.contains_key("qvel"));
    // Episodes: terminals at rows 6 and 21 end ids 0 and 2, timeouts at 13, 30 and 38 end
    // ids 1, 3 and 4; row 39 (id 5) is the dropped last row, so the last kept id is 4.
    let ep = ds.episode.as_ref().unwrap();
    assert_eq!(*ep.last().unwrap(), 4);
    assert_eq!(
        ds.step.as_ref().unwrap()[7],
        0,
        "row after the first terminal starts an episode"
    );
}

#[test]
fn d4rl_file_without_timeouts_uses_the_horizon() {
    let dir = tempfile::tempdir().unwrap();
    let (h5, exp) = (
        dir.path().join("old.hdf5"),
        dir.path().join("expected.json"),
    );
    python(
        "make_d4rl.py",
        &[&h5, &exp, Path::new("--no-timeouts"), Path::new("10")],
    );
    let want = read_json(&exp);
    let err = import_d4rl(&h5, &D4rlOptions::default()).unwrap_err();
    assert!(err.to_string().contains("--max-episode-steps"), "{err}");
    let opts = D4rlOptions {
        max_episode_steps: Some(10),
        ..Default::default()
    };
    let ds = import_d4rl(&h5, &opts).unwrap();
    assert_eq!(ds.len(), want["rows"].as_u64().unwrap() as usize);
    assert_eq!(ds.observations, f32s(&want["observations"]));
    assert_eq!(ds.next_observations, f32s(&want["next_observations"]));
}

/// Writes a D4RL-layout file with h5py from a Python expression per array.
fn write_h5(path: &Path, arrays: &str) {
    let script = format!(
        "import sys, h5py, numpy as np\nwith h5py.File(sys.argv[1], 'w') as f:\n{}",
        arrays
            .lines()
            .map(|l| format!("    {l}\n"))
            .collect::<String>()
    );
    let ok = Command::new("python3")
        .args(["-c", &script])
        .arg(path)
        .status()
        .unwrap();
    assert!(ok.success(), "h5py needed (cargo xtask setup)");
}

#[test]
fn bad_d4rl_files_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n);
    let base = "f['observations'] = np.zeros((5, 3))\nf['actions'] = np.zeros((5, 2))\nf['rewards'] = np.zeros(5)\nf['terminals'] = np.zeros(5, bool)\nf['timeouts'] = np.zeros(5, bool)";
    let cases: [(&str, String, &[&str]); 7] = [
        (
            "no-actions.hdf5",
            base.replace("f['actions'] = np.zeros((5, 2))\n", ""),
            &["'actions'", "missing"],
        ),
        (
            "short.hdf5",
            base.replace("f['rewards'] = np.zeros(5)", "f['rewards'] = np.zeros(4)"),
            &["'rewards'", "4 rows"],
        ),
        (
            "nan.hdf5",
            format!("{base}\nf['observations'][2, 1] = np.nan"),
            &["'observations'", "row 2"],
        ),
        (
            "inf-reward.hdf5",
            base.replace("np.zeros(5)\n", "np.array([0, 0, np.inf, 0, 0.])\n"),
            &["'rewards'", "inf"],
        ),
        (
            "one-row.hdf5",
            base.replace("(5,", "(1,")
                .replace("(5)", "(1)")
                .replace("zeros(5", "zeros(1"),
            &["empty"],
        ),
        (
            "flat-obs.hdf5",
            base.replace("np.zeros((5, 3))", "np.zeros(5)"),
            &["'observations'", "shape"],
        ),
        (
            // A declared size no machine holds (chunked, so h5py writes none of it): refused
            // before the allocation that would abort.
            "huge.hdf5",
            base.replace(
                "f['actions'] = np.zeros((5, 2))",
                "f.create_dataset('actions', shape=(2**40, 1024), dtype='f4', chunks=(1, 1024))",
            ),
            &["'actions'", "more than this machine has available"],
        ),
    ];
    for (name, arrays, needles) in cases {
        write_h5(&p(name), &arrays);
        let err = import_d4rl(&p(name), &D4rlOptions::default()).unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains(name), "{name}: {msg}");
        for n in needles {
            assert!(msg.contains(n), "{name}: {msg} lacks {n}");
        }
    }
    // Not HDF5 at all, and a truncated HDF5 file.
    std::fs::write(p("text.hdf5"), "not hdf5").unwrap();
    assert!(matches!(
        import_d4rl(&p("text.hdf5"), &D4rlOptions::default()).unwrap_err(),
        DataError::Hdf5 { .. }
    ));
    write_h5(&p("whole.hdf5"), base);
    let bytes = std::fs::read(p("whole.hdf5")).unwrap();
    std::fs::write(p("cut.hdf5"), &bytes[..bytes.len() / 3]).unwrap();
    let err = import_d4rl(&p("cut.hdf5"), &D4rlOptions::default()).unwrap_err();
    assert!(err.to_string().contains("cut.hdf5"), "{err}");
}

#[test]
fn minari_dataset_imports_with_its_episode_boundaries() {
    let dir = tempfile::tempdir().unwrap();
    let (root, exp) = (dir.path().join("minari"), dir.path().join("expected.json"));
    python("make_minari.py", &[&root, &exp]);
    let want = read_json(&exp);
    let path = Path::new(want["path"].as_str().unwrap());
    let meta_text = std::fs::read_to_string(path.join("data/metadata.json")).unwrap();
    assert!(
        meta_text.contains("Infinity"),
        "fixture should exercise Python's Infinity"
    );

    let ds = import_minari(path, &MinariOptions::default()).unwrap();
    assert_eq!(ds.len() as u64, want["total_steps"].as_u64().unwrap());
    assert_eq!(ds.len(), 12 + 5 + 12 + 9);
    assert_eq!(ds.meta.env, "pendulum/cobimo-test-v0");
    assert_eq!((ds.meta.obs_dim, ds.meta.act_dim), (3, 1));
    assert_eq!(
        (ds.meta.ref_min_score, ds.meta.ref_max_score),
        (Some(-1500.0), Some(-100.0))
    );

    let mut row = 0;
    for ep in want["episodes"].as_array().unwrap() {
        let obs = f32s(&ep["observations"]);
        let t = f32s(&ep["rewards"]).len();
        for i in 0..t {
            assert_eq!(
                ds.observation(row),
                &obs[i * 3..(i + 1) * 3],
                "s at episode row {i}"
            );
            assert_eq!(
                ds.next_observation(row),
                &obs[(i + 1) * 3..(i + 2) * 3],
                "s' at episode row {i}"
            );
            assert_eq!(
                ds.episode.as_ref().unwrap()[row],
                ep["id"].as_i64().unwrap()
            );
            assert_eq!(ds.step.as_ref().unwrap()[row], i as i64);
            assert_eq!(ds.terminals[row], bools(&ep["terminations"])[i]);
            assert_eq!(ds.timeouts[row], bools(&ep["truncations"])[i]);
            row += 1;
        }
    }
    assert_eq!(row, ds.len());
    // Episode ends: the 12-step ones are truncated (time limit), the others terminated.
    let ends: Vec<(bool, bool)> = ds
        .episodes()
        .iter()
        .map(|e| (e.complete, e.len == 12))
        .collect();
    assert_eq!(
        ends,
        vec![(true, true), (true, false), (true, true), (true, false)]
    );
    let eps = ds.episodes();
    assert!(ds.timeouts[11] && !ds.terminals[11] && ds.terminals[16] && eps.len() == 4);

    // The data/ folder itself works too; a folder without metadata does not.
    assert_eq!(
        import_minari(&path.join("data"), &MinariOptions::default()).unwrap(),
        ds
    );
    let err = import_minari(dir.path(), &MinariOptions::default()).unwrap_err();
    assert!(err.to_string().contains("metadata.json"), "{err}");
}

#[test]
fn minari_with_wrong_step_count_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let (root, exp) = (dir.path().join("minari"), dir.path().join("expected.json"));
    python("make_minari.py", &[&root, &exp]);
    let want = read_json(&exp);
    let path = Path::new(want["path"].as_str().unwrap());
    let md = path.join("data/metadata.json");
    let text = std::fs::read_to_string(&md)
        .unwrap()
        .replace("\"total_steps\": 38", "\"total_steps\": 40");
    std::fs::write(&md, text).unwrap();
    let msg = import_minari(path, &MinariOptions::default())
        .unwrap_err()
        .to_string();
    assert!(msg.contains("total_steps") && msg.contains("38"), "{msg}");
}
