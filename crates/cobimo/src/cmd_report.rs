//! `cobimo report SWEEP.toml`: the pipeline's report of a sweep (tables in the paper's
//! layout, statistics, SVG plots). `cargo xtask report` builds the release binary and runs
//! this.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use cobimo_pipeline::report::write_report;

#[derive(clap::Args)]
#[command(after_help = "Examples:
  cobimo report experiments/study/variants.toml
  cobimo report experiments/study/hopper.toml --results experiments/results/study/hopper
  cobimo report experiments/study/task-rewards.toml --compare 'cobimo, task rewards' 'cobimo, simulator rewards'")]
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
        )?;
        println!("{}", path.display());
        Ok(ExitCode::SUCCESS)
    }
}
