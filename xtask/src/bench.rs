//! `cargo xtask bench [--out FILE] [--only NAME] [--repeats N] [--torch [--rounds N]]`:
//! builds the release `cobimo` binary and runs `cobimo bench`, so benchmarks always measure
//! optimised code; with `--torch`, then runs the PyTorch reference
//! (`bench/torch_reference.py`) on the same workloads — and, for a build with the MuJoCo
//! tasks, Gymnasium's step rate of them (`bench/gym_reference.py`) — and prints the ratio of
//! each figure; with `--rounds N`, the two sides alternate N times and each ratio is the
//! median over the rounds, with their range.

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context, bail};
use serde_json::Value;

#[derive(clap::Args)]
pub struct Bench {
    /// Write the figures as JSON (one object per figure) here.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Only figures whose name contains this.
    #[arg(long)]
    only: Option<String>,
    #[arg(long, default_value_t = 5)]
    repeats: usize,
    /// Also run the PyTorch reference (skipped with a message when PyTorch is missing).
    #[arg(long)]
    torch: bool,
    /// With `--torch`: alternate ours and the reference this many times, each time with
    /// `--repeats` repeats, and give each ratio as the median over the rounds with their
    /// range. On a shared machine whose speed drifts over minutes, one sitting of each
    /// side can put them in different weather; paired rounds keep each ratio's two sides
    /// minutes apart at most.
    #[arg(long, default_value_t = 1, requires = "torch")]
    rounds: usize,
}

fn read_figures(path: &Path) -> anyhow::Result<Vec<Value>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
    Ok(serde_json::from_str(&text)?)
}

/// One round: our figures and the references' (PyTorch's forms, Gymnasium's).
struct Round {
    ours: Vec<Value>,
    theirs: Vec<Value>,
}

impl Bench {
    pub fn run(self) -> anyhow::Result<()> {
        let exe = crate::delegate::build_release()?;
        let root = crate::wheels::root();
        let tmp = tempfile_dir()?;
        let python = std::env::var("PYTHON").unwrap_or_else(|_| "python3".into());
        let torch = self.torch && has_torch(&python);
        let rounds = if torch { self.rounds.max(1) } else { 1 };
        let mut all = Vec::new();
        for r in 0..rounds {
            if rounds > 1 {
                eprintln!("round {} of {rounds}", r + 1);
            }
            let ours = self.ours(&exe, &tmp)?;
            let theirs = if torch {
                self.references(&python, &root, &tmp, &ours)?
            } else {
                Vec::new()
            };
            all.push(Round { ours, theirs });
        }
        let ratios = if torch {
            print_ratios(&all)
        } else {
            Vec::new()
        };
        let mut figures = Vec::new();
        for (r, round) in all.into_iter().enumerate() {
            for mut f in round.ours.into_iter().chain(round.theirs) {
                if rounds > 1 {
                    f["round"] = (r + 1).into();
                }
                figures.push(f);
            }
        }
        figures.extend(ratios);
        if let Some(j) = &self.out {
            std::fs::write(j, serde_json::to_string_pretty(&figures)?)
                .with_context(|| format!("{}", j.display()))?;
        }
        let _ = std::fs::remove_dir_all(&tmp);
        Ok(())
    }

    /// `cobimo bench` with this run's repeats and filter; its figures.
    fn ours(&self, exe: &Path, tmp: &Path) -> anyhow::Result<Vec<Value>> {
        let ours_json = tmp.join("cobimo.json");
        let mut cmd = Command::new(exe);
        cmd.args(["--log-level", "warn", "bench", "--repeats"])
            .arg(self.repeats.to_string())
            .arg("--out")
            .arg(&ours_json);
        if let Some(o) = &self.only {
            cmd.args(["--only", o]);
        }
        let status = cmd.status().context("running cobimo bench")?;
        if !status.success() {
            bail!("cobimo bench failed");
        }
        read_figures(&ours_json)
    }

    /// The PyTorch reference's figures, and Gymnasium's step rates of the MuJoCo tasks
    /// where our build has them.
    fn references(
        &self,
        python: &str,
        root: &Path,
        tmp: &Path,
        ours: &[Value],
    ) -> anyhow::Result<Vec<Value>> {
        let mut theirs = self.reference(python, &root.join("bench/torch_reference.py"), tmp)?;
        let has_gym = Command::new(python)
            .args(["-c", "import gymnasium, mujoco"])
            .output()
            .is_ok_and(|o| o.status.success());
        if has_gym && ours.iter().any(|o| o["name"] == "env_steps_per_s/hopper") {
            theirs.extend(self.reference(python, &root.join("bench/gym_reference.py"), tmp)?);
        }
        Ok(theirs)
    }

    /// Runs one reference script with this run's repeats and filter; its figures.
    fn reference(&self, python: &str, script: &Path, tmp: &Path) -> anyhow::Result<Vec<Value>> {
        let json = tmp.join("reference.json");
        let mut cmd = Command::new(python);
        cmd.arg(script)
            .args(["--repeats", &self.repeats.to_string(), "--out"])
            .arg(&json);
        if let Some(o) = &self.only {
            cmd.args(["--only", o]);
        }
        let status = cmd
            .status()
            .with_context(|| format!("running {}", script.display()))?;
        if !status.success() {
            bail!("{} failed", script.display());
        }
        // A filter that matches nothing of a script leaves no file.
        if !json.exists() {
            return Ok(Vec::new());
        }
        let figures = read_figures(&json)?;
        std::fs::remove_file(&json)?;
        Ok(figures)
    }
}

