//! Where a forward CVAE's actions sit among the behaviour policy's, at D's own states.
//!
//! At each of `--starts` seeded rows s of a dataset `cobimo` collected, the behaviour
//! policy as it stood at each of the `--neighbours` rows nearest s (standardised
//! observations, s itself included) acts at s without the collection's noise. Those are
//! the modes of D's actions at s: for a maze controller, its pushes towards the waypoints
//! of the goals it was chasing near s, which the state does not hold. The forward CVAE of
//! the run config (trained or fetched, as `cobimo run` makes it) draws `--samples` actions
//! at s, as a rollout draws them (before selection). Per seed, averaged over the starts:
//! mean |a| per coordinate (D's action at s, the CVAE's, the modes' mean, s's own mode),
//! the modes' spread (mean squared distance from their mean), and the squared distance of
//! D's action and of the CVAE's samples to the modes' mean, to the nearest mode and to
//! s's own mode, overall and in the lower and upper half of the starts by spread. Across
//! the seeds: the paired differences CVAE − D with 95 % bootstrap intervals.
//!
//! ```text
//! cargo run --release -p cobimo-pipeline --example behaviour_modes -- --store STORE \
//!   --config experiments/study/base.toml --set data.collect.env=pointmaze-medium \
//!   --seeds 0,1,2,3,4 [--starts 2000] [--neighbours 32] [--samples 10] [--out FILE.json]
//! ```

use std::path::PathBuf;

use anyhow::{Context, bail};
use cobimo_cvae::Cvae;
use cobimo_data::Direction;
use cobimo_env::BehaviourLog;
use cobimo_pipeline::artifacts::{DATASET_FILE, dataset_artifact};
use cobimo_pipeline::components::train_cvae;
use cobimo_pipeline::config::load_config;
use cobimo_pipeline::run::dataset_file;
use cobimo_pipeline::stats::paired;
use cobimo_store::{Store, derive_seed};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;

struct Args {
    store: PathBuf,
    config: PathBuf,
    sets: Vec<String>,
    seeds: Vec<u64>,
    starts: usize,
    neighbours: usize,
    samples: usize,
    out: Option<PathBuf>,
}

fn parse() -> anyhow::Result<Args> {
    let mut it = std::env::args().skip(1);
    let mut a = Args {
        store: PathBuf::new(),
        config: PathBuf::new(),
        sets: Vec::new(),
        seeds: vec![0],
        starts: 2000,
        neighbours: 32,
        samples: 10,
        out: None,
    };
    while let Some(flag) = it.next() {
        let value = it.next().with_context(|| format!("{flag} needs a value"))?;
        match flag.as_str() {
            "--store" => a.store = value.into(),
            "--config" => a.config = value.into(),
            "--set" => a.sets.push(value),
            "--seeds" => {
                a.seeds = value
                    .split(',')
                    .map(str::parse)
                    .collect::<Result<_, _>>()
                    .context("--seeds: comma-separated integers")?
            }
            "--starts" => a.starts = value.parse().context("--starts")?,
            "--neighbours" => a.neighbours = value.parse().context("--neighbours")?,
            "--samples" => a.samples = value.parse().context("--samples")?,
            "--out" => a.out = Some(value.into()),
            other => bail!("unknown flag {other}"),
        }
    }
    if a.store.as_os_str().is_empty() || a.config.as_os_str().is_empty() {
        bail!("--store and --config are required");
    }
    if a.starts == 0 || a.neighbours == 0 || a.samples == 0 {
        bail!("--starts, --neighbours and --samples must be at least 1");
    }
    Ok(a)
}

/// The actions measured at each start: D's there, the CVAE's samples, the CVAE decoded at
/// z = 0 (its latent's centre), D's action at another row drawn uniformly (what a sampler
/// that ignored the state would give), and the CVAE decoded at s from the encoder's
/// posterior means of neighbouring rows (its aggregate posterior near s, not its prior).
const SOURCES: [&str; 5] = ["data", "cvae", "cvae_z0", "random_row", "cvae_posterior"];

/// The figures of one seed, each a mean over its starts.
#[derive(Default, Clone, Copy)]
struct Figures {
    abs: [f64; 5],
    abs_modes_mean: f64,
    abs_own: f64,
    spread: f64,
    to_mean: [f64; 5],
    to_nearest: [f64; 5],
    to_own: [f64; 5],
    /// The CVAE's reconstruction of D's action at s (encoder mean, decoded): squared error.
    reconstruction: f64,
}

