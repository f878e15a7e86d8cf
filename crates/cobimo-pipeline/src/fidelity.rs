//! Rollout fidelity: how far model rollouts drift from the true dynamics (the
//! empirical side of the paper's Theorem 4.3, which no public implementation we know of
//! measures). For start states drawn from the dataset it makes rollouts of total length k —
//! forward-only k, backward-only k, bidirectional ⌈k/2⌉ + ⌊k/2⌋ — each with conservative
//! selection (C candidates) and without (one), replays every joined trajectory in the
//! simulator from its earliest state with the same actions, and reports the state and reward
//! error after each step: a Markdown table, JSON, and an SVG plot. `--max-horizon N` does
//! this for every k from 1 to N, from the same start states, and adds the mean errors
//! against k.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::Context;
use cobimo_data::Dataset;
use cobimo_rollout::{RolloutConfig, Variant};
use cobimo_store::{Store, derive_seed};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;

use crate::artifacts::{DATASET_FILE, dataset_artifact, seed_label};
use crate::buffer::{BufferJob, component_artifacts};
use crate::charts::line_chart;
use crate::config::RunConfig;
use crate::run::dataset_file;

/// Intervals over start states at total length `k`: each kind's mean state error over the
/// joined trajectory with its 95 % bootstrap interval, and the differences the paper's
/// claims are about (bidirectional against each single direction, with selection against
/// without), each with the interval of the difference of means.
fn intervals(
    md: &mut String,
    table: &[(String, cobimo_eval::Fidelity)],
    k: usize,
) -> anyhow::Result<()> {
    use crate::stats::{diff_ci, mean_ci};
    let of = |kind: &str| {
        table
            .iter()
            .find(|(l, f)| kind_of(l) == kind && f.trajectories > 0)
            .map(|(_, f)| f.per_trajectory.as_slice())
    };
    let ci =
        |c: Option<(f64, f64)>| c.map_or("–".into(), |(lo, hi)| format!("[{lo:.4}, {hi:.4}]"));
    writeln!(
        md,
        "\n## Intervals over start states at k = {k}\n\nMean state error over each joined \
         trajectory; mean over trajectories with a 95 % bootstrap interval.\n\n| rollout | \
         trajectories | mean | 95 % CI |\n| --- | --- | --- | --- |"
    )?;
    for (label, f) in table.iter().filter(|(_, f)| f.trajectories > 0) {
        let xs = &f.per_trajectory;
        let m = xs.iter().sum::<f64>() / xs.len() as f64;
        writeln!(
            md,
            "| {} | {} | {m:.4} | {} |",
            kind_of(label),
            xs.len(),
            ci(mean_ci(xs))
        )?;
    }
    let c = table
        .iter()
        .find_map(|(l, _)| l.rsplit(", ").next().filter(|s| s.starts_with("C=")))
        .unwrap_or("C=1")
        .to_string();
    let pairs = [
        (format!("COBiMO, {c}"), format!("forward-only, {c}")),
        (format!("COBiMO, {c}"), format!("backward-only, {c}")),
        (format!("COBiMO, {c}"), "BiMO, no selection".to_string()),
        (
            format!("forward-only, {c}"),
            "forward-only, no selection".to_string(),
        ),
        (
            format!("backward-only, {c}"),
            "backward-only, no selection".to_string(),
        ),
    ];
    writeln!(
        md,
        "\n| A − B (mean state error) | difference | 95 % CI | interval |\n| --- | --- | --- | --- |"
    )?;
    for (a, b) in &pairs {
        let (Some(x), Some(y)) = (of(a), of(b)) else {
            continue;
        };
        let d = x.iter().sum::<f64>() / x.len() as f64 - y.iter().sum::<f64>() / y.len() as f64;
        let interval = diff_ci(x, y);
        let side = crate::stats::side(interval);
        writeln!(md, "| {a} − {b} | {d:+.4} | {} | {side} |", ci(interval))?;
    }
    Ok(())
}

/// A rollout kind and its mean (state, reward) error over the joined trajectory.
type KindErrors = (String, (f64, f64));

/// [`KindErrors`] of each setting that replayed a trajectory.
fn kind_errors(table: &[(String, cobimo_eval::Fidelity)]) -> Vec<KindErrors> {
    table
        .iter()
        .filter(|(_, f)| f.trajectories > 0)
        .map(|(l, f)| (kind_of(l), f.mean_errors()))
        .collect()
}

/// The kind of a rollout setting without its lengths: the row of the table against k.
fn kind_of(label: &str) -> String {
    let (name, rest) = label.split_once(' ').unwrap_or((label, ""));
    let selection = rest.rsplit(", ").next().unwrap_or("");
    format!("{name}, {selection}")
}

