//! `cobimo plot RUN…|SWEEP.toml`: one learner metric over the steps, as SVG or PNG — a
//! line per named run folder, or for a sweep a band (mean over seeds, 95 % interval) per
//! variant.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use cobimo_pipeline::charts::write_chart;
use cobimo_pipeline::report::plot_sweep;
use cobimo_pipeline::runs::{plot_runs, runs_beside};

#[derive(clap::Args)]
#[command(after_help = "Examples:
  cobimo plot quickstart-s0-20261217-081500 --out curve.svg
  cobimo plot first second --metric critic_loss --out losses.png
  cobimo plot experiments/study/hopper.toml --results experiments/results/study/hopper --out hopper.svg")]
pub struct PlotCmd {
    /// Run folder names (as `runs ls` lists them), or one sweep file (`.toml`).
    #[arg(required = true)]
    targets: Vec<PathBuf>,
    /// The metric, a field of the learners' metrics.jsonl (eval_score, critic_loss, …).
    #[arg(long, default_value = "eval_score")]
    metric: String,
    /// Where the run folders are (default: `runs/` beside the store).
    #[arg(long)]
    runs: Option<PathBuf>,
    /// A sweep's results folder (default: `sweeps/<sweep name>/` beside the store).
    #[arg(long)]
    results: Option<PathBuf>,
    /// The chart to write: `.svg`, or `.png` (rasterised with the system's fonts).
    #[arg(long)]
    out: PathBuf,
}

impl PlotCmd {
    pub fn run(self, store: &Path) -> anyhow::Result<ExitCode> {
        let sweep = self
            .targets
            .iter()
            .find(|t| t.extension().is_some_and(|e| e == "toml"));
        let (svg, what) = match sweep {
            Some(file) => {
                if self.targets.len() > 1 {
                    anyhow::bail!(
                        "{}: a sweep is plotted alone (give one sweep file, or run names)",
                        file.display()
                    );
                }
                let svg = plot_sweep(store, file, self.results.as_deref(), &self.metric)?;
                (svg, format!("the sweep {}", file.display()))
            }
            None => {
                let dir = self.runs.unwrap_or_else(|| runs_beside(store));
                let names: Vec<String> = self
                    .targets
                    .iter()
                    .map(|t| t.to_string_lossy().to_string())
                    .collect();
                let svg = plot_runs(&dir, &names, &self.metric)?;
                (svg, format!("{} run(s)", names.len()))
            }
        };
        write_chart(&self.out, &svg)?;
        eprintln!("{} of {what}: {}", self.metric, self.out.display());
        Ok(ExitCode::SUCCESS)
    }
}
