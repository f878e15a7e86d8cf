//! `cobimo fidelity CONFIG.toml`: how far model rollouts drift from the true dynamics (the
//! empirical side of the paper's Theorem 4.3, which no public implementation we know of
//! measures). For start states drawn from the dataset it makes rollouts of total length k —
//! forward-only k, backward-only k, bidirectional ⌈k/2⌉ + ⌊k/2⌋ — each with conservative
//! selection (C candidates) and without (one), replays every joined trajectory in the
//! simulator from its earliest state with the same actions, and reports the error after
//! each step: a Markdown table, JSON, and an SVG plot.

use std::fmt::Write as _;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use cobimo_data::Dataset;
use cobimo_rollout::{RolloutConfig, Variant};
use cobimo_store::{Store, derive_seed};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;

use crate::cmd_rollout::{BufferJob, component_artifacts};
use crate::cmd_run::{dataset_file, load_config};

#[derive(clap::Args)]
pub struct FidelityCmd {
    /// The run config whose dataset and components to measure (they are trained or fetched).
    config: PathBuf,
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    #[arg(long)]
    seed: Option<u64>,
    /// Start states drawn from the dataset.
    #[arg(long, default_value_t = 500)]
    starts: usize,
    /// Total rollout length k.
    #[arg(long, default_value_t = 4)]
    horizon: usize,
    /// Output folder (default: fidelity/<config name>/ beside the store).
    #[arg(long)]
    out: Option<PathBuf>,
}

/// (label, variant, k1, k2, candidates).
fn settings(k: usize, c: usize) -> Vec<(String, Variant, usize, usize, usize)> {
    let (k1, k2) = (k.div_ceil(2), k / 2);
    vec![
        (
            format!("forward-only k1={k}, C={c}"),
            Variant::ForwardOnly,
            k,
            0,
            c,
        ),
        (
            format!("forward-only k1={k}, no selection"),
            Variant::ForwardOnly,
            k,
            0,
            1,
        ),
        (
            format!("backward-only k2={k}, C={c}"),
            Variant::BackwardOnly,
            0,
            k,
            c,
        ),
        (
            format!("backward-only k2={k}, no selection"),
            Variant::BackwardOnly,
            0,
            k,
            1,
        ),
        (
            format!("COBiMO k1={k1} + k2={k2}, C={c}"),
            Variant::Cobimo,
            k1,
            k2,
            c,
        ),
        (
            format!("BiMO k1={k1} + k2={k2}, no selection"),
            Variant::Bimo,
            k1,
            k2,
            1,
        ),
    ]
}