/// (label, variant, k1, k2, candidates).
fn settings(k: usize, c: usize) -> Vec<(String, Variant, usize, usize, usize)> {
    let (k1, k2) = (k.div_ceil(2), k / 2);
    vec![
        (
            format!("forward-only k1={k}, C={c}"),
            Variant::ForwardOnly,
            k,
            0,
            c,
        ),
        (
            format!("forward-only k1={k}, no selection"),
            Variant::ForwardOnly,
            k,
            0,
            1,
        ),
        (
            format!("backward-only k2={k}, C={c}"),
            Variant::BackwardOnly,
            0,
            k,
            c,
        ),
        (
            format!("backward-only k2={k}, no selection"),
            Variant::BackwardOnly,
            0,
            k,
            1,
        ),
        (
            format!("COBiMO k1={k1} + k2={k2}, C={c}"),
            Variant::Cobimo,
            k1,
            k2,
            c,
        ),
        (
            format!("BiMO k1={k1} + k2={k2}, no selection"),
            Variant::Bimo,
            k1,
            k2,
            1,
        ),
    ]
}

/// How many start states, and which total lengths.
#[derive(Debug, Clone)]
pub struct FidelityOptions {
    /// Start states drawn from the dataset.
    pub starts: usize,
    /// The total rollout length k of the per-step table.
    pub horizon: usize,
    /// Also every total length from 1 to this.
    pub max_horizon: Option<usize>,
}

/// The measurement as Markdown, with the files it is written as (Markdown, JSON, SVG).
#[derive(Debug, Clone)]
pub struct FidelityReport {
    pub markdown: String,
    pub files: Vec<(&'static str, Vec<u8>)>,
}

impl FidelityReport {
    /// Writes every file into `dir` (each atomically).
    pub fn write_to(&self, dir: &Path) -> anyhow::Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("{}", dir.display()))?;
        for (name, bytes) in &self.files {
            let path = dir.join(name);
            cobimo_store::write_atomic(&path, |f| std::io::Write::write_all(f, bytes))?;
        }
        Ok(())
    }
}

