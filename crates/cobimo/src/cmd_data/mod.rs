//! `cobimo data import | collect | train-behaviour | synth | info`.

mod train_behaviour;

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::{Subcommand, ValueEnum};
use cobimo_data::{
    D4rlExport, D4rlOptions, MinariExport, MinariOptions, TableOptions, read_parquet, write_parquet,
};
use cobimo_pipeline::dataset_info::DatasetInfo;

#[derive(Subcommand)]
pub enum DataCmd {
    /// Import a D4RL HDF5 file, a Minari dataset folder, or a Parquet / NumPy `.npz` table
    /// with D4RL's names (from pandas, pyarrow, polars, `np.savez`) into a Parquet dataset.
    #[command(after_help = "Examples:
  cobimo data import --from d4rl hopper-medium-v2.hdf5 --out hopper-medium.parquet
  cobimo data import --from minari ~/.minari/datasets/mujoco/hopper/medium-v0 --out hopper.parquet
  cobimo data import --from parquet table.parquet --env pendulum --out pendulum.parquet")]
    Import {
        /// Source format.
        #[arg(long = "from", value_enum)]
        format: Format,
        /// The D4RL `.hdf5` file, the Minari dataset folder, or the `.parquet` / `.npz` file.
        path: PathBuf,
        /// Output Parquet file (written atomically).
        #[arg(long)]
        out: PathBuf,
        /// Environment id (default: the file name without extension, or the Minari dataset
        /// id; a cobimo table keeps its own).
        #[arg(long)]
        env: Option<String>,
        /// Files without `timeouts` (and, for tables, without `next_observations`): the
        /// episode horizon (default: D4RL's for the env).
        #[arg(long)]
        max_episode_steps: Option<usize>,
    },
    /// Export a dataset or buffer (a Parquet file or a store key) to D4RL's HDF5 layout or
    /// a Minari dataset folder; `data import` reads either back to the same rows.
    #[command(after_help = "Examples:
  cobimo data export --to d4rl hopper-medium.parquet hopper-medium.hdf5
  cobimo data export --to minari hopper-medium.parquet hopper-medium-v0")]
    Export {
        /// A Parquet dataset or buffer, or a dataset / buffer key (or prefix) in the store.
        source: String,
        /// Target format.
        #[arg(long = "to", value_enum)]
        format: ExportFormat,
        /// The `.hdf5` file (d4rl) or the new dataset folder (minari), written atomically.
        out: PathBuf,
        /// Minari's `dataset_id` (default `cobimo/<env>-v0`).
        #[arg(long)]
        id: Option<String>,
    },
    /// Collect a dataset in a native environment with a behaviour policy.
    #[command(after_help = "Examples:
  cobimo data collect --env pointmaze-umaze --policy controller --noise 0.5 --steps 50000 --out umaze.parquet
  cobimo data collect --env pendulum --policy random --steps 10000 --seed 1 --out pendulum.parquet")]
    Collect {
        /// Environment id (pendulum, pointmaze-umaze, pointmaze-medium, pointmaze-large, …-dense).
        #[arg(long)]
        env: String,
        /// Behaviour policy: random, controller (D4RL's maze controller; a swing-up for
        /// pendulum), or checkpoint:DIR (a saved learner's stochastic policy, e.g. a
        /// `train-behaviour` checkpoint).
        #[arg(long, default_value = "controller")]
        policy: String,
        /// Standard deviation of Gaussian action noise (D4RL's maze2d data used 0.5).
        #[arg(long, default_value_t = 0.0)]
        noise: f32,
        /// Transitions to collect.
        #[arg(long)]
        steps: usize,
        /// Seed of the policy's noise and the episodes' resets.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output Parquet file (written atomically).
        #[arg(long)]
        out: PathBuf,
    },
    /// Train a behaviour policy online with SAC: evaluated checkpoints (medium and expert
    /// picked as D4RL defines them) and the replay buffer (medium-replay).
    TrainBehaviour(train_behaviour::TrainBehaviourCmd),
    /// A synthetic dataset of any dimensions from a seeded smooth system (benchmarks and
    /// paper-scale timing runs; its environment `synthetic` is never evaluated).
    #[command(after_help = "Examples:
  cobimo data synth --obs-dim 11 --act-dim 3 --rows 100000 --out synthetic.parquet")]
    Synth {
        /// Observation dimensions (11: hopper's).
        #[arg(long, default_value_t = 11)]
        obs_dim: usize,
        /// Action dimensions (3: hopper's).
        #[arg(long, default_value_t = 3)]
        act_dim: usize,
        /// Transitions (1M: a D4RL dataset's).
        #[arg(long, default_value_t = 1_000_000)]
        rows: usize,
        /// Steps per episode.
        #[arg(long, default_value_t = 1000)]
        horizon: usize,
        /// Seed of the system and its rows.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output Parquet file (written atomically).
        #[arg(long)]
        out: PathBuf,
    },
    /// Rows, dimensions, episodes, returns and reference scores of a dataset or buffer.
    #[command(after_help = "Examples:
  cobimo data info umaze.parquet
  cobimo data info umaze.parquet --json")]
    Info {
        /// A dataset or buffer (Parquet).
        file: PathBuf,
    },
}

