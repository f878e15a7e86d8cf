//! Every learner behind the one trait: determinism, resume through the shared loop, and
//! each algorithm against a case whose answer is known.

mod common;

use std::path::Path;

use candle_core::{Device, Tensor};
use cobimo_cql::{
    Algo, AlgoConfig, Bc, BcConfig, BcPolicy, Bcq, BcqConfig, Bear, BearConfig, CqlConfig,
    EvalPoint, Hooks, IqlConfig, LoopConfig, MmdKernel, OfflineLearner, Td3BcConfig, UnionSampler,
    WEIGHTS_FILE, build, mmd, train,
};
use cobimo_data::Dataset;
use cobimo_nn::Normalizer;
use common::{bandit, behaviour_data};

/// Small networks so that each algorithm's test runs in seconds.
fn small_config(algo: Algo) -> AlgoConfig {
    match algo {
        Algo::Cql => AlgoConfig::Cql(CqlConfig {
            hidden: vec![32, 32],
            batch_size: 32,
            with_lagrange: true,
            ..Default::default()
        }),
        Algo::Bcq => AlgoConfig::Bcq(BcqConfig {
            hidden: vec![32, 32],
            vae_hidden: vec![32, 32],
            batch_size: 32,
            act_samples: 10,
            ..Default::default()
        }),
        Algo::Bear => AlgoConfig::Bear(BearConfig {
            hidden: vec![32, 32],
            vae_hidden: vec![32, 32],
            batch_size: 32,
            act_samples: 10,
            warmup_steps: 6,
            ..Default::default()
        }),
        Algo::Bc => AlgoConfig::Bc(BcConfig {
            policy: BcPolicy::Gaussian,
            hidden: vec![32, 32],
            batch_size: 32,
            ..Default::default()
        }),
        // The loop's tests run on one-dimensional states; a fitted standardisation.
        Algo::Td3Bc => AlgoConfig::Td3Bc(Td3BcConfig {
            hidden: vec![32, 32],
            batch_size: 32,
            state_norm: Some(Normalizer {
                mean: vec![0.1],
                std: vec![0.5],
            }),
            ..Default::default()
        }),
        Algo::Iql => AlgoConfig::Iql(IqlConfig {
            hidden: vec![32, 32],
            batch_size: 32,
            actor_lr_decay_steps: Some(20),
            state_norm: Some(Normalizer {
                mean: vec![0.1],
                std: vec![0.5],
            }),
            ..Default::default()
        }),
    }
}

fn weights(l: &mut dyn OfflineLearner, dir: &Path) -> Vec<u8> {
    std::fs::create_dir_all(dir).unwrap();
    cobimo_cql::save(l, dir).unwrap();
    std::fs::read(dir.join(WEIGHTS_FILE)).unwrap()
}

/// Trains `algo` for 20 steps through the shared loop in `work`; `fail_at` makes the
/// evaluation hook fail at that step, as a killed process would stop the run there.
fn run(algo: Algo, ds: &Dataset, seed: u64, work: &Path, fail_at: Option<u64>) -> Option<Vec<u8>> {
    let sampler = UnionSampler::new(ds, None, None, &Device::Cpu).unwrap();
    let cfg = LoopConfig {
        steps: 20,
        log_every: 4,
        eval_every: 4,
        checkpoint_every: 8,
    };
    let mut hook = |l: &mut dyn OfflineLearner| -> Result<EvalPoint, String> {
        if Some(l.steps()) == fail_at {
            return Err("killed".into());
        }
        let a = l.act(&[0.0], true).map_err(|e| e.to_string())?;
        Ok(EvalPoint {
            mean_return: a[0] as f64,
            mean_score: None,
        })
    };
    let mut seen = Vec::new();
    let mut on_line = |v: &serde_json::Value| -> Result<(), String> {
        seen.push(v.clone());
        Ok(())
    };
    let fresh = || build(&small_config(algo), 1, 1, seed, &Device::Cpu);
    let hooks = Hooks {
        eval: Some(&mut hook),
        on_line: Some(&mut on_line),
    };
    match train(fresh, &sampler, &cfg, work, hooks) {
        Ok(mut t) => {
            assert_eq!(t.learner.steps(), 20);
            let lines = std::fs::read_to_string(&t.metrics).unwrap();
            assert_eq!(lines.lines().count(), 5, "one metrics line per 4 steps");
            let seen: Vec<String> = seen.iter().map(|v| v.to_string()).collect();
            assert_eq!(
                seen,
                lines.lines().collect::<Vec<_>>(),
                "the hook sees every line, a resumed run's kept ones too"
            );
            Some(weights(t.learner.as_mut(), &work.join("final")))
        }
        Err(e) => {
            assert!(e.to_string().contains("killed"), "{e}");
            None
        }
    }
}

