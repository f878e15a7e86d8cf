//! End-to-end tests of the `cobimo` binary: one stage at a time: `train`, `rollout`, `learn`
//! with every learner, `fidelity`.

mod common;

use cobimo_store::Store;
use serde_json::{Value, json};

use common::{assert_clean_failure, cobimo, collect_umaze, in_store, smoke_config, stderr, stdout};

#[test]
fn train_components_once_then_cache_hits() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("umaze.parquet");
    let store = dir.path().join("store");
    let (d, s) = (data.to_str().unwrap(), store.to_str().unwrap());
    let o = collect_umaze(600, d);
    assert!(o.status.success(), "{}", stderr(&o));
    let dynamics = [
        "--store",
        s,
        "train",
        "dynamics",
        "--data",
        d,
        "--direction",
        "backward",
        "--set",
        "members=3",
        "--set",
        "elites=2",
        "--set",
        "hidden=[16,16]",
        "--set",
        "weight_decay=[0,0,0]",
        "--set",
        "max_epochs=2",
    ];
    let first = cobimo(&dynamics);
    assert!(first.status.success(), "{}", stderr(&first));
    assert!(
        stderr(&first).contains("dynamics: made"),
        "{}",
        stderr(&first)
    );
    let second = cobimo(&dynamics);
    assert!(
        stderr(&second).contains("dynamics: cached"),
        "{}",
        stderr(&second)
    );
    assert_eq!(stdout(&first), stdout(&second), "the same key both times");
    // Human text by default; with --json the documented object.
    assert!(
        stdout(&first).starts_with("dynamics "),
        "{}",
        stdout(&first)
    );
    let json = cobimo(&[&dynamics[..], &["--json"]].concat());
    let v: Value = serde_json::from_str(stdout(&json).trim()).unwrap();
    assert_eq!(v["kind"], "dynamics");
    assert!(stdout(&first).contains(v["key"].as_str().unwrap()));
    assert!(std::path::Path::new(v["dir"].as_str().unwrap()).is_dir());

    let cvae = [
        "--store",
        s,
        "train",
        "cvae",
        "--data",
        d,
        "--direction",
        "forward",
        "--set",
        "hidden=[16]",
        "--set",
        "iterations=20",
    ];
    let o = cobimo(&cvae);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&cobimo(&cvae)).contains("cvae: cached"));

    // One dataset, one ensemble, one CVAE; the ensemble's manifest names the dataset.
    let store = Store::open(&store).unwrap();
    let manifests = store.list().unwrap();
    let kinds: Vec<&str> = manifests.iter().map(|m| m.kind.as_str()).collect();
    assert_eq!(kinds, vec!["cvae", "dataset", "dynamics"]);
    let dataset = manifests.iter().find(|m| m.kind == "dataset").unwrap();
    let dyn_m = manifests.iter().find(|m| m.kind == "dynamics").unwrap();
    assert_eq!(dyn_m.inputs, vec![dataset.key]);
    assert_eq!(dyn_m.metrics["epochs"], 2);
    assert!(
        dyn_m.files.contains_key("model.safetensors") && dyn_m.files.contains_key("model.json")
    );

    assert_clean_failure(
        &in_store(
            s,
            &[
                "train",
                "dynamics",
                "--data",
                d,
                "--direction",
                "forward",
                "--set",
                "widht=3",
            ],
        ),
        &["widht"],
    );
    assert_clean_failure(
        &in_store(
            s,
            &[
                "train",
                "dynamics",
                "--data",
                d,
                "--direction",
                "forward",
                "--set",
                "elites=9",
            ],
        ),
        &["elites"],
    );
    assert_clean_failure(
        &in_store(
            s,
            &[
                "train",
                "cvae",
                "--data",
                "/no/data.parquet",
                "--direction",
                "forward",
            ],
        ),
        &["/no/data.parquet"],
    );
}

