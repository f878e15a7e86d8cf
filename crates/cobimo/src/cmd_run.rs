//! `cobimo run CONFIG.toml`: the whole job (the pipeline's `run`), its plan, its summary.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use cobimo_pipeline::config::{RunConfig, load_config};
use cobimo_pipeline::policy::eval_line;
use cobimo_pipeline::run::{PlanRow, final_eval, plan, run_with_lines};
use cobimo_pipeline::runs::{
    LiveFolder, check_name, default_name, runs_beside, stopped_folder_of, unused_name,
    write_run_folder,
};
use cobimo_store::Store;
use serde_json::json;

#[derive(clap::Args)]
#[command(after_help = "Examples:
  cobimo run experiments/quickstart.toml
  cobimo run experiments/quickstart.toml --set rollout.variant=bimo --set learner.algo=td3bc --name bimo-td3bc
  cobimo run experiments/smoke.toml --seed 3 --plan")]
pub struct RunCmd {
    /// The experiment (TOML), e.g. experiments/quickstart.toml.
    config: PathBuf,
    /// Override any field: `--set rollout.k1=3 --set learner.steps=1000`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    /// The run seed (default: the config's `seed`); every component's seed derives from it.
    #[arg(long)]
    seed: Option<u64>,
    /// Print which artifacts are cached and which would be made, and stop.
    #[arg(long)]
    plan: bool,
    /// Also write one JSON line per stage here: stage, key, whether it was made now, its
    /// making time and its manifest's metrics (the learner's per-step metrics are in the
    /// policy's metrics.jsonl).
    #[arg(long)]
    metrics: Option<PathBuf>,
    /// The run folder's name (default: `<config>-s<seed>-<UTC time>`, or, for a run that
    /// resumes a stopped one, the folder that one left); a folder of that name is replaced.
    #[arg(long)]
    name: Option<String>,
    /// Where run folders go (default: `runs/` beside the store).
    #[arg(long)]
    runs: Option<PathBuf>,
}

impl RunCmd {
    /// What the command would read of its flags and config files, checked without
    /// running it (the help-example test).
    #[cfg(test)]
    pub fn check(&self) -> anyhow::Result<()> {
        load_config(&self.config, &self.sets, self.seed).map(drop)
    }

    pub fn run(self, root: &Path, json: bool) -> anyhow::Result<ExitCode> {
        let cfg = load_config(&self.config, &self.sets, self.seed)?;
        let store = Store::open(root)?;
        let rows = plan(&store, &cfg)?;
        eprintln!("plan:");
        for r in &rows {
            let state = if r.cached { "cached" } else { "to make" };
            let key = r.key.map_or_else(
                || "(key known once upstream is made)".to_string(),
                |k| k.short(),
            );
            eprintln!("  {:<22} {state:<8} {key}", r.stage);
        }
        if self.plan {
            let to_make = rows.iter().filter(|r| !r.cached).count();
            if json {
                println!("{}", json!({ "to_make": to_make }));
            } else {
                println!("{to_make} of {} artifacts to make", rows.len());
            }
            return Ok(ExitCode::SUCCESS);
        }
        let runs = self.runs.clone().unwrap_or_else(|| runs_beside(root));
        let policy = policy_of(&rows);
        // A run resumed without a name continues the folder its stopped run left.
        let resumed = match (&self.name, &policy) {
            (None, Some(key)) => stopped_folder_of(&runs, key)?,
            _ => None,
        };
        if let Some(name) = &resumed {
            eprintln!("continuing the run folder of the stopped run: {name}");
        }
        let name = self.name.clone().or(resumed).unwrap_or_else(|| {
            let at = std::time::SystemTime::now();
            unused_name(&runs, default_name(&self.config, cfg.method, cfg.seed, at))
        });
        check_name(&name)?;
        // The learner's lines go to the run folder as they come (TensorBoard follows them).
        // The view is a convenience: where it cannot be written, training goes on without
        // it, and the folder is written whole when the run ends.
        let mut live = LiveFolder::unless_finished(&runs, &name)?;
        let mut push = |line: &serde_json::Value| -> Result<(), String> {
            if let Some(l) = live.as_mut() {
                // By the first line the upstream artifacts are made, so the policy's key
                // is known even where the plan could not tell it.
                if !l.started()
                    && let Some(key) = policy.clone().or_else(|| policy_key(&store, &cfg))
                {
                    l.record_policy(key);
                }
                if let Err(e) = l.push(line) {
                    tracing::warn!("the run folder's live view stops here: {e:#}");
                    live = None;
                }
            }
            Ok(())
        };
        let started = std::time::Instant::now();
        let finished = run_with_lines(&store, &cfg, Some(&mut push))?;
        eprintln!();
        if let Some(line) = eval_line(final_eval(&finished)) {
            eprintln!("{line}");
        }
        if let Some(best) = finished.summary.best_score {
            eprintln!("best evaluation during training: {best:.2}");
        }
        for s in &finished.stages {
            eprintln!(
                "  {:<22} {}  {:>8.1}s",
                s.name,
                s.artifact.key().short(),
                s.artifact.manifest.wall_time_s
            );
        }
        eprintln!("run finished in {:.1}s", started.elapsed().as_secs_f64());
        if let Some(path) = &self.metrics {
            let text = finished.stage_lines();
            cobimo_store::write_atomic(path, |f| std::io::Write::write_all(f, text.as_bytes()))?;
        }
        let folder = write_run_folder(&runs, &name, &self.config, &cfg, &finished, live.as_ref())?;
        eprintln!("run folder: {}", folder.display());
        let s = &finished.summary;
        if json {
            println!("{}", serde_json::to_string(s)?);
        } else {
            let f = |x: Option<f64>| x.map_or("–".to_string(), |v| format!("{v:.2}"));
            println!(
                "score {} ± {} (best {}), policy {}, run folder {}",
                f(s.score),
                f(s.score_std),
                f(s.best_score),
                s.policy,
                folder.display()
            );
        }
        Ok(ExitCode::SUCCESS)
    }
}

/// The policy's key in a plan, where the plan can tell it.
fn policy_of(rows: &[PlanRow]) -> Option<String> {
    rows.iter()
        .find(|r| r.stage == "policy")
        .and_then(|r| r.key)
        .map(|k| k.to_string())
}

/// The policy's key of a run whose upstream artifacts are made.
fn policy_key(store: &Store, cfg: &RunConfig) -> Option<String> {
    plan(store, cfg).ok().as_deref().and_then(policy_of)
}
