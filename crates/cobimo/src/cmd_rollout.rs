//! `cobimo rollout`: the four components (trained or fetched) and a model buffer from them.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use cobimo_pipeline::artifacts::{BUFFER_FILE, dataset_artifact};
use cobimo_pipeline::buffer::{BufferJob, make_buffer};
use cobimo_pipeline::overrides::with_overrides;
use cobimo_rollout::{RolloutConfig, Variant};
use cobimo_store::Store;

#[derive(clap::Args)]
#[command(after_help = "Examples:
  cobimo rollout --data umaze.parquet --out buffer.parquet
  cobimo rollout --data umaze.parquet --k1 3 --k2 3 --variant bimo --size 20000")]
pub struct RolloutCmd {
    /// The dataset D (Parquet).
    #[arg(long)]
    data: PathBuf,
    /// Forward steps (default: the paper's for the environment: 1 for walker2d, else 5).
    #[arg(long)]
    k1: Option<usize>,
    /// Backward steps (default as k1).
    #[arg(long)]
    k2: Option<usize>,
    /// Candidates per direction (paper: 5).
    #[arg(long)]
    candidates: Option<usize>,
    /// Transitions in the buffer (default |D|).
    #[arg(long)]
    size: Option<usize>,
    /// cobimo, bimo, forward-only (the paper's COBiMO-bwd) or backward-only (COBiMO-fwd).
    #[arg(long)]
    variant: Option<Variant>,
    #[command(flatten)]
    stage: crate::args::StageArgs,
    /// Also copy the buffer here.
    #[arg(long)]
    out: Option<PathBuf>,
}

impl RolloutCmd {
    /// What the command would read of its flags and config files, checked without
    /// running it (the help-example test).
    #[cfg(test)]
    pub fn check(&self) -> anyhow::Result<()> {
        with_overrides(&BufferJob::default(), &self.stage.sets).map(drop)
    }

    pub fn run(self, root: &Path, json: bool) -> anyhow::Result<ExitCode> {
        let store = Store::open(root)?;
        let (meta, _) = cobimo_data::read_parquet_meta(&self.data)?;
        let mut job = BufferJob {
            rollout: RolloutConfig::for_env(&meta.env),
            ..Default::default()
        };
        let r = &mut job.rollout;
        r.k1 = self.k1.unwrap_or(r.k1);
        r.k2 = self.k2.unwrap_or(r.k2);
        r.candidates = self.candidates.unwrap_or(r.candidates);
        r.size = self.size.or(r.size);
        r.variant = self.variant.unwrap_or(r.variant);
        let job = with_overrides(&job, &self.stage.sets)?;
        let buffer = make_buffer(
            &store,
            &dataset_artifact(&store, &self.data)?,
            &job,
            self.stage.seed,
            &self.stage.device,
        )?;
        if let Some(out) = &self.out {
            std::fs::copy(buffer.path(BUFFER_FILE), out)
                .with_context(|| format!("copying the buffer to {}", out.display()))?;
        }
        crate::output::artifact("buffer", &buffer, json);
        Ok(ExitCode::SUCCESS)
    }
}
