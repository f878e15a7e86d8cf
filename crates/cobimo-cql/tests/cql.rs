//! CQL against hand computations and a bandit whose good actions are out of the data.

mod common;

use candle_core::{Device, Tensor};
use cobimo_cql::{Cql, CqlConfig, OfflineLearner, PenaltyInputs, UnionSampler, cql_penalty};
use cobimo_data::{Dataset, DatasetMeta};
use common::bandit;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn t(v: &[f32], shape: (usize, usize)) -> Tensor {
    Tensor::from_slice(v, shape, &Device::Cpu).unwrap()
}

fn penalty(inputs: &PenaltyInputs, temperature: f64) -> f32 {
    cql_penalty(inputs, temperature)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

#[test]
fn penalty_matches_a_hand_computation() {
    // One state, one action per group: values 2 − ln ½, 1 − 0, 3 − 1 = 2.6931, 1, 2.
    // log(e^2.6931 + e^1 + e^2) = log(14.7781 + 2.7183 + 7.3891) = log(24.8855) = 3.21428;
    // minus Q(s, a_data) = 1 gives 2.21428.
    let p = penalty(
        &PenaltyInputs {
            q_data: &Tensor::new(&[1f32], &Device::Cpu).unwrap(),
            q_rand: &t(&[2.0], (1, 1)),
            log_uniform: 0.5f64.ln(),
            q_next: &t(&[1.0], (1, 1)),
            logp_next: &t(&[0.0], (1, 1)),
            q_curr: &t(&[3.0], (1, 1)),
            logp_curr: &t(&[1.0], (1, 1)),
        },
        1.0,
    );
    assert!((p - 2.21428).abs() < 1e-4, "{p}");
}

#[test]
fn log_sum_exp_runs_over_all_three_groups_of_ten() {
    // All 30 values equal c per state: log Σ exp = c + log 30 (not log 10, the value a
    // reshape that drops two groups would give). With Q(s, a_data) = c the penalty is log 30.
    let c = [0.7f32, -1.3];
    let q = t(&[[c[0]; 10], [c[1]; 10]].concat(), (2, 10));
    let zeros = t(&[0.0; 20], (2, 10));
    let q_data = Tensor::new(&c, &Device::Cpu).unwrap();
    let inputs = PenaltyInputs {
        q_data: &q_data,
        q_rand: &q,
        log_uniform: 0.0,
        q_next: &q,
        logp_next: &zeros,
        q_curr: &q,
        logp_curr: &zeros,
    };
    let p = penalty(&inputs, 1.0);
    assert!(
        (p - 30f32.ln()).abs() < 1e-5,
        "{p} vs ln 30 = {}",
        30f32.ln()
    );
    // Temperature T: T·log Σ exp(x/T) = c + T·log 30 for equal values.
    assert!((penalty(&inputs, 2.0) - 2.0 * 30f32.ln()).abs() < 1e-5);
}

fn train(cfg: &CqlConfig, steps: usize, seed: u64) -> Cql {
    let ds = bandit(2000);
    let sampler = UnionSampler::new(&ds, None, None, &Device::Cpu).unwrap();
    let mut cql = Cql::new(1, 1, cfg, seed, &Device::Cpu).unwrap();
    for _ in 0..steps {
        let b = sampler.sample(cfg.batch_size, cql.rng()).unwrap();
        cql.update(&b).unwrap();
    }
    cql
}

fn small() -> CqlConfig {
    CqlConfig {
        hidden: vec![64, 64],
        batch_size: 64,
        actor_lr: 1e-3,
        critic_lr: 1e-3,
        ..Default::default()
    }
}

#[test]
fn cql_is_conservative_where_sac_extrapolates() {
    let sac = train(
        &CqlConfig {
            cql_weight: 0.0,
            ..small()
        },
        600,
        1,
    );
    let mut cql = train(&small(), 600, 1);
    let data_actions = [-0.9f32, -0.75, -0.6];
    let ood = [0.5f32, 0.8, 1.0];
    let mean = |m: &Cql, acts: &[f32]| {
        m.q_values(&vec![0.0; acts.len()], acts)
            .unwrap()
            .iter()
            .sum::<f32>()
            / acts.len() as f32
    };
    let (sac_data, sac_ood) = (mean(&sac, &data_actions), mean(&sac, &ood));
    let (cql_data, cql_ood) = (mean(&cql, &data_actions), mean(&cql, &ood));
    println!(
        "SAC: data {sac_data:.3}, out of data {sac_ood:.3}; CQL: data {cql_data:.3}, out of data {cql_ood:.3}"
    );
    // At the probe actions r = 0.0975, 0.234, 0.36: mean 0.23, the data-supported value.
    // SAC's critic extrapolates upwards out of the data (its actor then chases those
    // actions); CQL's stays below the data's value there.
    assert!(
        (sac_data - 0.23).abs() < 0.1,
        "SAC fits the data: {sac_data}"
    );
    assert!(
        cql_ood < cql_data,
        "CQL Q out of data {cql_ood} ≥ in data {cql_data}"
    );
    assert!(
        cql_ood < sac_ood - 0.1,
        "CQL {cql_ood} not below SAC {sac_ood} out of data"
    );
    // And CQL's deterministic policy stays near the data's actions.
    let a = cobimo_cql::load(&saved(&mut cql), &Device::Cpu)
        .unwrap()
        .act(&[0.0], true)
        .unwrap()[0];
    assert!(a < 0.0, "CQL's action {a} left the data's side");
}

#[test]
fn union_sampling_and_bad_inputs() {
    let d = bandit(100);
    let mut b = bandit(300);
    b.terminals = vec![false; 300];
    let s = UnionSampler::new(&d, Some(&b), None, &Device::Cpu).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let batch = s.sample(4000, &mut rng).unwrap();
    // Uniform over D ∪ B: 300 of 400 rows are the buffer's.
    assert!(
        (batch.model_fraction() - 0.75).abs() < 0.03,
        "{}",
        batch.model_fraction()
    );
    let fixed = UnionSampler::new(&d, Some(&b), Some(0.5), &Device::Cpu)
        .unwrap()
        .sample(256, &mut rng)
        .unwrap();
    assert_eq!(fixed.model_fraction(), 0.5);
    let other = Dataset::empty(DatasetMeta::new("x", 3, 1, "test"));
    assert!(UnionSampler::new(&d, Some(&other), None, &Device::Cpu).is_err());
    assert!(UnionSampler::new(&d, None, Some(1.5), &Device::Cpu).is_err());
    let mut cql = Cql::new(1, 1, &small(), 0, &Device::Cpu).unwrap();
    assert!(cql.act(&[0.0, 1.0, 2.0], true).is_ok());
    let bad = Cql::new(2, 1, &small(), 0, &Device::Cpu)
        .unwrap()
        .act(&[0.0; 3], true);
    assert!(bad.unwrap_err().to_string().contains("rows of 2"));
}

/// Saves a learner to a fresh folder (kept for the test's lifetime).
fn saved(l: &mut dyn OfflineLearner) -> std::path::PathBuf {
    let dir = tempfile::tempdir().unwrap().keep();
    cobimo_cql::save(l, &dir).unwrap();
    dir
}

/// The batched update (one actor pass for the three state groups, one critic pass over the
/// four action groups) against the straightforward one (a pass per group): the same losses
/// step by step and, after several updates, the same weights — so the same gradients.
#[test]
fn batched_update_equals_the_straightforward_one() {
    // On the CPU the batched update is the host critic pass with its hand-differentiated
    // penalty; both versions of the conservative weight.
    // Batch 128: 128 × 31 critic rows, enough for the weight gradient's sum over rows in
    // chunks.
    for (with_lagrange, batch_size) in [(true, 32), (false, 32), (false, 128)] {
        batched_equals_straightforward(with_lagrange, batch_size);
    }
}

/// The same seed gives the same weights whatever the thread count: the host passes split
/// rows among threads, and no split may change a value (gemm rounds tiny products by
/// another kernel; the bandit's two inputs make the critics' input-gradient products
/// tiny).
#[test]
fn same_bytes_on_any_thread_count() {
    let ds = bandit(2000);
    let cfg = CqlConfig {
        hidden: vec![32, 32],
        ..Default::default()
    };
    let run = |threads: usize| -> Vec<Vec<u8>> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let sampler = UnionSampler::new(&ds, None, None, &Device::Cpu).unwrap();
            let mut cql = Cql::new(1, 1, &cfg, 7, &Device::Cpu).unwrap();
            for _ in 0..3 {
                let b = sampler.sample(cfg.batch_size, cql.rng()).unwrap();
                cql.update(&b).unwrap();
            }
            let dir = saved(&mut cql);
            let mut files: Vec<_> = std::fs::read_dir(&dir)
                .unwrap()
                .map(|e| e.unwrap().path())
                .filter(|p| p.extension().is_some_and(|e| e == "safetensors"))
                .collect();
            files.sort();
            assert!(!files.is_empty());
            files.iter().map(|p| std::fs::read(p).unwrap()).collect()
        })
    };
    let one = run(1);
    for threads in [2, 3, 5] {
        assert!(
            run(threads) == one,
            "{threads} threads: other weights than 1 thread's"
        );
    }
}

