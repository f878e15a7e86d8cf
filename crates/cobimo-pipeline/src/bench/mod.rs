//! The benchmark behind `cobimo bench`: throughput of each stage on synthetic data of the
//! peers' shapes (seeded), with warm-up and repeats; medians with min/max, each figure
//! tagged with the machine ([`machine`]). `cargo xtask bench` runs it in release.
//!
//! The concurrency figures start the running executable again as
//! `<exe> --log-level warn bench --only STAGE --repeats N --out FILE` (with
//! `COBIMO_BENCH_CHILD` set): a front end that offers the bench takes those flags.

pub mod machine;

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use candle_core::{Device, Tensor};
use cobimo_cql::{Algo, AlgoConfig, BcqConfig, BearConfig, IqlConfig, OfflineLearner, Td3BcConfig};
use cobimo_cvae::{Cvae, CvaeConfig};
use cobimo_data::Direction;
use cobimo_data::{Dataset, DatasetMeta};
use cobimo_models::{Ensemble, EnsembleConfig};
use cobimo_nn::Adam;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use machine::Machine;

/// Hopper's dimensions, the peers' benchmark shape.
const OBS: usize = 11;
const ACT: usize = 3;

/// What to measure and where the figures go.
#[derive(Debug, Clone)]
pub struct BenchOptions {
    /// Timed repeats per figure (after one warm-up).
    pub repeats: usize,
    /// Only figures whose name contains this.
    pub only: Option<String>,
    /// Also write the figures as JSON here (rewritten after each figure).
    pub out: Option<PathBuf>,
    /// Print the figures as one JSON array on stdout at the end (the lines for people go
    /// to stderr either way).
    pub json: bool,
    /// Where the networks run: `cpu` or `cuda:N`.
    pub device: String,
}

/// Peak resident memory of this process (Linux's VmHWM), in MB.
fn peak_rss_mb() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// `rows` transitions of hopper's shape, states and actions uniform in [−1, 1], s' = s,
/// rewards uniform in [0, 1) or zero.
fn bench_data(rng: &mut ChaCha8Rng, rows: usize, random_rewards: bool) -> Dataset {
    let mut ds = Dataset::empty(DatasetMeta::new("bench", OBS, ACT, "bench"));
    for _ in 0..rows {
        let s: Vec<f32> = (0..OBS).map(|_| rng.random_range(-1.0..1.0)).collect();
        let a: Vec<f32> = (0..ACT).map(|_| rng.random_range(-1.0..1.0)).collect();
        let r = if random_rewards { rng.random() } else { 0.0 };
        ds.push(&s, &a, r, &s, false, false);
    }
    ds
}

/// The peers' memory workload: CQL (3 × 256, batch 256) on 100k transitions, 200 updates.
fn cql_memory_workload() -> anyhow::Result<()> {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let ds = bench_data(&mut rng, 100_000, true);
    let sampler = cobimo_cql::UnionSampler::new(&ds, None, None, &Device::Cpu)?;
    let cfg = cobimo_cql::CqlConfig::default();
    let mut cql = cobimo_cql::Cql::new(OBS, ACT, &cfg, 0, &Device::Cpu)?;
    for _ in 0..200 {
        let b = sampler.sample(cfg.batch_size, cql.rng())?;
        cql.update(&b)?;
    }
    Ok(())
}

/// The figures so far, rewritten to `--out` after each one, so that a run stopped by a time
/// limit (the GPU script's) keeps what it finished.
struct Figures {
    list: Vec<Figure>,
    out: Option<PathBuf>,
    machine: Machine,
}

impl Figures {
    fn push(&mut self, mut fig: Figure) -> anyhow::Result<()> {
        fig.machine = Some(self.machine.clone());
        self.list.push(fig);
        self.write()
    }

    fn write(&self) -> anyhow::Result<()> {
        if let Some(path) = &self.out {
            std::fs::write(path, serde_json::to_string_pretty(&self.list)?)?;
        }
        Ok(())
    }
}

