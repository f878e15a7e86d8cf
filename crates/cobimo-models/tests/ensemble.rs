//! The ensemble on a linear-Gaussian system whose forward and backward conditionals are
//! known, plus training invariants, reproducibility and shape errors.

use candle_core::Device;
use cobimo_data::Direction;
use cobimo_data::{Dataset, DatasetMeta};
use cobimo_models::{Ensemble, EnsembleConfig, ModelError};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

const A: [[f32; 3]; 3] = [[0.9, 0.1, 0.0], [0.0, 0.8, 0.2], [0.1, 0.0, 0.95]];
const B: [[f32; 2]; 3] = [[0.5, 0.0], [0.0, 0.3], [0.2, 0.1]];
const SIGMA: f32 = 0.05;

fn step(s: &[f32], a: &[f32]) -> [f32; 3] {
    let mut out = [0.0; 3];
    for i in 0..3 {
        out[i] = (0..3).map(|j| A[i][j] * s[j]).sum::<f32>()
            + (0..2).map(|j| B[i][j] * a[j]).sum::<f32>();
    }
    out
}

/// s ~ N(0, I), a ~ U(−1, 1)², s' = A s + B a + σ ε, r = 0.1·Σs + a₀ (noise-free).
fn linear_system(rows: usize, seed: u64) -> Dataset {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut ds = Dataset::empty(DatasetMeta::new("linear", 3, 2, "test"));
    for _ in 0..rows {
        let s: Vec<f32> = (0..3).map(|_| StandardNormal.sample(&mut rng)).collect();
        let a: Vec<f32> = (0..2).map(|_| rng.random_range(-1.0..1.0)).collect();
        let mean = step(&s, &a);
        let s2: Vec<f32> = mean
            .iter()
            .map(|m| {
                let z: f32 = StandardNormal.sample(&mut rng);
                m + SIGMA * z
            })
            .collect();
        let r = 0.1 * s.iter().sum::<f32>() + a[0];
        ds.push(&s, &a, r, &s2, false, false);
    }
    ds
}

fn small() -> EnsembleConfig {
    EnsembleConfig {
        members: 3,
        elites: 2,
        hidden: vec![64, 64],
        weight_decay: vec![2.5e-5, 5e-5, 1e-4],
        batch_size: 128,
        max_epochs: Some(60),
        ..Default::default()
    }
}

fn rms(a: &[f32], b: &[f32]) -> f32 {
    (a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f32>() / a.len() as f32).sqrt()
}

/// Mean over members of the state part of a prediction, `[B, 3]`.
fn mean_state(p: &cobimo_models::Prediction) -> (Vec<f32>, Vec<f32>) {
    let (e, b) = (p.members, p.rows);
    let mut mean = vec![0.0; b * 3];
    let mut std = vec![0.0; b * 3];
    for m in 0..e {
        for r in 0..b {
            for j in 0..3 {
                mean[r * 3 + j] += p.mean[(m * b + r) * 4 + j] / e as f32;
                std[r * 3 + j] += p.var[(m * b + r) * 4 + j].sqrt() / e as f32;
            }
        }
    }
    (mean, std)
}

#[test]
fn forward_and_backward_recover_a_linear_gaussian_system() {
    let ds = linear_system(3000, 0);
    let test = linear_system(500, 99);
    let dev = Device::Cpu;

    let fwd = Ensemble::train(&ds, Direction::Forward, &small(), 1, &dev).unwrap();
    let p = fwd.predict(&test.observations, &test.actions).unwrap();
    let (mean, std) = mean_state(&p);
    let truth: Vec<f32> = (0..test.len())
        .flat_map(|i| step(test.observation(i), test.action(i)))
        .collect();
    // The noise-free next state is the conditional mean: the error of the predicted mean
    // should be well under the noise σ = 0.05, and the predicted std should approach σ.
    let err = rms(&mean, &truth);
    assert!(err < 0.03, "forward mean error {err}");
    let avg_std = std.iter().sum::<f32>() / std.len() as f32;
    assert!(
        (0.6 * SIGMA..1.6 * SIGMA).contains(&avg_std),
        "forward predicted std {avg_std}, true {SIGMA}"
    );
    // The reward is a known linear function.
    let rewards: Vec<f32> = (0..test.len()).map(|r| p.mean[r * 4 + 3]).collect();
    assert!(
        rms(&rewards, &test.rewards) < 0.05,
        "reward error {}",
        rms(&rewards, &test.rewards)
    );

    // A is invertible: the backward model recovers s from (s', a). Its conditional mean is
    // shrunk towards the prior by O(σ²) only, so it sits within about σ·‖A⁻¹‖ of s.
    let bwd = Ensemble::train(&ds, Direction::Backward, &small(), 1, &dev).unwrap();
    let p = bwd.predict(&test.next_observations, &test.actions).unwrap();
    let (mean, _) = mean_state(&p);
    let err = rms(&mean, &test.observations);
    assert!(err < 0.1, "backward error {err}");
}

