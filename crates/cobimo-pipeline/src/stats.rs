//! The statistics a study reports, after Agarwal et al. 2021 (`rliable`): percentile
//! bootstrap intervals of a mean, paired differences matched by seed, the probability of
//! improvement P(X > Y), and the interquartile mean (IQM) across tasks with a stratified
//! bootstrap interval. Every resample comes from a generator with a fixed seed, so the
//! same results give the same report.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Resamples per interval (rliable's default is 50 000 for its figures; 10 000 keeps a
/// report under a second and moves a 95 % bound by well under 1 % of the spread).
pub const RESAMPLES: usize = 10_000;

pub use cobimo_eval::mean_std;

fn mean(xs: &[f64]) -> f64 {
    xs.iter().sum::<f64>() / xs.len() as f64
}

/// The `q`-quantile (0..=1) of sorted values, linearly interpolated (NumPy's default).
fn quantile(sorted: &[f64], q: f64) -> f64 {
    let pos = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

/// The central 95 % of `stat` over bootstrap resamples drawn by `draw`.
fn interval(mut draw: impl FnMut(&mut ChaCha8Rng) -> f64) -> (f64, f64) {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut stats: Vec<f64> = (0..RESAMPLES).map(|_| draw(&mut rng)).collect();
    stats.sort_by(f64::total_cmp);
    (quantile(&stats, 0.025), quantile(&stats, 0.975))
}

fn resample(xs: &[f64], rng: &mut ChaCha8Rng) -> Vec<f64> {
    (0..xs.len())
        .map(|_| xs[rng.random_range(0..xs.len())])
        .collect()
}

/// 95 % percentile bootstrap interval of the mean of `xs` (None for fewer than two).
pub fn mean_ci(xs: &[f64]) -> Option<(f64, f64)> {
    (xs.len() >= 2).then(|| interval(|rng| mean(&resample(xs, rng))))
}

/// Which of `cells` (a row of a results table; None where a column has no runs) leads it
/// beyond the noise: the one of highest mean whose 95 % interval ([`mean_ci`]) lies above
/// every other column's. None where two intervals overlap, where any column has fewer
/// than two values, or with fewer than two columns.
pub fn leader(cells: &[Option<&[f64]>]) -> Option<usize> {
    let present: Vec<(usize, f64, (f64, f64))> = cells
        .iter()
        .enumerate()
        .filter_map(|(i, c)| c.map(|xs| (i, xs)))
        .filter(|(_, xs)| !xs.is_empty())
        .map(|(i, xs)| mean_ci(xs).map(|ci| (i, mean(xs), ci)))
        .collect::<Option<_>>()?;
    if present.len() < 2 {
        return None;
    }
    let (best, _, (low, _)) = *present.iter().max_by(|a, b| a.1.total_cmp(&b.1))?;
    present
        .iter()
        .all(|&(i, _, (_, high))| i == best || high < low)
        .then_some(best)
}

/// 95 % percentile bootstrap interval of mean(x) − mean(y) for independent samples
/// (each resampled on its own); None unless both have two values or more.
pub fn diff_ci(x: &[f64], y: &[f64]) -> Option<(f64, f64)> {
    (x.len() >= 2 && y.len() >= 2)
        .then(|| interval(|rng| mean(&resample(x, rng)) - mean(&resample(y, rng))))
}

/// Where a 95 % interval of a difference lies: "above 0", "below 0", "includes 0", or "–"
/// where there is none (the study's verdict rule).
pub fn side(ci: Option<(f64, f64)>) -> &'static str {
    match ci {
        Some((lo, _)) if lo > 0.0 => "above 0",
        Some((_, hi)) if hi < 0.0 => "below 0",
        Some(_) => "includes 0",
        None => "–",
    }
}

/// P(X > Y) for independent draws, as the Mann–Whitney statistic over all pairs (ties
/// count one half): rliable's probability of improvement on one task.
pub fn prob_improvement(x: &[f64], y: &[f64]) -> f64 {
    let mut wins = 0.0;
    for a in x {
        for b in y {
            wins += if a > b {
                1.0
            } else if a == b {
                0.5
            } else {
                0.0
            };
        }
    }
    wins / (x.len() * y.len()) as f64
}

/// The interquartile mean: the mean after dropping ⌊n/4⌋ values from each end
/// (`scipy.stats.trim_mean(x, 0.25)`, which rliable uses).
pub fn iqm(xs: &[f64]) -> f64 {
    let mut s = xs.to_vec();
    s.sort_by(f64::total_cmp);
    let cut = s.len() / 4;
    mean(&s[cut..s.len() - cut])
}

/// IQM over the runs of every task pooled, with a stratified bootstrap interval: each
/// resample draws runs with replacement within each task (rliable's
/// `StratifiedBootstrap`).
pub fn iqm_ci(tasks: &[Vec<f64>]) -> (f64, Option<(f64, f64)>) {
    let all: Vec<f64> = tasks.iter().flatten().copied().collect();
    let point = iqm(&all);
    let ci = tasks.iter().all(|t| t.len() >= 2).then(|| {
        interval(|rng| {
            let pooled: Vec<f64> = tasks.iter().flat_map(|t| resample(t, rng)).collect();
            iqm(&pooled)
        })
    });
    (point, ci)
}

/// Paired comparison of two variants on one task: per seed the difference x − y (seeds
/// are the pairs: the same components upstream and the same evaluation episodes).
#[derive(Debug, Clone, PartialEq)]
pub struct Paired {
    pub pairs: usize,
    pub mean_diff: f64,
    pub ci: Option<(f64, f64)>,
    /// Fraction of seeds where x beats y (ties one half).
    pub seed_wins: f64,
    /// P(X > Y) over all pairs of runs (rliable).
    pub prob_improvement: f64,
}

