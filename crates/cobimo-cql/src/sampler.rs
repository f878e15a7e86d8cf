//! Minibatches from D ∪ B without copying the union: uniform over all rows (Algorithm 1 adds
//! B to D), or a fixed fraction of real rows per batch (MOPO/COMBO's `real_ratio`).

use candle_core::{Device, Tensor};
use cobimo_data::Dataset;
use cobimo_nn::Normalizer;
use rand::Rng;

use crate::error::{LearnError, Result};

/// A minibatch as tensors: s `[B, od]`, a `[B, ad]`, r `[B]`, s' `[B, od]`, done `[B]`
/// (1 for terminal), and which rows came from the model buffer.
#[derive(Debug, Clone)]
pub struct Batch {
    pub obs: Tensor,
    pub actions: Tensor,
    pub rewards: Tensor,
    pub next_obs: Tensor,
    pub dones: Tensor,
    /// Per row: true where it came from B, false where from D.
    pub from_model: Vec<bool>,
    /// A second batch, from D alone, for a learner whose actor trains on its own rows
    /// ([`crate::OfflineLearner::actor_batch`]); none for every other learner.
    pub actor: Option<Box<Batch>>,
}

impl Batch {
    /// The share of the batch's rows that came from B.
    pub fn model_fraction(&self) -> f64 {
        let n = self.from_model.len().max(1);
        self.from_model.iter().filter(|&&m| m).count() as f64 / n as f64
    }
}

pub struct UnionSampler<'a> {
    real: &'a Dataset,
    model: Option<&'a Dataset>,
    /// None: uniform over D ∪ B; Some(f): round(f·batch) rows from D, the rest from B.
    real_ratio: Option<f64>,
    device: Device,
}

impl<'a> UnionSampler<'a> {
    pub fn new(
        real: &'a Dataset,
        model: Option<&'a Dataset>,
        real_ratio: Option<f64>,
        device: &Device,
    ) -> Result<Self> {
        if let Some(m) = model
            && (m.obs_dim(), m.act_dim()) != (real.obs_dim(), real.act_dim())
        {
            return Err(LearnError::Dims(format!(
                "the buffer has {}-dim observations and {}-dim actions, the dataset {} and {}",
                m.obs_dim(),
                m.act_dim(),
                real.obs_dim(),
                real.act_dim()
            )));
        }
        if real.is_empty() {
            return Err(LearnError::Dims("the dataset is empty".into()));
        }
        if let Some(f) = real_ratio
            && !(0.0..=1.0).contains(&f)
        {
            return Err(LearnError::Config {
                field: "real_ratio".into(),
                what: format!("must be in [0, 1], got {f}"),
            });
        }
        Ok(UnionSampler {
            real,
            model: model.filter(|m| !m.is_empty()),
            real_ratio,
            device: device.clone(),
        })
    }

    pub fn obs_dim(&self) -> usize {
        self.real.obs_dim()
    }
    pub fn act_dim(&self) -> usize {
        self.real.act_dim()
    }
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The mean and std (+ 1e-3, TD3+BC's and CORL's ε) of every state of D ∪ B, in f64:
    /// the state standardisation of TD3+BC and IQL, fitted on what they train on.
    pub fn state_norm(&self) -> Normalizer {
        let od = self.obs_dim();
        let parts: Vec<&Dataset> = std::iter::once(self.real).chain(self.model).collect();
        let n: f64 = parts.iter().map(|d| d.len() as f64).sum();
        let mut mean = vec![0f64; od];
        for d in &parts {
            for row in d.observations.chunks_exact(od) {
                mean.iter_mut().zip(row).for_each(|(m, x)| *m += *x as f64);
            }
        }
        mean.iter_mut().for_each(|m| *m /= n);
        let mut var = vec![0f64; od];
        for d in &parts {
            for row in d.observations.chunks_exact(od) {
                for j in 0..od {
                    var[j] += (row[j] as f64 - mean[j]).powi(2);
                }
            }
        }
        Normalizer {
            mean: mean.iter().map(|m| *m as f32).collect(),
            std: var.iter().map(|v| ((v / n).sqrt() + 1e-3) as f32).collect(),
        }
    }

    /// The same D with `model` as B, `real_ratio` of each batch from D.
    pub fn with_model<'b>(&self, model: &'b Dataset, real_ratio: f64) -> Result<UnionSampler<'b>>
    where
        'a: 'b,
    {
        UnionSampler::new(self.real, Some(model), Some(real_ratio), &self.device)
    }

    /// Draws `n` rows with replacement.
    pub fn sample(&self, n: usize, rng: &mut impl Rng) -> Result<Batch> {
        let (nr, nm) = (self.real.len(), self.model.map_or(0, |m| m.len()));
        let picks: Vec<(bool, usize)> = match (self.model, self.real_ratio) {
            (None, _) => (0..n).map(|_| (false, rng.random_range(0..nr))).collect(),
            (Some(_), None) => (0..n)
                .map(|_| {
                    let i = rng.random_range(0..nr + nm);
                    if i < nr { (false, i) } else { (true, i - nr) }
                })
                .collect(),
            (Some(_), Some(f)) => {
                let k = real_rows(f, n);
                (0..n)
                    .map(|j| {
                        if j < k {
                            (false, rng.random_range(0..nr))
                        } else {
                            (true, rng.random_range(0..nm))
                        }
                    })
                    .collect()
            }
        };
        self.gather(picks)
    }

    /// Draws `n` rows of D alone with replacement, whatever the mix.
    pub fn sample_data(&self, n: usize, rng: &mut impl Rng) -> Result<Batch> {
        let nr = self.real.len();
        self.gather((0..n).map(|_| (false, rng.random_range(0..nr))).collect())
    }

    /// The batch of the picked rows, each (from B, its index there).
    fn gather(&self, picks: Vec<(bool, usize)>) -> Result<Batch> {
        let n = picks.len();
        let (od, ad) = (self.obs_dim(), self.act_dim());
        let (mut s, mut a, mut r, mut s2, mut d) = (
            Vec::with_capacity(n * od),
            Vec::with_capacity(n * ad),
            Vec::with_capacity(n),
            Vec::with_capacity(n * od),
            Vec::with_capacity(n),
        );
        let mut from_model = Vec::with_capacity(n);
        for (is_model, i) in picks {
            let src = if is_model {
                self.model.expect("model rows only with a buffer")
            } else {
                self.real
            };
            from_model.push(is_model);
            s.extend_from_slice(src.observation(i));
            a.extend_from_slice(src.action(i));
            r.push(src.rewards[i]);
            s2.extend_from_slice(src.next_observation(i));
            d.push(src.terminals[i] as u8 as f32);
        }
        let dev = &self.device;
        Ok(Batch {
            obs: Tensor::from_vec(s, (n, od), dev)?,
            actions: Tensor::from_vec(a, (n, ad), dev)?,
            rewards: Tensor::from_vec(r, n, dev)?,
            next_obs: Tensor::from_vec(s2, (n, od), dev)?,
            dones: Tensor::from_vec(d, n, dev)?,
            from_model,
            actor: None,
        })
    }
}

/// The real rows of an `n`-row batch at a fixed real ratio: round(f·n), the batch's first.
pub(crate) fn real_rows(real_ratio: f64, n: usize) -> usize {
    (real_ratio * n as f64).round() as usize
}
