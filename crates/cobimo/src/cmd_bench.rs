//! `cobimo bench`: throughput of each stage (`cobimo_pipeline::bench`).

use std::path::PathBuf;
use std::process::ExitCode;

use cobimo_pipeline::bench::{BenchOptions, rss_probe};

#[derive(clap::Args)]
#[command(after_help = "Examples:
  cobimo bench --only ensemble_train --repeats 3
  cobimo bench --json --out bench.json")]
pub struct BenchCmd {
    /// Timed repeats per figure (after one warm-up).
    #[arg(long, default_value_t = 5)]
    repeats: usize,
    /// Only figures whose name contains this.
    #[arg(long)]
    only: Option<String>,
    /// Also write the figures as JSON to this file (rewritten after each figure).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Where the networks run: `cpu` or `cuda:N` (a build with the `cuda` feature).
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Internal: run the CQL memory workload and print this process's peak RSS in MB.
    #[arg(long, hide = true)]
    rss_probe: bool,
}

impl BenchCmd {
    /// With `--json`, the figures as one JSON array on stdout (each figure's line goes to
    /// stderr).
    pub fn run(self, json: bool) -> anyhow::Result<ExitCode> {
        if self.rss_probe {
            println!("{}", rss_probe()?);
        } else {
            BenchOptions {
                repeats: self.repeats,
                only: self.only,
                out: self.out,
                json,
                device: self.device,
            }
            .run()?;
        }
        Ok(ExitCode::SUCCESS)
    }
}
