//! Datasets the learner tests share.
#![allow(dead_code)] // each test binary uses some of these

use cobimo_data::{Dataset, DatasetMeta};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A one-state bandit: s = 0, actions in [−1, −0.5] only (the good ones, near +1, are
/// never tried), reward 1 − (a − 1)²/4 — from 0 to 0.44 in the data, 1 at a = 1; every
/// step terminal, so Q(s, a) = r(a).
pub fn bandit(rows: usize) -> Dataset {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut ds = Dataset::empty(DatasetMeta::new("bandit", 1, 1, "test"));
    for _ in 0..rows {
        let a: f32 = rng.random_range(-1.0..-0.5);
        ds.push(
            &[0.0],
            &[a],
            1.0 - (a - 1.0).powi(2) / 4.0,
            &[0.0],
            true,
            false,
        );
    }
    ds
}

/// States uniform in [−1, 1]², actions `behaviour(s) + N(0, noise²)`; next states random,
/// rewards zero (behaviour cloning ignores both).
pub fn behaviour_data(rows: usize, noise: f32, behaviour: impl Fn(&[f32]) -> f32) -> Dataset {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut ds = Dataset::empty(DatasetMeta::new("behaviour", 2, 1, "test"));
    for _ in 0..rows {
        let s = [
            rng.random_range(-1.0f32..1.0),
            rng.random_range(-1.0f32..1.0),
        ];
        let eps: f32 = rand_distr::Distribution::sample(&rand_distr::StandardNormal, &mut rng);
        let a = behaviour(&s) + noise * eps;
        ds.push(&s, &[a], 0.0, &s, false, false);
    }
    ds
}

/// A two-state MDP whose optimum is known. In A (s = 0) an action a > 0 leads to B with
/// reward 0, a ≤ 0 ends the episode with reward 0.3; in B (s = 1) every action ends it
/// with reward 1 − a². So Q*(A, a > 0) = γ = 0.99 > 0.3 and the optimal policy is a > 0 in
/// A and a = 0 in B. The data holds both choices in A (a = ±0.5 + N(0, 0.05²)) and
/// uniform actions in B: half the data's actions in A are the wrong ones, and their mean
/// is neither.
pub fn two_state_mdp(rows: usize) -> Dataset {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut ds = Dataset::empty(DatasetMeta::new("two-state", 1, 1, "test"));
    for i in 0..rows {
        if i % 2 == 0 {
            let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            let eps: f32 = rand_distr::Distribution::sample(&rand_distr::StandardNormal, &mut rng);
            let a = (0.5 * sign + 0.05 * eps).clamp(-1.0, 1.0);
            if a > 0.0 {
                ds.push(&[0.0], &[a], 0.0, &[1.0], false, false);
            } else {
                ds.push(&[0.0], &[a], 0.3, &[0.0], true, false);
            }
        } else {
            let a: f32 = rng.random_range(-1.0..1.0);
            ds.push(&[1.0], &[a], 1.0 - a * a, &[1.0], true, false);
        }
    }
    ds
}

/// `rows` random transitions with `od`-dimensional states and `ad`-dimensional actions:
/// states and next states uniform in [−2, 2], action j uniform in ±`max_action[j]`,
/// rewards uniform in [−1, 1], one in ten terminal — data with no structure, for checks
/// that two ways of computing an update agree.
pub fn random_transitions(rows: usize, od: usize, max_action: &[f32]) -> Dataset {
    let ad = max_action.len();
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    let mut ds = Dataset::empty(DatasetMeta::new("random", od, ad, "test"));
    for _ in 0..rows {
        let s: Vec<f32> = (0..od).map(|_| rng.random_range(-2.0..2.0)).collect();
        let s2: Vec<f32> = (0..od).map(|_| rng.random_range(-2.0..2.0)).collect();
        let a: Vec<f32> = max_action
            .iter()
            .map(|m| rng.random_range(-*m..*m))
            .collect();
        let r = rng.random_range(-1.0..1.0);
        ds.push(&s, &a, r, &s2, rng.random_bool(0.1), false);
    }
    ds
}