#[derive(Debug, Serialize)]
struct Figure {
    name: String,
    value: f64,
    unit: &'static str,
    median: f64,
    min: f64,
    max: f64,
    repeats: usize,
    /// Where it was measured (set as the figure is kept).
    machine: Option<Machine>,
}

impl Figure {
    /// A figure measured once.
    fn single(name: String, value: f64, unit: &'static str) -> Figure {
        Figure {
            name,
            value,
            unit,
            median: value,
            min: value,
            max: value,
            repeats: 1,
            machine: None,
        }
    }
}

/// Runs `work` (which does `units` units of work) twice to warm up, then `repeats` times;
/// each run ends when `dev` has finished its queued work (a GPU runs asynchronously).
fn measure(
    dev: &Device,
    name: &str,
    unit: &'static str,
    units: f64,
    repeats: usize,
    mut work: impl FnMut() -> anyhow::Result<()>,
) -> anyhow::Result<Figure> {
    // Two warm-ups: the first run after start-up also pays the allocator's first growth.
    let mut run = || -> anyhow::Result<()> {
        work()?;
        dev.synchronize()?;
        Ok(())
    };
    run()?;
    run()?;
    let mut rates = Vec::with_capacity(repeats);
    for _ in 0..repeats {
        let t = Instant::now();
        run()?;
        rates.push(units / t.elapsed().as_secs_f64());
    }
    rates.sort_by(f64::total_cmp);
    let median = rates[rates.len() / 2];
    let fig = Figure {
        name: name.to_string(),
        value: median,
        unit,
        median,
        min: rates[0],
        max: *rates.last().unwrap(),
        repeats,
        machine: None,
    };
    eprintln!(
        "{:<36} {:>12.1} {unit:<16} (min {:.1}, max {:.1}, {repeats} repeats)",
        fig.name, fig.median, fig.min, fig.max
    );
    Ok(fig)
}

/// Set in a bench child: its `--only STAGE` also matches the concurrent figures' names,
/// which it must not run again.
const BENCH_CHILD: &str = "COBIMO_BENCH_CHILD";

/// The median of figure `stage` from `cobimo bench --only STAGE` in a child process with
/// `threads` rayon threads (its own warm-up and repeats).
fn child_figure(stage: &str, threads: usize, repeats: usize, tag: &str) -> anyhow::Result<f64> {
    let json = std::env::temp_dir().join(format!("cobimo-bench-{}-{tag}.json", std::process::id()));
    let out = std::process::Command::new(std::env::current_exe()?)
        .args(["--log-level", "warn", "bench", "--only", stage, "--repeats"])
        .arg(repeats.to_string())
        .arg("--out")
        .arg(&json)
        .env("RAYON_NUM_THREADS", threads.to_string())
        .env(BENCH_CHILD, "1")
        .stdout(std::process::Stdio::null())
        .output()?;
    anyhow::ensure!(out.status.success(), "bench child for {stage} failed");
    let figs: Vec<serde_json::Value> = serde_json::from_slice(&std::fs::read(&json)?)?;
    let _ = std::fs::remove_file(&json);
    figs.iter()
        .find(|f| f["name"] == stage)
        .and_then(|f| f["median"].as_f64())
        .with_context(|| format!("no figure {stage} from the bench child"))
}

/// Two runs of `stage` side by side against one alone on every core: their summed
/// throughput over the single run's. `shared`: each of the two gets half the cores (what
/// `cobimo sweep --jobs 2` gives its runs); else each takes every core (two users).
fn concurrent_efficiency(stage: &str, repeats: usize, shared: bool) -> anyhow::Result<f64> {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let alone = child_figure(stage, cores, repeats, "alone")?;
    let each = if shared { (cores / 2).max(1) } else { cores };
    let pair: Vec<f64> = std::thread::scope(|scope| {
        let runs: Vec<_> = ["a", "b"]
            .iter()
            .map(|tag| scope.spawn(move || child_figure(stage, each, repeats, tag)))
            .collect();
        runs.into_iter()
            .map(|h| h.join().expect("bench child thread"))
            .collect::<anyhow::Result<Vec<f64>>>()
    })?;
    Ok(pair.iter().sum::<f64>() / alone)
}

