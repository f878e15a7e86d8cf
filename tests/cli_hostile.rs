//! End-to-end tests of the `cobimo` binary against hostile input: invalid config values,
//! damaged artifacts, the store graph `gc` must keep, diverging training, environments that
//! do not fit the data. Each must end in a clean result or one error line naming its cause,
//! never a panic, and never leave a wrong artifact in the store.

mod common;

use std::path::Path;

use cobimo_store::Store;
use serde_json::Value;

use common::{assert_clean_failure, collect_umaze, in_store, smoke_config, stderr, stdout};

/// The kinds present in a store (its artifact folders' parents).
fn kinds(root: &Path) -> Vec<String> {
    match Store::open(root) {
        Ok(s) => s.list().unwrap().into_iter().map(|m| m.kind).collect(),
        Err(_) => Vec::new(),
    }
}

#[test]
fn invalid_config_values_are_refused_before_anything_runs() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("store");
    let s = root.to_str().unwrap();
    let config = smoke_config();

    // A value in the file is named by its dot path, its file and line.
    let text = std::fs::read_to_string(&config).unwrap();
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, text.replace("steps = 1500", "steps = 0")).unwrap();
    let line = text
        .lines()
        .position(|l| l == "steps = 1500")
        .expect("the smoke config collects 1500 steps")
        + 1;
    let o = in_store(s, &["--json", "run", bad.to_str().unwrap()]);
    assert_clean_failure(
        &o,
        &[
            "data.collect.steps: must be at least 1, got 0",
            &format!("bad.toml:{line}"),
        ],
    );
    std::fs::write(&bad, text.replace("noise = 0.5", "noise = nan")).unwrap();
    let o = in_store(s, &["--json", "run", bad.to_str().unwrap()]);
    assert_clean_failure(&o, &["data.collect.noise: must be finite", "bad.toml:"]);

    // Each override: one line naming the field and the --set that gave it.
    for (sets, says) in [
        (&["rollout.size=0"][..], "rollout.size: must be in 1..="),
        (
            &["rollout.size=1000000000000"],
            "rollout.size: must be in 1..=",
        ),
        (
            &["rollout.candidates=0"],
            "rollout.candidates: must be at least 1",
        ),
        (
            &["rollout.batch_starts=0"],
            "rollout.batch_starts: must be at least 1",
        ),
        (
            &["rollout.range_margin=-0.1"],
            "rollout.range_margin: must be at least 0",
        ),
        (
            &["rollout.k2=0", "rollout.k1=0"],
            "rollout.k1: variant cobimo with k1 = 0 and k2 = 0 makes no transitions",
        ),
        (
            &["learner.cql.batch_size=0"],
            "learner.cql.batch_size: must be at least 1",
        ),
        (
            &["learner.bcq.batch_size=0"],
            "learner.bcq.batch_size: must be at least 1",
        ),
        (&["learner.steps=0"], "learner.steps: must be at least 1"),
        (
            &["learner.eval_episodes=0"],
            "learner.eval_episodes: must be at least 1",
        ),
        (
            &["learner.cql.critic_lr=-1e-3"],
            "learner.cql.critic_lr: must be positive",
        ),
        (
            &["learner.real_ratio=1.5"],
            "learner.real_ratio: must be in [0, 1]",
        ),
        (
            &["cvae.latent_dim=0"],
            "cvae.latent_dim: must be at least 1",
        ),
        (&["cvae.kl_weight=-1"], "cvae.kl_weight: must be at least 0"),
        (
            &["dynamics.learning_rate=nan"],
            "dynamics.learning_rate: must be finite",
        ),
        (
            &["dynamics.max_epochs=0"],
            "dynamics.max_epochs: must be at least 1",
        ),
        (
            &["dynamics.elites=9"],
            "dynamics.elites: must be at most 3 (members)",
        ),
        (
            &["data.collect.env=pointmaze-nope"],
            "unknown environment 'pointmaze-nope'",
        ),
        (&["device=gpu"], "device: must be cpu, cuda or cuda:N"),
        (&["rollout.k1=abc"], "rollout.k1: invalid type"),
    ] {
        let mut args = vec!["run", config.as_str()];
        for set in sets {
            args.extend(["--set", set]);
        }
        let last = sets.last().unwrap();
        assert_clean_failure(&in_store(s, &args), &[says, &format!("--set {last}")]);
    }
    assert!(
        kinds(&root).is_empty(),
        "a refused config made {:?}",
        kinds(&root)
    );
}

