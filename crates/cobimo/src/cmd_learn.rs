//! `cobimo learn` and `cobimo eval`: an offline learner on D ∪ B into the store, and a
//! policy evaluated in its environment.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use cobimo_cql::Algo;
use cobimo_pipeline::artifacts::dataset_artifact;
use cobimo_pipeline::overrides::with_overrides;
use cobimo_pipeline::policy::{LearnerConfig, eval_line, evaluate, learn_policy};
use cobimo_pipeline::policy_files::locate_policy;
use cobimo_store::Store;
use serde_json::Value;

fn parse_algo(s: &str) -> Result<Algo, String> {
    serde_json::from_value(Value::String(s.into())).map_err(|_| {
        let names: Vec<_> = Algo::ALL.iter().map(|a| a.as_str()).collect();
        format!("unknown algorithm '{s}' (one of {})", names.join(", "))
    })
}

#[derive(clap::Args)]
#[command(after_help = "Examples:
  cobimo learn --algo td3bc --data umaze.parquet --buffer buffer.parquet --steps 10000
  cobimo learn --algo cql --data umaze.parquet --set cql.batch_size=128 --set eval_every=1000")]
pub struct LearnCmd {
    /// cql, bcq, bear, bc, td3bc or iql (default: cql).
    #[arg(long, value_parser = parse_algo)]
    algo: Option<Algo>,
    /// The dataset D.
    #[arg(long)]
    data: PathBuf,
    /// A model buffer B to add to D.
    #[arg(long)]
    buffer: Option<PathBuf>,
    /// Gradient steps (default: the learner config's `steps`, 1M).
    #[arg(long)]
    steps: Option<usize>,
    #[command(flatten)]
    stage: crate::args::StageArgs,
    /// Environment to evaluate in (default: the dataset's).
    #[arg(long)]
    env: Option<String>,
}

impl LearnCmd {
    /// The learner's config: the defaults, `--algo`, `--steps`, then `--set`.
    pub fn learner_config(&self) -> anyhow::Result<LearnerConfig> {
        let mut cfg = LearnerConfig::default();
        if let Some(a) = self.algo {
            cfg.algo = a;
        }
        if let Some(s) = self.steps {
            cfg.steps = s;
        }
        with_overrides(&cfg, &self.stage.sets)
    }

    pub fn run(self, root: &Path, json: bool) -> anyhow::Result<ExitCode> {
        let store = Store::open(root)?;
        let cfg = self.learner_config()?;
        let data = dataset_artifact(&store, &self.data)?;
        let buffer = self
            .buffer
            .as_deref()
            .map(|b| dataset_artifact(&store, b))
            .transpose()?;
        let policy = learn_policy(
            &store,
            &data,
            buffer.as_ref(),
            &cfg,
            self.stage.seed,
            &self.stage.device,
            self.env.as_deref(),
        )?;
        if let Some(line) = eval_line(&policy.manifest.metrics["final"]) {
            eprintln!("{line}");
        }
        crate::output::artifact("policy", &policy, json);
        Ok(ExitCode::SUCCESS)
    }
}

#[derive(clap::Args)]
#[command(after_help = "Examples:
  cobimo eval 3f9c2a --episodes 20
  cobimo eval 3f9c2a --env pointmaze-umaze --json")]
pub struct EvalCmd {
    /// A policy artifact key (or prefix), or a folder with learner.json and
    /// learner.safetensors.
    policy: String,
    /// The environment to evaluate in (an id `cobimo data collect --env` knows); default:
    /// the one the policy was evaluated in when trained, else its dataset's.
    #[arg(long)]
    env: Option<String>,
    /// Episodes, at least 1.
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    /// Seed of the first episode's reset (episode i resets with seed + i).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Where the policy's network runs: cpu or cuda:N (one observation per step: the CPU
    /// is usually the faster).
    #[arg(long, default_value = "cpu")]
    device: String,
}

impl EvalCmd {
    pub fn run(self, root: &Path, json: bool) -> anyhow::Result<ExitCode> {
        let policy = locate_policy(root, &self.policy)?;
        let Some(env) = self.env.or(policy.env) else {
            anyhow::bail!(
                "{}: the policy records no environment (no evaluation in its summary.json, \
                 no dataset in the store): pass --env",
                policy.dir.display()
            );
        };
        let dir = policy.dir;
        let mut learner = cobimo_cql::load(&dir, &cobimo_nn::device(&self.device)?)?;
        let e = evaluate(learner.as_mut(), &env, self.episodes, self.seed)?;
        if json {
            println!("{}", serde_json::to_string_pretty(&e)?);
        } else if let Some(line) = eval_line(&serde_json::to_value(&e)?) {
            println!("{line}");
        }
        Ok(ExitCode::SUCCESS)
    }
}