impl Figures {
    fn scalars(&mut self) -> [&mut f64; 4] {
        [
            &mut self.abs_modes_mean,
            &mut self.abs_own,
            &mut self.spread,
            &mut self.reconstruction,
        ]
    }

    fn arrays(&mut self) -> [&mut [f64; 5]; 4] {
        [
            &mut self.abs,
            &mut self.to_mean,
            &mut self.to_nearest,
            &mut self.to_own,
        ]
    }

    fn mean_of(all: &[Figures]) -> Figures {
        let mut f = Figures::default();
        let n = all.len().max(1) as f64;
        for o in all {
            let mut o = *o;
            for (x, y) in f.scalars().into_iter().zip(o.scalars()) {
                *x += *y / n;
            }
            for (x, y) in f.arrays().into_iter().zip(o.arrays()) {
                for i in 0..SOURCES.len() {
                    x[i] += y[i] / n;
                }
            }
        }
        f
    }

    fn json(&self) -> serde_json::Value {
        let by = |v: &[f64; 5]| -> serde_json::Value {
            SOURCES
                .iter()
                .zip(v)
                .map(|(k, x)| ((*k).to_string(), json!(x)))
                .collect()
        };
        json!({
            "abs": by(&self.abs), "abs_modes_mean": self.abs_modes_mean,
            "abs_own_mode": self.abs_own, "spread": self.spread,
            "to_modes_mean": by(&self.to_mean), "to_nearest_mode": by(&self.to_nearest),
            "to_own_mode": by(&self.to_own), "reconstruction": self.reconstruction,
        })
    }
}

fn sq(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| ((x - y) * (x - y)) as f64)
        .sum()
}

fn mean_abs(a: &[f32]) -> f64 {
    a.iter().map(|v| v.abs() as f64).sum::<f64>() / a.len() as f64
}