#[test]
fn rollout_reuses_components_across_k1_and_variants() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("umaze.parquet");
    let buf = dir.path().join("buffer.parquet");
    let store = dir.path().join("store");
    let (d, s) = (data.to_str().unwrap(), store.to_str().unwrap());
    let o = collect_umaze(800, d);
    assert!(o.status.success(), "{}", stderr(&o));
    let tiny = [
        "--set",
        "dynamics.members=3",
        "--set",
        "dynamics.elites=2",
        "--set",
        "dynamics.hidden=[16,16]",
        "--set",
        "dynamics.weight_decay=[0,0,0]",
        "--set",
        "dynamics.max_epochs=2",
        "--set",
        "cvae.hidden=[16]",
        "--set",
        "cvae.iterations=20",
        "--set",
        "rollout.range_margin=1.0",
    ];
    let run = |extra: &[&str]| {
        let mut args = vec![
            "--store",
            s,
            "rollout",
            "--data",
            d,
            "--size",
            "300",
            "--candidates",
            "3",
        ];
        args.extend_from_slice(extra);
        args.extend_from_slice(&tiny);
        cobimo(&args)
    };
    let first = run(&["--k1", "2", "--k2", "2", "--out", buf.to_str().unwrap()]);
    assert!(first.status.success(), "{}", stderr(&first));
    let second = run(&["--k1", "3", "--k2", "2"]);
    assert!(second.status.success(), "{}", stderr(&second));
    let third = run(&["--k1", "3", "--k2", "2", "--variant", "forward-only"]);
    assert!(third.status.success(), "{}", stderr(&third));
    let again = run(&["--k1", "3", "--k2", "2"]);
    assert_eq!(stdout(&again), stdout(&second), "same buffer key");
    assert!(
        stderr(&again).contains("buffer: cached"),
        "{}",
        stderr(&again)
    );

    // The components were trained once: one dataset, two ensembles, two CVAEs, three buffers.
    let st = Store::open(&store).unwrap();
    let count = |k: &str| st.list().unwrap().iter().filter(|m| m.kind == k).count();
    assert_eq!(
        (
            count("dataset"),
            count("dynamics"),
            count("cvae"),
            count("buffer")
        ),
        (1, 2, 2, 3)
    );
    let m = st
        .list()
        .unwrap()
        .into_iter()
        .find(|m| m.kind == "buffer")
        .unwrap();
    assert_eq!(m.inputs.len(), 5);
    assert!(
        m.metrics["stats"]["forward"]["recon_error_chosen"]
            .as_f64()
            .unwrap()
            <= m.metrics["stats"]["forward"]["recon_error_all"]
                .as_f64()
                .unwrap()
                + 1e-9
    );

    // The copied buffer is a Parquet table of kind buffer with the provenance columns.
    let o = cobimo(&["data", "info", buf.to_str().unwrap(), "--json"]);
    let info: Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(info["kind"], "buffer");
    assert_eq!(info["rows"], 300);
    for col in [
        "direction",
        "offset",
        "origin",
        "candidate",
        "recon_error",
        "member",
        "trajectory",
    ] {
        assert!(
            info["extra_columns"][col].is_string(),
            "missing {col}: {info}"
        );
    }
    assert_clean_failure(&run(&["--variant", "sideways"]), &["sideways"]);
}

