//! The CVAE: config, training, sampling, save/load.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use cobimo_data::Dataset;
use cobimo_data::Direction;

use crate::error::{CvaeError, Result};
use cobimo_nn::io::{load_json, load_tensors, save_json, save_tensors, take};
use cobimo_nn::{Adam, Normalizer, init};

use crate::net::CvaeNet;
use cobimo_check::{Validate, rule};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

pub const WEIGHTS_FILE: &str = "cvae.safetensors";
pub const META_FILE: &str = "cvae.json";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema, Validate)]
#[serde(deny_unknown_fields, default)]
pub struct CvaeConfig {
    /// [750, 750] — hidden layers of encoder and decoder (BCQ).
    #[garde(inner(custom(rule::at_least(1))))]
    pub hidden: Vec<usize>,
    /// None — latent size; none means 2 × action dim (BCQ).
    #[garde(inner(custom(rule::at_least(1))))]
    pub latent_dim: Option<usize>,
    /// 1e-3 — α_ω = α_ξ (paper §C.2).
    #[garde(custom(rule::positive))]
    pub learning_rate: f64,
    /// 100 — N_B (paper §C.2).
    #[garde(custom(rule::at_least(1)))]
    pub batch_size: usize,
    /// 0.5 — weight of the KL term: BCQ's code, which the paper says it follows (its eq. 4/5
    /// write 1).
    #[garde(custom(rule::non_negative))]
    pub kl_weight: f64,
    /// 100000 — gradient steps T_p (the paper gives none; BCQ trains its VAE alongside a
    /// 1M-step run; 1e5 fits a behaviour policy of a D4RL dataset well).
    #[garde(custom(rule::at_least(1)))]
    pub iterations: usize,
    /// 0.5 — z ~ N(0, I) clipped to ±this when sampling (BCQ).
    #[garde(custom(rule::positive))]
    pub latent_clip: f32,
    /// −4 — lower clamp of the encoder's log σ (BCQ).
    #[garde(custom(rule::finite))]
    pub log_std_min: f32,
    /// 15 — upper clamp of the encoder's log σ (BCQ).
    #[garde(custom(rule::above(self.log_std_min, "log_std_min")))]
    pub log_std_max: f32,
    /// None — action bounds the decoder is squashed into; none means each dimension's range
    /// in the dataset.
    #[garde(inner(inner(custom(rule::finite))))]
    pub action_low: Option<Vec<f32>>,
    /// None — upper action bounds, as `action_low`.
    #[garde(inner(inner(custom(rule::finite))))]
    pub action_high: Option<Vec<f32>>,
    /// false — standardise the conditioning state (BCQ does not).
    #[garde(skip)]
    pub normalize_states: bool,
}

impl Default for CvaeConfig {
    fn default() -> Self {
        CvaeConfig {
            hidden: vec![750, 750],
            latent_dim: None,
            learning_rate: 1e-3,
            batch_size: 100,
            kl_weight: 0.5,
            iterations: 100_000,
            latent_clip: 0.5,
            log_std_min: -4.0,
            log_std_max: 15.0,
            action_low: None,
            action_high: None,
            normalize_states: false,
        }
    }
}

/// What training reports.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CvaeReport {
    pub iterations: usize,
    /// (iteration, mean reconstruction loss, mean KL) over windows of the run.
    pub curve: Vec<(usize, f64, f64)>,
}

#[derive(Debug, Serialize, Deserialize)]
struct Meta {
    direction: Direction,
    obs_dim: usize,
    act_dim: usize,
    latent_dim: usize,
    config: CvaeConfig,
    action_low: Vec<f32>,
    action_high: Vec<f32>,
    normalizer: Normalizer,
    report: CvaeReport,
}

pub struct Cvae {
    pub direction: Direction,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub latent_dim: usize,
    pub config: CvaeConfig,
    pub action_low: Vec<f32>,
    pub action_high: Vec<f32>,
    pub normalizer: Normalizer,
    pub report: CvaeReport,
    net: CvaeNet,
}

impl std::fmt::Debug for Cvae {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Cvae")
            .field("direction", &self.direction)
            .field("obs_dim", &self.obs_dim)
            .field("act_dim", &self.act_dim)
            .finish()
    }
}

fn bad(field: &str, what: String) -> CvaeError {
    CvaeError::Config {
        field: field.into(),
        what,
    }
}

impl Cvae {
    fn device(&self) -> &Device {
        self.net.device()
    }