/// One seed: (all starts, lower half by spread, upper half by spread).
fn measure(store: &Store, args: &Args, seed: u64) -> anyhow::Result<[Figures; 3]> {
    let cfg = load_config(&args.config, &args.sets, Some(seed))?;
    let file = dataset_file(store, &cfg)?;
    let data = dataset_artifact(store, &file)?;
    let cvae_art = train_cvae(
        store,
        &data,
        Direction::Forward,
        &cfg.cvae,
        cfg.seed,
        &cfg.device,
    )?;
    let dev = cobimo_nn::device(&cfg.device)?;
    let cvae = Cvae::load(&cvae_art.dir, &dev)?;
    // The same network with its latent clipped to zero: the decoder at z = 0.
    let mut centre = Cvae::load(&cvae_art.dir, &dev)?;
    centre.config.latent_clip = 0.0;
    if let Some((step, rec, kl)) = cvae.report.curve.last() {
        println!(
            "- seed {seed}: the forward CVAE {}, at its step {step}: training reconstruction \
             {rec:.4}, KL {kl:.4} (means over elements)",
            &cvae_art.key().to_string()[..12]
        );
    }
    let ds = cobimo_data::read_parquet(&data.path(DATASET_FILE))?;
    let log = cobimo_env::behaviour_of(&ds)?;
    let env = cobimo_env::make(&ds.meta.env)?;
    let (n, od, ad) = (ds.len(), ds.meta.obs_dim, ds.meta.act_dim);

    // Standardised observations, for the neighbours.
    let all: Vec<usize> = (0..n).collect();
    let z = cobimo_nn::Normalizer::fit(&ds.observations, od, &all).standardise(&ds.observations);

    let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(seed, "behaviour-modes"));
    let starts: Vec<usize> = (0..args.starts).map(|_| rng.random_range(0..n)).collect();
    let mut states = Vec::with_capacity(starts.len() * args.samples * od);
    for &r in &starts {
        for _ in 0..args.samples {
            states.extend_from_slice(ds.observation(r));
        }
    }
    let cvae_actions = cvae.sample(&states, &mut rng)?;
    let start_states: Vec<f32> = starts
        .iter()
        .flat_map(|&r| ds.observation(r).to_vec())
        .collect();
    let centre_actions = centre.sample(&start_states, &mut rng)?;
    let random_rows: Vec<usize> = (0..starts.len()).map(|_| rng.random_range(0..n)).collect();

    let k = args.neighbours.min(n);
    let mut at_starts = Vec::with_capacity(starts.len());
    let mut dist: Vec<(f32, usize)> = Vec::with_capacity(n);
    for &s in &starts {
        let zs = &z[s * od..(s + 1) * od];
        dist.clear();
        dist.extend((0..n).map(|r| {
            let d: f32 = z[r * od..(r + 1) * od]
                .iter()
                .zip(zs)
                .map(|(a, b)| (a - b) * (a - b))
                .sum();
            // s itself first among equals.
            (if r == s { -1.0 } else { d }, r)
        }));
        dist.select_nth_unstable_by(k - 1, |a, b| a.0.total_cmp(&b.0));
        let obs = ds.observation(s);
        let mode_at = |row: usize, rng: &mut ChaCha8Rng| {
            BehaviourLog::act_without_noise(&mut log.at(row), env.as_ref(), obs, rng)
        };
        let neighbours: Vec<usize> = dist[..k].iter().map(|&(_, r)| r).collect();
        let modes: Vec<Vec<f32>> = neighbours.iter().map(|&r| mode_at(r, &mut rng)).collect();
        let own = mode_at(s, &mut rng);
        at_starts.push((neighbours, modes, own));
    }

    // The aggregate posterior near s: z at the encoder's mean for neighbouring rows'
    // (state, action), decoded at s.
    let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(seed, "behaviour-modes-posterior"));
    let (mut nbr_states, mut nbr_actions) = (Vec::new(), Vec::new());
    for (neighbours, _, _) in &at_starts {
        for _ in 0..args.samples {
            let r = neighbours[rng.random_range(0..neighbours.len())];
            nbr_states.extend_from_slice(ds.observation(r));
            nbr_actions.extend_from_slice(ds.action(r));
        }
    }
    let (mu, sigma) = cvae.posterior(&nbr_states, &nbr_actions)?;
    let posterior_actions = cvae.decode_at(&states, &mu)?;
    let ld = cvae.latent_dim;
    let latent: Vec<String> = (0..ld)
        .map(|j| {
            let col: Vec<f64> = mu.iter().skip(j).step_by(ld).map(|v| *v as f64).collect();
            let mean = col.iter().sum::<f64>() / col.len() as f64;
            let sd =
                (col.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / col.len() as f64).sqrt();
            let sig = sigma
                .iter()
                .skip(j)
                .step_by(ld)
                .map(|v| *v as f64)
                .sum::<f64>()
                / col.len() as f64;
            format!("{mean:+.2} ± {sd:.2} (σ {sig:.2})")
        })
        .collect();
    println!(
        "- seed {seed}: the encoder's means over D's rows near the starts, per latent \
         coordinate (mean ± sd, mean σ): {}",
        latent.join(", ")
    );

    let mut per_start = Vec::with_capacity(starts.len());
    for (i, (&s, (_, modes, own))) in starts.iter().zip(&at_starts).enumerate() {
        let obs = ds.observation(s);
        let mut m = vec![0f32; ad];
        for a in modes {
            for j in 0..ad {
                m[j] += a[j] / k as f32;
            }
        }
        let nearest = |a: &[f32]| modes.iter().map(|b| sq(a, b)).fold(f64::INFINITY, f64::min);
        let a_data = ds.action(s);
        let per = |all: &'_ [f32]| -> Vec<f32> {
            all[i * args.samples * ad..(i + 1) * args.samples * ad].to_vec()
        };
        let (samples, posterior) = (per(&cvae_actions), per(&posterior_actions));
        let sources: [&[f32]; 5] = [
            a_data,
            &samples,
            &centre_actions[i * ad..(i + 1) * ad],
            ds.action(random_rows[i]),
            &posterior,
        ];
        // Each source's mean of `f` over its actions at s.
        let each = |f: &dyn Fn(&[f32]) -> f64| {
            sources.map(|acts| acts.chunks(ad).map(f).sum::<f64>() / (acts.len() / ad) as f64)
        };
        per_start.push(Figures {
            abs: sources.map(mean_abs),
            abs_modes_mean: mean_abs(&m),
            abs_own: mean_abs(own),
            spread: modes.iter().map(|a| sq(a, &m)).sum::<f64>() / k as f64,
            to_mean: each(&|a| sq(a, &m)),
            to_nearest: each(&|a| nearest(a)),
            to_own: each(&|a| sq(a, own)),
            reconstruction: cvae.reconstruction_mse(obs, a_data)? * ad as f64,
        });
    }
    let mut by_spread = per_start.clone();
    by_spread.sort_by(|a, b| a.spread.total_cmp(&b.spread));
    let half = by_spread.len() / 2;
    Ok([
        Figures::mean_of(&per_start),
        Figures::mean_of(&by_spread[..half]),
        Figures::mean_of(&by_spread[half..]),
    ])
}

