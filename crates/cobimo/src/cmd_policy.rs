//! `cobimo policy export`: a trained policy out of cobimo, as an ONNX model.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::Subcommand;
use cobimo_pipeline::policy_files::{export_onnx, locate_policy};

#[derive(Subcommand)]
pub enum PolicyCmd {
    /// Write a policy's deterministic acting network as ONNX: observation standardisation,
    /// the MLP and `max_action · tanh` in one graph (input `obs` [batch, obs_dim], output
    /// `action` [batch, act_dim]); cql, td3bc, iql and bc.
    #[command(after_help = "Examples:
  cobimo policy export 3f9c2a --onnx policy.onnx")]
    Export {
        /// A policy artifact key (or prefix), or a folder with learner.json.
        policy: String,
        /// The ONNX file to write (atomically).
        #[arg(long)]
        onnx: PathBuf,
    },
}

impl PolicyCmd {
    pub fn run(self, root: &Path) -> anyhow::Result<ExitCode> {
        match self {
            PolicyCmd::Export { policy, onnx } => {
                let folder = locate_policy(root, &policy)?;
                let algo = export_onnx(&folder, &onnx)?;
                tracing::info!(
                    "exported the {} policy {} as {}",
                    algo.as_str(),
                    folder.dir.display(),
                    onnx.display()
                );
            }
        }
        Ok(ExitCode::SUCCESS)
    }
}
