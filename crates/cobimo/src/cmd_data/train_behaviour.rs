//! `cobimo data train-behaviour`: online SAC in an environment, its checkpoints and replay.

use std::path::PathBuf;

use cobimo_cql::OnlineConfig;
use cobimo_pipeline::behaviour::{
    BehaviourConfig, REPLAY_FILE, SUMMARY_FILE, sac_config, train_behaviour,
};
use cobimo_pipeline::overrides::with_overrides;

#[derive(clap::Args)]
#[command(after_help = "Examples:
  cobimo data train-behaviour --env hopper --steps 200000 --out behaviour/hopper
  cobimo data train-behaviour --env pendulum --steps 20000 --checkpoint-every 2000 --set hidden=[64,64] --out behaviour/pendulum")]
pub struct TrainBehaviourCmd {
    /// Environment id.
    #[arg(long)]
    env: String,
    /// Environment steps (D4RL's expert SAC policies: 1M).
    #[arg(long, default_value_t = 1_000_000)]
    steps: u64,
    /// Seed of SAC's weights, its replay sampling and the environment's resets.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Evaluate and save the policy this often.
    #[arg(long, default_value_t = 10_000)]
    checkpoint_every: u64,
    /// Uniform-random actions first (SpinningUp: 10 000).
    #[arg(long, default_value_t = 10_000)]
    start_steps: u64,
    /// Stored steps before the first update (SpinningUp: 1000).
    #[arg(long, default_value_t = 1000)]
    update_after: u64,
    /// Episodes per checkpoint evaluation.
    #[arg(long, default_value_t = 10)]
    eval_episodes: usize,
    /// Override a SAC field: `--set hidden=[64,64]`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    /// Output folder: `step-N/` checkpoints, `replay.parquet`, `behaviour.json`.
    #[arg(long)]
    out: PathBuf,
    /// Where SAC's networks run: cpu or cuda:N.
    #[arg(long, default_value = "cpu")]
    device: String,
}

impl TrainBehaviourCmd {
    /// What the command would read of its flags and config files, checked without
    /// running it (the help-example test).
    #[cfg(test)]
    pub fn check(&self) -> anyhow::Result<()> {
        with_overrides(&sac_config(), &self.sets).map(drop)
    }

    pub fn run(self) -> anyhow::Result<()> {
        let cfg = BehaviourConfig {
            online: OnlineConfig {
                steps: self.steps,
                start_steps: self.start_steps,
                update_after: self.update_after,
                checkpoint_every: self.checkpoint_every,
            },
            eval_episodes: self.eval_episodes,
            sac: with_overrides(&sac_config(), &self.sets)?,
        };
        let summary = train_behaviour(&self.env, &cfg, self.seed, &self.out, &self.device)?;
        for c in &summary.checkpoints {
            let is = |pick: Option<u64>| pick == Some(c.step);
            let tag = match (is(summary.medium), is(summary.expert)) {
                (true, true) => "  ← medium, expert",
                (true, false) => "  ← medium",
                (false, true) => "  ← expert",
                _ => "",
            };
            eprintln!(
                "  step {:>9}  mean return {:>10.2}{tag}",
                c.step, c.mean_return
            );
        }
        eprintln!(
            "checkpoints, {REPLAY_FILE} and {SUMMARY_FILE} in {}",
            self.out.display()
        );
        Ok(())
    }
}