#[test]
fn training_invariants_nll_falls_elites_bounds() {
    let ds = linear_system(1500, 3);
    let cfg = EnsembleConfig {
        max_epochs: Some(25),
        ..small()
    };
    let m = Ensemble::train(&ds, Direction::Forward, &cfg, 5, &Device::Cpu).unwrap();
    let curve = &m.report.curve;
    assert_eq!(curve.len(), m.report.epochs);
    assert!(
        curve.last().unwrap().holdout_nll < curve[0].holdout_nll - 1.0,
        "holdout NLL did not fall: {:?}",
        curve.iter().map(|c| c.holdout_nll).collect::<Vec<_>>()
    );
    assert_eq!(m.report.holdout_rows, 300);
    // Elites are exactly the K members of least model error.
    let mut order: Vec<usize> = (0..cfg.members).collect();
    order.sort_by(|&a, &b| m.report.model_error[a].total_cmp(&m.report.model_error[b]));
    assert_eq!(m.elites, order[..cfg.elites].to_vec());
    // The log-variance stays strictly inside its learned bounds, even far off the data.
    let (lo, hi) = m.logvar_bounds().unwrap();
    let states = [0.0, 0.0, 0.0, 1e3, -1e3, 50.0, -7.0, 1e-6, 3.0];
    let actions = [0.0, 0.0, 1e3, -1e3, 1.0, -1.0];
    let p = m.predict(&states, &actions).unwrap();
    for (k, v) in p.var.iter().enumerate() {
        let lv = v.ln();
        let j = k % 4;
        assert!(
            lv >= lo[j] - 1e-4 && lv <= hi[j] + 1e-4,
            "log-variance {lv} outside [{}, {}]",
            lo[j],
            hi[j]
        );
    }
}

#[test]
fn early_stopping_ends_training() {
    let ds = linear_system(600, 4);
    let cfg = EnsembleConfig {
        max_epochs: None,
        early_stop_epochs: 2,
        improvement_threshold: 0.2,
        ..small()
    };
    let m = Ensemble::train(&ds, Direction::Forward, &cfg, 0, &Device::Cpu).unwrap();
    assert!(m.report.epochs < 200, "ran {} epochs", m.report.epochs);
    // Each member keeps the weights of its best epoch.
    for (i, best) in m.report.best_holdout_mse.iter().enumerate() {
        let min = m
            .report
            .curve
            .iter()
            .map(|c| c.holdout_mse[i])
            .fold(f64::INFINITY, f64::min);
        assert!(
            *best <= min * 1.2 + 1e-12,
            "member {i}: kept {best}, best seen {min}"
        );
    }
}

#[test]
fn same_seed_same_bytes_and_load_round_trips() {
    let ds = linear_system(400, 5);
    let cfg = EnsembleConfig {
        max_epochs: Some(3),
        ..small()
    };
    let dir = tempfile::tempdir().unwrap();
    let save = |seed: u64, name: &str| {
        let m = Ensemble::train(&ds, Direction::Backward, &cfg, seed, &Device::Cpu).unwrap();
        let d = dir.path().join(name);
        std::fs::create_dir(&d).unwrap();
        m.save(&d).unwrap();
        (m, std::fs::read(d.join("model.safetensors")).unwrap(), d)
    };
    let (m, a, d) = save(7, "a");
    let (_, b, _) = save(7, "b");
    let (_, c, _) = save(8, "c");
    assert_eq!(a, b, "same seed, different weights");
    assert_ne!(a, c);
    let loaded = Ensemble::load(&d, &Device::Cpu).unwrap();
    assert_eq!(loaded.elites, m.elites);
    let p1 = m
        .predict(&ds.next_observations[..30], &ds.actions[..20])
        .unwrap();
    let p2 = loaded
        .predict(&ds.next_observations[..30], &ds.actions[..20])
        .unwrap();
    assert_eq!(p1.mean, p2.mean);
    assert_eq!(p1.var, p2.var);
    // Sampling is seeded too, and picks only elites.
    let mut r1 = ChaCha8Rng::seed_from_u64(1);
    let mut r2 = ChaCha8Rng::seed_from_u64(1);
    let s1 = m
        .sample(&ds.next_observations[..30], &ds.actions[..20], &mut r1)
        .unwrap();
    let s2 = loaded
        .sample(&ds.next_observations[..30], &ds.actions[..20], &mut r2)
        .unwrap();
    assert_eq!(s1, s2);
    assert!(s1.members.iter().all(|k| m.elites.contains(k)));
}

