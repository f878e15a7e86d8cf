//! Action fit: how near the rollout policies' sampled actions sit to the actions D took at
//! D's own states, with no learner and no simulator. A rollout draws its actions from the
//! CVAE's prior (BCQ's sampling); a CVAE can reconstruct D's actions through its encoder
//! while its prior's draws still miss them, which its flat reconstruction loss hides (the
//! study's H18–H20 in docs/results.md: such draws made every buffer cost TD3+BC).
//!
//! At seeded start rows of D, D's actions at the K rows nearest each start (by the
//! standardised observation the CVAE is conditioned on: s forward, s′ backward; the start
//! itself left out) stand for what D does there. Three kinds of action are scored by their
//! squared distance to the nearest of those K: D's own action at the start (what a policy
//! that samples D's actions at the state scores), the CVAE's draws there, and the action of
//! a random row of D (what a policy that ignores the state scores).

use std::fmt::Write as _;

use cobimo_cvae::Cvae;
use cobimo_data::Direction;
use cobimo_store::{Store, derive_seed};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;

use crate::artifacts::{DATASET_FILE, dataset_artifact, seed_label};
use crate::components::train_cvae;
use crate::config::RunConfig;
use crate::fidelity::FidelityReport;
use crate::run::dataset_file;
use crate::stats::mean_ci;

/// What `measure_action_fit` samples.
#[derive(Debug, Clone)]
pub struct ActionFitOptions {
    /// Start rows drawn from the dataset.
    pub starts: usize,
    /// D's rows nearest each start whose actions stand for D's there.
    pub neighbours: usize,
    /// The CVAE's draws at each start.
    pub samples: usize,
}

/// Per start row, the squared distance to the nearest of D's actions at its neighbours:
/// D's own action, the mean over the CVAE's draws, a random row's action.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Fit {
    pub data: Vec<f64>,
    pub cvae: Vec<f64>,
    pub random: Vec<f64>,
}

/// The rows of `cond` (n rows of `cond_dim`), their actions `actions` (n rows of
/// `act_dim`): for each of `starts`, the `k` rows nearest it by standardised condition
/// (itself left out), and the distances of [`Fit`]. `drawn` holds `samples` actions per
/// start in the order of `starts`; `random_rows` one row per start.
#[allow(clippy::too_many_arguments)]
pub fn fit_at(
    cond: &[f32],
    cond_dim: usize,
    actions: &[f32],
    act_dim: usize,
    starts: &[usize],
    k: usize,
    drawn: &[f32],
    samples: usize,
    random_rows: &[usize],
) -> anyhow::Result<Fit> {
    let n = cond.len() / cond_dim.max(1);
    anyhow::ensure!(n >= 2, "action fit needs at least two rows, got {n}");
    anyhow::ensure!(
        actions.len() == n * act_dim,
        "{} action values for {n} rows of {act_dim}",
        actions.len()
    );
    anyhow::ensure!(
        drawn.len() == starts.len() * samples * act_dim && random_rows.len() == starts.len(),
        "{} drawn action values and {} random rows for {} starts of {samples} draws",
        drawn.len(),
        random_rows.len(),
        starts.len()
    );
    let k = k.clamp(1, n - 1);
    let all: Vec<usize> = (0..n).collect();
    let z = cobimo_nn::Normalizer::fit(cond, cond_dim, &all).standardise(cond);
    let action = |r: usize| &actions[r * act_dim..(r + 1) * act_dim];
    let sq = |a: &[f32], b: &[f32]| -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (f64::from(*x) - f64::from(*y)).powi(2))
            .sum()
    };
    let mut fit = Fit::default();
    let mut dist: Vec<(f32, usize)> = Vec::with_capacity(n);
    for (i, &s) in starts.iter().enumerate() {
        anyhow::ensure!(s < n, "start row {s} of {n}");
        let zs = &z[s * cond_dim..(s + 1) * cond_dim];
        dist.clear();
        dist.extend((0..n).filter(|&r| r != s).map(|r| {
            let d: f32 = z[r * cond_dim..(r + 1) * cond_dim]
                .iter()
                .zip(zs)
                .map(|(a, b)| (a - b) * (a - b))
                .sum();
            (d, r)
        }));
        dist.select_nth_unstable_by(k - 1, |a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let near = &dist[..k];
        let nearest = |a: &[f32]| {
            near.iter()
                .map(|&(_, r)| sq(a, action(r)))
                .fold(f64::INFINITY, f64::min)
        };
        let own = &drawn[i * samples * act_dim..(i + 1) * samples * act_dim];
        fit.data.push(nearest(action(s)));
        fit.cvae
            .push(own.chunks_exact(act_dim).map(nearest).sum::<f64>() / samples as f64);
        fit.random.push(nearest(action(random_rows[i])));
    }
    Ok(fit)
}

