//! `cobimo sweep SWEEP.toml`: the pipeline's sweeps from the command line — the grid run
//! here `--jobs` at a time or submitted to Slurm (`--backend slurm`), `--status`, `--dry-run`.
//! `cargo xtask sweep` builds the release binary and runs this.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use cobimo_pipeline::sweep::{
    RunPoint, RunResult, RunStatus, adopt, fill_run_folders, label, load_sweep, local, pending,
    read_results, reusable, slurm, sweep_dir, write_table,
};
use serde_json::json;

#[derive(clap::Args)]
#[command(after_help = "Examples:
  cobimo sweep experiments/sweeps/ablation-pointmaze.toml --jobs 2
  cobimo sweep experiments/study/variants.toml --dry-run
  cobimo sweep experiments/study/hopper.toml --backend slurm --partition gpu --gres gpu:1 --time 24:00:00")]
pub struct SweepCmd {
    /// The sweep file, e.g. experiments/sweeps/ablation-pointmaze.toml.
    sweep: PathBuf,
    /// Runs at a time (each a `cobimo run` process).
    #[arg(long, default_value_t = 1)]
    jobs: usize,
    /// The sweep's results folder (default: `sweeps/<sweep name>/` beside the store), as
    /// `report` and `plot` take it.
    #[arg(long)]
    results: Option<PathBuf>,
    /// Print the grid and what is already done, run nothing.
    #[arg(long)]
    dry_run: bool,
    /// local (run here, `--jobs` at a time) or slurm (submit a job array, one task per
    /// run, and return).
    #[arg(long, value_enum, default_value = "local")]
    backend: Backend,
    /// Slurm: the partition, generic resources (e.g. gpu:1) and time limit per task.
    #[arg(long)]
    partition: Option<String>,
    /// Slurm: generic resources per task, e.g. `gpu:1`.
    #[arg(long)]
    gres: Option<String>,
    /// Slurm: time limit per task, e.g. `24:00:00`.
    #[arg(long)]
    time: Option<String>,
    /// Slurm: at most this many tasks of the array at once (`--array=…%N`).
    #[arg(long)]
    max_parallel: Option<usize>,
    /// How many runs are done, failed, queued, running and not started; runs nothing.
    #[arg(long)]
    status: bool,
    /// Slurm: submit only the runs that failed or never finished (none may be queued).
    #[arg(long)]
    resubmit_failed: bool,
    /// Internal: run task I of a submitted array (its run list in --points).
    #[arg(long, hide = true, requires = "points")]
    slurm_task: Option<usize>,
    #[arg(long, hide = true)]
    points: Option<PathBuf>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Backend {
    Local,
    Slurm,
}

impl SweepCmd {
    /// What the command would read of its flags and config files, checked without
    /// running it (the help-example test).
    #[cfg(test)]
    pub fn check(&self) -> anyhow::Result<()> {
        load_sweep(&self.sweep).map(drop)
    }

