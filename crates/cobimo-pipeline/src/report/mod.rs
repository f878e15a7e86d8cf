//! A sweep's report: Markdown tables in the layout of the paper's Tables 1–3
//! (rows: dataset and learner; columns: the variants; cells: mean ± std of the final
//! normalised score over seeds — the paper reports no spread, we do), a k1 × k2 grid per
//! variant, and SVG plots: learning curves per variant (from each policy's metrics) and the
//! k1 × k2 score grid. `grouped` lays the results out in rows and columns and draws the
//! curves (`cobimo plot SWEEP.toml` too); `scored` says what stands for a run (its final
//! score, or its last n evaluations); `statistics` makes the intervals, the paired
//! comparisons and the IQM.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context;
use cobimo_store::{Key, Store};
use serde_json::Value;

use crate::charts::{band_chart, heatmap, line_chart};
use crate::stats::{self, mean_std};
use crate::sweep::{RunResult, RunStatus, label};

mod grouped;
mod scored;
mod statistics;

pub use grouped::plot_sweep;
use grouped::{Grouped, text};
pub use scored::Scored;
use statistics::{column, statistics};

/// Reads the sweep's results (`results`, else `sweeps/<name>/` beside the store), writes
/// `report.md` and its SVG plots into `out` (else the results folder) and returns the
/// report's path. Each `compare` pair (A, B), columns named as the report heads them or by
/// their variant key, adds the paired rows A − B to those the report makes on its own
/// (every column against D alone and against COBiMO). `scored` says what stands for a
/// run in the tables and statistics.
pub fn write_report(
    store_root: &Path,
    sweep_path: &Path,
    results: Option<&Path>,
    out: Option<&Path>,
    compare: &[(String, String)],
    scored: Scored,
) -> anyhow::Result<PathBuf> {
    let g = Grouped::read(store_root, sweep_path, results)?;
    let results = &g.results;
    let dir = out.unwrap_or(&g.dir);
    let ok = g.ok();
    let failed: Vec<&RunResult> = results
        .iter()
        .filter(|r| r.status != RunStatus::Ok)
        .collect();
    let store = Store::open(store_root)?;
    let scores = scored.of(&store, &g.dir, &ok)?;
    let score = |r: &RunResult| scores.get(&r.run_id).copied();
    std::fs::create_dir_all(dir).with_context(|| format!("{}", dir.display()))?;

    // (row, variant) → scores over seeds, and best scores.
    let mut cells: BTreeMap<(String, String), (Vec<f64>, Vec<f64>)> = BTreeMap::new();
    for r in &ok {
        let e = cells.entry((g.row(r), g.variant(r))).or_default();
        if let Some(s) = score(r) {
            e.0.push(s);
        }
        if let Some(b) = r.best_score {
            e.1.push(b);
        }
    }
    let (rows, columns) = g.layout();
    let asked = compare
        .iter()
        .map(|(a, b)| Ok((column(&columns, a)?, column(&columns, b)?)))
        .collect::<anyhow::Result<Vec<_>>>()?;

    let mut md = String::new();
    writeln!(md, "# Sweep report: {}\n", sweep_path.display())?;
    writeln!(
        md,
        "{} runs complete, {} failed. {} (normalised, D4RL formula, ×100), mean ± std over \
             seeds (n); best score during training in the second table. Bold: the \
             best mean, where its 95 % bootstrap interval lies above every other column's \
             (none where they overlap). The paper's names in the headers: forward-only is \
             its COBiMO-bwd, backward-only its COBiMO-fwd.\n",
        ok.len(),
        failed.len(),
        scored.title()
    )?;
    if g.others > 0 {
        writeln!(
            md,
            "{} more runs in the results folder are of no point of this grid (a log \
             copied from another grid, or a point since removed) and are left out.\n",
            g.others
        )?;
    }
    for (title, pick) in [
        (scored.title(), 0),
        ("Best score during training".into(), 1),
    ] {
        writeln!(md, "## {title}\n")?;
        let mut header = String::from("| dataset / setting |");
        let mut rule = String::from("| --- |");
        for (_, name) in &columns {
            write!(header, " {name} |")?;
            rule.push_str(" --- |");
        }
        writeln!(md, "{header}\n{rule}")?;
        for row in &rows {
            let samples: Vec<Option<&[f64]>> = columns
                .iter()
                .map(|(v, _)| {
                    cells.get(&((*row).clone(), v.to_string())).map(|c| {
                        let xs = if pick == 0 { &c.0 } else { &c.1 };
                        xs.as_slice()
                    })
                })
                .collect();
            let stats: Vec<Option<(f64, f64, usize)>> = samples
                .iter()
                .map(|xs| {
                    xs.filter(|xs| !xs.is_empty()).map(|xs| {
                        let (m, s) = mean_std(xs);
                        (m, s, xs.len())
                    })
                })
                .collect();
            let lead = stats::leader(&samples);
            let mut line = format!("| {row} |");
            for (i, s) in stats.iter().enumerate() {
                match s {
                    Some((m, sd, n)) if lead == Some(i) => {
                        write!(line, " **{m:.1} ± {sd:.1}** ({n}) |")?
                    }
                    Some((m, sd, n)) => write!(line, " {m:.1} ± {sd:.1} ({n}) |")?,
                    None => line.push_str(" – |"),
                }
            }
            writeln!(md, "{line}")?;
        }
        writeln!(md)?;
    }

    // Per (row, variant), the score of each seed (averaged over a seed's runs where k1 or
    // k2 vary): what the intervals and the paired comparisons use.
    let mut by_seed: BTreeMap<(String, String), BTreeMap<u64, Vec<f64>>> = BTreeMap::new();
    for r in &ok {
        if let Some(s) = score(r) {
            by_seed
                .entry((g.row(r), g.variant(r)))
                .or_default()
                .entry(r.seed)
                .or_default()
                .push(s);
        }
    }
    let seeds_of = |row: &str, v: &str| -> Vec<(u64, f64)> {
        by_seed
            .get(&(row.to_string(), v.to_string()))
            .map(|m| m.iter().map(|(s, xs)| (*s, mean_std(xs).0)).collect())
            .unwrap_or_default()
    };
    statistics(&mut md, &rows, &columns, &asked, &seeds_of, &scored.noun())?;

    // k1 × k2 grids (mean score), a table and a heat map per variant.
    let k = |r: &RunResult, axis: &str, fallback: usize| -> Option<String> {
        match r.axes.get(axis) {
            Some(v) if v == "-" => None,
            Some(v) => Some(text(v)),
            None => Some(fallback.to_string()),
        }
    };
    let mut plots = Vec::new();
    let varies = |axis: &str| {
        ok.iter()
            .filter_map(|r| r.axes.get(axis).map(Value::to_string))
            .collect::<BTreeSet<_>>()
            .len()
            > 1
    };
    if varies("rollout.k1") || varies("rollout.k2") {
        writeln!(md, "## {} over k1 × k2\n", scored.title())?;
        for (v, name) in columns.iter().filter(|(v, _)| *v != "none") {
            let mut grid: BTreeMap<(usize, usize), Vec<f64>> = BTreeMap::new();
            for r in ok.iter().filter(|r| g.variant(r) == *v) {
                let (Some(a), Some(b), Some(s)) = (
                    k(r, "rollout.k1", g.base_k.0),
                    k(r, "rollout.k2", g.base_k.1),
                    score(r),
                ) else {
                    continue;
                };
                if let (Ok(a), Ok(b)) = (a.parse(), b.parse()) {
                    grid.entry((a, b)).or_default().push(s);
                }
            }
            let k1s: BTreeSet<usize> = grid.keys().map(|(a, _)| *a).collect();
            let k2s: BTreeSet<usize> = grid.keys().map(|(_, b)| *b).collect();
            writeln!(md, "### {name}\n")?;
            let mut header = String::from("| k1 \\ k2 |");
            let mut rule = String::from("| --- |");
            for b in &k2s {
                write!(header, " {b} |")?;
                rule.push_str(" --- |");
            }
            writeln!(md, "{header}\n{rule}")?;
            let mut values = Vec::new();
            for a in &k1s {
                let mut line = format!("| {a} |");
                let mut row = Vec::new();
                for b in &k2s {
                    let m = grid.get(&(*a, *b)).map(|xs| mean_std(xs).0);
                    match m {
                        Some(m) => write!(line, " {m:.1} |")?,
                        None => line.push_str(" – |"),
                    }
                    row.push(m);
                }
                writeln!(md, "{line}")?;
                values.push(row);
            }
            writeln!(md)?;
            let file = format!("k-grid-{v}.svg");
            let svg = heatmap(
                &format!("{name}: {} over k1 × k2", scored.noun()),
                &k1s.iter().map(|a| format!("k1={a}")).collect::<Vec<_>>(),
                &k2s.iter().map(|b| format!("k2={b}")).collect::<Vec<_>>(),
                &values,
            )?;
            plots.push((file, svg, format!("{name}, k1 × k2")));
        }
    }

    // Rollout error against horizon: the mean reconstruction error of the kept
    // candidates (the model-side error Algorithm 4 minimises, from each buffer's
    // manifest) against k1 (forward) and k2 (backward), per variant. The error against
    // the true simulator is `cobimo fidelity`'s.
    let mut recon: BTreeMap<(String, usize), Vec<f64>> = BTreeMap::new();
    for r in ok.iter() {
        let v = g.variant(r);
        let Some(stats) = buffer_stats(&store, r)? else {
            continue;
        };
        for (dir, axis, fallback) in [
            ("forward", "rollout.k1", g.base_k.0),
            ("backward", "rollout.k2", g.base_k.1),
        ] {
            let e = stats[dir]["recon_error_chosen"].as_f64();
            let k = k(r, axis, fallback).and_then(|k| k.parse::<usize>().ok());
            if let (Some(e), Some(k)) = (e, k)
                && stats[dir]["transitions"].as_u64().unwrap_or(0) > 0
            {
                recon
                    .entry((format!("{v} ({dir})"), k))
                    .or_default()
                    .push(e);
            }
        }
    }
    let mut series: BTreeMap<String, Vec<(f64, f64)>> = BTreeMap::new();
    for ((name, k), xs) in &recon {
        series
            .entry(name.clone())
            .or_default()
            .push((*k as f64, mean_std(xs).0));
    }
    if series.values().any(|p| p.len() > 1) {
        let series: Vec<(String, Vec<(f64, f64)>)> = series.into_iter().collect();
        plots.push((
            "rollout-error.svg".to_string(),
            line_chart(
                "Reconstruction error of the kept candidates against rollout length",
                "rollout length (k1 forward, k2 backward)",
                "mean reconstruction error",
                &series,
            )?,
            "rollout error against horizon".to_string(),
        ));
    }

    // Learning curves: the evaluation score logged during training, mean over seeds with a
    // 95 % bootstrap band.
    for (row, series) in g.curves(&store, "eval_score")? {
        let slug: String = row
            .chars()
            .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
            .collect();
        plots.push((
            format!("curves-{slug}.svg"),
            band_chart(
                &format!("{row}: evaluation during training (mean, 95 % interval)"),
                "step",
                "normalised score",
                &series,
            )?,
            format!("{row}, learning curves"),
        ));
    }
    if !plots.is_empty() {
        writeln!(md, "## Plots\n")?;
        for (file, svg, caption) in &plots {
            let path = dir.join(file);
            std::fs::write(&path, svg).with_context(|| format!("{}", path.display()))?;
            writeln!(md, "![{caption}]({file})\n")?;
        }
    }
    writeln!(md, "## Runs\n")?;
    writeln!(md, "| run | settings | status | score | best | wall (s) |")?;
    writeln!(md, "| --- | --- | --- | --- | --- | --- |")?;
    for r in results {
        let f = |x: Option<f64>| x.map_or("–".into(), |v| format!("{v:.2}"));
        let status = match &r.error {
            Some(e) => format!("failed: {}", e.replace('|', "/")),
            None => r.status.as_str().to_string(),
        };
        writeln!(
            md,
            "| {} | {} | {status} | {} | {} | {:.0} |",
            r.run_id,
            label(&r.axes),
            f(r.score),
            f(r.best_score),
            r.wall_s
        )?;
    }
    let path = dir.join("report.md");
    cobimo_store::write_atomic(&path, |f| std::io::Write::write_all(f, md.as_bytes()))?;
    Ok(path)
}

/// The rollout statistics of a run's buffer (its manifest's `stats`), if it has one.
fn buffer_stats(store: &Store, r: &RunResult) -> anyhow::Result<Option<Value>> {
    let Some(key) = r.keys.get("buffer").and_then(|k| k.parse::<Key>().ok()) else {
        return Ok(None);
    };
    Ok(store
        .get(&key)?
        .map(|a| a.manifest.metrics["stats"].clone()))
}