fn random_tensor(rng: &mut ChaCha8Rng, shape: &[usize], dev: &Device) -> anyhow::Result<Tensor> {
    Ok(cobimo_nn::init::standard_normal(rng, shape, dev)?)
}

/// The CQL memory workload; this process's peak resident memory after it, in MB (NaN where
/// the OS does not say).
pub fn rss_probe() -> anyhow::Result<f64> {
    cql_memory_workload()?;
    Ok(peak_rss_mb().unwrap_or(f64::NAN))
}

impl BenchOptions {
    /// Measures every figure `only` selects, printing each as it comes.
    pub fn run(&self) -> anyhow::Result<()> {
        let dev = cobimo_nn::device(&self.device)?;
        let dev = &dev;
        let want = |name: &str| self.only.as_deref().is_none_or(|o| name.contains(o));
        let r = self.repeats.max(1);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let machine = Machine::detect();
        eprintln!("{machine}");
        let mut figures = Figures {
            list: Vec::new(),
            out: self.out.clone(),
            machine,
        };
        figures.write()?;
        let paper = EnsembleConfig::default();
        let (e, bs) = (paper.members, paper.batch_size);

        if want("ensemble_train_steps_per_s") {
            // One Adam step of the 7 × (14 → 200×4 → 2·12) ensemble, batch 256 per member.
            let model = Ensemble::new(OBS, ACT, Direction::Forward, &paper, 0, dev)?;
            let mut opt = Adam::new(model.vars(), paper.learning_rate)?;
            let mut tape = cobimo_nn::host_mlp::Tape::default();
            let x = random_tensor(&mut rng, &[e, bs, OBS + ACT], dev)?;
            let y = random_tensor(&mut rng, &[e, bs, OBS + 1], dev)?;
            let steps = 20;
            figures.push(measure(
                dev,
                "ensemble_train_steps_per_s",
                "steps/s",
                steps as f64,
                r,
                || {
                    for _ in 0..steps {
                        model.train_step(&x, &y, &mut opt, &mut tape)?;
                    }
                    Ok(())
                },
            )?)?;
        }
        if want("ensemble_forward_rows_per_s") {
            // Means and variances of all 7 members for 50k rows each.
            let model = Ensemble::new(OBS, ACT, Direction::Forward, &paper, 0, dev)?;
            let rows = 50_000;
            let s: Vec<f32> = (0..rows * OBS)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            let a: Vec<f32> = (0..rows * ACT)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            figures.push(measure(
                dev,
                "ensemble_forward_rows_per_s",
                "rows·members/s",
                (rows * e) as f64,
                r,
                || {
                    model.predict_tensors(&s, &a)?;
                    Ok(())
                },
            )?)?;
        }
        if want("cvae_train_steps_per_s") {
            // BCQ's VAE (750-750) on hopper dimensions, batch 100.
            let ds = bench_data(&mut rng, 10_000, false);
            let iterations = 50;
            let cfg = CvaeConfig {
                iterations,
                ..Default::default()
            };
            figures.push(measure(
                dev,
                "cvae_train_steps_per_s",
                "steps/s",
                iterations as f64,
                r,
                || {
                    Cvae::train(&ds, Direction::Forward, &cfg, 0, dev)?;
                    Ok(())
                },
            )?)?;
        }
        if want("rollout_transitions_per_s") {
            // Algorithm 4 at B = 10 000 starts, C = 5, k1 = k2 = 5, hopper dimensions, with
            // untrained paper-size ensembles and CVAEs after one step (the cost does not depend
            // on training).
            let ds = bench_data(&mut rng, 10_000, false);
            let fm = Ensemble::new(OBS, ACT, Direction::Forward, &paper, 1, dev)?;
            let bm = Ensemble::new(OBS, ACT, Direction::Backward, &paper, 2, dev)?;
            let cfg = CvaeConfig {
                iterations: 1,
                ..Default::default()
            };
            let fp = Cvae::train(&ds, Direction::Forward, &cfg, 3, dev)?;
            let bp = Cvae::train(&ds, Direction::Backward, &cfg, 4, dev)?;
            let comps = cobimo_rollout::Components {
                forward_model: &fm,
                forward_steps: None,
                backward_model: &bm,
                forward_policy: &fp,
                backward_policy: &bp,
                termination: &cobimo_env::NeverTerminal,
            };
            let rcfg = cobimo_rollout::RolloutConfig {
                size: Some(100_000),
                range_margin: 1e6,
                ..Default::default()
            };
            // 10 000 starts × (5 + 5 steps) × 5 candidates, each step also reconstructed.
            let (_, stats) = cobimo_rollout::rollout(&ds, &comps, &rcfg, 0)?;
            let queries = stats.model_queries as f64;
            figures.push(measure(
                dev,
                "rollout_transitions_per_s",
                "transitions/s",
                queries,
                r.min(3),
                || {
                    cobimo_rollout::rollout(&ds, &comps, &rcfg, 0)?;
                    Ok(())
                },
            )?)?;
        }
        if want("mopo_rollout_transitions_per_s") {
            // MOPO's rollouts at 10 000 starts × h = 5 on hopper dimensions: the untrained
            // paper-size ensemble with its penalty (every member runs), a SAC actor acting.
            let ds = bench_data(&mut rng, 10_000, false);
            let fm = Ensemble::new(OBS, ACT, Direction::Forward, &paper, 1, dev)?;
            let model = cobimo_rollout::PenalisedModel {
                ensemble: &fm,
                coef: 0.5,
            };
            let sac = cobimo_cql::CqlConfig {
                hidden: vec![256; 2],
                cql_weight: 0.0,
                ..Default::default()
            };
            let mut actor = cobimo_cql::Cql::new(OBS, ACT, &sac, 0, dev)?;
            let mut act = |o: &[f32]| actor.act(o, false).map_err(|e| e.to_string());
            let (starts, horizon) = (10_000, 5);
            figures.push(measure(
                dev,
                "mopo_rollout_transitions_per_s",
                "transitions/s",
                (starts * horizon) as f64,
                r.min(3),
                || {
                    let mut g = ChaCha8Rng::seed_from_u64(0);
                    let nt = cobimo_env::NeverTerminal;
                    cobimo_rollout::policy_rollouts(
                        &ds, starts, horizon, &model, &mut act, &nt, &mut g,
                    )?;
                    Ok(())
                },
            )?)?;
        }
        for (name, hidden, cql_weight) in [
            ("cql_updates_per_s", vec![256usize; 3], 5.0),
            ("cql_updates_per_s/2x128", vec![128; 2], 5.0),
            ("sac_updates_per_s", vec![256; 2], 0.0),
        ] {
            if !want(name) {
                continue;
            }
            // One CQL update at batch 256 on hopper dimensions (CORL's and OfflineRL-Kit's
            // benchmark shape is 3 × 256); SAC (MOPO's and MOBILE's learner) as
            // OfflineRL-Kit's, 2 × 256.
            let ds = bench_data(&mut rng, 10_000, true);
            let sampler = cobimo_cql::UnionSampler::new(&ds, None, None, dev)?;
            let cfg = cobimo_cql::CqlConfig {
                hidden,
                cql_weight,
                ..Default::default()
            };
            let mut cql = cobimo_cql::Cql::new(OBS, ACT, &cfg, 0, dev)?;
            let updates = 5;
            figures.push(measure(dev, name, "updates/s", updates as f64, r, || {
                for _ in 0..updates {
                    let b = sampler.sample(cfg.batch_size, cql.rng())?;
                    cql.update(&b)?;
                }
                Ok(())
            })?)?;
        }
        for (name, algo) in [
            ("td3bc_updates_per_s", Algo::Td3Bc),
            ("iql_updates_per_s", Algo::Iql),
            ("bcq_updates_per_s", Algo::Bcq),
            ("bear_updates_per_s", Algo::Bear),
        ] {
            if !want(name) {
                continue;
            }
            // Each learner at its defaults (the authors' sizes) on hopper dimensions.
            let ds = bench_data(&mut rng, 10_000, true);
            let sampler = cobimo_cql::UnionSampler::new(&ds, None, None, dev)?;
            let norm = Some(sampler.state_norm());
            let config = match algo {
                Algo::Td3Bc => AlgoConfig::Td3Bc(Td3BcConfig {
                    state_norm: norm,
                    ..Default::default()
                }),
                Algo::Iql => AlgoConfig::Iql(IqlConfig {
                    state_norm: norm,
                    ..Default::default()
                }),
                Algo::Bcq => AlgoConfig::Bcq(BcqConfig::default()),
                // Past its warm-up, as the reference: the actor's full loss, critics and all.
                _ => AlgoConfig::Bear(BearConfig {
                    warmup_steps: 0,
                    ..Default::default()
                }),
            };
            let mut learner = cobimo_cql::build(&config, OBS, ACT, 0, dev)?;
            let updates = 20;
            figures.push(measure(dev, name, "updates/s", updates as f64, r, || {
                for _ in 0..updates {
                    let b = sampler.sample(learner.batch_size(), learner.rng())?;
                    learner.update(&b)?;
                }
                Ok(())
            })?)?;
        }
        for stage in ["td3bc_updates_per_s", "ensemble_train_steps_per_s"] {
            for (suffix, shared) in [("", true), ("/oversubscribed", false)] {
                let name = format!("concurrent_efficiency/{stage}{suffix}");
                if !want(&name) || std::env::var_os(BENCH_CHILD).is_some() {
                    continue;
                }
                let eff = concurrent_efficiency(stage, r.min(3), shared)?;
                eprintln!(
                    "{name:<36} {eff:>12.3} {:<16} (two runs side by side / one alone)",
                    "ratio"
                );
                figures.push(Figure::single(name, eff, "ratio"))?;
            }
        }
        if want("cql_peak_rss_mb") {
            // In a fresh process, so that nothing else this benchmark did counts.
            let out = std::process::Command::new(std::env::current_exe()?)
                .args(["--log-level", "warn", "bench", "--rss-probe"])
                .output()?;
            let text = String::from_utf8_lossy(&out.stdout);
            if let Ok(mb) = text.trim().parse::<f64>()
                && mb.is_finite()
            {
                eprintln!(
                    "{:<36} {mb:>12.1} {:<16} (CQL 3 × 256 on 100k transitions, 200 updates)",
                    "cql_peak_rss_mb", "MB"
                );
                figures.push(Figure::single("cql_peak_rss_mb".into(), mb, "MB"))?;
            }
        }
        for id in cobimo_env::known_ids() {
            let name = format!("env_steps_per_s/{id}");
            if !want(&name) {
                continue;
            }
            let mut env = cobimo_env::make(id)?;
            let steps = 100_000;
            let dim = env.action_space().dim();
            env.reset(Some(0));
            figures.push(measure(dev, &name, "steps/s", steps as f64, r, || {
                for i in 0..steps {
                    let a = vec![((i % 7) as f32 - 3.0) / 3.0; dim];
                    let s = env.step(&a)?;
                    if s.terminated || s.truncated {
                        env.reset(None);
                    }
                }
                Ok(())
            })?)?;
        }
        if self.json {
            println!("{}", serde_json::to_string_pretty(&figures.list)?);
        }
        Ok(())
    }
}
