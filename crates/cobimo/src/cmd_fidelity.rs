//! `cobimo fidelity CONFIG.toml`: model rollouts replayed in the simulator, the error after
//! each step for each rollout kind (the pipeline's `fidelity`), written and printed; with
//! `--actions`, how near the CVAEs' draws sit to D's actions (`action_fit`).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use cobimo_pipeline::action_fit::{ActionFitOptions, measure_action_fit};
use cobimo_pipeline::config::load_config;
use cobimo_pipeline::fidelity::{FidelityOptions, measure_fidelity};
use cobimo_store::Store;

#[derive(clap::Args)]
#[command(after_help = "Examples:
  cobimo fidelity experiments/study/base.toml --starts 500 --horizon 10 --max-horizon 10
  cobimo fidelity experiments/quickstart.toml --set rollout.candidates=3 --seed 1
  cobimo fidelity experiments/study/base.toml --actions --set cvae.iterations=50000")]
pub struct FidelityCmd {
    /// The run config whose dataset and components to measure (they are trained or fetched).
    config: PathBuf,
    /// Override a field of the run config: `--set rollout.candidates=3`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    /// The run seed (default: the config's `seed`).
    #[arg(long)]
    seed: Option<u64>,
    /// Start states drawn from the dataset.
    #[arg(long, default_value_t = 500)]
    starts: usize,
    /// Total rollout length k.
    #[arg(long, default_value_t = 4)]
    horizon: usize,
    /// Also measure every total length from 1 to this (the per-step table stays at
    /// `--horizon`).
    #[arg(long)]
    max_horizon: Option<usize>,
    /// Output folder (default: `fidelity/<config name>/` beside the store).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Measure the CVAEs' actions instead of the rollouts: at each start row, the squared
    /// distance of their draws to the nearest of D's actions at the rows nearest it, beside
    /// D's own action's and a random row's (`actions.md`, `actions.json`). Needs no
    /// simulator.
    #[arg(long)]
    actions: bool,
    /// With `--actions`: D's rows nearest each start whose actions stand for D's there.
    #[arg(long, default_value_t = 32)]
    neighbours: usize,
    /// With `--actions`: the CVAE's draws at each start.
    #[arg(long, default_value_t = 10)]
    samples: usize,
}

impl FidelityCmd {
    /// What the command would read of its flags and config files, checked without
    /// running it (the help-example test).
    #[cfg(test)]
    pub fn check(&self) -> anyhow::Result<()> {
        load_config(&self.config, &self.sets, self.seed).map(drop)
    }

    pub fn run(self, root: &Path) -> anyhow::Result<ExitCode> {
        anyhow::ensure!(self.horizon >= 1, "--horizon must be at least 1");
        anyhow::ensure!(self.starts >= 1, "--starts must be at least 1");
        let cfg = load_config(&self.config, &self.sets, self.seed)?;
        let store = Store::open(root)?;
        let opts = FidelityOptions {
            starts: self.starts,
            horizon: self.horizon,
            max_horizon: self.max_horizon,
        };
        let title = self.config.display().to_string();
        let report = if self.actions {
            let opts = ActionFitOptions {
                starts: self.starts,
                neighbours: self.neighbours,
                samples: self.samples,
            };
            measure_action_fit(&store, &cfg, &title, &opts)?
        } else {
            measure_fidelity(&store, &cfg, &title, &opts)?
        };
        let dir = self.out.clone().unwrap_or_else(|| {
            let stem = self
                .config
                .file_stem()
                .map(|s| s.to_string_lossy().to_string())
                .unwrap_or_else(|| "run".into());
            root.parent()
                .unwrap_or(Path::new("."))
                .join("fidelity")
                .join(stem)
        });
        report.write_to(&dir)?;
        print!("{}", report.markdown);
        eprintln!("written to {}", dir.display());
        Ok(ExitCode::SUCCESS)
    }
}
