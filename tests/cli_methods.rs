//! End-to-end tests of the model-based baselines (`method = mopo | mobile | combo`): they run from
//! `cobimo run`, share the dataset and the forward ensemble with COBiMO's run of the same
//! seed, sweep as a `variant`, and appear in the report beside COBiMO.

mod common;

use serde_json::Value;

use common::{assert_clean_failure, cobimo, in_store, smoke_config, stderr, stdout};

/// A small rollout schedule for the smoke run's 60 updates: a refill every 20, 40 starts.
const SMALL: [&str; 4] = [
    "--set",
    "policy_rollouts.every=20",
    "--set",
    "policy_rollouts.starts=40",
];

fn keys(o: &std::process::Output) -> Value {
    assert!(o.status.success(), "{}", stderr(o));
    let v: Value = serde_json::from_str(stdout(o).lines().last().unwrap()).unwrap();
    v["keys"].clone()
}

#[test]
fn the_methods_run_on_the_cached_forward_ensemble() {
    let dir = tempfile::tempdir().unwrap();
    let s = dir.path().join("store");
    let s = s.to_str().unwrap();
    let config = smoke_config();
    let run = |method: &str| {
        let set = format!("method={method}");
        let args = [&["--json", "run", &config, "--set", &set][..], &SMALL[..]].concat();
        in_store(s, &args)
    };
    let cobimo_keys = keys(&run("cobimo"));
    for method in ["mopo", "mobile", "combo"] {
        let o = run(method);
        let k = keys(&o);
        let stages: Vec<&String> = k.as_object().unwrap().keys().collect();
        assert_eq!(
            stages,
            ["dataset", "dynamics (forward)", "policy"],
            "{method}: {k}"
        );
        for shared in ["dataset", "dynamics (forward)"] {
            assert_eq!(
                k[shared], cobimo_keys[shared],
                "{method} remade the {shared}"
            );
        }
        assert_ne!(k["policy"], cobimo_keys["policy"]);
        let log = stderr(&o);
        assert!(log.contains("dynamics: cached"), "{method}: {log}");
        assert!(log.contains("normalised score"), "{method}: {log}");
        // Same seed, same policy: the second run makes nothing.
        assert_eq!(keys(&run(method)), k, "{method}: a second run moved a key");
    }
    // The run folders say which method trained each policy.
    let table = stdout(&in_store(s, &["runs", "ls"]));
    for label in ["mopo (sac)", "mobile (sac)", "combo (cql)"] {
        assert!(table.contains(label), "{table}");
    }
    let ls = stdout(&in_store(s, &["runs", "ls", "--json"]));
    assert!(ls.contains(r#""method":"mobile""#), "{ls}");
    // MOPO's SAC is CQL without its penalty; another λ is another policy.
    let o = in_store(
        s,
        &[
            &[
                "--json",
                "run",
                &config,
                "--set",
                "method=mopo",
                "--set",
                "mopo.penalty_coef=2",
            ][..],
            &SMALL[..],
        ]
        .concat(),
    );
    assert!(stderr(&o).contains("policy: made"), "{}", stderr(&o));
    // Settings that cannot work are one-line errors naming the field.
    assert_clean_failure(
        &in_store(
            s,
            &[
                "run",
                &config,
                "--set",
                "method=mopo",
                "--set",
                "use_buffer=false",
            ],
        ),
        &["use_buffer"],
    );
    assert_clean_failure(
        &in_store(
            s,
            &[
                "run",
                &config,
                "--set",
                "method=combo",
                "--set",
                "learner.algo=td3bc",
            ],
        ),
        &["method", "learner.algo"],
    );
    assert_clean_failure(
        &in_store(s, &["run", &config, "--set", "method=mobo"]),
        &["mobo"],
    );
}

#[test]
fn a_sweep_puts_the_methods_beside_cobimo_in_the_report() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store");
    let out = dir.path().join("results");
    let sweep = dir.path().join("methods.toml");
    let sets: String = SMALL
        .chunks(2)
        .map(|p| {
            let (k, v) = p[1].split_once('=').unwrap();
            format!("{k:?} = {v}\n")
        })
        .collect();
    std::fs::write(
        &sweep,
        format!(
            "base = {:?}\n[set]\n{sets}[axes]\nseed = [0]\nvariant = [\"cobimo\", \"mopo\", \"mobile\", \"combo\", \"none\"]\n\"rollout.k1\" = [1, 2]\n",
            smoke_config()
        ),
    )
    .unwrap();
    let (st, sw, res) = (
        store.to_str().unwrap(),
        sweep.to_str().unwrap(),
        out.to_str().unwrap(),
    );
    let o = cobimo(&["--store", st, "sweep", sw, "--results", res]);
    assert!(o.status.success(), "{}", stderr(&o));
    // k1 does not apply to the methods without COBiMO's buffer: two COBiMO runs, one each.
    assert!(stderr(&o).contains("6 runs"), "{}", stderr(&o));
    let logs: String = std::fs::read_dir(out.join("logs"))
        .unwrap()
        .map(|e| std::fs::read_to_string(e.unwrap().path()).unwrap())
        .collect();
    assert_eq!(
        logs.matches("dynamics: made").count(),
        2,
        "forward and backward once: {logs}"
    );
    let o = cobimo(&["--store", st, "report", sw, "--results", res]);
    assert!(o.status.success(), "{}", stderr(&o));
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(
        md.contains("| dataset / setting | COBiMO | MOPO | MOBILE | COMBO | learner on D alone |"),
        "{md}"
    );
}