#[test]
fn wrong_shapes_are_errors_not_panics() {
    let ds = linear_system(100, 6);
    let m = Ensemble::train(
        &ds,
        Direction::Forward,
        &EnsembleConfig {
            max_epochs: Some(1),
            ..small()
        },
        0,
        &Device::Cpu,
    )
    .unwrap();
    let e = m.predict(&[0.0; 4], &[0.0; 2]).unwrap_err();
    assert!(matches!(e, ModelError::Dims(_)), "{e}");
    let other = Dataset::empty(DatasetMeta::new("x", 11, 3, "test"));
    let msg = m.check_dataset(&other).unwrap_err().to_string();
    assert!(
        msg.contains("11-dim observations") && msg.contains("trained on 3"),
        "{msg}"
    );
    let bad = EnsembleConfig {
        weight_decay: vec![0.0],
        ..small()
    };
    let msg = Ensemble::train(&ds, Direction::Forward, &bad, 0, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("weight_decay"), "{msg}");
    let dir = tempfile::tempdir().unwrap();
    m.save(dir.path()).unwrap();
    std::fs::write(dir.path().join("model.safetensors"), b"junk").unwrap();
    let msg = Ensemble::load(dir.path(), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("model.safetensors"), "{msg}");
}

#[test]
fn grouped_sampling_equals_the_chosen_members_gaussian() {
    // `sample` runs each row through its elite only (rows grouped by member, padded); it must
    // equal the full ensemble's prediction for that member plus σ·z with the same draws:
    // first one elite slot per row, then `obs_dim + 1` normals per row, in row order.
    let ds = linear_system(300, 8);
    let m = Ensemble::train(
        &ds,
        Direction::Forward,
        &EnsembleConfig {
            max_epochs: Some(3),
            ..small()
        },
        0,
        &Device::Cpu,
    )
    .unwrap();
    let (s, a) = (&ds.observations[..60 * 3], &ds.actions[..60 * 2]);
    let got = m.sample(s, a, &mut ChaCha8Rng::seed_from_u64(4)).unwrap();
    let p = m.predict(s, a).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let slots: Vec<usize> = (0..60)
        .map(|_| rng.random_range(0..m.elites.len()))
        .collect();
    for (r, &slot) in slots.iter().enumerate() {
        let member = m.elites[slot];
        assert_eq!(got.members[r], member);
        for d in 0..4 {
            let z: f32 = StandardNormal.sample(&mut rng);
            let at = (member * 60 + r) * 4 + d;
            let want = p.mean[at] + p.var[at].sqrt() * z;
            let have = if d < 3 {
                got.states[r * 3 + d]
            } else {
                got.rewards[r]
            };
            assert!(
                (want - have).abs() < 1e-4 * (1.0 + want.abs()),
                "row {r} dim {d}: {have} vs {want}"
            );
        }
    }
}

#[test]
fn host_training_step_equals_autograd_of_the_loss() {
    // The hand-differentiated host step (network, soft log-variance bounds, their penalty,
    // weight decay) against candle's autograd of `Ensemble::loss`, at a state where the
    // bounds are active: raw log-variances far outside them, non-zero biases.
    let dev = Device::Cpu;
    let cfg = EnsembleConfig {
        members: 3,
        elites: 2,
        hidden: vec![16, 16],
        weight_decay: vec![1e-2, 2e-2, 3e-2],
        ..small()
    };
    let model = Ensemble::new(4, 2, Direction::Forward, &cfg, 5, &dev).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let x = cobimo_nn::init::standard_normal(&mut rng, &[3, 20, 6], &dev).unwrap();
    let x = (x * 3.0).unwrap();
    let y = cobimo_nn::init::standard_normal(&mut rng, &[3, 20, 5], &dev).unwrap();
    let vars = model.vars();
    let want_loss = model.loss(&x, &y).unwrap();
    let grads = want_loss.backward().unwrap();
    let mut tape = cobimo_nn::host_mlp::Tape::default();
    let (loss, host) = model
        .host_loss_and_grads(&x, &y, &mut tape)
        .unwrap()
        .expect("CPU tensors take the host path");
    let want = want_loss.to_scalar::<f32>().unwrap();
    assert!(
        (loss - want).abs() <= 1e-5 * want.abs().max(1.0),
        "loss {loss} vs {want}"
    );
    assert_eq!(host.len(), vars.len());
    for (i, (v, g)) in vars.iter().zip(&host).enumerate() {
        let want: Vec<f32> = grads
            .get(v.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let got: Vec<f32> = g.flatten_all().unwrap().to_vec1().unwrap();
        let scale = want.iter().fold(1e-6f32, |m, v| m.max(v.abs()));
        let err = got
            .iter()
            .zip(&want)
            .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(
            err / scale < 1e-4,
            "parameter {i}: error {err} at scale {scale}"
        );
    }
}
