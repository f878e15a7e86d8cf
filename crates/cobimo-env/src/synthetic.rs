//! Synthetic datasets of any dimensions, for benchmarks and paper-scale timing runs where no
//! simulator of that shape is built (the GPU machine's hopper-sized run: 11-d observations,
//! 3-d actions, 1M rows as D4RL's hopper-medium). Not a task to score a policy on: the
//! system has no reference returns, and runs on it train without evaluation.
//!
//! The system is smooth, stable and seeded: s' = 0.98·s + 0.05·tanh(A·s + B·a + c) with
//! A, B, c drawn from N(0, 1/d) by the seed, reward −|s|²/d − 0.1·|a|²/|A| (so that models
//! have a nonlinear reward to fit), episodes of `horizon` steps started from U(−0.1, 0.1)
//! and ending in a timeout; the behaviour policy is tanh(K·s) plus N(0, 0.3²) noise, clipped
//! to [−1, 1]. Same seed, same bytes.

use cobimo_data::{Dataset, DatasetMeta};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, StandardNormal};

use crate::error::{EnvError, Result};

/// The environment id a synthetic dataset carries (known to no registry, so never evaluated).
pub const SYNTHETIC_ENV: &str = "synthetic";

/// Shape and size of a synthetic dataset.
#[derive(Debug, Clone, PartialEq)]
pub struct SyntheticConfig {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub rows: usize,
    /// Steps per episode (D4RL's MuJoCo horizon by default).
    pub horizon: usize,
}

impl Default for SyntheticConfig {
    /// Hopper's dimensions, D4RL's 1M rows and 1000-step episodes.
    fn default() -> Self {
        SyntheticConfig {
            obs_dim: 11,
            act_dim: 3,
            rows: 1_000_000,
            horizon: 1000,
        }
    }
}

/// A dense row-major `rows × cols` matrix of N(0, 1/cols) entries.
fn random_matrix(rng: &mut ChaCha8Rng, rows: usize, cols: usize) -> Vec<f32> {
    let scale = 1.0 / (cols as f32).sqrt();
    (0..rows * cols)
        .map(|_| {
            let v: f32 = StandardNormal.sample(rng);
            scale * v
        })
        .collect()
}

/// `out[i] = Σ_j m[i, j]·v[j]` added onto `out`.
fn mat_vec_add(m: &[f32], v: &[f32], out: &mut [f32]) {
    for (o, row) in out.iter_mut().zip(m.chunks_exact(v.len())) {
        *o += row.iter().zip(v).map(|(a, b)| a * b).sum::<f32>();
    }
}

/// The dataset `cfg` describes, drawn with `seed` (system and behaviour alike).
pub fn synthetic_dataset(cfg: &SyntheticConfig, seed: u64) -> Result<Dataset> {
    let (od, ad) = (cfg.obs_dim, cfg.act_dim);
    if od == 0 || ad == 0 || cfg.rows == 0 || cfg.horizon == 0 {
        return Err(EnvError::BadConfig(format!(
            "synthetic data needs positive dimensions, rows and horizon, got {cfg:?}"
        )));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let a_mat = random_matrix(&mut rng, od, od);
    let b_mat = random_matrix(&mut rng, od, ad);
    let c_vec = random_matrix(&mut rng, od, 1);
    let k_mat = random_matrix(&mut rng, ad, od);
    let noise = Normal::new(0.0f32, 0.3).expect("positive std");
    let source = format!(
        "synthetic:obs={od},act={ad},rows={},horizon={},seed={seed}",
        cfg.rows, cfg.horizon
    );
    let mut meta = DatasetMeta::new(SYNTHETIC_ENV, od, ad, &source);
    meta.extra
        .insert("max_episode_steps".into(), cfg.horizon.to_string());
    let mut ds = Dataset::empty(meta);
    let (mut s, mut s2, mut a, mut pre) = (
        vec![0f32; od],
        vec![0f32; od],
        vec![0f32; ad],
        vec![0f32; od],
    );
    let mut t = 0;
    for _ in 0..cfg.rows {
        if t == 0 {
            s.iter_mut().for_each(|v| *v = rng.random_range(-0.1..0.1));
        }
        a.fill(0.0);
        mat_vec_add(&k_mat, &s, &mut a);
        for v in a.iter_mut() {
            *v = (v.tanh() + noise.sample(&mut rng)).clamp(-1.0, 1.0);
        }
        pre.copy_from_slice(&c_vec);
        mat_vec_add(&a_mat, &s, &mut pre);
        mat_vec_add(&b_mat, &a, &mut pre);
        for ((n, &x), &p) in s2.iter_mut().zip(&s).zip(&pre) {
            *n = 0.98 * x + 0.05 * p.tanh();
        }
        let r = -s.iter().map(|v| v * v).sum::<f32>() / od as f32
            - 0.1 * a.iter().map(|v| v * v).sum::<f32>() / ad as f32;
        t += 1;
        let timeout = t == cfg.horizon;
        ds.push(&s, &a, r, &s2, false, timeout);
        if timeout {
            t = 0;
        } else {
            std::mem::swap(&mut s, &mut s2);
        }
    }
    Ok(ds)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_follow_the_stated_system_and_episodes() {
        let cfg = SyntheticConfig {
            obs_dim: 4,
            act_dim: 2,
            rows: 250,
            horizon: 100,
        };
        let ds = synthetic_dataset(&cfg, 3).unwrap();
        assert_eq!(ds.len(), 250);
        ds.validate().unwrap();
        // Episodes chain: s' of one row is s of the next, except across a timeout.
        for row in 0..249 {
            if ds.timeouts[row] {
                assert_eq!(row % 100, 99);
            } else {
                assert_eq!(
                    ds.next_observation(row),
                    ds.observation(row + 1),
                    "row {row}"
                );
            }
        }
        assert_eq!(ds.timeouts.iter().filter(|&&t| t).count(), 2);
        // Stable: bounded well inside the tanh's reach after 100 steps.
        assert!(ds.observations.iter().all(|v| v.abs() < 2.5));
        // The reward is the stated function of (s, a).
        let (s, a) = (ds.observation(7), ds.action(7));
        let want = -s.iter().map(|v| v * v).sum::<f32>() / 4.0
            - 0.1 * a.iter().map(|v| v * v).sum::<f32>() / 2.0;
        assert!((ds.rewards[7] - want).abs() < 1e-6);
        assert!(ds.actions.iter().all(|v| (-1.0..=1.0).contains(v)));
        // Same seed, same rows; another seed, another system.
        let again = synthetic_dataset(&cfg, 3).unwrap();
        assert_eq!(again.observations, ds.observations);
        let other = synthetic_dataset(&cfg, 4).unwrap();
        assert_ne!(other.observations, ds.observations);
    }

    #[test]
    fn empty_shapes_are_refused() {
        let cfg = SyntheticConfig {
            obs_dim: 0,
            ..Default::default()
        };
        let err = synthetic_dataset(&cfg, 0).unwrap_err().to_string();
        assert!(err.contains("positive dimensions"), "{err}");
    }
}