impl FidelityCmd {
    pub fn run(self, root: &std::path::Path) -> anyhow::Result<ExitCode> {
        anyhow::ensure!(self.horizon >= 1, "--horizon must be at least 1");
        anyhow::ensure!(self.starts >= 1, "--starts must be at least 1");
        let cfg = load_config(&self.config, &self.sets, self.seed)?;
        let store = Store::open(root)?;
        let file = dataset_file(&store, &cfg)?;
        let job = BufferJob {
            dynamics: cfg.dynamics.clone(),
            cvae: cfg.cvae.clone(),
            rollout: cfg.rollout.clone(),
        };
        let parts = component_artifacts(&store, &file, &job, cfg.seed, &cfg.device)?;
        let ds = cobimo_data::read_parquet(&file)?;
        let dev = cobimo_nn::device(&cfg.device)?;
        let loaded = parts.load(&ds, &dev)?;
        let comps = loaded.borrow();
        let mut env = cobimo_env::make(&ds.meta.env)
            .with_context(|| format!("fidelity needs the simulator of '{}'", ds.meta.env))?;
        anyhow::ensure!(
            env.state_of_observation(ds.observation(0)).is_some(),
            "{}: its observations do not determine the simulator state, so rollouts cannot \
             be replayed from them",
            ds.meta.env
        );

        // The start states: a seeded sample of the dataset's rows.
        let seed = derive_seed(cfg.seed, "fidelity");
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut starts = Dataset::empty(ds.meta.clone());
        for _ in 0..self.starts {
            let i = rng.random_range(0..ds.len());
            starts.push(
                ds.observation(i),
                ds.action(i),
                ds.rewards[i],
                ds.next_observation(i),
                ds.terminals[i],
                ds.timeouts[i],
            );
        }

        let c = cfg.rollout.candidates.max(1);
        let mut table = Vec::new();
        for (label, variant, k1, k2, cands) in settings(self.horizon, c) {
            let rcfg = RolloutConfig {
                variant,
                k1: k1.max(1),
                k2: k2.max(1),
                candidates: cands,
                size: Some(self.starts * (k1 + k2)),
                batch_starts: self.starts,
                ..cfg.rollout.clone()
            };
            let (buffer, _) = cobimo_rollout::rollout(&starts, &comps, &rcfg, seed)?;
            let f = cobimo_eval::replay(env.as_mut(), &buffer)?;
            tracing::info!("{label}: {} trajectories replayed", f.trajectories);
            table.push((label, f));
        }

        let dir = self.out.clone().unwrap_or_else(|| {
            let stem = self
                .config
                .file_stem()
                .map(|s| s.to_string_lossy().to_string())
                .unwrap_or_else(|| "run".into());
            root.parent()
                .unwrap_or(std::path::Path::new("."))
                .join("fidelity")
                .join(stem)
        });
        std::fs::create_dir_all(&dir).with_context(|| format!("{}", dir.display()))?;
        let k = self.horizon;
        let mut md = format!(
            "# Rollout fidelity: {} ({}, {} start states)\n\nMean ‖s_sim − s_model‖₂ after \
             each transition, replaying each joined trajectory in the simulator from its \
             earliest state with the model's actions.\n\n| rollout |",
            self.config.display(),
            ds.meta.env,
            self.starts
        );
        let mut rule = String::from("| --- |");
        for j in 1..=k {
            write!(md, " step {j} |")?;
            rule.push_str(" --- |");
        }
        writeln!(md, " mean | trajectories |\n{rule} --- | --- |")?;
        let mut series = Vec::new();
        let mut json_rows = Vec::new();
        for (label, f) in &table {
            let m = f.mean_per_step();
            let all: Vec<f64> = f.per_step.iter().flatten().copied().collect();
            let mean = all.iter().sum::<f64>() / all.len().max(1) as f64;
            let mut line = format!("| {label} |");
            for j in 0..k {
                match m.get(j) {
                    Some(e) => write!(line, " {e:.4} |")?,
                    None => line.push_str(" – |"),
                }
            }
            writeln!(md, "{line} {mean:.4} | {} |", f.trajectories)?;
            series.push((
                label.clone(),
                m.iter()
                    .enumerate()
                    .map(|(j, e)| ((j + 1) as f64, *e))
                    .collect(),
            ));
            json_rows.push(json!({
                "rollout": label,
                "mean_error_per_step": m,
                "mean_error": mean,
                "trajectories": f.trajectories,
            }));
        }
        let svg = crate::cmd_report::line_chart(
            &format!("Rollout error against the simulator ({})", ds.meta.env),
            "step along the joined trajectory",
            "mean state error",
            &series,
        );
        writeln!(md, "\n![rollout error against horizon](fidelity.svg)")?;
        for (name, bytes) in [
            ("fidelity.md", md.clone().into_bytes()),
            ("fidelity.json", serde_json::to_vec_pretty(&json_rows)?),
            ("fidelity.svg", svg.into_bytes()),
        ] {
            let path = dir.join(name);
            cobimo_store::write_atomic(&path, |f| std::io::Write::write_all(f, &bytes))?;
        }
        print!("{md}");
        eprintln!("written to {}", dir.display());
        Ok(ExitCode::SUCCESS)
    }
}