#[test]
fn every_learner_is_deterministic_and_resumes_exactly() {
    let ds = bandit(300);
    for algo in Algo::ALL {
        let dir = tempfile::tempdir().unwrap();
        let a = run(algo, &ds, 5, &dir.path().join("a"), None).unwrap();
        let b = run(algo, &ds, 5, &dir.path().join("b"), None).unwrap();
        assert!(a == b, "{algo}: same seed, different weights");
        let c = run(algo, &ds, 6, &dir.path().join("c"), None).unwrap();
        assert!(a != c, "{algo}: another seed, same weights");
        // Stopped at step 12, after the checkpoint at step 8; run again, it resumes there.
        let work = dir.path().join("d");
        assert!(run(algo, &ds, 5, &work, Some(12)).is_none());
        assert_eq!(
            std::fs::read_to_string(work.join("latest")).unwrap(),
            "step-8"
        );
        let d = run(algo, &ds, 5, &work, None).unwrap();
        assert!(
            d == a,
            "{algo}: resumed run differs from the uninterrupted one"
        );
        // And a saved learner loads to the same bits and acts the same.
        let mut l = cobimo_cql::load(&dir.path().join("a/final"), &Device::Cpu).unwrap();
        assert_eq!(l.algo(), algo);
        assert!(
            weights(l.as_mut(), &dir.path().join("again")) == a,
            "{algo}: load changed bits"
        );
    }
}

fn fit(l: &mut dyn OfflineLearner, ds: &Dataset, steps: usize) {
    let sampler = UnionSampler::new(ds, None, None, &Device::Cpu).unwrap();
    for _ in 0..steps {
        let b = sampler.sample(l.batch_size(), l.rng()).unwrap();
        l.update(&b).unwrap();
    }
}

/// Fresh states on a grid over [−0.9, 0.9]².
fn probe_states() -> Vec<[f32; 2]> {
    let g: Vec<f32> = (0..7).map(|i| -0.9 + 0.3 * i as f32).collect();
    g.iter()
        .flat_map(|&x| g.iter().map(move |&y| [x, y]))
        .collect()
}

#[test]
fn bc_learns_the_behaviour_policy() {
    // Deterministic BC on a noiseless nonlinear behaviour: mean squared error ≤ 2.5e-3.
    let pi = |s: &[f32]| 0.6 * (1.5 * s[0] - s[1]).tanh();
    let ds = behaviour_data(4000, 0.0, pi);
    let cfg = BcConfig {
        hidden: vec![64, 64],
        ..Default::default()
    };
    let mut bc = Bc::new(2, 1, &cfg, 0, &Device::Cpu).unwrap();
    fit(&mut bc, &ds, 1500);
    let states = probe_states();
    let obs: Vec<f32> = states.iter().flatten().copied().collect();
    let acts = bc.act(&obs, true).unwrap();
    let mse: f32 = states
        .iter()
        .zip(&acts)
        .map(|(s, a)| (a - pi(s)).powi(2))
        .sum::<f32>()
        / states.len() as f32;
    assert!(mse < 2.5e-3, "deterministic BC: mse {mse}");

    // Gaussian BC on a linear behaviour with σ = 0.1: mean within 0.05, σ within 0.03.
    let pi = |s: &[f32]| 0.5 * s[0] - 0.2 * s[1];
    let ds = behaviour_data(4000, 0.1, pi);
    let mut bc = Bc::new(
        2,
        1,
        &BcConfig {
            policy: BcPolicy::Gaussian,
            ..cfg
        },
        0,
        &Device::Cpu,
    )
    .unwrap();
    fit(&mut bc, &ds, 2000);
    let acts = bc.act(&obs, true).unwrap();
    let stds = bc.std(&obs).unwrap().unwrap();
    for ((s, a), sd) in states.iter().zip(&acts).zip(&stds) {
        assert!(
            (a - pi(s)).abs() < 0.05,
            "Gaussian BC mean {a} vs {}",
            pi(s)
        );
        assert!((sd - 0.1).abs() < 0.03, "Gaussian BC σ {sd} vs 0.1");
    }
    // Sampled actions stay in the bounds.
    let sampled = bc.act(&obs, false).unwrap();
    assert!(sampled.iter().all(|a| a.abs() <= 1.0));
}

