//! `cargo xtask bench [--out FILE] [--only NAME] [--repeats N] [--torch]`: builds the release
//! `cobimo` binary and runs `cobimo bench`, so benchmarks always measure optimised code;
//! with `--torch`, then runs the PyTorch reference (`bench/torch_reference.py`) on the same
//! workloads — and, for a build with the MuJoCo tasks, Gymnasium's step rate of them
//! (`bench/gym_reference.py`) — and prints the ratio of each figure.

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
}

fn read_figures(path: &Path) -> anyhow::Result<Vec<Value>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
    Ok(serde_json::from_str(&text)?)
}

impl Bench {
    pub fn run(self) -> anyhow::Result<()> {
        let exe = crate::delegate::build_release()?;
        let root = crate::wheels::root();
        let tmp = tempfile_dir()?;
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
        let mut figures = read_figures(&ours_json)?;
        if self.torch {
            figures.extend(self.torch_figures(&root, &tmp, &figures)?);
        }
        if let Some(j) = &self.out {
            std::fs::write(j, serde_json::to_string_pretty(&figures)?)
                .with_context(|| format!("{}", j.display()))?;
        }
        let _ = std::fs::remove_dir_all(&tmp);
        Ok(())
    }

    /// Runs the PyTorch reference; returns its figures plus one `ratio/NAME` figure per
    /// workload both sides measured (ours ÷ PyTorch's; above 1 means faster).
    fn torch_figures(&self, root: &Path, tmp: &Path, ours: &[Value]) -> anyhow::Result<Vec<Value>> {
        let python = std::env::var("PYTHON").unwrap_or_else(|_| "python3".into());
        let has_torch = Command::new(&python)
            .args(["-c", "import torch"])
            .output()
            .is_ok_and(|o| o.status.success());
        if !has_torch {
            eprintln!(
                "PyTorch is not installed for {python}: skipping the reference (pip install torch)"
            );
            return Ok(Vec::new());
        }
        let mut theirs = self.reference(&python, &root.join("bench/torch_reference.py"), tmp)?;
        // Gymnasium's step rate of the MuJoCo tasks, where our build has them.
        let has_gym = Command::new(&python)
            .args(["-c", "import gymnasium, mujoco"])
            .output()
            .is_ok_and(|o| o.status.success());
        if has_gym && ours.iter().any(|o| o["name"] == "env_steps_per_s/hopper") {
            theirs.extend(self.reference(&python, &root.join("bench/gym_reference.py"), tmp)?);
        }
        let mut out = theirs.clone();
        println!(
            "\n{:<36} {:>12} {:>12} {:>8}  strongest reference form",
            "figure", "cobimo", "reference", "ratio"
        );
        for (name, t, form) in strongest(&theirs) {
            let Some(o) = ours.iter().find(|o| o["name"] == name) else {
                continue;
            };
            let (a, b) = (
                o["median"].as_f64().unwrap_or(0.0),
                t["median"].as_f64().unwrap_or(1.0),
            );
            println!("{name:<36} {a:>12.1} {b:>12.1} {:>7.2}×  {form}", a / b);
            out.push(serde_json::json!({
                "name": format!("ratio/{name}"),
                "value": a / b,
                "unit": "cobimo ÷ PyTorch (its fastest form)",
                "reference_form": form,
                "median": a / b,
                "min": o["min"].as_f64().unwrap_or(0.0) / t["max"].as_f64().unwrap_or(1.0),
                "max": o["max"].as_f64().unwrap_or(0.0) / t["min"].as_f64().unwrap_or(1.0),
                "repeats": o["repeats"],
            }));
        }
        Ok(out)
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
}