fn has_torch(python: &str) -> bool {
    let ok = Command::new(python)
        .args(["-c", "import torch"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        eprintln!(
            "PyTorch is not installed for {python}: skipping the reference (pip install torch)"
        );
    }
    ok
}

fn median_of(v: &Value) -> f64 {
    v["median"].as_f64().unwrap_or(0.0)
}

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    let n = xs.len();
    if n % 2 == 1 {
        xs[n / 2]
    } else {
        0.5 * (xs[n / 2 - 1] + xs[n / 2])
    }
}

/// One `ratio/NAME` figure per workload both sides measured (ours ÷ the reference's
/// strongest form; above 1 means faster). Each round compares our median with the highest
/// median among the reference's forms in that same round. One round keeps the sitting's
/// spread as the range (our min ÷ their max, and the reverse); several give the median
/// ratio and the range over the rounds, and name the form strongest in most rounds.
fn ratios(rounds: &[Round]) -> Vec<Value> {
    let pooled: Vec<Value> = rounds.iter().flat_map(|r| r.theirs.clone()).collect();
    let mut out = Vec::new();
    for (name, _, _) in strongest(&pooled) {
        let mut per_round = Vec::new();
        for r in rounds {
            let o = r.ours.iter().find(|o| o["name"] == name.as_str());
            let t = strongest(&r.theirs)
                .into_iter()
                .find(|(n, _, _)| *n == name);
            if let (Some(o), Some((_, t, form))) = (o, t) {
                per_round.push((o, t, form));
            }
        }
        if per_round.is_empty() {
            continue;
        }
        let each: Vec<f64> = per_round
            .iter()
            .map(|(o, t, _)| median_of(o) / median_of(t))
            .collect();
        let forms: Vec<&str> = per_round.iter().map(|(_, _, f)| f.as_str()).collect();
        let form = forms
            .iter()
            .copied()
            .max_by_key(|f| {
                let count = forms.iter().filter(|g| *g == f).count();
                // Most rounds first; among equals, the first seen.
                (count, std::cmp::Reverse(forms.iter().position(|g| g == f)))
            })
            .unwrap_or("-");
        let (lo, hi) = if per_round.len() == 1 {
            let (o, t, _) = per_round[0];
            (
                o["min"].as_f64().unwrap_or(0.0) / t["max"].as_f64().unwrap_or(1.0),
                o["max"].as_f64().unwrap_or(0.0) / t["min"].as_f64().unwrap_or(1.0),
            )
        } else {
            (
                each.iter().copied().fold(f64::INFINITY, f64::min),
                each.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            )
        };
        let ours_median = median(per_round.iter().map(|(o, _, _)| median_of(o)).collect());
        let theirs_median = median(per_round.iter().map(|(_, t, _)| median_of(t)).collect());
        let value = median(each.clone());
        out.push(serde_json::json!({
            "name": format!("ratio/{name}"),
            "value": value,
            "unit": "cobimo ÷ PyTorch (its fastest form)",
            "reference_form": form,
            "median": value,
            "min": lo,
            "max": hi,
            "repeats": per_round[0].0["repeats"],
            "rounds": per_round.len(),
            "per_round": each,
            "per_round_form": forms,
            "cobimo": ours_median,
            "reference": theirs_median,
        }));
    }
    out
}

/// [`ratios`], printed as a table; returns the figures.
fn print_ratios(rounds: &[Round]) -> Vec<Value> {
    let figures = ratios(rounds);
    let several = rounds.len() > 1;
    println!(
        "\n{:<36} {:>12} {:>12} {:>8}{}  strongest reference form",
        "figure",
        "cobimo",
        "reference",
        "ratio",
        if several { "  range over rounds" } else { "" }
    );
    for f in &figures {
        let name = f["name"]
            .as_str()
            .unwrap_or("")
            .trim_start_matches("ratio/");
        let range = if several {
            format!(
                "  {:.2}–{:.2}× ({} rounds)",
                f["min"].as_f64().unwrap_or(0.0),
                f["max"].as_f64().unwrap_or(0.0),
                f["rounds"]
            )
        } else {
            String::new()
        };
        println!(
            "{name:<36} {:>12.1} {:>12.1} {:>7.2}×{range}  {}",
            f["cobimo"].as_f64().unwrap_or(0.0),
            f["reference"].as_f64().unwrap_or(0.0),
            f["median"].as_f64().unwrap_or(0.0),
            f["reference_form"].as_str().unwrap_or("-")
        );
    }
    figures
}