#[test]
fn bcq_stays_in_the_data_where_the_good_actions_are_not() {
    // The data's actions lie in [−1, −0.5]; the reward grows towards +1. BCQ may only move
    // a proposal by Φ·m = 0.05, so its actions stay within the support (plus the
    // CVAE's spread) and pick its best end, not the out-of-data optimum.
    let ds = bandit(2000);
    let cfg = BcqConfig {
        hidden: vec![64, 64],
        vae_hidden: vec![64, 64],
        batch_size: 100,
        ..Default::default()
    };
    let mut bcq = Bcq::new(1, 1, &cfg, 0, &Device::Cpu).unwrap();
    fit(&mut bcq, &ds, 1500);
    let acts = bcq.act(&[0.0; 20], false).unwrap();
    for a in &acts {
        assert!(
            (-1.06..=-0.42).contains(a),
            "BCQ action {a} left the data's support"
        );
    }
    let mean = acts.iter().sum::<f32>() / acts.len() as f32;
    assert!(
        mean > -0.7,
        "BCQ should prefer the data's best actions, got {mean}"
    );
    let det = bcq.act(&[0.0], true).unwrap();
    assert_eq!(
        det,
        bcq.act(&[0.0], true).unwrap(),
        "deterministic acting repeats"
    );
}

#[test]
fn mmd_matches_a_hand_computation() {
    // x = {0, 1}, y = {0, 0}, Laplacian kernel with σ = 0.5: k(a, b) = exp(−|a − b|).
    // E k(x, x') = (2 + 2/e)/4, E k(y, y') = 1, E k(x, y) = (2 + 2/e)/4, so
    // MMD² = 1 − (2 + 2/e)/4 = (1 − 1/e)/2.
    let x = Tensor::new(&[[[0f32], [1.0]]], &Device::Cpu).unwrap();
    let y = Tensor::new(&[[[0f32], [0.0]]], &Device::Cpu).unwrap();
    let got = mmd(&x, &y, MmdKernel::Laplacian, 0.5)
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()[0];
    let want = ((1.0 - (-1f32).exp()) / 2.0 + 1e-6).sqrt();
    assert!((got - want).abs() < 1e-6, "{got} vs {want}");
    // Gaussian kernel, σ = 1: k = exp(−d²/2); x = {0, 2}, y = {0}: E k(x, x') = (2 + 2e⁻²)/4,
    // E k(y, y') = 1, E k(x, y) = (1 + e⁻²)/2, MMD² = (1 − e⁻²)/2.
    let x = Tensor::new(&[[[0f32], [2.0]]], &Device::Cpu).unwrap();
    let y = Tensor::new(&[[[0f32]]], &Device::Cpu).unwrap();
    let got = mmd(&x, &y, MmdKernel::Gaussian, 1.0)
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()[0];
    let want = ((1.0 - (-2f32).exp()) / 2.0 + 1e-6).sqrt();
    assert!((got - want).abs() < 1e-6, "{got} vs {want}");
    // Identical sets: zero (up to the 1e-6 inside the root).
    let got = mmd(&y, &y, MmdKernel::Laplacian, 20.0)
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()[0];
    assert!(got < 2e-3);
}

#[test]
fn bear_keeps_its_actor_near_the_behaviour_policy() {
    // During warm-up the actor minimises only the MMD to the behaviour CVAE, so its
    // samples move from wherever they start into the data's [−1, −0.5].
    let ds = bandit(2000);
    let cfg = BearConfig {
        hidden: vec![64, 64],
        vae_hidden: vec![64, 64],
        warmup_steps: 1000,
        ..Default::default()
    };
    let mut bear = Bear::new(1, 1, &cfg, 0, &Device::Cpu).unwrap();
    fit(&mut bear, &ds, 1000);
    let acts = bear.act(&[0.0; 50], false).unwrap();
    let mean = acts.iter().sum::<f32>() / acts.len() as f32;
    assert!(
        (-0.95..=-0.55).contains(&mean),
        "BEAR's actions average {mean}"
    );
}

#[test]
fn bad_configs_and_inputs_are_clear_errors() {
    let err = AlgoConfig::from_value(Algo::Bcq, &serde_json::json!({ "phii": 0.1 }))
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("bcq") && err.contains("phii"), "{err}");
    let err = Bear::new(
        1,
        2,
        &BearConfig {
            max_action: Some(vec![1.0]),
            ..Default::default()
        },
        0,
        &Device::Cpu,
    )
    .err()
    .unwrap()
    .to_string();
    assert!(err.contains("max_action"), "{err}");
    let mut bc = Bc::new(2, 1, &BcConfig::default(), 0, &Device::Cpu).unwrap();
    assert!(
        bc.act(&[0.0; 3], true)
            .unwrap_err()
            .to_string()
            .contains("rows of 2")
    );
    // A checkpoint from another data shape is refused by the loop, not half-used.
    let dir = tempfile::tempdir().unwrap();
    let mut other = build(&small_config(Algo::Bc), 2, 1, 0, &Device::Cpu).unwrap();
    std::fs::create_dir_all(dir.path().join("step-4")).unwrap();
    cobimo_cql::save(other.as_mut(), &dir.path().join("step-4")).unwrap();
    cobimo_store::write_checksums(
        &dir.path().join("step-4"),
        &[cobimo_cql::WEIGHTS_FILE, cobimo_cql::META_FILE],
    )
    .unwrap();
    std::fs::write(dir.path().join("latest"), "step-4").unwrap();
    let ds = bandit(50);
    let sampler = UnionSampler::new(&ds, None, None, &Device::Cpu).unwrap();
    let cfg = LoopConfig {
        steps: 8,
        log_every: 4,
        eval_every: 0,
        checkpoint_every: 0,
    };
    let fresh = || build(&small_config(Algo::Bc), 1, 1, 0, &Device::Cpu);
    let err = train(fresh, &sampler, &cfg, dir.path(), Hooks::default())
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("dimensions"), "{err}");
}