#[test]
fn every_learner_runs_on_the_same_components() {
    let dir = tempfile::tempdir().unwrap();
    let s = dir.path().join("store");
    let s = s.to_str().unwrap();
    let config = smoke_config();
    let first = in_store(s, &["--json", "run", &config]);
    assert!(first.status.success(), "{}", stderr(&first));
    for (algo, sets) in [
        (
            "bcq",
            &[
                "learner.bcq.hidden=[32,32]",
                "learner.bcq.vae_hidden=[32,32]",
            ][..],
        ),
        (
            "bear",
            &[
                "learner.bear.hidden=[32,32]",
                "learner.bear.vae_hidden=[32,32]",
                "learner.bear.warmup_steps=20",
            ][..],
        ),
        ("bc", &["learner.bc.policy=gaussian"][..]),
        ("td3bc", &["learner.td3bc.hidden=[32,32]"][..]),
        (
            "iql",
            &[
                "learner.iql.hidden=[32,32]",
                "learner.iql.policy=deterministic",
            ][..],
        ),
    ] {
        let mut args = vec!["--store", s, "--json", "run", &config];
        let algo_set = format!("learner.algo={algo}");
        for set in std::iter::once(algo_set.as_str()).chain(sets.iter().copied()) {
            args.extend(["--set", set]);
        }
        let o = cobimo(&args);
        assert!(o.status.success(), "{algo}: {}", stderr(&o));
        let err = stderr(&o);
        // Only the learner is new: dataset, models, CVAEs and buffer come from the store.
        assert!(err.contains("policy: made"), "{algo}: {err}");
        for stage in ["dynamics", "cvae", "buffer"] {
            assert!(
                !err.contains(&format!("{stage}: made")),
                "{algo} remade {stage}: {err}"
            );
        }
        let result: Value = serde_json::from_str(stdout(&o).lines().last().unwrap()).unwrap();
        assert_eq!(result["algo"], algo);
        let key = result["policy"].as_str().unwrap().to_string();
        // No --env: the policy's own evaluation names it.
        let e = in_store(s, &["eval", &key, "--episodes", "2", "--json"]);
        assert!(e.status.success(), "{algo}: {}", stderr(&e));
        let e: Value = serde_json::from_str(&stdout(&e)).unwrap();
        assert_eq!(e["episodes"], 2, "{algo}");
        assert_eq!(e["env"], "pointmaze-umaze", "{algo}");

        // Out as ONNX where the action is one network; onnxruntime runs it.
        let model = dir.path().join(format!("{algo}.onnx"));
        let o = in_store(
            s,
            &["policy", "export", &key, "--onnx", model.to_str().unwrap()],
        );
        if matches!(algo, "bcq" | "bear") {
            assert_clean_failure(&o, &[algo, "not by one network"]);
            assert!(!model.exists());
            continue;
        }
        assert!(o.status.success(), "{algo}: {}", stderr(&o));
        let (obs, out) = (dir.path().join("obs.json"), dir.path().join("actions.json"));
        let rows: Vec<f32> = (0..40).map(|i| i as f32 * 0.1 - 2.0).collect();
        std::fs::write(&obs, json!({"obs_dim": 4, "obs": rows}).to_string()).unwrap();
        common::py_fixture("run_onnx.py", &[&model, &obs, &out]);
        let ran: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
        assert_eq!(ran["action"].as_array().unwrap().len(), 20, "{algo}");
        assert_eq!(ran["metadata"]["cobimo.algo"], algo);
        assert_eq!(ran["metadata"]["cobimo.env"], "pointmaze-umaze");
    }
    assert_clean_failure(
        &in_store(s, &["--json", "run", &config, "--set", "learner.algo=sac"]),
        &["sac"],
    );
}

