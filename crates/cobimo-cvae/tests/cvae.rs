//! The CVAE on a bimodal behaviour policy, reproducibility and errors.

use candle_core::Device;
use cobimo_cvae::{Cvae, CvaeConfig};
use cobimo_data::Direction;
use cobimo_data::{Dataset, DatasetMeta};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// s ~ U(−1, 1)², a = ±0.8 with equal probability (plus N(0, 0.02²) noise), s' = s + 0.1a.
fn bimodal(rows: usize, seed: u64) -> Dataset {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut ds = Dataset::empty(DatasetMeta::new("bimodal", 2, 1, "test"));
    for _ in 0..rows {
        let s = [
            rng.random_range(-1.0..1.0f32),
            rng.random_range(-1.0..1.0f32),
        ];
        let a = if rng.random::<bool>() { 0.8 } else { -0.8 } + rng.random_range(-0.02..0.02f32);
        ds.push(&s, &[a], 0.0, &[s[0] + 0.1 * a, s[1]], false, false);
    }
    ds
}

fn small(iterations: usize) -> CvaeConfig {
    CvaeConfig {
        hidden: vec![64, 64],
        iterations,
        action_low: Some(vec![-1.0]),
        action_high: Some(vec![1.0]),
        ..Default::default()
    }
}

#[test]
fn cvae_reproduces_both_modes_not_their_mean() {
    let ds = bimodal(2000, 0);
    for direction in [Direction::Forward, Direction::Backward] {
        let m = Cvae::train(&ds, direction, &small(3000), 1, &Device::Cpu).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let states: Vec<f32> = (0..1000)
            .flat_map(|i| [(i % 20) as f32 / 10.0 - 1.0, 0.3])
            .collect();
        let a = m.sample(&states, &mut rng).unwrap();
        let near = |mode: f32| a.iter().filter(|x| (**x - mode).abs() < 0.2).count();
        let (pos, neg) = (near(0.8), near(-0.8));
        // A regression to the mean would put everything near 0; the CVAE keeps both modes.
        assert!(
            pos + neg > 800,
            "{direction:?}: only {} of 1000 samples near a mode",
            pos + neg
        );
        assert!(pos > 200 && neg > 200, "{direction:?}: modes {pos} / {neg}");
        assert!(
            a.iter().all(|x| (-1.0..=1.0).contains(x)),
            "samples leave the action bounds"
        );
        // Training lowered the reconstruction loss.
        let c = &m.report.curve;
        assert!(c.last().unwrap().1 < c[0].1 * 0.5, "{c:?}");
    }
}

#[test]
fn same_seed_same_bytes_and_round_trip() {
    let ds = bimodal(300, 1);
    let dir = tempfile::tempdir().unwrap();
    let bytes = |seed: u64, name: &str| {
        let m = Cvae::train(&ds, Direction::Backward, &small(50), seed, &Device::Cpu).unwrap();
        let d = dir.path().join(name);
        std::fs::create_dir(&d).unwrap();
        m.save(&d).unwrap();
        (m, std::fs::read(d.join("cvae.safetensors")).unwrap(), d)
    };
    let (m, a, d) = bytes(3, "a");
    let (_, b, _) = bytes(3, "b");
    let (_, c, _) = bytes(4, "c");
    assert_eq!(a, b);
    assert_ne!(a, c);
    // On any thread count: the fused layer op splits rows among threads, and no split
    // may change a value.
    for threads in [1, 3] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let (_, t, _) = pool.install(|| bytes(3, &format!("threads-{threads}")));
        assert!(
            t == a,
            "{threads} threads: other bytes than the default pool's"
        );
    }
    let loaded = Cvae::load(&d, &Device::Cpu).unwrap();
    let s = &ds.next_observations[..20];
    let x = m.sample(s, &mut ChaCha8Rng::seed_from_u64(9)).unwrap();
    let y = loaded.sample(s, &mut ChaCha8Rng::seed_from_u64(9)).unwrap();
    assert_eq!(x, y);
}

#[test]
fn data_range_bounds_and_errors() {
    let ds = bimodal(200, 2);
    let cfg = CvaeConfig {
        action_low: None,
        action_high: None,
        ..small(5)
    };
    let m = Cvae::train(&ds, Direction::Forward, &cfg, 0, &Device::Cpu).unwrap();
    let lo = ds.actions.iter().copied().fold(f32::INFINITY, f32::min);
    assert_eq!(m.action_low, vec![lo]);
    assert!(
        m.sample(&[0.0; 3], &mut ChaCha8Rng::seed_from_u64(0))
            .unwrap_err()
            .to_string()
            .contains("2-dim states")
    );
    let bad = CvaeConfig {
        action_low: Some(vec![-1.0]),
        action_high: None,
        ..small(5)
    };
    assert!(Cvae::train(&ds, Direction::Forward, &bad, 0, &Device::Cpu).is_err());
}

#[test]
fn the_posterior_mean_decoded_is_the_reconstruction() {
    let ds = bimodal(500, 2);
    let m = Cvae::train(&ds, Direction::Forward, &small(300), 1, &Device::Cpu).unwrap();
    let (s, a) = (&ds.observations[..200], &ds.actions[..100]);
    let (mu, sigma) = m.posterior(s, a).unwrap();
    assert_eq!(
        (mu.len(), sigma.len()),
        (100 * m.latent_dim, 100 * m.latent_dim)
    );
    assert!(sigma.iter().all(|v| *v > 0.0));
    let rec = m.decode_at(s, &mu).unwrap();
    let mse = rec
        .iter()
        .zip(a)
        .map(|(x, y)| ((x - y) * (x - y)) as f64)
        .sum::<f64>()
        / a.len() as f64;
    let want = m.reconstruction_mse(s, a).unwrap();
    assert!(
        (mse - want).abs() <= 1e-6 * want.max(1e-3),
        "{mse} against {want}"
    );
    // The two modes' actions get different posteriors.
    let (pos, neg): (Vec<usize>, Vec<usize>) = (0..100).partition(|&i| a[i] > 0.0);
    let mean_mu = |rows: &[usize], j: usize| {
        rows.iter()
            .map(|&i| mu[i * m.latent_dim + j] as f64)
            .sum::<f64>()
            / rows.len() as f64
    };
    let gap: f64 = (0..m.latent_dim)
        .map(|j| (mean_mu(&pos, j) - mean_mu(&neg, j)).powi(2))
        .sum::<f64>()
        .sqrt();
    assert!(gap > 0.5, "the modes' posterior means lie {gap} apart");
    // At z = 0 the decoder gives what sampling with the latent clipped to zero gives.
    let zero = vec![0f32; 100 * m.latent_dim];
    let mut centre = m;
    centre.config.latent_clip = 0.0;
    let sampled = centre.sample(s, &mut ChaCha8Rng::seed_from_u64(1)).unwrap();
    assert_eq!(centre.decode_at(s, &zero).unwrap(), sampled);
    // Mismatched rows are an error, not a panic.
    assert!(centre.posterior(s, &a[..99]).is_err());
    assert!(centre.decode_at(&s[..199], &zero).is_err());
}
