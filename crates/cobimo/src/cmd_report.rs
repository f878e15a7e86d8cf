//! `cobimo report SWEEP.toml`: the pipeline's report of a sweep (tables in the paper's
//! layout, statistics, SVG plots). `cargo xtask report` builds the release binary and runs
//! this.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use cobimo_pipeline::report::{Scored, write_report};

#[derive(clap::Args)]
#[command(after_help = "Examples:
  cobimo report experiments/study/variants.toml
  cobimo report experiments/study/hopper.toml --results experiments/results/study/hopper
  cobimo report experiments/study/task-rewards.toml --compare 'cobimo, task rewards' 'cobimo, simulator rewards'
  cobimo report experiments/study/cvae-budget-sim.toml --results experiments/results/study/cvae-budget-sim --last 5")]
pub struct ReportCmd {
    /// The sweep file whose results to report.
    sweep: PathBuf,
    /// The sweep's results folder (default: `sweeps/<sweep name>/` beside the store), as
    /// `sweep --results` wrote it.
    #[arg(long)]
    results: Option<PathBuf>,
    /// Folder for `report.md` and its plots (default: the results folder).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Two columns to compare, A then B: the paired rows A − B beside those the report
    /// makes on its own (each column against D alone and against COBiMO). Name a column as
    /// the report heads it ('cobimo, simulator rewards') or by its variant key ('none').
    /// Repeatable.
    #[arg(long, num_args = 2, value_names = ["A", "B"], action = clap::ArgAction::Append)]
    compare: Vec<String>,
    /// Score each run by the mean of its last N evaluations during training instead of
    /// its final evaluation (OfflineRL-Kit reports its last 10), in every table and
    /// statistic but the best score. A run that logged fewer is an error naming it.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..))]
    last: Option<u64>,
}

impl ReportCmd {
    /// The sweep file, read without reporting (the help-example test).
    #[cfg(test)]
    pub fn check(&self) -> anyhow::Result<()> {
        cobimo_pipeline::sweep::load_sweep(&self.sweep).map(drop)
    }

    pub fn run(self, store_root: &Path) -> anyhow::Result<ExitCode> {
        let path = write_report(
            store_root,
            &self.sweep,
            self.results.as_deref(),
            self.out.as_deref(),
            &self
                .compare
                .chunks(2)
                .map(|p| (p[0].clone(), p[1].clone()))
                .collect::<Vec<_>>(),
            match self.last {
                Some(n) => Scored::LastEvaluations(n as usize),
                None => Scored::Final,
            },
        )?;
        println!("{}", path.display());
        Ok(ExitCode::SUCCESS)
    }
}