#[test]
fn fidelity_replays_every_rollout_kind_in_the_simulator() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store");
    let out = dir.path().join("fidelity");
    let config = smoke_config();
    let args = [
        "--store",
        store.to_str().unwrap(),
        "fidelity",
        &config,
        "--starts",
        "40",
        "--horizon",
        "3",
        "--max-horizon",
        "3",
        "--out",
        out.to_str().unwrap(),
    ];
    let o = cobimo(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    let all: Vec<Value> =
        serde_json::from_str(&std::fs::read_to_string(out.join("fidelity.json")).unwrap()).unwrap();
    let (rows, by_k): (Vec<Value>, Vec<Value>) =
        all.into_iter().partition(|r| r.get("rollout").is_some());
    // Against k = 1, 2, 3: up to four single-direction kinds at every k and two
    // bidirectional ones from k = 2 (a step each way); a kind the smoke run's tiny models
    // cannot extend at all is left out, not a failure.
    assert!(by_k.len() <= 4 + 6 + 6, "{by_k:?}");
    let has = |k: u64, kind: &str| by_k.iter().any(|r| r["k"] == k && r["kind"] == kind);
    for k in 1..=3 {
        assert!(has(k, "forward-only, C=3"), "{by_k:?}");
        assert_eq!(has(k, "COBiMO, C=3"), k >= 2, "{by_k:?}");
    }
    assert!(
        by_k.iter()
            .all(|r| r["mean_reward_error"].as_f64().unwrap() >= 0.0)
    );
    assert_eq!(
        rows.len(),
        6,
        "forward, backward, bidirectional; with and without selection"
    );
    for r in &rows {
        let per_step = r["mean_error_per_step"].as_array().unwrap();
        assert_eq!(per_step.len(), 3, "{r}");
        assert!(
            per_step
                .iter()
                .all(|e| e.as_f64().unwrap().is_finite() && e.as_f64().unwrap() >= 0.0)
        );
        assert!(r["trajectories"].as_u64().unwrap() > 0, "{r}");
        assert_eq!(r["mean_reward_error_per_step"].as_array().unwrap().len(), 3);
    }
    let md = std::fs::read_to_string(out.join("fidelity.md")).unwrap();
    assert!(
        md.contains("COBiMO k1=2 + k2=1, C=3") && md.contains("step 3"),
        "{md}"
    );
    assert!(
        md.contains("| COBiMO, C=3 | – |") && md.contains("reward error over the joined"),
        "{md}"
    );
    assert!(
        md.contains("## Intervals over start states at k = 3")
            && md.contains("| COBiMO, C=3 − BiMO, no selection |"),
        "{md}"
    );
    assert!(
        std::fs::read_to_string(out.join("fidelity.svg"))
            .unwrap()
            .contains("<polyline")
    );
    // The components came from (and stay in) the store: a second call trains nothing.
    let again = cobimo(&args);
    assert!(again.status.success());
    assert!(!stderr(&again).contains(": made"), "{}", stderr(&again));
}