/// `x` and `y`: (seed, score); the seeds both have are paired.
pub fn paired(x: &[(u64, f64)], y: &[(u64, f64)]) -> Option<Paired> {
    let diffs: Vec<f64> = x
        .iter()
        .filter_map(|(s, a)| y.iter().find(|(t, _)| t == s).map(|(_, b)| a - b))
        .collect();
    if diffs.is_empty() {
        return None;
    }
    let wins = diffs
        .iter()
        .map(|d| match d.partial_cmp(&0.0) {
            Some(std::cmp::Ordering::Greater) => 1.0,
            Some(std::cmp::Ordering::Equal) => 0.5,
            _ => 0.0,
        })
        .sum::<f64>()
        / diffs.len() as f64;
    let xs: Vec<f64> = x.iter().map(|p| p.1).collect();
    let ys: Vec<f64> = y.iter().map(|p| p.1).collect();
    Some(Paired {
        pairs: diffs.len(),
        mean_diff: mean(&diffs),
        ci: mean_ci(&diffs),
        seed_wins: wins,
        prob_improvement: prob_improvement(&xs, &ys),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iqm_drops_the_outer_quarters() {
        // 8 values, sorted −50, 1, 2, 3, 4, 5, 6, 100: the middle four are 2 to 5.
        assert_eq!(iqm(&[100.0, 1.0, 3.0, 4.0, 5.0, 6.0, 2.0, -50.0]), 3.5);
        // 5 values: ⌊5/4⌋ = 1 from each end, as scipy's trim_mean(x, 0.25).
        assert_eq!(iqm(&[1.0, 2.0, 3.0, 4.0, 100.0]), 3.0);
    }

    #[test]
    fn only_a_lead_beyond_every_interval_is_marked() {
        let (a, b, c) = ([10.0, 11.0, 12.0], [1.0, 2.0, 3.0], [0.0, 1.0, 2.0]);
        // a's interval (10..12) lies above b's and c's (at most 3): a leads.
        assert_eq!(leader(&[Some(&b), Some(&a), None, Some(&c)]), Some(1));
        // A mean higher by 0.1 inside the spread leads nothing.
        let close = [1.1, 2.1, 3.1];
        assert_eq!(leader(&[Some(&b), Some(&close)]), None);
        // One value has no interval, one column has nothing to lead.
        assert_eq!(leader(&[Some(&a), Some(&[1.0][..])]), None);
        assert_eq!(leader(&[Some(&a), None]), None);
    }

    #[test]
    fn probability_of_improvement_counts_pairs() {
        // x = {1, 3}, y = {2, 2}: 1 < 2 twice, 3 > 2 twice: ½. Ties count a half.
        assert_eq!(prob_improvement(&[1.0, 3.0], &[2.0, 2.0]), 0.5);
        assert_eq!(prob_improvement(&[2.0], &[2.0]), 0.5);
        assert_eq!(prob_improvement(&[5.0, 6.0], &[1.0, 2.0, 3.0]), 1.0);
    }

    #[test]
    fn bootstrap_interval_covers_the_mean_and_shrinks_with_n() {
        let small: Vec<f64> = (0..5).map(|i| i as f64).collect();
        let (lo, hi) = mean_ci(&small).unwrap();
        assert!(lo < 2.0 && hi > 2.0 && lo >= 0.0 && hi <= 4.0, "{lo} {hi}");
        let large: Vec<f64> = (0..500).map(|i| (i % 5) as f64).collect();
        let (lo2, hi2) = mean_ci(&large).unwrap();
        assert!(hi2 - lo2 < (hi - lo) / 5.0, "{lo2} {hi2}");
        // A constant sample has a zero-width interval; one value has none.
        assert_eq!(mean_ci(&[3.0, 3.0, 3.0]), Some((3.0, 3.0)));
        assert_eq!(mean_ci(&[3.0]), None);
    }

    #[test]
    fn difference_interval_separates_distinct_samples() {
        let x: Vec<f64> = (0..50).map(|i| 10.0 + (i % 5) as f64).collect();
        let y: Vec<f64> = (0..50).map(|i| (i % 5) as f64).collect();
        let (lo, hi) = diff_ci(&x, &y).unwrap();
        assert!(
            lo > 9.0 && hi < 11.0 && lo <= 10.0 && 10.0 <= hi,
            "{lo} {hi}"
        );
        let (lo, hi) = diff_ci(&y, &y).unwrap();
        assert!(lo < 0.0 && hi > 0.0, "{lo} {hi}");
        assert!(diff_ci(&[1.0], &y).is_none());
    }

    #[test]
    fn paired_differences_match_seeds() {
        let x = [(0, 10.0), (1, 12.0), (2, 8.0)];
        let y = [(2, 9.0), (0, 7.0), (5, 100.0)];
        let p = paired(&x, &y).unwrap();
        // Seeds 0 and 2 pair: differences 3 and −1.
        assert_eq!(p.pairs, 2);
        assert_eq!(p.mean_diff, 1.0);
        assert_eq!(p.seed_wins, 0.5);
        assert!(paired(&x, &[(9, 1.0)]).is_none());
    }

    #[test]
    fn stratified_iqm_interval_contains_the_point() {
        let tasks = vec![vec![1.0, 2.0, 3.0, 4.0], vec![10.0, 11.0, 12.0, 13.0]];
        let (point, ci) = iqm_ci(&tasks);
        let (lo, hi) = ci.unwrap();
        assert!(lo <= point && point <= hi, "{lo} {point} {hi}");
    }
}