/// Measures the action fit of `cfg`'s CVAEs (trained or fetched), each direction its
/// variant uses; `title` names the config in the report, written as `actions.md` and
/// `actions.json`.
pub fn measure_action_fit(
    store: &Store,
    cfg: &RunConfig,
    title: &str,
    opts: &ActionFitOptions,
) -> anyhow::Result<FidelityReport> {
    anyhow::ensure!(opts.starts >= 1, "--starts must be at least 1");
    anyhow::ensure!(opts.neighbours >= 1, "--neighbours must be at least 1");
    anyhow::ensure!(opts.samples >= 1, "--samples must be at least 1");
    let file = dataset_file(store, cfg)?;
    let data = dataset_artifact(store, &file)?;
    let ds = cobimo_data::read_parquet(&data.path(DATASET_FILE))?;
    let dev = cobimo_nn::device(&cfg.device)?;
    let (n, od, ad) = (ds.len(), ds.meta.obs_dim, ds.meta.act_dim);
    anyhow::ensure!(
        n >= 2,
        "{}: action fit needs at least two rows",
        ds.meta.env
    );
    let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(cfg.seed, seed_label::ACTION_FIT));
    let starts: Vec<usize> = (0..opts.starts).map(|_| rng.random_range(0..n)).collect();
    let random_rows: Vec<usize> = (0..opts.starts).map(|_| rng.random_range(0..n)).collect();

    let mut md = String::new();
    writeln!(
        md,
        "# Action fit: {title}\n\n{} start rows of {} ({n} rows, seed {}); D's actions at the \
         {} rows nearest each start (standardised s forward, s′ backward; the start left \
         out). Squared distance to the nearest of them, mean over the starts [95 % \
         bootstrap interval]:\n\n| rollout policy | CVAE key | D's own action | the CVAE's \
         draws ({} per start) | a random row's action | CVAE − D |\n| --- | --- | --- | \
         --- | --- | --- |",
        opts.starts, ds.meta.env, cfg.seed, opts.neighbours, opts.samples
    )?;
    let mut by_direction = serde_json::Map::new();
    let variant = cfg.rollout.variant;
    for (direction, used, cond, name) in [
        (
            Direction::Forward,
            variant.forward(),
            &ds.observations,
            "forward CVAE (conditioned on s)",
        ),
        (
            Direction::Backward,
            variant.backward(),
            &ds.next_observations,
            "backward CVAE (conditioned on s′)",
        ),
    ] {
        if !used {
            continue;
        }
        let art = train_cvae(store, &data, direction, &cfg.cvae, cfg.seed, &cfg.device)?;
        let cvae = Cvae::load(&art.dir, &dev)?;
        // Each direction's draws from a generator of its own, so that they do not depend
        // on which other direction the variant measures.
        let label = format!("{}/{}", seed_label::ACTION_FIT, direction.as_str());
        let mut draws = ChaCha8Rng::seed_from_u64(derive_seed(cfg.seed, &label));
        let mut states = Vec::with_capacity(starts.len() * opts.samples * od);
        for &s in &starts {
            for _ in 0..opts.samples {
                states.extend_from_slice(&cond[s * od..(s + 1) * od]);
            }
        }
        let drawn = cvae.sample(&states, &mut draws)?;
        let fit = fit_at(
            cond,
            od,
            &ds.actions,
            ad,
            &starts,
            opts.neighbours,
            &drawn,
            opts.samples,
            &random_rows,
        )?;
        let gap: Vec<f64> = fit.cvae.iter().zip(&fit.data).map(|(c, d)| c - d).collect();
        let cell = |xs: &[f64]| {
            let m = xs.iter().sum::<f64>() / xs.len() as f64;
            match mean_ci(xs) {
                Some((lo, hi)) => format!("{m:.3} [{lo:.3}, {hi:.3}]"),
                None => format!("{m:.3}"),
            }
        };
        let key = art.key().to_string();
        writeln!(
            md,
            "| {name} | {} | {} | {} | {} | {} |",
            &key[..12],
            cell(&fit.data),
            cell(&fit.cvae),
            cell(&fit.random),
            cell(&gap)
        )?;
        let summary = |xs: &[f64]| {
            let m = xs.iter().sum::<f64>() / xs.len() as f64;
            json!({ "mean": m, "ci": mean_ci(xs) })
        };
        by_direction.insert(
            direction.as_str().to_string(),
            json!({
                "cvae": key,
                "data": summary(&fit.data),
                "cvae_draws": summary(&fit.cvae),
                "random_row": summary(&fit.random),
                "cvae_minus_data": summary(&gap),
            }),
        );
    }
    writeln!(
        md,
        "\nD's own action scores what drawing D's actions at the state would; a random row's, \
         what ignoring the state would. Draws well above D's own figure are actions D does \
         not take there: such a CVAE wants more training (`cvae.iterations`)."
    )?;
    let report = json!({
        "title": title,
        "dataset": ds.meta.env,
        "seed": cfg.seed,
        "starts": opts.starts,
        "neighbours": opts.neighbours,
        "samples": opts.samples,
        "directions": by_direction,
    });
    Ok(FidelityReport {
        files: vec![
            ("actions.md", md.clone().into_bytes()),
            ("actions.json", serde_json::to_vec_pretty(&report)?),
        ],
        markdown: md,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 200 rows on a line, each row's action its own position: draws of each start's own
    /// action score as D's own do, draws of the far end's action score as far off as it
    /// lies, and every figure is known.
    #[test]
    fn draws_at_the_state_fit_and_draws_elsewhere_do_not() {
        let n = 200;
        let cond: Vec<f32> = (0..n).map(|i| i as f32).collect();
        let actions: Vec<f32> = (0..n).map(|i| i as f32 / n as f32).collect();
        let starts = [10usize, 100, 150];
        let random_rows = [199usize, 0, 50];
        let step = 1.0 / n as f64;
        let fit_of = |drawn: &[f32]| {
            fit_at(&cond, 1, &actions, 1, &starts, 4, drawn, 2, &random_rows).unwrap()
        };
        let close = |a: &[f64], b: &[f64]| {
            // The actions are f32, so a step of 1 / 200 between two of them to about 1e-5.
            a.len() == b.len()
                && a.iter()
                    .zip(b)
                    .all(|(x, y)| (x - y).abs() <= 1e-4 * y.max(1e-6))
        };

        // D's own action at row s: its nearest neighbours are s ± 1, one step away.
        let at_state: Vec<f32> = starts.iter().flat_map(|&s| [actions[s]; 2]).collect();
        let fit = fit_of(&at_state);
        assert!(close(&fit.data, &[step * step; 3]), "{fit:?}");
        assert_eq!(fit.cvae, fit.data);
        // A random row's action: its distance from the start's neighbours (s ± 1, ± 2).
        let off = |r: usize, s: usize| {
            let d = (r as f64 - s as f64).abs() - 2.0;
            (d * step).powi(2)
        };
        assert!(
            close(&fit.random, &[off(199, 10), off(0, 100), off(50, 150)]),
            "{fit:?}"
        );

        // Draws that ignore the state (always the action of row 0) and draws that are exact
        // for one draw and off for the other, averaged.
        let ignoring = vec![actions[0]; starts.len() * 2];
        let fit = fit_of(&ignoring);
        assert!(
            close(&fit.cvae, &[off(0, 10), off(0, 100), off(0, 150)]),
            "{fit:?}"
        );
        let half: Vec<f32> = starts
            .iter()
            .flat_map(|&s| [actions[s + 1], actions[0]])
            .collect();
        let fit = fit_of(&half);
        assert!(
            close(
                &fit.cvae,
                &[off(0, 10) / 2.0, off(0, 100) / 2.0, off(0, 150) / 2.0]
            ),
            "{fit:?}"
        );
    }

    #[test]
    fn mismatched_inputs_are_errors_not_panics() {
        let cond = [0.0f32, 1.0, 2.0];
        let actions = [0.0f32, 1.0, 2.0];
        let e = fit_at(&cond, 1, &actions, 1, &[0], 1, &[0.0], 2, &[1]).unwrap_err();
        assert!(e.to_string().contains("1 drawn action values"), "{e}");
        let e = fit_at(&cond, 1, &actions[..2], 1, &[0], 1, &[0.0], 1, &[1]).unwrap_err();
        assert!(e.to_string().contains("2 action values for 3 rows"), "{e}");
        let e = fit_at(&cond, 1, &actions, 1, &[5], 1, &[0.0], 1, &[1]).unwrap_err();
        assert!(e.to_string().contains("start row 5 of 3"), "{e}");
    }
}