    pub fn run(self, store: &Path, json: bool) -> anyhow::Result<ExitCode> {
        let sweep = load_sweep(&self.sweep)?;
        let points = &sweep.points;
        let dir = sweep_dir(&self.sweep, store, self.results.as_deref());
        // A dry run and `--status` write nothing: the results folder is made by what runs.
        let make_dir = || {
            std::fs::create_dir_all(dir.join("logs")).with_context(|| format!("{}", dir.display()))
        };
        let exe = std::env::current_exe().context("locating the cobimo binary")?;
        if let Some(i) = self.slurm_task {
            let points_file = self.points.as_deref().expect("clap requires --points");
            make_dir()?;
            let (point, result) = slurm::task(
                &exe,
                store,
                &sweep.base,
                &sweep.file,
                points,
                &dir,
                points_file,
                i,
            )?;
            eprintln!(
                "{} {}: {}",
                point.run_id,
                label(&point.axes),
                result.status.as_str()
            );
            return Ok(if result.status == RunStatus::Ok {
                ExitCode::SUCCESS
            } else {
                ExitCode::FAILURE
            });
        }
        if self.status {
            let c = slurm::status(points, &dir)?;
            if json {
                println!("{}", json!(c));
            } else {
                println!(
                    "{} runs: {} done, {} failed, {} running, {} queued, {} not started",
                    c.runs, c.done, c.failed, c.running, c.queued, c.not_started
                );
            }
            return Ok(ExitCode::SUCCESS);
        }
        // Runs of this grid finished in a `reuse` folder are recorded here first (a dry run
        // only counts them).
        let kept = reusable(points, &dir, &sweep.reuse)?;
        if !kept.is_empty() {
            eprintln!(
                "sweep: {} runs of this grid kept from its reuse folders",
                kept.len()
            );
        }
        if !self.dry_run {
            make_dir()?;
            adopt(&dir, &kept)?;
            fill_run_folders(points, &dir, &sweep.reuse)?;
        }
        let (mut done, mut todo) = pending(points, &dir, self.jobs)?;
        for k in &kept {
            todo.retain(|p| p.run_id != k.result.run_id);
            done.insert(k.result.run_id.clone());
        }
        let how = match self.backend {
            Backend::Local => format!("{} at a time", self.jobs.max(1)),
            Backend::Slurm => "as a Slurm job array".to_string(),
        };
        eprintln!(
            "sweep {}: {} runs, {} already complete, {} to run {how}; results in {}",
            self.sweep.display(),
            points.len(),
            points.len() - todo.len(),
            todo.len(),
            dir.display()
        );
        if self.dry_run {
            for p in points {
                let state = if done.contains(&p.run_id) {
                    "done"
                } else {
                    "to run"
                };
                if json {
                    println!(
                        "{}",
                        json!({ "run_id": p.run_id, "state": state, "axes": p.axes })
                    );
                } else {
                    println!("{}  {state:<7} {}", p.run_id, label(&p.axes));
                }
            }
            return Ok(ExitCode::SUCCESS);
        }
        if self.backend == Backend::Slurm {
            let opts = slurm::Options {
                partition: self.partition.clone(),
                gres: self.gres.clone(),
                time: self.time.clone(),
                max_parallel: self.max_parallel,
                resubmit_failed: self.resubmit_failed,
            };
            match slurm::submit(&exe, store, &self.sweep, &dir, points, &opts)? {
                slurm::Submission::Nothing { complete } => {
                    eprintln!("nothing to submit: {complete} runs complete");
                }
                slurm::Submission::Submitted {
                    job,
                    runs,
                    complete,
                } => {
                    eprintln!(
                        "submitted job array {job}: {runs} runs ({complete} already complete); \
                         watch with --status"
                    );
                    println!("{job}");
                }
            }
            return Ok(ExitCode::SUCCESS);
        }
        let total = todo.len();
        let progress = |n: usize, p: &RunPoint, result: &RunResult| {
            eprintln!(
                "[{n}/{total}] {} {}: {}",
                p.run_id,
                label(&p.axes),
                result.outcome()
            )
        };
        let failed = local::run_local(
            &exe,
            store,
            &sweep.base,
            &sweep.file,
            todo,
            &dir,
            self.jobs,
            &progress,
        )?;
        let results = read_results(&dir)?;
        write_table(&dir.join("results.parquet"), &results)?;
        eprintln!(
            "{} of {} runs complete ({} failed now); results: {}",
            // A log copied from another grid may hold runs of no point of this one.
            results
                .iter()
                .filter(|r| r.status == RunStatus::Ok && points.iter().any(|p| p.run_id == r.run_id))
                .count(),
            points.len(),
            failed,
            dir.join("results.parquet").display()
        );
        Ok(if failed > 0 {
            ExitCode::FAILURE
        } else {
            ExitCode::SUCCESS
        })
    }
}