fn batched_equals_straightforward(with_lagrange: bool, batch_size: usize) {
    let ds = bandit(500);
    // A buffer of other actions, so that Q1 by origin has two parts to tell apart.
    let mut buffer = bandit(200);
    buffer.actions.iter_mut().for_each(|a| *a = -*a);
    let sampler = UnionSampler::new(&ds, Some(&buffer), None, &Device::Cpu).unwrap();
    // Learning rates high enough that an error in any gradient shows within five
    // updates (the actor's through μ and log σ, the temperature's).
    let cfg = CqlConfig {
        hidden: vec![32, 32],
        batch_size,
        with_lagrange,
        actor_lr: 3e-2,
        alpha_lr: 3e-2,
        ..Default::default()
    };
    let mut batched = Cql::new(1, 1, &cfg, 3, &Device::Cpu).unwrap();
    let plain_cfg = CqlConfig {
        unbatched: true,
        ..cfg.clone()
    };
    let mut plain = Cql::new(1, 1, &plain_cfg, 3, &Device::Cpu).unwrap();
    for _ in 0..5 {
        let b1 = sampler.sample(cfg.batch_size, batched.rng()).unwrap();
        let b2 = sampler.sample(cfg.batch_size, plain.rng()).unwrap();
        let (m1, m2) = (batched.update(&b1).unwrap(), plain.update(&b2).unwrap());
        for key in [
            "critic_loss",
            "actor_loss",
            "cql_penalty1",
            "cql_penalty2",
            "q1",
            "q1_data",
            "q1_model",
            "entropy",
            "alpha",
        ] {
            let (a, b) = (m1[key], m2[key]);
            assert!((a - b).abs() <= 1e-4 * (1.0 + a.abs()), "{key}: {a} vs {b}");
        }
    }
    let probe: Vec<f32> = (0..21).map(|i| -1.0 + 0.1 * i as f32).collect();
    let (q1, q2) = (
        batched.q_values(&[0.0; 21], &probe).unwrap(),
        plain.q_values(&[0.0; 21], &probe).unwrap(),
    );
    for (a, b) in q1.iter().zip(&q2) {
        assert!(
            (a - b).abs() <= 1e-4 * (1.0 + a.abs()),
            "Q after 5 updates: {a} vs {b}"
        );
    }
}