#[derive(Clone, Copy, ValueEnum)]
pub enum Format {
    /// D4RL's HDF5 layout (`qlearning_dataset`'s rows).
    D4rl,
    /// A Minari dataset folder.
    Minari,
    /// A Parquet table with D4RL's column names (docs/data-format.md).
    Parquet,
    /// A NumPy `.npz` archive with D4RL's array names.
    Npz,
}

#[derive(Clone, Copy, ValueEnum)]
pub enum ExportFormat {
    /// D4RL's HDF5 layout, with `next_observations` and MuJoCo states as `infos/qpos`,
    /// `infos/qvel`.
    D4rl,
    /// A Minari dataset folder (`data/main_data.hdf5`, `data/metadata.json`).
    Minari,
}

impl DataCmd {
    /// The behaviour run's SAC overrides, checked without running (the help-example test).
    #[cfg(test)]
    pub fn check(&self) -> anyhow::Result<()> {
        match self {
            DataCmd::TrainBehaviour(c) => c.check(),
            _ => Ok(()),
        }
    }

    pub fn run(self, root: &Path, json: bool) -> anyhow::Result<ExitCode> {
        match self {
            DataCmd::Export {
                source,
                format,
                out,
                id,
            } => {
                let path = cobimo_pipeline::artifacts::table_path(root, &source)?;
                let ds = read_parquet(&path)?;
                match format {
                    ExportFormat::D4rl => {
                        let opts = D4rlExport {
                            qpos_width: cobimo_env::qpos_width(&ds.meta.env),
                        };
                        cobimo_data::export_d4rl(&ds, &out, &opts)?
                    }
                    ExportFormat::Minari => {
                        cobimo_data::export_minari(&ds, &out, &MinariExport { dataset_id: id })?
                    }
                }
                tracing::info!(
                    "exported {} transitions of {} to {}",
                    ds.len(),
                    ds.meta.env,
                    out.display()
                );
            }
            DataCmd::Import {
                format,
                path,
                out,
                env,
                max_episode_steps,
            } => {
                let ds = match format {
                    Format::D4rl => cobimo_data::import_d4rl(
                        &path,
                        &D4rlOptions {
                            env,
                            max_episode_steps,
                        },
                    )?,
                    Format::Minari => cobimo_data::import_minari(&path, &MinariOptions { env })?,
                    Format::Parquet => cobimo_data::import_parquet_table(
                        &path,
                        &TableOptions {
                            env,
                            max_episode_steps,
                        },
                    )?,
                    Format::Npz => cobimo_data::import_npz(
                        &path,
                        &TableOptions {
                            env,
                            max_episode_steps,
                        },
                    )?,
                };
                write_parquet(&ds, &out).with_context(|| format!("writing {}", out.display()))?;
                tracing::info!(
                    "imported {} transitions ({}-dim observations, {}-dim actions) of {} into {}",
                    ds.len(),
                    ds.obs_dim(),
                    ds.act_dim(),
                    ds.meta.env,
                    out.display()
                );
            }
            DataCmd::Collect {
                env,
                policy,
                noise,
                steps,
                seed,
                out,
            } => {
                let ds = cobimo_pipeline::behaviour::collect(&env, &policy, noise, steps, seed)?;
                write_parquet(&ds, &out).with_context(|| format!("writing {}", out.display()))?;
                let eps = ds.episodes();
                let mean = eps.iter().map(|e| e.ret).sum::<f64>() / eps.len().max(1) as f64;
                tracing::info!(
                    "collected {} transitions in {} episodes (mean return {mean:.2}) into {}",
                    ds.len(),
                    eps.len(),
                    out.display()
                );
            }
            DataCmd::TrainBehaviour(cmd) => cmd.run()?,
            DataCmd::Synth {
                obs_dim,
                act_dim,
                rows,
                horizon,
                seed,
                out,
            } => {
                let cfg = cobimo_env::SyntheticConfig {
                    obs_dim,
                    act_dim,
                    rows,
                    horizon,
                };
                let ds = cobimo_env::synthetic_dataset(&cfg, seed)?;
                write_parquet(&ds, &out).with_context(|| format!("writing {}", out.display()))?;
                tracing::info!(
                    "made {rows} synthetic transitions ({obs_dim}-dim observations, {act_dim}-dim actions) into {}",
                    out.display()
                );
            }
            DataCmd::Info { file } => {
                let info = DatasetInfo::of(&file, &read_parquet(&file)?);
                if json {
                    println!("{}", serde_json::to_string_pretty(&info)?);
                } else {
                    print!("{info}");
                }
            }
        }
        Ok(ExitCode::SUCCESS)
    }
}
