//! `cobimo report SWEEP.toml`: the pipeline's report of a sweep (tables in the paper's
//! layout, statistics, SVG plots). `cargo xtask report` builds the release binary and runs
//! this.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use cobimo_pipeline::report::write_report;

#[derive(clap::Args)]
pub struct ReportCmd {
    /// The sweep file whose results to report.
    sweep: PathBuf,
    /// Results folder (default: the sweep's, `sweeps/<name>/` beside the store).
    #[arg(long)]
    out: Option<PathBuf>,
}

impl ReportCmd {
    pub fn run(self, store_root: &Path) -> anyhow::Result<ExitCode> {
        let path = write_report(store_root, &self.sweep, self.out.as_deref())?;
        println!("{}", path.display());
        Ok(ExitCode::SUCCESS)
    }
}