#[test]
fn behaviour_cloning_warm_up_keeps_the_actor_on_the_data() {
    // Without the conservative term the critic extrapolates towards a = 1 (see above) and
    // SAC's actor follows it; during the warm-up the actor clones the data's actions,
    // which lie in [−1, −0.5].
    let warm = CqlConfig {
        cql_weight: 0.0,
        policy_eval_start: 10_000,
        ..small()
    };
    let a = train(&warm, 400, 2).act(&[0.0], true).unwrap()[0];
    assert!((-1.0..=-0.45).contains(&a), "warm-up actor at {a}");
    let sac = CqlConfig {
        cql_weight: 0.0,
        ..small()
    };
    let b = train(&sac, 400, 2).act(&[0.0], true).unwrap()[0];
    assert!(
        b > a + 0.2,
        "SAC's actor {b} should leave the data, warm-up {a}"
    );
}

#[test]
fn cosine_schedule_anneals_the_actor_and_then_holds_it() {
    // Two epochs of three updates: the actor's rate runs 1e-3 (updates 0–2), 5e-4 (3–5),
    // then 0, where the actor stops moving while the critics go on learning.
    let cfg = CqlConfig {
        actor_lr_cosine: Some(cobimo_cql::CosineLr {
            epochs: 2,
            epoch_updates: 3,
        }),
        ..small()
    };
    let ds = bandit(500);
    let sampler = UnionSampler::new(&ds, None, None, &Device::Cpu).unwrap();
    let mut cql = Cql::new(1, 1, &cfg, 0, &Device::Cpu).unwrap();
    let mut rates = Vec::new();
    let (mut acts, mut qs) = (Vec::new(), Vec::new());
    for _ in 0..9 {
        let b = sampler.sample(cfg.batch_size, cql.rng()).unwrap();
        cql.update(&b).unwrap();
        let state = cql.state();
        let (_, actor) = state
            .optimisers
            .into_iter()
            .find(|(name, _)| *name == "actor")
            .unwrap();
        rates.push(actor.lr);
        acts.push(cql.act(&[0.3], true).unwrap()[0]);
        qs.push(cql.q_values(&[0.3], &[0.1]).unwrap()[0]);
    }
    let want = [1e-3, 1e-3, 1e-3, 5e-4, 5e-4, 5e-4, 0.0, 0.0, 0.0];
    for (got, want) in rates.iter().zip(want) {
        assert!((got - want).abs() < 1e-15, "rates {rates:?}");
    }
    assert_ne!(acts[4], acts[5], "the actor moves at half its rate");
    assert_eq!(acts[5..], [acts[5]; 4], "at rate 0 the actor holds");
    assert_ne!(qs[7], qs[8], "the critics keep learning");
}