fn main() -> anyhow::Result<()> {
    let args = parse()?;
    let store = Store::open(&args.store)?;
    println!(
        "# Where the forward CVAE's actions sit among the behaviour policy's modes\n\n\
         {} with {}: {} starts per seed, {} neighbours, {} CVAE samples per start.\n",
        args.config.display(),
        args.sets.join(", "),
        args.starts,
        args.neighbours,
        args.samples
    );
    let mut all = Vec::new();
    let parts = ["all", "lower spread", "upper spread"];
    let mut modes_table = String::from(
        "| seed | part | spread | abs(modes' mean) | abs(own mode) | reconstruction |\n\
         | --- | --- | --- | --- | --- | --- |\n",
    );
    let mut actions_table = String::from(
        "| seed | part | actions | abs(a) | to modes' mean | to nearest mode | to own mode |\n\
         | --- | --- | --- | --- | --- | --- | --- |\n",
    );
    for &seed in &args.seeds {
        let figs = measure(&store, &args, seed)?;
        for (part, f) in parts.iter().zip(&figs) {
            modes_table += &format!(
                "| {seed} | {part} | {:.3} | {:.3} | {:.3} | {:.3} |\n",
                f.spread, f.abs_modes_mean, f.abs_own, f.reconstruction
            );
            for (i, source) in SOURCES.iter().enumerate() {
                actions_table += &format!(
                    "| {seed} | {part} | {source} | {:.3} | {:.3} | {:.3} | {:.3} |\n",
                    f.abs[i], f.to_mean[i], f.to_nearest[i], f.to_own[i]
                );
            }
        }
        all.push((seed, figs));
    }
    println!("\n{modes_table}\n{actions_table}");
    // Paired over seeds: CVAE − D, per figure.
    let diff = |pick: &dyn Fn(&[Figures; 3]) -> f64| -> serde_json::Value {
        let x: Vec<(u64, f64)> = all.iter().map(|(s, f)| (*s, pick(f))).collect();
        let zero: Vec<(u64, f64)> = all.iter().map(|(s, _)| (*s, 0.0)).collect();
        match paired(&x, &zero) {
            Some(p) => json!({"mean": p.mean_diff, "ci": p.ci, "seeds_above": p.seed_wins}),
            None => serde_json::Value::Null,
        }
    };
    let excess = |f: &Figures| f.to_nearest[1] - f.to_nearest[0];
    let comparisons = json!({
        "H18a: to_modes_mean (CVAE - D)": diff(&|f| f[0].to_mean[1] - f[0].to_mean[0]),
        "H18b: to_nearest_mode (CVAE - D)": diff(&|f| excess(&f[0])),
        "H18c: to_nearest_mode (CVAE - D), upper - lower spread":
            diff(&|f| excess(&f[2]) - excess(&f[1])),
        "abs (CVAE - D)": diff(&|f| f[0].abs[1] - f[0].abs[0]),
        "abs (CVAE - modes' mean)": diff(&|f| f[0].abs[1] - f[0].abs_modes_mean),
        "to_own_mode (CVAE - random row)": diff(&|f| f[0].to_own[1] - f[0].to_own[3]),
        "to_own_mode (CVAE at z = 0 - D)": diff(&|f| f[0].to_own[2] - f[0].to_own[0]),
        "to_nearest_mode (CVAE from the posterior near s - D)":
            diff(&|f| f[0].to_nearest[4] - f[0].to_nearest[0]),
    });
    println!("\n{}", serde_json::to_string_pretty(&comparisons)?);
    if let Some(out) = &args.out {
        let seeds: Vec<serde_json::Value> = all
            .iter()
            .map(|(s, f)| {
                json!({"seed": s, "all": f[0].json(), "lower_spread": f[1].json(),
                       "upper_spread": f[2].json()})
            })
            .collect();
        let doc = json!({
            "config": args.config, "set": args.sets, "starts": args.starts,
            "neighbours": args.neighbours, "samples": args.samples,
            "seeds": seeds, "paired": comparisons,
        });
        std::fs::write(out, serde_json::to_string_pretty(&doc)?)
            .with_context(|| format!("{}", out.display()))?;
    }
    Ok(())
}