#[test]
fn damage_is_repaired_and_gc_keeps_what_made_the_data() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("store");
    let s = root.to_str().unwrap();
    let config = smoke_config();
    let first = in_store(s, &["--json", "run", &config]);
    assert!(first.status.success(), "{}", stderr(&first));
    let summary: Value = serde_json::from_str(stdout(&first).lines().last().unwrap()).unwrap();
    let key = |stage: &str| summary["keys"][stage].as_str().unwrap().to_string();
    let store = Store::open(&root).unwrap();
    let folder = |stage: &str| {
        store
            .get(&key(stage).parse().unwrap())
            .unwrap()
            .unwrap()
            .dir
    };

    // One flipped byte in a model, a policy without its manifest.
    let weights = folder("dynamics (forward)").join("model.safetensors");
    let mut bytes = std::fs::read(&weights).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x40;
    std::fs::write(&weights, bytes).unwrap();
    let policy_dir = folder("policy");
    std::fs::remove_file(policy_dir.join("manifest.json")).unwrap();

    let ls = in_store(s, &["store", "ls"]);
    assert!(stdout(&ls).contains("1 stray folders"), "{}", stdout(&ls));
    let verify = in_store(s, &["store", "verify"]);
    assert!(!verify.status.success());
    assert!(
        stdout(&verify).contains("model.safetensors")
            && stdout(&verify).contains("no manifest.json"),
        "{}",
        stdout(&verify)
    );

    // The next run moves both aside and makes them again, to the same keys.
    let second = in_store(s, &["--json", "run", &config]);
    assert!(second.status.success(), "{}", stderr(&second));
    let again: Value = serde_json::from_str(stdout(&second).lines().last().unwrap()).unwrap();
    assert_eq!(again["keys"], summary["keys"]);
    assert_eq!(again["score"], summary["score"]);
    assert!(in_store(s, &["store", "verify"]).status.success());

    // gc keeping the policy keeps the collection its dataset came from.
    let gc = in_store(s, &["store", "gc", "--keep", &key("policy")]);
    assert!(gc.status.success(), "{}", stderr(&gc));
    let left = kinds(&root);
    assert!(
        left.contains(&"collect".to_string()) && left.contains(&"dataset".to_string()),
        "{left:?}"
    );
    let third = in_store(s, &["--json", "run", &config, "--plan"]);
    assert!(third.status.success(), "{}", stderr(&third));
    let plan: Value = serde_json::from_str(stdout(&third).trim()).unwrap();
    assert_eq!(
        plan["to_make"],
        0,
        "after gc --keep POLICY the run needs nothing made: {}",
        stderr(&third)
    );

    // An evaluation of no episodes is refused.
    let o = in_store(
        s,
        &[
            "eval",
            &key("policy"),
            "--env",
            "pointmaze-umaze",
            "--episodes",
            "0",
        ],
    );
    assert_clean_failure(&o, &["episodes: must be at least 1"]);

    // A policy folder outside the store that records no environment needs --env.
    let bare = dir.path().join("bare-policy");
    std::fs::create_dir(&bare).unwrap();
    let from = folder("policy");
    for file in ["learner.json", "learner.safetensors"] {
        std::fs::copy(from.join(file), bare.join(file)).unwrap();
    }
    let o = in_store(s, &["eval", bare.to_str().unwrap(), "--episodes", "1"]);
    assert_clean_failure(&o, &["bare-policy", "records no environment", "--env"]);
}

#[test]
fn environments_are_checked_before_training() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("store");
    let s = root.to_str().unwrap();
    let data = dir.path().join("maze.parquet");
    let d = data.to_str().unwrap();
    assert!(collect_umaze(300, d).status.success());
    let learn = |env: &str| {
        in_store(
            s,
            &["learn", "--data", d, "--env", env, "--steps", "100000"],
        )
    };
    assert_clean_failure(
        &learn("pendulum"),
        &["environment 'pendulum' has 3-dim observations and 1-dim actions"],
    );
    assert_clean_failure(
        &learn("hopper-nope"),
        &["unknown environment 'hopper-nope'", "known: pendulum"],
    );
    assert!(!kinds(&root).contains(&"policy".to_string()));
    let o = in_store(s, &["rollout", "--data", d, "--size", "0"]);
    assert_clean_failure(&o, &["rollout.size: must be in 1..=", "got 0"]);
}

#[test]
fn diverging_training_stores_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("store");
    let s = root.to_str().unwrap();
    // A dataset with one observation of 3e38: finite, so accepted, but its squares are not.
    let data = dir.path().join("maze.parquet");
    assert!(collect_umaze(300, data.to_str().unwrap()).status.success());
    let mut ds = cobimo_data::read_parquet(&data).unwrap();
    ds.observations[7] = 3e38;
    ds.next_observations[7] = -3e38;
    let bad = dir.path().join("huge.parquet");
    cobimo_data::write_parquet(&ds, &bad).unwrap();
    let b = bad.to_str().unwrap();

    let o = in_store(
        s,
        &[
            "train",
            "dynamics",
            "--direction",
            "forward",
            "--data",
            b,
            "--set",
            "max_epochs=2",
            "--set",
            "hidden=[8]",
            "--set",
            "weight_decay=[0.0, 0.0]",
        ],
    );
    assert_clean_failure(&o, &["diverged"]);
    let o = in_store(
        s,
        &[
            "learn",
            "--algo",
            "bc",
            "--data",
            data.to_str().unwrap(),
            "--steps",
            "200",
            "--set",
            "bc.lr=1e30",
        ],
    );
    assert_clean_failure(&o, &["diverged at step"]);
    let left = kinds(&root);
    assert!(
        !left.contains(&"dynamics".to_string()) && !left.contains(&"policy".to_string()),
        "a diverged model was stored: {left:?}"
    );
}
