//! A report's statistics: intervals per cell, paired comparisons, the IQM across rows.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;

use crate::stats::{self, mean_std};

/// (seed, score) of one cell.
pub(super) type SeedScores = Vec<(u64, f64)>;

/// A report column, (variant key, heading), named by either.
pub(super) type Column = (String, String);

/// The column `name` names, by its heading or its variant key; else an error listing the
/// headings.
pub(super) fn column(columns: &[Column], name: &str) -> anyhow::Result<Column> {
    let name = name.trim();
    columns
        .iter()
        .find(|(key, heading)| key == name || heading == name)
        .cloned()
        .ok_or_else(|| {
            let known: Vec<&str> = columns.iter().map(|(_, h)| h.as_str()).collect();
            anyhow::anyhow!(
                "--compare: no column '{name}' in this sweep's report (columns: {})",
                known.join("; ")
            )
        })
}

/// The study's statistics: a 95 % bootstrap interval per cell, every variant with a buffer
/// against D alone and COBiMO against every other, then the `asked` pairs, paired by seed;
/// and the IQM of each variant across the rows (tasks).
pub(super) fn statistics(
    md: &mut String,
    rows: &BTreeSet<String>,
    columns: &[Column],
    asked: &[(Column, Column)],
    seeds_of: &dyn Fn(&str, &str) -> SeedScores,
    noun: &str,
) -> anyhow::Result<()> {
    let fmt_ci = |ci: Option<(f64, f64)>| {
        ci.map_or("–".to_string(), |(lo, hi)| format!("[{lo:.1}, {hi:.1}]"))
    };
    writeln!(
        md,
        "## Intervals\n\nEach seed's {noun} (the mean of a seed's runs where k1 or k2 \
         vary): mean and 95 % percentile bootstrap interval over seeds ({} resamples).\n",
        stats::RESAMPLES
    )?;
    let mut header = String::from("| dataset / setting |");
    let mut rule = String::from("| --- |");
    for (_, name) in columns {
        write!(header, " {name} |")?;
        rule.push_str(" --- |");
    }
    writeln!(md, "{header}\n{rule}")?;
    for row in rows {
        let mut line = format!("| {row} |");
        for (v, _) in columns {
            let xs: Vec<f64> = seeds_of(row, v).iter().map(|p| p.1).collect();
            if xs.is_empty() {
                line.push_str(" – |");
            } else {
                let m = mean_std(&xs).0;
                write!(line, " {m:.1} {} |", fmt_ci(stats::mean_ci(&xs)))?;
            }
        }
        writeln!(md, "{line}")?;
    }
    writeln!(md)?;

    // Every variant with a buffer against D alone (H1), and COBiMO against every other
    // variant with a buffer (H2).
    let has = |v: &str| columns.iter().any(|(c, _)| *c == v);
    let mut comparisons: Vec<(&str, &str, &str, &str)> = Vec::new();
    if has("none") {
        for (v, name) in columns.iter().filter(|(v, _)| *v != "none") {
            comparisons.push((v, name, "none", "D alone"));
        }
    }
    if has("cobimo") {
        for (v, name) in columns
            .iter()
            .filter(|(v, _)| !matches!(v.as_str(), "cobimo" | "none"))
        {
            comparisons.push(("cobimo", "COBiMO", v, name));
        }
    }
    for ((a, a_name), (b, b_name)) in asked {
        let pair = (a.as_str(), a_name.as_str(), b.as_str(), b_name.as_str());
        if a != b && !comparisons.iter().any(|c| (c.0, c.2) == (pair.0, pair.2)) {
            comparisons.push(pair);
        }
    }
    if comparisons.is_empty() {
        return Ok(());
    }
    writeln!(
        md,
        "## Paired comparisons\n\nA − B per seed (same dataset, components and evaluation \
         episodes): the mean difference in {noun} with its 95 % bootstrap interval \
         (\"above 0\" or \"below 0\" where it excludes zero), the share of seeds A wins, \
         and P(A > B) over all pairs of runs (the probability of improvement).\n"
    )?;
    writeln!(
        md,
        "| dataset / setting | A | B | pairs | mean A − B | 95 % CI | interval | seeds A wins | P(A > B) |"
    )?;
    writeln!(
        md,
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"
    )?;
    let mut across: BTreeMap<(&str, &str), Vec<f64>> = BTreeMap::new();
    for row in rows {
        for (a, a_name, b, b_name) in &comparisons {
            let Some(p) = stats::paired(&seeds_of(row, a), &seeds_of(row, b)) else {
                continue;
            };
            across
                .entry((a_name, b_name))
                .or_default()
                .push(p.prob_improvement);
            let side = stats::side(p.ci);
            writeln!(
                md,
                "| {row} | {a_name} | {b_name} | {} | {:+.1} | {} | {side} | {:.0} % | {:.2} |",
                p.pairs,
                p.mean_diff,
                fmt_ci(p.ci),
                100.0 * p.seed_wins,
                p.prob_improvement
            )?;
        }
    }
    writeln!(md)?;
    writeln!(md, "Mean over rows of P(A > B):\n")?;
    writeln!(md, "| A | B | rows | mean P(A > B) |")?;
    writeln!(md, "| --- | --- | --- | --- |")?;
    for ((a, b), ps) in &across {
        writeln!(md, "| {a} | {b} | {} | {:.2} |", ps.len(), mean_std(ps).0)?;
    }
    writeln!(md)?;

    writeln!(
        md,
        "## Across tasks\n\nThe interquartile mean of every run's {noun} over the rows \
         above, with a 95 % stratified bootstrap interval (runs resampled within each row).\n"
    )?;
    writeln!(md, "| variant | rows | runs | IQM | 95 % CI |")?;
    writeln!(md, "| --- | --- | --- | --- | --- |")?;
    for (v, name) in columns {
        let tasks: Vec<Vec<f64>> = rows
            .iter()
            .map(|row| seeds_of(row, v).iter().map(|p| p.1).collect::<Vec<f64>>())
            .filter(|t| !t.is_empty())
            .collect();
        if tasks.is_empty() {
            continue;
        }
        let (point, ci) = stats::iqm_ci(&tasks);
        writeln!(
            md,
            "| {name} | {} | {} | {point:.1} | {} |",
            tasks.len(),
            tasks.iter().map(Vec::len).sum::<usize>(),
            fmt_ci(ci)
        )?;
    }
    writeln!(md)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn columns() -> Vec<Column> {
        [
            "cobimo",
            "cobimo, task rewards",
            "cobimo, simulator rewards",
            "none",
        ]
        .iter()
        .map(|v| {
            let heading = if *v == "cobimo" { "COBiMO" } else { v };
            (v.to_string(), heading.to_string())
        })
        .collect()
    }

    /// Scores by seed: task rewards beat simulator rewards by 1, 2 and 3 points.
    fn seeds_of(_: &str, v: &str) -> SeedScores {
        let base = [10.0, 20.0, 30.0];
        let lift = match v {
            "cobimo, task rewards" => [1.0, 2.0, 3.0],
            _ => [0.0; 3],
        };
        (0..3).map(|i| (i as u64, base[i] + lift[i])).collect()
    }

    #[test]
    fn an_asked_pair_gets_its_paired_row_once() {
        let cols = columns();
        let rows: BTreeSet<String> = ["maze".to_string()].into();
        let pair = |a: &str, b: &str| (column(&cols, a).unwrap(), column(&cols, b).unwrap());
        let task_vs_sim = "| maze | cobimo, task rewards | cobimo, simulator rewards | 3 | +2.0 |";
        let mut md = String::new();
        statistics(&mut md, &rows, &cols, &[], &seeds_of, "final score").unwrap();
        assert!(!md.contains(task_vs_sim), "{md}");
        // Named by heading or by key; a pair the report already makes is not repeated.
        let asked = [
            pair("cobimo, task rewards", "cobimo, simulator rewards"),
            pair("COBiMO", "none"),
            pair("cobimo", "cobimo, task rewards"),
        ];
        let mut md = String::new();
        statistics(&mut md, &rows, &cols, &asked, &seeds_of, "final score").unwrap();
        assert_eq!(md.matches(task_vs_sim).count(), 1, "{md}");
        assert_eq!(
            md.matches("| maze | COBiMO | D alone | 3 | +0.0 |").count(),
            1
        );
        assert_eq!(
            md.matches("| maze | COBiMO | cobimo, task rewards | 3 | -2.0 |")
                .count(),
            1
        );
    }

    #[test]
    fn an_unknown_column_is_refused_with_the_known_ones() {
        let e = column(&columns(), "cobimo, model rewards")
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "--compare: no column 'cobimo, model rewards' in this sweep's report (columns: \
             COBiMO; cobimo, task rewards; cobimo, simulator rewards; none)"
        );
    }
}
