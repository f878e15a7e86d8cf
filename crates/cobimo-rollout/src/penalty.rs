//! The model-based baselines' uncertainty penalties: MOPO's on the model's rewards
//! (the spread of the ensemble's predicted standard deviations) and MOBILE's on the
//! learner's Bellman targets (their spread across the ensemble's members).

use cobimo_models::{Ensemble, Prediction, Sample};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::error::Result;
use crate::rollout::Dynamics;

/// MOPO's uncertainty u(s, a) per row: the largest, over every member of the ensemble
/// (elites or not), of the L2 norm of the member's predicted standard deviation over the
/// state and reward dimensions. MOPO's code (and OfflineRL-Kit's `EnsembleDynamics.step`,
/// `np.amax(np.linalg.norm(std, axis=2), axis=0)`) takes this Frobenius-style norm of the
/// std vector, not the paper's matrix norm of Σ.
pub fn mopo_uncertainty(pred: &Prediction) -> Vec<f32> {
    let out = pred.mean.len() / (pred.members * pred.rows).max(1);
    (0..pred.rows)
        .map(|r| {
            (0..pred.members)
                .map(|e| {
                    let at = (e * pred.rows + r) * out;
                    pred.var[at..at + out].iter().sum::<f32>().sqrt()
                })
                .fold(0f32, f32::max)
        })
        .collect()
}

/// A forward ensemble whose rewards are MOPO's r̃ = r − λ·u(s, a). Every member runs (the
/// penalty needs them all); each row's sample comes from one uniformly drawn elite.
pub struct PenalisedModel<'a> {
    pub ensemble: &'a Ensemble,
    /// λ: 0 leaves the model's rewards as they are, and samples as the ensemble does
    /// (only each row's elite runs).
    pub coef: f32,
}

impl Dynamics for PenalisedModel<'_> {
    fn sample(&self, states: &[f32], actions: &[f32], rng: &mut ChaCha8Rng) -> Result<Sample> {
        if self.coef == 0.0 {
            return Ok(self.ensemble.sample(states, actions, rng)?);
        }
        let pred = self.ensemble.predict(states, actions)?;
        let penalty = mopo_uncertainty(&pred);
        let (od, rows) = (self.ensemble.obs_dim, pred.rows);
        let out = od + 1;
        let elites = &self.ensemble.elites;
        let mut sample = Sample {
            states: vec![0.0; rows * od],
            rewards: vec![0.0; rows],
            members: vec![0; rows],
        };
        for (r, u) in penalty.iter().enumerate() {
            let e = elites[rng.random_range(0..elites.len())];
            let at = (e * rows + r) * out;
            for d in 0..out {
                let z: f32 = rand_distr::Distribution::sample(&rand_distr::StandardNormal, rng);
                let v = pred.mean[at + d] + pred.var[at + d].sqrt() * z;
                if d < od {
                    sample.states[r * od + d] = v;
                } else {
                    sample.rewards[r] = v - self.coef * u;
                }
            }
            sample.members[r] = e;
        }
        Ok(sample)
    }
}

/// MOBILE's next states for its penalty: for every elite and every row, `samples` draws of
/// s' from the elite's Gaussian, as `[samples, elites, rows, obs_dim]` (OfflineRL-Kit's
/// `EnsembleDynamics.sample_next_obss`).
pub fn elite_next_states(
    pred: &Prediction,
    elites: &[usize],
    samples: usize,
    rng: &mut ChaCha8Rng,
) -> Vec<f32> {
    let out = pred.mean.len() / (pred.members * pred.rows).max(1);
    let od = out - 1;
    let mut states = Vec::with_capacity(samples * elites.len() * pred.rows * od);
    for _ in 0..samples {
        for &e in elites {
            for r in 0..pred.rows {
                let at = (e * pred.rows + r) * out;
                for d in 0..od {
                    let z: f32 = rand_distr::Distribution::sample(&rand_distr::StandardNormal, rng);
                    states.push(pred.mean[at + d] + pred.var[at + d].sqrt() * z);
                }
            }
        }
    }
    states
}

/// MOBILE's penalty per row from the learner's backup values V(s') of the states of
/// [`elite_next_states`] (`[samples, elites, rows]`): the mean over the samples of each
/// elite, then the standard deviation of those means across the elites (with Bessel's
/// correction, as `torch.std`); OfflineRL-Kit's `MOBILEPolicy.compute_lcb`.
pub fn bellman_spread(values: &[f32], samples: usize, elites: usize, rows: usize) -> Vec<f32> {
    (0..rows)
        .map(|r| {
            let means: Vec<f64> = (0..elites)
                .map(|e| {
                    (0..samples)
                        .map(|n| values[(n * elites + e) * rows + r] as f64)
                        .sum::<f64>()
                        / samples as f64
                })
                .collect();
            let m = means.iter().sum::<f64>() / elites as f64;
            let ss: f64 = means.iter().map(|x| (x - m).powi(2)).sum();
            (ss / (elites.max(2) - 1) as f64).sqrt() as f32
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mopo_uncertainty_is_the_largest_member_std_norm() {
        // Two members, two rows, state dim 2 + reward: member 0's variances on row 0 are
        // (1, 4, 4) → ‖σ‖ = √9 = 3; member 1's (0.25, 0, 0) → 0.5. Row 1: member 0
        // (0, 0, 0) → 0; member 1 (1, 1, 2) → 2. The penalty is each row's largest.
        let pred = Prediction {
            members: 2,
            rows: 2,
            mean: vec![0.0; 12],
            var: vec![1.0, 4.0, 4.0, 0.0, 0.0, 0.0, 0.25, 0.0, 0.0, 1.0, 1.0, 2.0],
        };
        assert_eq!(mopo_uncertainty(&pred), [3.0, 2.0]);
    }

    #[test]
    fn mobile_penalty_is_the_elite_spread_of_mean_backup_values() {
        // Two samples, two elites, one row: elite 0's values 1 and 3 (mean 2), elite 1's
        // 5 and 7 (mean 6); the spread of (2, 6) with Bessel's correction is √8.
        // values are [samples, elites, rows]: (n0: e0 e1), (n1: e0 e1).
        let v = [1.0, 5.0, 3.0, 7.0];
        let p = bellman_spread(&v, 2, 2, 1);
        assert!((p[0] - 8f32.sqrt()).abs() < 1e-6, "{p:?}");
        // Equal elites: no penalty.
        assert_eq!(bellman_spread(&[4.0, 4.0, 2.0, 2.0], 2, 2, 1), [0.0]);
    }

    #[test]
    fn elite_samples_have_the_elites_means_when_the_variance_is_zero() {
        // Three members, one row, state dim 1: means 10, 20, 30; elites 2 and 0.
        let pred = Prediction {
            members: 3,
            rows: 1,
            mean: vec![10.0, 0.0, 20.0, 0.0, 30.0, 0.0],
            var: vec![0.0; 6],
        };
        let mut rng = rand::SeedableRng::seed_from_u64(0);
        assert_eq!(
            elite_next_states(&pred, &[2, 0], 2, &mut rng),
            [30.0, 10.0, 30.0, 10.0]
        );
    }
}
