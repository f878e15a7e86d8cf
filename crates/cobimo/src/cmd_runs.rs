//! `cobimo runs ls | plot`: the named run folders, with their scores, and their learners'
//! metrics as a chart.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::Subcommand;
use cobimo_pipeline::charts::write_chart;
use cobimo_pipeline::runs::{list_runs, plot_runs, runs_beside};

#[derive(Subcommand)]
pub enum RunsCmd {
    /// List the run folders, oldest first: name, learner, final score, policy key.
    Ls {
        /// Where the run folders are (default: `runs/` beside the store).
        #[arg(long)]
        runs: Option<PathBuf>,
        /// One JSON object per run (its `run.json`) instead of the table.
        #[arg(long)]
        json: bool,
    },
    /// Plot one metric of the learner over its steps (eval_score, critic_loss, …), one line
    /// per run, as SVG or PNG (by the file's extension).
    Plot {
        /// Run folder names (as `runs ls` lists them).
        #[arg(required = true)]
        names: Vec<String>,
        /// The metric, a field of the runs' metrics.jsonl.
        #[arg(long, default_value = "eval_score")]
        metric: String,
        /// Where the run folders are (default: `runs/` beside the store).
        #[arg(long)]
        runs: Option<PathBuf>,
        /// The chart to write: `.svg`, or `.png` (rasterised with the system's fonts).
        #[arg(long)]
        out: PathBuf,
    },
}

impl RunsCmd {
    pub fn run(self, store: &Path) -> anyhow::Result<ExitCode> {
        let (runs, json) = match self {
            RunsCmd::Ls { runs, json } => (runs, json),
            RunsCmd::Plot {
                names,
                metric,
                runs,
                out,
            } => {
                let dir = runs.unwrap_or_else(|| runs_beside(store));
                let svg = plot_runs(&dir, &names, &metric)?;
                write_chart(&out, &svg)?;
                eprintln!("{metric} of {} run(s): {}", names.len(), out.display());
                return Ok(ExitCode::SUCCESS);
            }
        };
        let dir = runs.unwrap_or_else(|| runs_beside(store));
        let list = list_runs(&dir)?;
        if json {
            for r in &list {
                println!("{}", serde_json::to_string(r)?);
            }
            return Ok(ExitCode::SUCCESS);
        }
        println!(
            "{:<40} {:<6} {:>16} {:>8}  policy",
            "name", "algo", "score", "best"
        );
        for r in &list {
            let s = &r.summary;
            let score = match (s.score, s.score_std) {
                (Some(m), Some(sd)) => format!("{m:.2} ± {sd:.2}"),
                (Some(m), None) => format!("{m:.2}"),
                _ => "–".into(),
            };
            let best = s.best_score.map_or("–".into(), |b| format!("{b:.2}"));
            let key = s.policy.get(..12).unwrap_or(&s.policy);
            println!(
                "{:<40} {:<6} {score:>16} {best:>8}  {key}",
                r.name,
                s.algo.as_str()
            );
        }
        if list.is_empty() {
            eprintln!("no run folders in {}", dir.display());
        }
        Ok(ExitCode::SUCCESS)
    }
}
