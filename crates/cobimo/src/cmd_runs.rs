//! `cobimo runs ls`: the named run folders, with their scores (`cobimo plot` charts their
//! metrics).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::Subcommand;
use cobimo_pipeline::runs::{list_runs, list_unfinished, runs_beside};

#[derive(Subcommand)]
pub enum RunsCmd {
    /// List the run folders, oldest first: name, learner (and method), final score, policy
    /// key; then the unfinished ones (training, or stopped before the end) with their last
    /// step and evaluation.
    #[command(after_help = "Examples:
  cobimo runs ls
  cobimo runs ls --runs sweeps/ablation-pointmaze/runs --json")]
    Ls {
        /// Where the run folders are (default: `runs/` beside the store).
        #[arg(long)]
        runs: Option<PathBuf>,
    },
}

impl RunsCmd {
    /// The table, or with `--json` one JSON line per finished run (its `run.json`), then
    /// one per unfinished run (`{"unfinished": {name, step, eval_figure, updated_unix_s, training}}`).
    pub fn run(self, store: &Path, json: bool) -> anyhow::Result<ExitCode> {
        let RunsCmd::Ls { runs } = self;
        let dir = runs.unwrap_or_else(|| runs_beside(store));
        let list = list_runs(&dir)?;
        let unfinished = list_unfinished(&dir)?;
        if json {
            for r in &list {
                println!("{}", serde_json::to_string(r)?);
            }
            for u in &unfinished {
                println!("{}", serde_json::json!({ "unfinished": u }));
            }
            return Ok(ExitCode::SUCCESS);
        }
        println!(
            "{:<40} {:<12} {:>16} {:>8}  policy",
            "name", "learner", "score", "best"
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
                "{:<40} {:<12} {score:>16} {best:>8}  {key}",
                r.name,
                s.learner_label()
            );
        }
        for u in &unfinished {
            let eval = u
                .eval_figure
                .map_or(String::new(), |e| format!(", last evaluation {e:.2}"));
            let state = if u.training {
                "training"
            } else {
                "stopped (killed or failed)"
            };
            println!("{:<40} {state} at step {}{eval}", u.name, u.step);
        }
        if list.is_empty() && unfinished.is_empty() {
            eprintln!("no run folders in {}", dir.display());
        }
        Ok(ExitCode::SUCCESS)
    }
}