    /// Trains on `ds` (Algorithm 3 with eq. 4/5's squared reconstruction error, each
    /// direction into its own loss where line 9 writes L_fp for L_bp): minibatches
    /// of `batch_size` rows drawn with replacement, Adam, seeded throughout.
    pub fn train(
        ds: &Dataset,
        direction: Direction,
        config: &CvaeConfig,
        seed: u64,
        device: &Device,
    ) -> Result<Cvae> {
        cobimo_check::check(config, &cobimo_check::Origin::flags(&[]))?;
        let (od, ad, n) = (ds.obs_dim(), ds.act_dim(), ds.len());
        if n == 0 {
            return Err(CvaeError::Dims("dataset is empty".into()));
        }
        let (low, high) = match (&config.action_low, &config.action_high) {
            (Some(l), Some(h)) => (l.clone(), h.clone()),
            (None, None) => {
                let mut lo = vec![f32::INFINITY; ad];
                let mut hi = vec![f32::NEG_INFINITY; ad];
                for a in ds.actions.chunks_exact(ad) {
                    for j in 0..ad {
                        lo[j] = lo[j].min(a[j]);
                        hi[j] = hi[j].max(a[j]);
                    }
                }
                (lo, hi)
            }
            _ => {
                return Err(bad(
                    "action_low",
                    "action_low and action_high go together".into(),
                ));
            }
        };
        if low.len() != ad || high.len() != ad {
            return Err(bad(
                "action_low",
                format!(
                    "bounds have {} and {} values; actions have {ad}",
                    low.len(),
                    high.len()
                ),
            ));
        }
        let (low, high): (Vec<f32>, Vec<f32>) = low
            .iter()
            .zip(&high)
            .map(|(&l, &h)| if h > l { (l, h) } else { (l - 1e-3, l + 1e-3) })
            .unzip();
        let ld = config.latent_dim.unwrap_or(2 * ad);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let net = CvaeNet::new(&mut rng, (od, ad, ld), &config.hidden, &low, &high, device)?
            .with_log_std_clamp(config.log_std_min, config.log_std_max);
        let cond = match direction {
            Direction::Forward => &ds.observations,
            Direction::Backward => &ds.next_observations,
        };
        let all: Vec<usize> = (0..n).collect();
        let normalizer = if config.normalize_states {
            Normalizer::fit(cond, od, &all)
        } else {
            Normalizer::identity(od)
        };
        let mut model = Cvae {
            direction,
            obs_dim: od,
            act_dim: ad,
            latent_dim: ld,
            config: config.clone(),
            action_low: low,
            action_high: high,
            normalizer,
            report: CvaeReport {
                iterations: config.iterations,
                curve: Vec::new(),
            },
            net,
        };
        let s_all = model.normalizer.apply_host(cond, device)?;
        let a_all = Tensor::from_slice(&ds.actions, (n, ad), device)?;
        let mut opt = Adam::new(model.net.vars(), config.learning_rate)?;
        let window = (config.iterations / 20).max(1);
        let (mut rec_sum, mut kl_sum, mut count) = (0.0, 0.0, 0usize);
        let mut bar = cobimo_nn::Progress::new(config.iterations as u64, 0);
        for it in 0..config.iterations {
            bar.draw(it as u64);
            let idx: Vec<u32> = (0..config.batch_size)
                .map(|_| rng.random_range(0..n as u32))
                .collect();
            let idx = Tensor::from_vec(idx, config.batch_size, device)?;
            let s = s_all.index_select(&idx, 0)?;
            let a = a_all.index_select(&idx, 0)?;
            let noise = init::standard_normal(&mut rng, &[config.batch_size, ld], device)?;
            let (rec, kl) = model.net.losses(&s, &a, &noise)?;
            let loss = (&rec + (&kl * config.kl_weight)?)?;
            opt.backward_step(&loss)?;
            let (rec, kl) = (rec.to_scalar::<f32>()?, kl.to_scalar::<f32>()?);
            if !rec.is_finite() || !kl.is_finite() {
                bar.finish();
                return Err(CvaeError::Diverged(format!(
                    "the {} CVAE diverged at step {}: reconstruction {rec}, KL {kl} (a smaller learning_rate?)",
                    direction.as_str(),
                    it + 1
                )));
            }
            rec_sum += rec as f64;
            kl_sum += kl as f64;
            count += 1;
            if (it + 1) % window == 0 || it + 1 == config.iterations {
                bar.suspend(|| {
                    tracing::info!(
                        "{} CVAE step {}/{}: reconstruction {:.4}, KL {:.4}",
                        direction.as_str(),
                        it + 1,
                        config.iterations,
                        rec_sum / count as f64,
                        kl_sum / count as f64
                    )
                });
                model
                    .report
                    .curve
                    .push((it + 1, rec_sum / count as f64, kl_sum / count as f64));
                (rec_sum, kl_sum, count) = (0.0, 0.0, 0);
            }
        }
        bar.finish();
        if let Some((_, rec, kl)) = model.report.curve.last() {
            tracing::info!(
                "{} CVAE: {} iterations, final reconstruction loss {rec:.4}, KL {kl:.4}",
                direction.as_str(),
                config.iterations
            );
        }
        Ok(model)
    }

