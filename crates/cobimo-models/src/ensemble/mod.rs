//! The Gaussian ensemble: E members of `[state, action] → (mean, log-variance)` of
//! `[Δstate, reward]`, trained together as one batched network.
//!
//! Here: the model and its predictions; `train.rs` the training loop; `nll.rs` the loss
//! head's gradient; `io.rs` saving and loading.

mod io;
mod nll;
mod train;

pub use io::{META_FILE, WEIGHTS_FILE};

use candle_core::{D, DType, Device, Tensor, Var};
use cobimo_data::Dataset;
use cobimo_nn::{Activation, EnsembleMlp, Normalizer, softplus};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::config::EnsembleConfig;
use crate::error::{ModelError, Result};
use cobimo_data::Direction;

/// One epoch of training, for the curve saved with the model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    pub epoch: usize,
    /// Mean minibatch loss (NLL terms, bound penalty and weight decay).
    pub train_loss: f64,
    /// Gaussian NLL on the holdout split, averaged over members (without the log 2π term).
    pub holdout_nll: f64,
    /// Mean squared error of each member's mean on the holdout split.
    pub holdout_mse: Vec<f64>,
}

/// What training reports, saved in `model.json` and the artifact's metrics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainReport {
    pub train_rows: usize,
    pub holdout_rows: usize,
    pub epochs: usize,
    pub curve: Vec<EpochRecord>,
    /// The paper's model error (eq. 38/39) of each member on the holdout split: mean of
    /// ‖ŝ − s‖² with ŝ sampled from the member.
    pub model_error: Vec<f64>,
    /// Each member's best holdout MSE (the weights it keeps).
    pub best_holdout_mse: Vec<f64>,
}

/// Means and variances of every member, in the data's units: the state part is the
/// predicted other state (s' for forward, s for backward), not the difference.
#[derive(Debug, Clone)]
pub struct Prediction {
    pub members: usize,
    pub rows: usize,
    /// `[E, B, obs_dim + 1]`: state then reward.
    pub mean: Vec<f32>,
    /// `[E, B, obs_dim + 1]`
    pub var: Vec<f32>,
}

/// One sampled transition per row, from a random elite.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// `[B, obs_dim]`: s' (forward) or s (backward).
    pub states: Vec<f32>,
    pub rewards: Vec<f32>,
    /// Which member made each row.
    pub members: Vec<usize>,
}

pub struct Ensemble {
    pub direction: Direction,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub config: EnsembleConfig,
    pub normalizer: Normalizer,
    /// Indices of the K members of least model error, best first.
    pub elites: Vec<usize>,
    pub report: TrainReport,
    net: EnsembleMlp,
    max_logvar: Var,
    min_logvar: Var,
}

impl std::fmt::Debug for Ensemble {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ensemble")
            .field("direction", &self.direction)
            .field("obs_dim", &self.obs_dim)
            .field("act_dim", &self.act_dim)
            .field("elites", &self.elites)
            .finish()
    }
}

impl Ensemble {
    fn out_dim(&self) -> usize {
        self.obs_dim + 1
    }

    fn device(&self) -> &Device {
        self.max_logvar.as_tensor().device()
    }

    /// Mean and bounded log-variance, `[E, B, out]` each, from standardised inputs
    /// `[E, B, in]`. The bounds are soft: max − softplus(max − x), then
    /// min + softplus(x − min) (MBPO), so the log-variance stays strictly inside them.
    fn forward(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        self.head(self.net.forward(x)?)
    }

    /// The network output split into mean and soft-bounded log-variance.
    fn head(&self, h: Tensor) -> Result<(Tensor, Tensor)> {
        let out = self.out_dim();
        let mean = h.narrow(D::Minus1, 0, out)?;
        let raw = h.narrow(D::Minus1, out, out)?;
        let max = self.max_logvar.as_tensor();
        let min = self.min_logvar.as_tensor();
        let lv = max.broadcast_sub(&softplus(&max.broadcast_sub(&raw)?)?)?;
        let lv = min.broadcast_add(&softplus(&lv.broadcast_sub(min)?)?)?;
        Ok((mean, lv))
    }