/// Measures the rollouts of `cfg`'s components (trained or fetched) against the simulator;
/// `title` names the config in the report.
pub fn measure_fidelity(
    store: &Store,
    cfg: &RunConfig,
    title: &str,
    opts: &FidelityOptions,
) -> anyhow::Result<FidelityReport> {
    anyhow::ensure!(opts.horizon >= 1, "the horizon must be at least 1");
    anyhow::ensure!(opts.starts >= 1, "fidelity needs at least one start state");
    let file = dataset_file(store, cfg)?;
    let data = dataset_artifact(store, &file)?;
    let job = BufferJob {
        dynamics: cfg.dynamics.clone(),
        cvae: cfg.cvae.clone(),
        rollout: cfg.rollout.clone(),
    };
    let parts = component_artifacts(store, &data, &job, cfg.seed, &cfg.device)?;
    let ds = cobimo_data::read_parquet(&data.path(DATASET_FILE))?;
    let dev = cobimo_nn::device(&cfg.device)?;
    let loaded = parts.load(&ds, &dev)?;
    let comps = loaded.borrow();
    let mut env = cobimo_env::make(&ds.meta.env)
        .with_context(|| format!("fidelity needs the simulator of '{}'", ds.meta.env))?;
    anyhow::ensure!(
        env.state_of_observation(ds.observation(0)).is_some(),
        "{}: its observations do not determine the simulator state, so rollouts cannot \
             be replayed from them",
        ds.meta.env
    );

    // The start states: a seeded sample of the dataset's rows.
    let seed = derive_seed(cfg.seed, seed_label::FIDELITY);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut starts = Dataset::empty(ds.meta.clone());
    for _ in 0..opts.starts {
        let i = rng.random_range(0..ds.len());
        starts.push(
            ds.observation(i),
            ds.action(i),
            ds.rewards[i],
            ds.next_observation(i),
            ds.terminals[i],
            ds.timeouts[i],
        );
    }

    let c = cfg.rollout.candidates.max(1);
    let mut measure = |k: usize| -> anyhow::Result<Vec<(String, cobimo_eval::Fidelity)>> {
        let mut table = Vec::new();
        for (label, variant, k1, k2, cands) in settings(k, c) {
            // A bidirectional rollout needs a step each way.
            if matches!(variant, Variant::Cobimo | Variant::Bimo) && k2 == 0 {
                continue;
            }
            let rcfg = RolloutConfig {
                variant,
                k1: k1.max(1),
                k2: k2.max(1),
                candidates: cands,
                size: Some(opts.starts * (k1 + k2)),
                batch_starts: opts.starts,
                // Fidelity measures the components' rollouts, whatever fills the buffer.
                source: cobimo_rollout::BufferSource::Rollouts,
                ..cfg.rollout.clone()
            };
            // A kind the models cannot extend from these starts has no trajectory to
            // replay: a row without errors, not the end of the measurement.
            let buffer = match cobimo_rollout::rollout(&starts, &comps, &rcfg, seed) {
                Ok((buffer, _)) => buffer,
                Err(cobimo_rollout::RolloutError::NoValidTransition { .. }) => {
                    tracing::warn!("{label}: no valid transition from these start states");
                    table.push((label, cobimo_eval::Fidelity::default()));
                    continue;
                }
                Err(e) => return Err(e.into()),
            };
            let f = cobimo_eval::replay(env.as_mut(), &buffer)?;
            tracing::info!("{label}: {} trajectories replayed", f.trajectories);
            table.push((label, f));
        }
        Ok(table)
    };
    let table = measure(opts.horizon)?;
    // Mean (state, reward) error over the joined trajectory, per kind and k.
    let mut by_k: Vec<(usize, Vec<KindErrors>)> = Vec::new();
    for k in 1..=opts.max_horizon.unwrap_or(0) {
        let rows = if k == opts.horizon {
            kind_errors(&table)
        } else {
            kind_errors(&measure(k)?)
        };
        by_k.push((k, rows));
    }

    let k = opts.horizon;
    let mut md = format!(
        "# Rollout fidelity: {} ({}, {} start states)\n\nMean ‖s_sim − s_model‖₂ after \
             each transition, replaying each joined trajectory in the simulator from its \
             earliest state with the model's actions.\n\n| rollout |",
        title, ds.meta.env, opts.starts
    );
    let mut rule = String::from("| --- |");
    for j in 1..=k {
        write!(md, " step {j} |")?;
        rule.push_str(" --- |");
    }
    writeln!(
        md,
        " mean | mean reward error | trajectories |\n{rule} --- | --- | --- |"
    )?;
    let mut series = Vec::new();
    let mut json_rows = Vec::new();
    for (label, f) in &table {
        let m = f.mean_per_step();
        let (mean, reward_mean) = f.mean_errors();
        let mut line = format!("| {label} |");
        for j in 0..k {
            match m.get(j) {
                Some(e) => write!(line, " {e:.4} |")?,
                None => line.push_str(" – |"),
            }
        }
        if f.trajectories > 0 {
            writeln!(
                md,
                "{line} {mean:.4} | {reward_mean:.4} | {} |",
                f.trajectories
            )?;
        } else {
            writeln!(md, "{line} – | – | 0 |")?;
        }
        series.push((
            label.clone(),
            m.iter()
                .enumerate()
                .map(|(j, e)| ((j + 1) as f64, *e))
                .collect(),
        ));
        json_rows.push(json!({
            "rollout": label,
            "mean_error_per_step": m,
            "mean_error": mean,
            "mean_reward_error_per_step": f.mean_reward_per_step(),
            "mean_reward_error": reward_mean,
            "trajectories": f.trajectories,
            "ended_early": f.ended_early,
        }));
    }
    let svg = line_chart(
        &format!("Rollout error against the simulator ({})", ds.meta.env),
        "step along the joined trajectory",
        "mean state error",
        &series,
    )?;
    writeln!(md, "\n![rollout error along the trajectory](fidelity.svg)")?;
    intervals(&mut md, &table, k)?;
    let mut files = vec![("fidelity.svg", svg.into_bytes())];
    if !by_k.is_empty() {
        let mut kinds: Vec<String> = Vec::new();
        for (kind, _) in by_k.iter().flat_map(|(_, rows)| rows) {
            if !kinds.contains(kind) {
                kinds.push(kind.clone());
            }
        }
        let at =
            |rows: &[KindErrors], kind: &str| rows.iter().find(|(k, _)| k == kind).map(|r| r.1);
        for (what, pick) in [("state error", 0), ("reward error", 1)] {
            write!(
                md,
                "\n## Mean {what} over the joined trajectory against total length k\n\n| rollout |"
            )?;
            let mut rule = String::from("| --- |");
            for (k, _) in &by_k {
                write!(md, " k={k} |")?;
                rule.push_str(" --- |");
            }
            writeln!(md, "\n{rule}")?;
            for kind in &kinds {
                let mut line = format!("| {kind} |");
                for (_, rows) in &by_k {
                    match at(rows, kind) {
                        Some(e) => write!(line, " {:.4} |", if pick == 0 { e.0 } else { e.1 })?,
                        None => line.push_str(" – |"),
                    }
                }
                writeln!(md, "{line}")?;
            }
        }
        let series: Vec<(String, Vec<(f64, f64)>)> = kinds
            .iter()
            .map(|kind| {
                let pts = by_k
                    .iter()
                    .filter_map(|(k, rows)| at(rows, kind).map(|e| (*k as f64, e.0)))
                    .collect();
                (kind.clone(), pts)
            })
            .collect();
        files.push((
            "fidelity-by-k.svg",
            line_chart(
                &format!("Mean state error against rollout length ({})", ds.meta.env),
                "total rollout length k",
                "mean state error",
                &series,
            )?
            .into_bytes(),
        ));
        writeln!(md, "\n![state error against k](fidelity-by-k.svg)")?;
        for (k, rows) in &by_k {
            for (kind, (state, reward)) in rows {
                json_rows.push(json!({
                    "kind": kind,
                    "k": k,
                    "mean_error": state,
                    "mean_reward_error": reward,
                }));
            }
        }
    }
    files.push(("fidelity.md", md.clone().into_bytes()));
    files.push(("fidelity.json", serde_json::to_vec_pretty(&json_rows)?));
    Ok(FidelityReport {
        markdown: md,
        files,
    })
}