    /// Actions for `states` (`[B, obs_dim]`, conditioning states: s for forward, s' for
    /// backward): decode z ~ N(0, I) clipped to ±latent_clip, noise from `rng`.
    pub fn sample(&self, states: &[f32], rng: &mut impl Rng) -> Result<Vec<f32>> {
        let od = self.obs_dim;
        if states.is_empty() || !states.len().is_multiple_of(od) {
            return Err(CvaeError::Dims(format!(
                "got {} state values; the CVAE takes rows of {od}-dim states",
                states.len()
            )));
        }
        let rows = states.len() / od;
        let s = self.normalizer.apply_host(states, self.device())?;
        let z = self
            .net
            .clipped_latent(rng, rows, self.config.latent_clip)?;
        Ok(self.net.decode(&s, &z)?.flatten_all()?.to_vec1()?)
    }

    /// The encoder's posterior over z for each (state, action) row: (μ, σ), each
    /// `[B, latent_dim]` flattened.
    pub fn posterior(&self, states: &[f32], actions: &[f32]) -> Result<(Vec<f32>, Vec<f32>)> {
        let rows = self.rows_of(states, actions.len(), self.act_dim, "action")?;
        let s = self.normalizer.apply_host(states, self.device())?;
        let a = Tensor::from_slice(actions, (rows, self.act_dim), self.device())?;
        let (mean, log_std) = self.net.encode(&s, &a)?;
        Ok((
            mean.flatten_all()?.to_vec1()?,
            log_std.exp()?.flatten_all()?.to_vec1()?,
        ))
    }

    /// Actions decoded at the given latents: `states` `[B, obs_dim]`, `z` `[B, latent_dim]`.
    pub fn decode_at(&self, states: &[f32], z: &[f32]) -> Result<Vec<f32>> {
        let rows = self.rows_of(states, z.len(), self.latent_dim, "latent")?;
        let s = self.normalizer.apply_host(states, self.device())?;
        let z = Tensor::from_slice(z, (rows, self.latent_dim), self.device())?;
        Ok(self.net.decode(&s, &z)?.flatten_all()?.to_vec1()?)
    }

    /// Rows of `states`, checked against a paired input of `other_len` values of
    /// `other_dim` each.
    fn rows_of(
        &self,
        states: &[f32],
        other_len: usize,
        other_dim: usize,
        what: &str,
    ) -> Result<usize> {
        let od = self.obs_dim;
        let rows = states.len() / od;
        if states.is_empty() || !states.len().is_multiple_of(od) || other_len != rows * other_dim {
            return Err(CvaeError::Dims(format!(
                "got {} state values and {other_len} {what} values; the CVAE takes rows of \
                 {od}-dim states with {other_dim} {what} values each",
                states.len()
            )));
        }
        Ok(rows)
    }

    /// Reconstruction error of the dataset's own actions through encoder and decoder
    /// (z at the encoder's mean): how well the policy fits the behaviour.
    pub fn reconstruction_mse(&self, states: &[f32], actions: &[f32]) -> Result<f64> {
        let rows = states.len() / self.obs_dim;
        let s = self.normalizer.apply_host(states, self.device())?;
        let a = Tensor::from_slice(actions, (rows, self.act_dim), self.device())?;
        let (z, _) = self.net.encode(&s, &a)?;
        Ok((self.net.decode(&s, &z)? - a)?
            .sqr()?
            .mean_all()?
            .to_scalar::<f32>()? as f64)
    }

    pub fn save(&self, dir: &Path) -> Result<()> {
        let t: BTreeMap<String, Tensor> = self.net.named("").into_iter().collect();
        save_tensors(&t, &dir.join(WEIGHTS_FILE))?;
        let meta = Meta {
            direction: self.direction,
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            latent_dim: self.latent_dim,
            config: self.config.clone(),
            action_low: self.action_low.clone(),
            action_high: self.action_high.clone(),
            normalizer: self.normalizer.clone(),
            report: self.report.clone(),
        };
        save_json(&meta, &dir.join(META_FILE))?;
        Ok(())
    }

    pub fn load(dir: &Path, device: &Device) -> Result<Cvae> {
        let meta: Meta = load_json(&dir.join(META_FILE))?;
        let wpath = dir.join(WEIGHTS_FILE);
        let mut tensors = load_tensors(&wpath, device)?;
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let net = CvaeNet::new(
            &mut rng,
            (meta.obs_dim, meta.act_dim, meta.latent_dim),
            &meta.config.hidden,
            &meta.action_low,
            &meta.action_high,
            device,
        )?
        .with_log_std_clamp(meta.config.log_std_min, meta.config.log_std_max);
        for (name, var) in net.named_vars("") {
            var.set(&take(&mut tensors, &wpath, &name, var.as_tensor().dims())?)?;
        }
        Ok(Cvae {
            direction: meta.direction,
            obs_dim: meta.obs_dim,
            act_dim: meta.act_dim,
            latent_dim: meta.latent_dim,
            config: meta.config,
            action_low: meta.action_low,
            action_high: meta.action_high,
            normalizer: meta.normalizer,
            report: meta.report,
            net,
        })
    }
}