    /// An untrained ensemble with seeded initial weights and identity normaliser (for
    /// benchmarks and tests; [`Ensemble::train`] is the usual way to make one).
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        direction: Direction,
        config: &EnsembleConfig,
        seed: u64,
        device: &Device,
    ) -> Result<Ensemble> {
        config.check()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut m = Self::new_untrained((obs_dim, act_dim), direction, config, &mut rng, device)?;
        m.elites = (0..config.elites).collect();
        Ok(m)
    }

    /// Every trained parameter: layer weights and biases, then the log-variance bounds.
    pub fn vars(&self) -> Vec<Var> {
        let mut vars = self.net.vars();
        vars.push(self.max_logvar.clone());
        vars.push(self.min_logvar.clone());
        vars
    }

    fn new_untrained(
        ds_dims: (usize, usize),
        direction: Direction,
        config: &EnsembleConfig,
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Result<Ensemble> {
        let (od, ad) = ds_dims;
        let out = od + 1;
        let mut sizes = vec![od + ad];
        sizes.extend(&config.hidden);
        sizes.push(2 * out);
        let net = EnsembleMlp::new(rng, config.members, &sizes, Activation::Swish, device)?;
        let max_logvar =
            Var::from_tensor(&Tensor::full(config.max_logvar_init, (1, out), device)?)?;
        let min_logvar =
            Var::from_tensor(&Tensor::full(config.min_logvar_init, (1, out), device)?)?;
        Ok(Ensemble {
            direction,
            obs_dim: od,
            act_dim: ad,
            config: config.clone(),
            normalizer: Normalizer::identity(od + ad),
            elites: Vec::new(),
            report: TrainReport {
                train_rows: 0,
                holdout_rows: 0,
                epochs: 0,
                curve: Vec::new(),
                model_error: Vec::new(),
                best_holdout_mse: Vec::new(),
            },
            net,
            max_logvar,
            min_logvar,
        })
    }

    /// Checks that a batch of `rows` conditioning states and actions fits the model.
    fn check(&self, states: &[f32], actions: &[f32]) -> Result<usize> {
        let (od, ad) = (self.obs_dim, self.act_dim);
        if !states.len().is_multiple_of(od)
            || !actions.len().is_multiple_of(ad)
            || states.len() / od != actions.len() / ad
        {
            return Err(ModelError::Dims(format!(
                "got {} state values and {} action values; the model takes rows of {od}-dim states and {ad}-dim actions",
                states.len(),
                actions.len()
            )));
        }
        Ok(states.len() / od)
    }

    /// Fails with a clear message when a dataset's dimensions differ from the model's.
    pub fn check_dataset(&self, ds: &Dataset) -> Result<()> {
        if (ds.obs_dim(), ds.act_dim()) != (self.obs_dim, self.act_dim) {
            return Err(ModelError::Dims(format!(
                "dataset has {}-dim observations and {}-dim actions, the model was trained on {} and {}",
                ds.obs_dim(),
                ds.act_dim(),
                self.obs_dim,
                self.act_dim
            )));
        }
        Ok(())
    }

    /// Raw member outputs for conditioning states and actions: `[E, B, out]` mean (state
    /// part in the data's units) and log-variance tensors.
    pub fn predict_tensors(&self, states: &[f32], actions: &[f32]) -> Result<(Tensor, Tensor)> {
        let rows = self.check(states, actions)?;
        let (od, ad) = (self.obs_dim, self.act_dim);
        let mut x = Vec::with_capacity(rows * (od + ad));
        for i in 0..rows {
            x.extend_from_slice(&states[i * od..(i + 1) * od]);
            x.extend_from_slice(&actions[i * ad..(i + 1) * ad]);
        }
        let xt = self.normalizer.apply_host(&x, self.device())?;
        let (mean, lv) = self.forward(&self.broadcast_members(&xt)?)?;
        // Add the conditioning state back to the Δstate part; the reward passes through.
        let s = Tensor::from_slice(states, (rows, od), self.device())?;
        let pad = Tensor::zeros((rows, 1), DType::F32, self.device())?;
        let base = Tensor::cat(&[&s, &pad], 1)?;
        Ok((mean.broadcast_add(&base)?, lv))
    }

    /// Means and variances of all members (`[E, B, obs_dim + 1]`).
    pub fn predict(&self, states: &[f32], actions: &[f32]) -> Result<Prediction> {
        let rows = self.check(states, actions)?;
        let (mean, lv) = self.predict_tensors(states, actions)?;
        Ok(Prediction {
            members: self.config.members,
            rows,
            mean: mean.flatten_all()?.to_vec1()?,
            var: lv.exp()?.flatten_all()?.to_vec1()?,
        })
    }

    /// Samples one transition per row from a uniformly chosen elite (paper §C.1: "we
    /// randomly pick one from the elite models"; per row, as MBPO), with noise from `rng`.
    /// Only the chosen member runs for a row: rows are grouped by elite into one padded
    /// `[K, M, in]` batch, so the cost is one member's, not the ensemble's.
    pub fn sample(&self, states: &[f32], actions: &[f32], rng: &mut impl Rng) -> Result<Sample> {
        let b = self.check(states, actions)?;
        let (od, ad, out) = (self.obs_dim, self.act_dim, self.out_dim());
        let din = od + ad;
        let k = self.elites.len();
        let slot: Vec<usize> = (0..b).map(|_| rng.random_range(0..k)).collect();
        let mut groups: Vec<Vec<usize>> = vec![Vec::new(); k];
        for (r, &j) in slot.iter().enumerate() {
            groups[j].push(r);
        }
        let m = groups.iter().map(Vec::len).max().unwrap_or(0).max(1);
        // [K, M, in], standardised, zero-padded.
        let mut x = vec![0f32; k * m * din];
        for (j, rows) in groups.iter().enumerate() {
            for (p, &r) in rows.iter().enumerate() {
                let dst = &mut x[(j * m + p) * din..(j * m + p + 1) * din];
                let src = states[r * od..(r + 1) * od]
                    .iter()
                    .chain(&actions[r * ad..(r + 1) * ad]);
                for ((d, v), (mu, sd)) in dst
                    .iter_mut()
                    .zip(src)
                    .zip(self.normalizer.mean.iter().zip(&self.normalizer.std))
                {
                    *d = (v - mu) / sd;
                }
            }
        }
        let xt = Tensor::from_vec(x, (k, m, din), self.device())?;
        let idx: Vec<u32> = self.elites.iter().map(|&e| e as u32).collect();
        let idx = Tensor::from_vec(idx, k, self.device())?;
        let (mean, lv) = self.head(self.net.forward_members(&xt, &idx)?)?;
        let mean: Vec<f32> = mean.flatten_all()?.to_vec1()?;
        let std: Vec<f32> = (lv * 0.5)?.exp()?.flatten_all()?.to_vec1()?;
        let mut sample = Sample {
            states: vec![0.0; b * od],
            rewards: vec![0.0; b],
            members: vec![0; b],
        };
        let mut pos = vec![0usize; k];
        let normal = rand_distr::StandardNormal;
        for r in 0..b {
            let j = slot[r];
            let at = (j * m + pos[j]) * out;
            pos[j] += 1;
            for d in 0..out {
                let z: f32 = rand_distr::Distribution::sample(&normal, rng);
                let v = mean[at + d] + std[at + d] * z;
                if d < od {
                    sample.states[r * od + d] = states[r * od + d] + v;
                } else {
                    sample.rewards[r] = v;
                }
            }
            sample.members[r] = self.elites[j];
        }
        Ok(sample)
    }

    /// The learned log-variance bounds `[out]` each (min, max).
    pub fn logvar_bounds(&self) -> Result<(Vec<f32>, Vec<f32>)> {
        Ok((
            self.min_logvar.as_tensor().flatten_all()?.to_vec1()?,
            self.max_logvar.as_tensor().flatten_all()?.to_vec1()?,
        ))
    }
}