#[test]
fn a_damaged_checkpoint_is_dropped_and_the_run_ends_in_the_bytes_of_an_unbroken_one() {
    let ds = bandit(60);
    let sampler = UnionSampler::new(&ds, None, None, &Device::Cpu).unwrap();
    let cfg = LoopConfig {
        steps: 8,
        log_every: 4,
        eval_every: 0,
        checkpoint_every: 4,
    };
    let fresh = || build(&small_config(Algo::Bc), 1, 1, 0, &Device::Cpu);
    let weights = |work: &Path, out: &Path| {
        let mut t = train(fresh, &sampler, &cfg, work, Hooks::default()).unwrap();
        std::fs::create_dir_all(out).unwrap();
        cobimo_cql::save(t.learner.as_mut(), out).unwrap();
        (
            t.resumed_from,
            std::fs::read(out.join(cobimo_cql::WEIGHTS_FILE)).unwrap(),
        )
    };
    let dir = tempfile::tempdir().unwrap();
    let (_, unbroken) = weights(&dir.path().join("a"), &dir.path().join("out-a"));
    // The same run leaves its step-4 checkpoint behind; damage it and run again.
    let work = dir.path().join("b");
    weights(&work, &dir.path().join("out-b"));
    let saved = work.join("step-4").join(cobimo_cql::WEIGHTS_FILE);
    let mut bytes = std::fs::read(&saved).unwrap();
    let at = bytes.len() - 3;
    bytes[at] ^= 0x01;
    std::fs::write(&saved, bytes).unwrap();
    assert!(cobimo_store::verify_checksums(&work.join("step-4")).is_err());
    let (resumed, again) = weights(&work, &dir.path().join("out-c"));
    assert_eq!(resumed, None, "a damaged checkpoint must not be resumed");
    assert_eq!(again, unbroken);
    // A whole one is resumed.
    let (resumed, again) = weights(&work, &dir.path().join("out-d"));
    assert_eq!((resumed, again == unbroken), (Some(4), true));
}

#[test]
fn a_non_finite_loss_stops_training() {
    let ds = bandit(40);
    let sampler = UnionSampler::new(&ds, None, None, &Device::Cpu).unwrap();
    let cfg = LoopConfig {
        steps: 200,
        log_every: 100,
        eval_every: 0,
        checkpoint_every: 0,
    };
    // A learning rate of 1e30: the first steps overflow the weights.
    let AlgoConfig::Bc(bc) = small_config(Algo::Bc) else {
        unreachable!()
    };
    let wild = AlgoConfig::Bc(BcConfig { lr: 1e30, ..bc });
    let fresh = || build(&wild, 1, 1, 0, &Device::Cpu);
    let dir = tempfile::tempdir().unwrap();
    let err = train(fresh, &sampler, &cfg, dir.path(), Hooks::default())
        .err()
        .expect("weights of 1e30 give no finite loss")
        .to_string();
    assert!(err.contains("training diverged at step"), "{err}");
}

#[test]
fn evaluations_run_on_their_own_schedule_and_best_is_their_maximum() {
    // eval_every below log_every: every evaluation still happens and is logged.
    let ds = bandit(100);
    let sampler = UnionSampler::new(&ds, None, None, &Device::Cpu).unwrap();
    let cfg = LoopConfig {
        steps: 12,
        log_every: 100,
        eval_every: 3,
        checkpoint_every: 0,
    };
    let figures = [0.5, 2.0, 1.0, 0.25];
    let mut calls = 0;
    let mut hook = |_: &mut dyn OfflineLearner| -> Result<EvalPoint, String> {
        calls += 1;
        Ok(EvalPoint {
            mean_return: figures[calls - 1],
            mean_score: None,
        })
    };
    let dir = tempfile::tempdir().unwrap();
    let fresh = || build(&small_config(Algo::Bc), 1, 1, 0, &Device::Cpu);
    let t = train(fresh, &sampler, &cfg, dir.path(), Hooks::eval(&mut hook)).unwrap();
    assert_eq!(t.best, Some(2.0));
    let text = std::fs::read_to_string(&t.metrics).unwrap();
    let evals = text.lines().filter(|l| l.contains("eval_figure")).count();
    assert_eq!(evals, 4, "{text}");
}
