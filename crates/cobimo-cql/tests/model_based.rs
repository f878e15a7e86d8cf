//! The training loop with a model buffer refilled by the learner's own policy (MOPO,
//! MOBILE, COMBO): when it refills, what the batches take from it, and resume in the bytes
//! of an unbroken run, FIFO included.

mod common;

use std::cell::Cell;
use std::path::Path;

use candle_core::Device;
use cobimo_cql::{
    AlgoConfig, CqlConfig, EvalPoint, Hooks, LoopConfig, ModelFifo, OfflineLearner,
    PeriodicRollouts, UnionSampler, WEIGHTS_FILE, build, train_with_rollouts,
};
use cobimo_data::Dataset;
use common::bandit;

/// SAC (CQL without its penalty), small.
fn sac() -> AlgoConfig {
    AlgoConfig::Cql(CqlConfig {
        hidden: vec![16, 16],
        batch_size: 20,
        cql_weight: 0.0,
        ..Default::default()
    })
}

/// The bandit's transitions for the learner's own actions at s = 0, rewards lowered by 0.1
/// (a stand-in for MOPO's penalty), 6 rows per refill.
fn rollout_rows(l: &mut dyn OfflineLearner) -> Result<Dataset, String> {
    let acts = l.act(&[0.0; 6], false).map_err(|e| e.to_string())?;
    let mut d = Dataset::empty(cobimo_data::DatasetMeta::new("bandit", 1, 1, "model"));
    for a in acts {
        d.push(
            &[0.0],
            &[a],
            0.9 - (a - 1.0).powi(2) / 4.0,
            &[0.0],
            true,
            false,
        );
    }
    Ok(d)
}

/// 8 updates, a metrics line every 4, no evaluation or checkpoint.
fn eight_updates() -> LoopConfig {
    LoopConfig {
        steps: 8,
        log_every: 4,
        eval_every: 0,
        checkpoint_every: 0,
    }
}

/// A FIFO of `capacity` rows refilled by `generate` every 4 updates.
fn rollouts<'a>(
    ds: &Dataset,
    real_ratio: f64,
    capacity: usize,
    generate: &'a mut cobimo_cql::RolloutFn<'a>,
) -> PeriodicRollouts<'a> {
    PeriodicRollouts {
        every: 4,
        real_ratio,
        fifo: ModelFifo::new(ds.meta.clone(), capacity),
        generate: Box::new(generate),
        penalty: None,
    }
}

/// 20 updates, refills every 4, a checkpoint every 8; `fail_at` kills the run at that step.
/// Returns the final weights (none when killed) and the steps at which it refilled.
fn run(work: &Path, fail_at: Option<u64>) -> (Option<Vec<u8>>, Vec<u64>) {
    let ds = bandit(100);
    let sampler = UnionSampler::new(&ds, None, None, &Device::Cpu).unwrap();
    let cfg = LoopConfig {
        steps: 20,
        log_every: 4,
        eval_every: 4,
        checkpoint_every: 8,
    };
    let refills = Cell::new(Vec::new());
    let mut generate = |l: &mut dyn OfflineLearner| {
        let mut seen = refills.take();
        seen.push(l.steps());
        refills.set(seen);
        rollout_rows(l)
    };
    let mut rollouts = rollouts(&ds, 0.25, 10, &mut generate);
    let mut hook = |l: &mut dyn OfflineLearner| -> Result<EvalPoint, String> {
        if Some(l.steps()) == fail_at {
            return Err("killed".into());
        }
        Ok(EvalPoint {
            mean_return: 0.0,
            mean_score: None,
        })
    };
    let fresh = || build(&sac(), 1, 1, 3, &Device::Cpu);
    let out = match train_with_rollouts(
        fresh,
        &sampler,
        &cfg,
        work,
        Hooks::eval(&mut hook),
        &mut rollouts,
    ) {
        Ok(mut t) => {
            assert_eq!(rollouts.fifo.len(), 10, "the FIFO holds its capacity");
            let dir = work.join("final");
            std::fs::create_dir_all(&dir).unwrap();
            cobimo_cql::save(t.learner.as_mut(), &dir).unwrap();
            Some(std::fs::read(dir.join(WEIGHTS_FILE)).unwrap())
        }
        Err(e) => {
            assert!(e.to_string().contains("killed"), "{e}");
            None
        }
    };
    drop(rollouts);
    (out, refills.take())
}

#[test]
fn rollouts_refill_on_schedule_and_a_resumed_run_ends_in_the_same_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let (a, refills) = run(&dir.path().join("a"), None);
    assert_eq!(
        refills,
        [0, 4, 8, 12, 16],
        "before the update after every 4th"
    );
    let (b, _) = run(&dir.path().join("b"), None);
    assert!(a.is_some() && a == b, "same seed, different weights");
    // Killed at step 12 (after the checkpoint at 8, which holds the FIFO as it was then).
    let work = dir.path().join("c");
    assert_eq!(run(&work, Some(12)).0, None);
    assert!(work.join("step-8").join("model-buffer.parquet").is_file());
    let (c, refills) = run(&work, None);
    assert_eq!(
        refills,
        [8, 12, 16],
        "the resumed run refills from its checkpoint on"
    );
    assert!(c == a, "resumed run differs from the uninterrupted one");
}