/// A fresh scratch folder under the target directory.
fn tempfile_dir() -> anyhow::Result<PathBuf> {
    let dir = crate::wheels::root()
        .join("target/tmp")
        .join(format!("bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("{}", dir.display()))?;
    Ok(dir)
}

/// Per workload the reference figure with the highest median among its forms
/// (`torch/NAME@FORM`, or `torch/NAME` / `gym/NAME` with one form), in first-seen order:
/// (NAME, the figure, FORM or "-").
fn strongest(theirs: &[Value]) -> Vec<(String, &Value, String)> {
    let mut best: Vec<(String, &Value, String)> = Vec::new();
    for t in theirs {
        let full = t["name"].as_str().unwrap_or("");
        let bare = full
            .strip_prefix("torch/")
            .or_else(|| full.strip_prefix("gym/"))
            .unwrap_or(full);
        let (name, form) = bare.split_once('@').unwrap_or((bare, "-"));
        let median = |v: &Value| v["median"].as_f64().unwrap_or(0.0);
        match best.iter_mut().find(|(n, _, _)| n == name) {
            Some(slot) if median(t) > median(slot.1) => *slot = (name.into(), t, form.into()),
            Some(_) => {}
            None => best.push((name.into(), t, form.into())),
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounds_are_refused_without_the_reference() {
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            bench: Bench,
        }
        use clap::Parser;
        assert!(Cli::try_parse_from(["bench", "--rounds", "3"]).is_err());
        let ok = Cli::try_parse_from(["bench", "--torch", "--rounds", "3"]).unwrap();
        assert_eq!(ok.bench.rounds, 3);
        assert_eq!(Cli::try_parse_from(["bench"]).unwrap().bench.rounds, 1);
    }

    #[test]
    fn each_workload_is_compared_with_its_fastest_form() {
        let fig = |n: &str, m: f64| serde_json::json!({"name": n, "median": m});
        let theirs = [
            fig("torch/ensemble_train_steps_per_s@baddbmm+foreach", 30.0),
            fig("torch/ensemble_train_steps_per_s@einsum+fused-adam", 34.0),
            fig("torch/ensemble_train_steps_per_s@bmm+foreach", 31.0),
            fig("torch/cql_updates_per_s/2x128@foreach", 19.0),
            fig("gym/env_steps_per_s/hopper", 4300.0),
        ];
        let got: Vec<(String, f64, String)> = strongest(&theirs)
            .into_iter()
            .map(|(n, t, f)| (n, t["median"].as_f64().unwrap(), f))
            .collect();
        assert_eq!(
            got,
            [
                (
                    "ensemble_train_steps_per_s".into(),
                    34.0,
                    "einsum+fused-adam".into()
                ),
                ("cql_updates_per_s/2x128".into(), 19.0, "foreach".into()),
                ("env_steps_per_s/hopper".into(), 4300.0, "-".into()),
            ]
        );
    }

    #[test]
    fn rounds_pair_each_side_with_the_other_in_the_same_round() {
        let fig = |n: &str, m: f64| serde_json::json!({"name": n, "median": m, "min": m, "max": m, "repeats": 3});
        let round = |ours: f64, bmm: f64, einsum: f64| Round {
            ours: vec![fig("ensemble_train_steps_per_s", ours)],
            theirs: vec![
                fig("torch/ensemble_train_steps_per_s@bmm", bmm),
                fig("torch/ensemble_train_steps_per_s@einsum", einsum),
            ],
        };
        // The machine slows down in round 2 and speeds up in round 3: each ratio is ours
        // over the strongest form of the same round (bmm, bmm, einsum).
        let rounds = [
            round(90.0, 60.0, 50.0),
            round(60.0, 45.0, 40.0),
            round(100.0, 50.0, 55.0),
        ];
        let got = ratios(&rounds);
        assert_eq!(got.len(), 1);
        let r = &got[0];
        assert_eq!(r["reference_form"], "bmm");
        let each: Vec<f64> = r["per_round"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(each, [1.5, 60.0 / 45.0, 100.0 / 55.0]);
        assert_eq!(
            r["per_round_form"],
            serde_json::json!(["bmm", "bmm", "einsum"])
        );
        assert_eq!(r["median"].as_f64().unwrap(), 1.5);
        assert_eq!(
            (r["min"].as_f64().unwrap(), r["max"].as_f64().unwrap()),
            (60.0 / 45.0, 100.0 / 55.0)
        );
        assert_eq!(
            (
                r["cobimo"].as_f64().unwrap(),
                r["reference"].as_f64().unwrap()
            ),
            (90.0, 55.0)
        );
        assert_eq!(r["rounds"], 3);
        // One round keeps the sitting's own spread as the range.
        let one = [Round {
            ours: vec![serde_json::json!({"name": "x", "median": 10.0, "min": 8.0, "max": 12.0})],
            theirs: vec![
                serde_json::json!({"name": "torch/x", "median": 5.0, "min": 4.0, "max": 6.0}),
            ],
        }];
        let r = &ratios(&one)[0];
        assert_eq!(
            (
                r["median"].as_f64().unwrap(),
                r["min"].as_f64().unwrap(),
                r["max"].as_f64().unwrap()
            ),
            (2.0, 8.0 / 6.0, 3.0)
        );
        assert_eq!(r["reference_form"], "-");
    }
}