/// `fidelity --actions` scores the CVAEs' draws at D's states beside D's own actions and
/// a random row's, for the directions the variant uses (each the same without the
/// other), the same figures on a second call; a nonsensical option is a clean failure.
#[test]
fn fidelity_actions_scores_the_cvaes_draws_against_ds_actions() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store");
    let out = dir.path().join("actions");
    let config = smoke_config();
    let on = |extra: &[&str]| {
        let mut a = vec![
            "--store",
            store.to_str().unwrap(),
            "fidelity",
            &config,
            "--actions",
            "--starts",
            "60",
            "--out",
            out.to_str().unwrap(),
        ];
        a.extend_from_slice(extra);
        cobimo(&a)
    };
    let o = on(&[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let json = std::fs::read(out.join("actions.json")).unwrap();
    let report: Value = serde_json::from_slice(&json).unwrap();
    assert_eq!(report["starts"], 60);
    assert_eq!(report["neighbours"], 32);
    for direction in ["forward", "backward"] {
        let d = &report["directions"][direction];
        let mean = |k: &str| d[k]["mean"].as_f64().unwrap();
        // The maze controller's actions depend on the state: D's own action lies nearer
        // its neighbours' than a random row's does.
        assert!(mean("data") < mean("random_row"), "{direction}: {d}");
        assert!(mean("cvae_draws") >= 0.0, "{d}");
        let gap = mean("cvae_draws") - mean("data");
        assert!((mean("cvae_minus_data") - gap).abs() < 1e-9, "{d}");
    }
    let md = std::fs::read_to_string(out.join("actions.md")).unwrap();
    assert!(
        md.contains("| forward CVAE (conditioned on s) |")
            && md.contains("| backward CVAE (conditioned on s′) |"),
        "{md}"
    );
    assert!(stdout(&o).contains("| forward CVAE (conditioned on s) |"));
    // Seeded: the same bytes again, from the stored CVAEs.
    let again = on(&[]);
    assert!(again.status.success());
    assert!(!stderr(&again).contains(": made"), "{}", stderr(&again));
    assert_eq!(std::fs::read(out.join("actions.json")).unwrap(), json);
    // A backward-only config measures the backward CVAE alone.
    let o = on(&["--set", "rollout.variant=backward-only"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let report: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("actions.json")).unwrap()).unwrap();
    let directions = report["directions"].as_object().unwrap();
    assert_eq!(directions.keys().collect::<Vec<_>>(), ["backward"]);
    // Its figures are those it had beside the forward one.
    let both: Value = serde_json::from_slice(&json).unwrap();
    assert_eq!(directions["backward"], both["directions"]["backward"]);
    assert_clean_failure(&on(&["--neighbours", "0"]), &["--neighbours"]);
}

/// `learner.seed` gives the learner its own seed: only the policy is made again, the
/// first run's key stays as pinned (the field is keyed only when set), and the same
/// learner seed finds its policy cached.
#[test]
fn a_learner_seed_varies_the_learner_alone() {
    let dir = tempfile::tempdir().unwrap();
    let s = dir.path().join("store");
    let s = s.to_str().unwrap();
    let config = smoke_config();
    let keys = |o: &std::process::Output| -> Value {
        assert!(o.status.success(), "{}", stderr(o));
        serde_json::from_str::<Value>(stdout(o).lines().last().unwrap()).unwrap()["keys"].clone()
    };
    let first = keys(&in_store(s, &["--json", "run", &config]));
    let seeded = in_store(s, &["--json", "run", &config, "--set", "learner.seed=5"]);
    let err = stderr(&seeded);
    let second = keys(&seeded);
    assert!(err.contains("policy: made"), "{err}");
    for stage in ["dataset", "dynamics", "cvae", "buffer"] {
        assert!(
            !err.contains(&format!("{stage}: made")),
            "{stage} remade: {err}"
        );
    }
    assert_ne!(first["policy"], second["policy"]);
    for stage in ["dataset", "buffer", "dynamics (forward)", "cvae (backward)"] {
        assert_eq!(first[stage], second[stage], "{stage}");
    }
    let again = in_store(s, &["--json", "run", &config, "--set", "learner.seed=5"]);
    assert!(
        stderr(&again).contains("policy: cached"),
        "{}",
        stderr(&again)
    );
    assert_eq!(keys(&again)["policy"], second["policy"]);
}

/// `rollout.rewards = "simulator"` remakes the buffer alone, with the model rollouts'
/// states and actions unchanged and every reward the point maze's own (0 or 1, where the
/// models predict values between); `"task"` pays each row the goal test on its own next
/// state; `rollout.successors = "simulator"` gives each row the simulator's step from its
/// state and action, and is refused without the simulator's rewards, as is
/// `rollout.forward_dynamics = "simulator"`, which steps the forward candidates in the
/// simulator; `rollout.source = "data"` fills the buffer with the dataset's own rows and
/// refuses the fields that would replace them, and `"behaviour"` with the behaviour
/// policy's forward rollouts in the simulator; a task without a simulator is refused
/// before any training.
#[test]
fn simulator_rewards_relabel_the_same_rollouts() {
    let dir = tempfile::tempdir().unwrap();
    let s = dir.path().join("store");
    let s = s.to_str().unwrap();
    let config = smoke_config();
    let run = |extra: &[&str]| -> (Value, String) {
        let metrics = dir.path().join("stages.jsonl");
        let _ = std::fs::remove_file(&metrics);
        let args = [
            &[
                "--json",
                "run",
                &config,
                "--metrics",
                metrics.to_str().unwrap(),
            ][..],
            extra,
        ]
        .concat();
        let o = in_store(s, &args);
        assert!(o.status.success(), "{}", stderr(&o));
        let buffer = std::fs::read_to_string(&metrics)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str::<Value>(l).unwrap())
            .find(|l| l["stage"] == "buffer")
            .unwrap();
        (buffer, stderr(&o))
    };
    let (model, _) = run(&[]);
    let (sim, err) = run(&["--set", "rollout.rewards=simulator"]);
    for stage in ["dataset", "dynamics", "cvae"] {
        assert!(!err.contains(&format!("{stage}: made")), "{stage}: {err}");
    }
    assert!(err.contains("buffer: made") && err.contains("the simulator's rewards on 600 rows"));
    assert_ne!(model["key"], sim["key"]);
    let relabel = &sim["metrics"]["simulator_rewards"];
    assert_eq!(
        (relabel["relabelled"].as_u64(), relabel["kept"].as_u64()),
        (Some(600), Some(0))
    );
    assert!(model["metrics"].get("simulator_rewards").is_none());
    let (task, err) = run(&["--set", "rollout.rewards=task"]);
    assert!(err.contains("buffer: made") && err.contains("the task's rewards on 600 rows"));
    assert_eq!(
        task["metrics"]["task_rewards"]["relabelled"].as_u64(),
        Some(600)
    );
    assert!(task["metrics"].get("simulator_rewards").is_none());

    let st = Store::open(std::path::Path::new(s)).unwrap();
    let buffer = |line: &Value| {
        let key = line["key"].as_str().unwrap().parse().unwrap();
        let a = st.get(&key).unwrap().unwrap();
        cobimo_data::read_parquet(&a.dir.join("buffer.parquet")).unwrap()
    };
    let (m, r) = (buffer(&model), buffer(&sim));
    assert_eq!(m.observations, r.observations);
    assert_eq!(m.actions, r.actions);
    assert_eq!(m.next_observations, r.next_observations);
    assert!(
        r.rewards.iter().all(|&x| x == 0.0 || x == 1.0),
        "{:?}",
        r.rewards
    );
    assert!(m.rewards.iter().any(|&x| x != 0.0 && x != 1.0));
    let mean = |v: &[f32]| v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64;
    assert!((relabel["mean_after"].as_f64().unwrap() - mean(&r.rewards)).abs() < 1e-9);
    assert!((relabel["mean_before"].as_f64().unwrap() - mean(&m.rewards)).abs() < 1e-6);
    let t = buffer(&task);
    assert_eq!(t.observations, m.observations);
    assert_eq!(t.next_observations, m.next_observations);
    let maze = cobimo_env::make_pointmaze("pointmaze-umaze").unwrap();
    for (i, &r) in t.rewards.iter().enumerate() {
        let next = t.next_observation(i);
        assert_eq!(
            r as f64,
            maze.reward_of([next[0] as f64, next[1] as f64]),
            "row {i}"
        );
    }

    let args = |successors: &str, rewards: &str| {
        let (a, b) = (
            format!("rollout.successors={successors}"),
            format!("rollout.rewards={rewards}"),
        );
        ["--set".to_string(), a, "--set".into(), b]
    };
    let refused = in_store(
        s,
        &[
            &["run", &config][..],
            &args("simulator", "model").each_ref().map(String::as_str)[..],
        ]
        .concat(),
    );
    assert!(!refused.status.success());
    let err = stderr(&refused);
    assert!(
        err.contains("rollout.successors = \"simulator\" needs rollout.rewards = \"simulator\"")
            && !err.contains("buffer: made"),
        "{err}"
    );
    let (succ, err) = run(&args("simulator", "simulator")
        .each_ref()
        .map(String::as_str));
    assert!(
        err.contains("buffer: made") && err.contains("the simulator's successors on 600 rows"),
        "{err}"
    );
    let resim = &succ["metrics"]["simulator_successors"];
    assert_eq!(
        (resim["relabelled"].as_u64(), resim["kept"].as_u64()),
        (Some(600), Some(0))
    );
    let n = buffer(&succ);
    assert_eq!(n.observations, m.observations);
    assert_eq!(n.actions, m.actions);
    assert_eq!(n.rewards, r.rewards, "the same steps pay the same rewards");
    assert_ne!(n.next_observations, m.next_observations);
    let mut sim_env = cobimo_env::make("pointmaze-umaze").unwrap();
    sim_env.reset(Some(0));
    let od = n.obs_dim();
    let mut msd = 0.0;
    for i in 0..n.len() {
        let state = sim_env.state_of_observation(n.observation(i)).unwrap();
        sim_env.set_state(&state).unwrap();
        let step = sim_env.step(n.action(i)).unwrap();
        assert_eq!(step.observation, n.next_observation(i), "row {i}");
        msd += (0..od)
            .map(|j| (m.next_observation(i)[j] as f64 - step.observation[j] as f64).powi(2))
            .sum::<f64>()
            / od as f64;
    }
    let got = resim["successor_msd"].as_f64().unwrap();
    assert!(
        (got - msd / n.len() as f64).abs() < 1e-9 * (1.0 + got),
        "{got}"
    );
    assert!(got > 0.0, "the models' next states are not the simulator's");

    // The simulator stepping the forward candidates: refused without its rewards; with
    // them, each forward row is the simulator's step and the next forward row starts where
    // it ended, while the backward rows stay the models'.
    let refused = in_store(
        s,
        &[
            "run",
            &config,
            "--set",
            "rollout.forward_dynamics=simulator",
        ],
    );
    assert!(!refused.status.success());
    let err = stderr(&refused);
    assert!(
        err.contains(
            "rollout.forward_dynamics = \"simulator\" needs rollout.rewards = \"simulator\""
        ) && !err.contains("buffer: made"),
        "{err}"
    );
    let (fwd, err) = run(&[
        "--set",
        "rollout.forward_dynamics=simulator",
        "--set",
        "rollout.rewards=simulator",
    ]);
    assert!(err.contains("buffer: made"), "{err}");
    let f = buffer(&fwd);
    let column = |name: &str| match &f.extra[name] {
        cobimo_data::Column::I64(v) => v.clone(),
        other => panic!("{name}: {other:?}"),
    };
    let (offset, member, trajectory) = (column("offset"), column("member"), column("trajectory"));
    let forward_rows = offset.iter().filter(|&&o| o >= 0).count();
    assert!(forward_rows > 0 && forward_rows < f.len(), "{forward_rows}");
    for i in 0..f.len() {
        if offset[i] < 0 {
            assert!(
                member[i] >= 0,
                "row {i}: a backward row is an ensemble member's"
            );
            continue;
        }
        let state = sim_env.state_of_observation(f.observation(i)).unwrap();
        sim_env.set_state(&state).unwrap();
        let step = sim_env.step(f.action(i)).unwrap();
        assert_eq!(step.observation, f.next_observation(i), "row {i}");
        assert_eq!(step.reward, f.rewards[i], "row {i}");
        assert_eq!(member[i], -1, "row {i}");
        if i + 1 < f.len() && trajectory[i + 1] == trajectory[i] {
            assert_eq!(f.next_observation(i), f.observation(i + 1), "row {i}");
        }
    }

    // D's own rows as the buffer: each row is the dataset's row at its origin + offset,
    // with D's reward; the fields that would replace D's rows are refused.
    let refused = in_store(
        s,
        &[
            "run",
            &config,
            "--set",
            "rollout.source=data",
            "--set",
            "rollout.rewards=simulator",
        ],
    );
    assert_clean_failure(&refused, &["rollout.source", "leave rewards"]);
    let (own, err) = run(&["--set", "rollout.source=data", "--set", "seed=5"]);
    assert!(err.contains("buffer: made"), "{err}");
    for stage in ["dynamics", "cvae"] {
        assert!(
            !err.contains(&format!("{stage}: ")),
            "no {stage} is needed: {err}"
        );
    }
    let lines = std::fs::read_to_string(dir.path().join("stages.jsonl")).unwrap();
    let data_key = lines
        .lines()
        .map(|l| serde_json::from_str::<Value>(l).unwrap())
        .find(|l| l["stage"] == "dataset")
        .unwrap()["key"]
        .as_str()
        .unwrap()
        .parse()
        .unwrap();
    let d = st.get(&data_key).unwrap().unwrap();
    let d = cobimo_data::read_parquet(&d.path("data.parquet")).unwrap();
    let o = buffer(&own);
    assert_eq!(o.len(), m.len(), "the buffer is as large as the rollouts'");
    let (offset, origin) = match (&o.extra["offset"], &o.extra["origin"]) {
        (cobimo_data::Column::I64(a), cobimo_data::Column::I64(b)) => (a.clone(), b.clone()),
        other => panic!("{other:?}"),
    };
    for i in 0..o.len() {
        let row = (origin[i] + offset[i]) as usize;
        assert_eq!(o.observation(i), d.observation(row), "row {i}");
        assert_eq!(o.action(i), d.action(row), "row {i}");
        assert_eq!(o.next_observation(i), d.next_observation(row), "row {i}");
        assert_eq!(o.rewards[i], d.rewards[row], "row {i}");
    }

    // The behaviour policy's forward rollouts as the buffer: refused for a bidirectional
    // variant; no component; each trajectory starts at its origin's state of D and every
    // row is the simulator's step.
    let refused = in_store(s, &["run", &config, "--set", "rollout.source=behaviour"]);
    assert_clean_failure(&refused, &["rollout.source", "forward-only"]);
    let behaviour = [
        "--set",
        "rollout.source=behaviour",
        "--set",
        "rollout.variant=forward-only",
        "--set",
        "seed=5",
    ];
    let (own, err) = run(&behaviour);
    assert!(err.contains("buffer: made"), "{err}");
    assert!(
        !err.contains("dynamics: ") && !err.contains("cvae: "),
        "{err}"
    );
    let b = buffer(&own);
    assert_eq!(b.len(), m.len(), "the buffer is as large as the rollouts'");
    let (offset, origin) = match (&b.extra["offset"], &b.extra["origin"]) {
        (cobimo_data::Column::I64(a), cobimo_data::Column::I64(b)) => (a.clone(), b.clone()),
        other => panic!("{other:?}"),
    };
    let mut env = cobimo_env::make(&d.meta.env).unwrap();
    for i in 0..b.len() {
        let step = env
            .step_from_observation(b.observation(i), b.action(i))
            .unwrap()
            .unwrap();
        assert_eq!(step.observation, b.next_observation(i), "row {i}");
        assert_eq!(step.reward, b.rewards[i], "row {i}");
        if offset[i] == 0 {
            assert_eq!(
                b.observation(i),
                d.observation(origin[i] as usize),
                "row {i}"
            );
        }
    }

    // A dataset file of an unknown task: refused before its components are trained.
    let data = dir.path().join("elsewhere.parquet");
    let data_str = data.to_str().unwrap();
    assert!(collect_umaze(800, data_str).status.success());
    let mut ds = cobimo_data::read_parquet(&data).unwrap();
    // A file that no collection of cobimo's made has no behaviour policy to replay.
    let mut imported = ds.clone();
    imported.meta.source = "import:elsewhere".into();
    let imported_path = dir.path().join("imported.parquet");
    cobimo_data::write_parquet(&imported, &imported_path).unwrap();
    let o = in_store(
        s,
        &[
            &["run", &config, "--set", "data.collect=null", "--set"][..],
            &[format!("data.path={:?}", imported_path.to_str().unwrap()).as_str()],
            &behaviour[..4],
        ]
        .concat(),
    );
    assert_clean_failure(&o, &["rollout.source", "not collected by cobimo"]);
    ds.meta.env = "a-robot-we-lack".into();
    cobimo_data::write_parquet(&ds, &data).unwrap();
    let o = in_store(
        s,
        &[
            "run",
            &config,
            "--set",
            "data.collect=null",
            "--set",
            &format!("data.path={data_str:?}"),
            "--set",
            "rollout.rewards=simulator",
        ],
    );
    assert_clean_failure(&o, &["rollout.rewards", "a-robot-we-lack"]);
    assert!(!stderr(&o).contains("dynamics: made"), "{}", stderr(&o));
}