#[test]
fn a_failed_rollout_names_its_step_and_a_zero_schedule_is_refused() {
    let ds = bandit(50);
    let sampler = UnionSampler::new(&ds, None, None, &Device::Cpu).unwrap();
    let cfg = eight_updates();
    let dir = tempfile::tempdir().unwrap();
    let mut fail = |l: &mut dyn OfflineLearner| -> Result<Dataset, String> {
        if l.steps() >= 4 {
            return Err("the model diverged".into());
        }
        rollout_rows(l)
    };
    let mut rollouts = rollouts(&ds, 0.5, 10, &mut fail);
    let err = sac_without_hooks(&sampler, &cfg, dir.path(), &mut rollouts)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("step 4") && err.contains("diverged"), "{err}");
    rollouts.every = 0;
    let err = sac_without_hooks(&sampler, &cfg, &dir.path().join("z"), &mut rollouts)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("rollout_freq"), "{err}");
}

/// SAC of seed 0 trained with `rollouts`, neither evaluated nor watched.
fn sac_without_hooks(
    sampler: &UnionSampler,
    cfg: &LoopConfig,
    dir: &Path,
    rollouts: &mut PeriodicRollouts,
) -> cobimo_cql::Result<cobimo_cql::Trained> {
    let fresh = || build(&sac(), 1, 1, 0, &Device::Cpu);
    train_with_rollouts(fresh, sampler, cfg, dir, Hooks::default(), rollouts)
}

#[test]
fn an_update_time_penalty_sees_and_lowers_only_the_model_rows() {
    // Batches of 20 at real ratio 0.25: the first 5 rows are D's, the penalty sees 15.
    let ds = bandit(50);
    let sampler = UnionSampler::new(&ds, None, None, &Device::Cpu).unwrap();
    let cfg = eight_updates();
    let calls = Cell::new(0);
    let mut penalty =
        |l: &mut dyn OfflineLearner, s: &[f32], a: &[f32]| -> Result<Vec<f32>, String> {
            assert_eq!((s.len(), a.len()), (15, 15));
            assert!(s.iter().all(|&x| x == 0.0));
            // The learner's backup values are there to take a penalty from.
            let v = l.backup_values(s).map_err(|e| e.to_string())?.unwrap();
            assert!(v.len() == 15 && v.iter().all(|x| x.is_finite()));
            calls.set(calls.get() + 1);
            Ok(vec![2.0; 15])
        };
    let mut generate = rollout_rows;
    let mut rollouts = rollouts(&ds, 0.25, 12, &mut generate);
    rollouts.penalty = Some(Box::new(&mut penalty));
    let dir = tempfile::tempdir().unwrap();
    let t = sac_without_hooks(&sampler, &cfg, dir.path(), &mut rollouts).unwrap();
    drop(rollouts);
    assert_eq!(calls.get(), 8, "once per update");
    let lines = std::fs::read_to_string(&t.metrics).unwrap();
    for line in lines.lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        assert_eq!(v["model_penalty"], 2.0, "{line}");
    }
}

#[test]
fn combo_takes_half_its_batch_from_the_model_and_penalises_those_states_too() {
    // D's states are 0, the FIFO's 5: at real ratio 0.5 the batch's first half is D's, the
    // second the model's (COMBO's mix).
    let ds = bandit(30);
    let mut model = Dataset::empty(ds.meta.clone());
    for _ in 0..8 {
        model.push(&[5.0], &[0.5], 0.0, &[5.0], true, false);
    }
    let sampler = UnionSampler::new(&ds, None, None, &Device::Cpu).unwrap();
    let mut rng: rand_chacha::ChaCha8Rng = rand::SeedableRng::seed_from_u64(0);
    let batch = sampler
        .with_model(&model, 0.5)
        .unwrap()
        .sample(20, &mut rng)
        .unwrap();
    let obs: Vec<f32> = batch.obs.flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!((&obs[..10], &obs[10..]), (&[0.0; 10][..], &[5.0; 10][..]));
    assert_eq!(batch.model_fraction(), 0.5);
    // CQL(H)'s penalty over that mixed batch (one action per group, temperature 1): each
    // real state's three values are 0, each model state's 2, so the log-sum-exp is ln 3 at
    // a real state and 2 + ln 3 at a model state; the data actions are valued 0 everywhere.
    // Penalty = mean(ln 3, ln 3, 2 + ln 3, 2 + ln 3) − 0 = 1 + ln 3: the model states are
    // pushed down as much as the real ones.
    let t = |v: [f32; 4]| candle_core::Tensor::new(&v, &Device::Cpu).unwrap();
    let col = |v: [f32; 4]| t(v).reshape((4, 1)).unwrap();
    let zero = col([0.0; 4]);
    let q = col([0.0, 0.0, 2.0, 2.0]);
    let p = cobimo_cql::cql_penalty(
        &cobimo_cql::PenaltyInputs {
            q_data: &t([0.0; 4]),
            q_rand: &q,
            log_uniform: 0.0,
            q_next: &q,
            logp_next: &zero,
            q_curr: &q,
            logp_curr: &zero,
        },
        1.0,
    )
    .unwrap()
    .to_scalar::<f32>()
    .unwrap();
    assert!((p - (1.0 + 3f32.ln())).abs() < 1e-5, "{p}");
}
