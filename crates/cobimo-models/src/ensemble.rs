//! The Gaussian ensemble: E members of `[state, action] → (mean, log-variance)` of
//! `[Δstate, reward]`, trained together as one batched network.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{D, DType, Device, Tensor, Var};
use cobimo_data::Dataset;
use cobimo_nn::host_mlp::{HostLayer, HostNet, Tape, on_pool, with_host_slices};
use cobimo_nn::io::{load_json, load_tensors, save_json, save_tensors, take};
use cobimo_nn::{Activation, Adam, EnsembleMlp, Normalizer, init, softplus};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::config::{Direction, EnsembleConfig};
use crate::error::{ModelError, Result};

pub const WEIGHTS_FILE: &str = "model.safetensors";
pub const META_FILE: &str = "model.json";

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

#[derive(Debug, Serialize, Deserialize)]
struct Meta {
    direction: Direction,
    obs_dim: usize,
    act_dim: usize,
    config: EnsembleConfig,
    normalizer: Normalizer,
    elites: Vec<usize>,
    report: TrainReport,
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

/// The (condition, other) states of a dataset for a direction.
fn sides(ds: &Dataset, direction: Direction) -> (&[f32], &[f32]) {
    match direction {
        Direction::Forward => (&ds.observations, &ds.next_observations),
        Direction::Backward => (&ds.next_observations, &ds.observations),
    }
}

/// Row-major `[N, od + ad]` inputs and `[N, od + 1]` targets (Δstate, reward).
fn inputs_targets(ds: &Dataset, direction: Direction) -> (Vec<f32>, Vec<f32>) {
    let (od, ad) = (ds.obs_dim(), ds.act_dim());
    let (cond, other) = sides(ds, direction);
    let mut x = Vec::with_capacity(ds.len() * (od + ad));
    let mut y = Vec::with_capacity(ds.len() * (od + 1));
    for i in 0..ds.len() {
        x.extend_from_slice(&cond[i * od..(i + 1) * od]);
        x.extend_from_slice(&ds.actions[i * ad..(i + 1) * ad]);
        y.extend((0..od).map(|j| other[i * od + j] - cond[i * od + j]));
        y.push(ds.rewards[i]);
    }
    (x, y)
}

fn gather_rows(values: &[f32], width: usize, rows: &[usize]) -> Vec<f32> {
    rows.iter()
        .flat_map(|&r| values[r * width..(r + 1) * width].iter().copied())
        .collect()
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
        config.validate()?;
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

    /// Trains an ensemble on `ds` (Algorithm 2 with MBPO's procedure): a seeded split into
    /// training and holdout rows, inputs standardised with training statistics, a bootstrap
    /// resample per member, minibatches of every member in one batched step, early stopping
    /// on holdout MSE with each member keeping its best weights, then the K elites of least
    /// model error (eq. 38/39). All randomness comes from `seed`.
    pub fn train(
        ds: &Dataset,
        direction: Direction,
        config: &EnsembleConfig,
        seed: u64,
        device: &Device,
    ) -> Result<Ensemble> {
        config.validate()?;
        let n = ds.len();
        if n < 2 {
            return Err(ModelError::Dims(format!(
                "dataset has {n} rows; training needs at least 2"
            )));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (od, ad) = (ds.obs_dim(), ds.act_dim());
        let mut model = Ensemble::new_untrained((od, ad), direction, config, &mut rng, device)?;
        let (e, din, out) = (config.members, od + ad, od + 1);

        let (x, y) = inputs_targets(ds, direction);
        let mut perm: Vec<usize> = (0..n).collect();
        perm.shuffle(&mut rng);
        let n_hold = ((n as f64 * config.holdout_ratio).round() as usize)
            .clamp(1, config.max_holdout.max(1))
            .min(n - 1);
        let (hold, train) = perm.split_at(n_hold);
        let n_train = train.len();
        model.normalizer = Normalizer::fit(&x, din, train);
        let x_train = model
            .normalizer
            .apply_host(&gather_rows(&x, din, train), device)?;
        let y_train = Tensor::from_vec(gather_rows(&y, out, train), (n_train, out), device)?;
        let x_hold = model
            .normalizer
            .apply_host(&gather_rows(&x, din, hold), device)?;
        let y_hold = Tensor::from_vec(gather_rows(&y, out, hold), (n_hold, out), device)?;

        // Bootstrap: each member draws its training rows with replacement.
        let mut boot: Vec<Vec<u32>> = (0..e)
            .map(|_| {
                (0..n_train)
                    .map(|_| rng.random_range(0..n_train as u32))
                    .collect()
            })
            .collect();

        let mut opt = Adam::new(model.vars(), config.learning_rate)?;
        let mut tape = Tape::default();

        let mut best = vec![f64::INFINITY; e];
        let mut snapshot: Vec<Vec<f32>> = model
            .net
            .layers
            .iter()
            .flat_map(|l| [l.weight.as_tensor(), l.bias.as_tensor()])
            .map(|t| t.flatten_all().and_then(|t| t.to_vec1::<f32>()))
            .collect::<candle_core::Result<_>>()?;
        let mut since_update = 0usize;
        let bs = config.batch_size.min(n_train);
        let batches = n_train.div_ceil(bs);
        let mut epoch = 0usize;
        // A bar where the epochs are capped; early stopping alone has no known end.
        let mut bar = config
            .max_epochs
            .map(|m| cobimo_nn::Progress::new(m as u64, 0));
        loop {
            if config.max_epochs.is_some_and(|m| epoch >= m) {
                break;
            }
            for b in boot.iter_mut() {
                b.shuffle(&mut rng);
            }
            let mut loss_sum = 0.0;
            for k in 0..batches {
                let lo = k * bs;
                let hi = ((k + 1) * bs).min(n_train);
                let idx: Vec<u32> = boot
                    .iter()
                    .flat_map(|b| b[lo..hi].iter().copied())
                    .collect();
                let idx = Tensor::from_vec(idx, e * (hi - lo), device)?;
                let xb = x_train.index_select(&idx, 0)?.reshape((e, hi - lo, din))?;
                let yb = y_train.index_select(&idx, 0)?.reshape((e, hi - lo, out))?;
                loss_sum += model.train_step(&xb, &yb, &mut opt, &mut tape)? as f64;
            }
            let (mse, nll) = model.holdout(&x_hold, &y_hold)?;
            // MBPO's _save_best: a member whose holdout MSE improved by more than the
            // threshold (relative) keeps these weights.
            let mut updated = false;
            let current: Vec<Vec<f32>> = model.host_weights()?;
            for i in 0..e {
                let improvement = if best[i].is_finite() {
                    (best[i] - mse[i]) / best[i]
                } else {
                    f64::INFINITY
                };
                if improvement > config.improvement_threshold {
                    best[i] = mse[i];
                    model.copy_member(&current, &mut snapshot, i);
                    updated = true;
                }
            }
            since_update = if updated { 0 } else { since_update + 1 };
            model.report.curve.push(EpochRecord {
                epoch,
                train_loss: loss_sum / batches as f64,
                holdout_nll: nll,
                holdout_mse: mse.clone(),
            });
            // The periodic line of a long stage (the paper trains to early stopping).
            if let Some(b) = bar.as_mut() {
                b.clear();
            }
            tracing::info!(
                "{} ensemble epoch {}: train loss {:.4}, holdout nll {nll:.4}, best member mse {:.5}, {since_update} epochs without improvement",
                direction.as_str(),
                epoch + 1,
                loss_sum / batches as f64,
                mse.iter().copied().fold(f64::INFINITY, f64::min)
            );
            epoch += 1;
            if let Some(b) = bar.as_mut() {
                b.draw(epoch as u64);
            }
            if since_update > config.early_stop_epochs {
                break;
            }
        }
        model.set_host_weights(&snapshot)?;
        model.report.train_rows = n_train;
        model.report.holdout_rows = n_hold;
        if let Some(b) = &bar {
            b.finish();
        }
        model.report.epochs = epoch;
        model.report.best_holdout_mse = best;
        // Elites: least model error of sampled predictions (eq. 38/39) on the holdout split.
        let errors = model.model_error(&x_hold, &y_hold, &mut rng)?;
        let mut order: Vec<usize> = (0..e).collect();
        order.sort_by(|&a, &b| errors[a].total_cmp(&errors[b]).then(a.cmp(&b)));
        model.elites = order[..config.elites].to_vec();
        model.report.model_error = errors;
        tracing::info!(
            "{} ensemble: {epoch} epochs on {n_train} rows, elites {:?}",
            direction.as_str(),
            model.elites
        );
        Ok(model)
    }

    /// MBPO's training loss, summed over members: mean((μ − y)² e^{−log σ²}) + mean(log σ²),
    /// plus the bound penalty and per-layer L2 weight decay (w²/2 summed). `x` are
    /// standardised inputs `[E, B, in]`, `y` targets `[E, B, obs_dim + 1]`.
    pub fn loss(&self, x: &Tensor, y: &Tensor) -> Result<Tensor> {
        let (mean, lv) = self.forward(x)?;
        let inv_var = lv.neg()?.exp()?;
        let fit = ((mean - y)?.sqr()? * inv_var)?
            .mean(D::Minus1)?
            .mean(D::Minus1)?;
        let spread = lv.mean(D::Minus1)?.mean(D::Minus1)?;
        let mut loss = (fit + spread)?.sum_all()?;
        let bound =
            (self.max_logvar.as_tensor().sum_all()? - self.min_logvar.as_tensor().sum_all()?)?;
        loss = (loss + (bound * self.config.logvar_bound_weight)?)?;
        for (layer, &wd) in self.net.layers.iter().zip(&self.config.weight_decay) {
            loss = (loss + (layer.weight.as_tensor().sqr()?.sum_all()? * (0.5 * wd))?)?;
        }
        Ok(loss)
    }

    /// One Adam step on a minibatch (`x` standardised `[E, B, in]`, `y` `[E, B, out]`);
    /// returns [`Ensemble::loss`]'s value. On the CPU the network runs as one host pass
    /// ([`cobimo_nn::host_mlp`]) with the loss head differentiated by hand below and the
    /// weight decay folded into Adam's pass; elsewhere (or with `COBIMO_UNFUSED`) through
    /// autograd of [`Ensemble::loss`]. The two agree to float rounding (`tests/ensemble.rs`).
    pub fn train_step(
        &self,
        x: &Tensor,
        y: &Tensor,
        opt: &mut Adam,
        tape: &mut Tape,
    ) -> Result<f32> {
        let host = on_pool(|| -> Result<_> {
            let Some((nll, grads)) = self.host_nll_and_grads(x, y, tape)? else {
                return Ok(None);
            };
            let decay = self.decay_per_var();
            let squares = opt.apply_host_grads(grads, &decay)?;
            Ok(Some((nll, squares, decay)))
        })?;
        if let Some((nll, squares, decay)) = host {
            let l2: f64 = squares
                .iter()
                .zip(&decay)
                .map(|(s, &d)| 0.5 * d as f64 * s)
                .sum();
            return Ok((nll + l2) as f32);
        }
        let loss = self.loss(x, y)?;
        let value = loss.to_scalar::<f32>()?;
        opt.backward_step(&loss)?;
        Ok(value)
    }

    /// The L2 coefficient of each parameter of [`Ensemble::vars`]: the layer's on weights,
    /// none on biases and bounds.
    fn decay_per_var(&self) -> Vec<f32> {
        let mut d: Vec<f32> = self
            .config
            .weight_decay
            .iter()
            .flat_map(|&wd| [wd as f32, 0.0])
            .collect();
        d.extend([0.0, 0.0]);
        d
    }

    /// [`Ensemble::loss`] and its gradient for every parameter of [`Ensemble::vars`], in
    /// that order, on host buffers; `None` where the tensors are not CPU f32.
    pub fn host_loss_and_grads(
        &self,
        x: &Tensor,
        y: &Tensor,
        tape: &mut Tape,
    ) -> Result<Option<(f32, Vec<Tensor>)>> {
        let Some((mut loss, mut grads)) = self.host_nll_and_grads(x, y, tape)? else {
            return Ok(None);
        };
        let vars = self.vars();
        for ((g, var), d) in grads.iter_mut().zip(&vars).zip(self.decay_per_var()) {
            let w: Vec<f32> = var.as_tensor().flatten_all()?.to_vec1()?;
            loss += 0.5 * d as f64 * w.iter().map(|&v| (v as f64) * (v as f64)).sum::<f64>();
            g.iter_mut().zip(&w).for_each(|(g, &v)| *g += d * v);
        }
        let grads = grads
            .into_iter()
            .zip(&vars)
            .map(|(g, v)| Tensor::from_vec(g, v.as_tensor().shape(), self.device()))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Some((loss as f32, grads)))
    }

    /// The loss without weight decay, and its host gradients in [`Ensemble::vars`]' order.
    fn host_nll_and_grads(
        &self,
        x: &Tensor,
        y: &Tensor,
        tape: &mut Tape,
    ) -> Result<Option<(f64, Vec<Vec<f32>>)>> {
        let (e, b, din) = x.dims3()?;
        let out = self.out_dim();
        if y.dims() != [e, b, out] || e != self.config.members {
            return Err(ModelError::Dims(format!(
                "training batch x {:?}, y {:?} for {} members of {din} → {out}",
                x.dims(),
                y.dims(),
                self.config.members
            )));
        }
        let mut tensors: Vec<&Tensor> = vec![
            x,
            y,
            self.max_logvar.as_tensor(),
            self.min_logvar.as_tensor(),
        ];
        for l in &self.net.layers {
            tensors.push(l.weight.as_tensor());
            tensors.push(l.bias.as_tensor());
        }
        let sizes: Vec<usize> = std::iter::once(din)
            .chain(self.config.hidden.iter().copied())
            .chain(std::iter::once(2 * out))
            .collect();
        let bound = self.config.logvar_bound_weight;
        Ok(with_host_slices(&tensors, |s| {
            let (xs, ys, max, min) = (s[0], s[1], s[2], s[3]);
            let depth = sizes.len() - 1;
            let layers = (0..depth)
                .map(|l| {
                    let (w, bias) = (s[4 + 2 * l], s[5 + 2 * l]);
                    let (wn, bn) = (w.len() / e, bias.len() / e);
                    HostLayer {
                        weight: w.chunks_exact(wn).collect(),
                        bias: bias.chunks_exact(bn).collect(),
                    }
                })
                .collect();
            let net = HostNet {
                sizes: sizes.clone(),
                members: e,
                act: self.net.activation,
                layers,
            };
            let (grads, partials) = net.train_pass(xs, b, false, tape, TRAIN_BLOCK_ROWS, |blk| {
                let rows = blk.output.len() / (2 * out);
                let at = (blk.member * b + blk.first_row) * out;
                gaussian_nll_block(
                    blk.output,
                    &ys[at..at + rows * out],
                    blk.grad,
                    max,
                    min,
                    b,
                    out,
                )
            });
            // The blocks' partial sums, added in order.
            let (mut grad_max, mut grad_min) = (vec![0f32; out], vec![0f32; out]);
            let mut nll = 0f64;
            for (l, dmax, dmin) in partials.into_iter().flatten() {
                nll += l;
                grad_max.iter_mut().zip(dmax).for_each(|(a, v)| *a += v);
                grad_min.iter_mut().zip(dmin).for_each(|(a, v)| *a += v);
            }
            let nll = nll * (1.0 / (b * out) as f32) as f64;
            // The bound penalty w·(Σ max − Σ min).
            let bound_sum: f64 = max
                .iter()
                .zip(min)
                .map(|(&a, &b)| a as f64 - b as f64)
                .sum();
            let loss = nll + bound * bound_sum;
            let mut all = Vec::with_capacity(2 * depth + 2);
            for (dw, db) in grads.weight.into_iter().zip(grads.bias) {
                all.push(dw);
                all.push(db);
            }
            let w = bound as f32;
            all.push(grad_max.iter().map(|g| g + w).collect());
            all.push(grad_min.iter().map(|g| g - w).collect());
            (loss, all)
        }))
    }

    fn broadcast_members(&self, x: &Tensor) -> Result<Tensor> {
        let e = self.config.members;
        Ok(x.unsqueeze(0)?.repeat((e, 1, 1))?)
    }

    /// Per-member holdout MSE of the means, and the mean holdout NLL.
    fn holdout(&self, x: &Tensor, y: &Tensor) -> Result<(Vec<f64>, f64)> {
        let (mean, lv) = self.forward(&self.broadcast_members(x)?)?;
        let err = (mean - y.unsqueeze(0)?.broadcast_as(lv.shape())?)?.sqr()?;
        let mse: Vec<f32> = err.mean(D::Minus1)?.mean(D::Minus1)?.to_vec1()?;
        let nll = ((err * lv.neg()?.exp()?)? + &lv)?
            .mean_all()?
            .to_scalar::<f32>()? as f64;
        Ok((mse.into_iter().map(|v| v as f64).collect(), nll))
    }

    /// Eq. 38/39 on standardised inputs `x` and targets `y`: for each member, the mean over
    /// rows of ‖ŝ − s‖² with ŝ drawn from its Gaussian (state part only).
    fn model_error(&self, x: &Tensor, y: &Tensor, rng: &mut ChaCha8Rng) -> Result<Vec<f64>> {
        let (mean, lv) = self.forward(&self.broadcast_members(x)?)?;
        let od = self.obs_dim;
        let noise = init::standard_normal(rng, mean.dims(), self.device())?;
        let sample = (&mean + ((lv * 0.5)?.exp()? * noise)?)?;
        let diff = sample
            .narrow(D::Minus1, 0, od)?
            .broadcast_sub(&y.narrow(D::Minus1, 0, od)?.unsqueeze(0)?)?;
        let err: Vec<f32> = diff.sqr()?.sum(D::Minus1)?.mean(D::Minus1)?.to_vec1()?;
        Ok(err.into_iter().map(|v| v as f64).collect())
    }

    fn host_weights(&self) -> Result<Vec<Vec<f32>>> {
        let mut out = Vec::new();
        for l in &self.net.layers {
            out.push(l.weight.as_tensor().flatten_all()?.to_vec1()?);
            out.push(l.bias.as_tensor().flatten_all()?.to_vec1()?);
        }
        Ok(out)
    }

    /// Copies member `i`'s block of every parameter from `from` into `to` (host copies of
    /// the stacked `[E, …]` tensors).
    fn copy_member(&self, from: &[Vec<f32>], to: &mut [Vec<f32>], i: usize) {
        let e = self.config.members;
        for (src, dst) in from.iter().zip(to.iter_mut()) {
            let per = src.len() / e;
            dst[i * per..(i + 1) * per].copy_from_slice(&src[i * per..(i + 1) * per]);
        }
    }

    fn set_host_weights(&self, w: &[Vec<f32>]) -> Result<()> {
        for (k, l) in self.net.layers.iter().enumerate() {
            l.weight.set(&Tensor::from_slice(
                &w[2 * k],
                l.weight.as_tensor().dims(),
                self.device(),
            )?)?;
            l.bias.set(&Tensor::from_slice(
                &w[2 * k + 1],
                l.bias.as_tensor().dims(),
                self.device(),
            )?)?;
        }
        Ok(())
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

    /// Writes `model.safetensors` (stacked `[E, in, out]` weights as `layers.K.weight`,
    /// `layers.K.bias`, `max_logvar`, `min_logvar`) and `model.json` (config, normaliser,
    /// elites, training report) into `dir`.
    pub fn save(&self, dir: &Path) -> Result<()> {
        let mut t = BTreeMap::new();
        for (k, l) in self.net.layers.iter().enumerate() {
            t.insert(format!("layers.{k}.weight"), l.weight.as_tensor().clone());
            t.insert(format!("layers.{k}.bias"), l.bias.as_tensor().clone());
        }
        t.insert("max_logvar".into(), self.max_logvar.as_tensor().clone());
        t.insert("min_logvar".into(), self.min_logvar.as_tensor().clone());
        save_tensors(&t, &dir.join(WEIGHTS_FILE))?;
        let meta = Meta {
            direction: self.direction,
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            config: self.config.clone(),
            normalizer: self.normalizer.clone(),
            elites: self.elites.clone(),
            report: self.report.clone(),
        };
        save_json(&meta, &dir.join(META_FILE))?;
        Ok(())
    }

    /// Reads what [`Ensemble::save`] wrote, checking every tensor's shape.
    pub fn load(dir: &Path, device: &Device) -> Result<Ensemble> {
        let meta: Meta = load_json(&dir.join(META_FILE))?;
        let wpath = dir.join(WEIGHTS_FILE);
        let mut tensors = load_tensors(&wpath, device)?;
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let model = Ensemble::new_untrained(
            (meta.obs_dim, meta.act_dim),
            meta.direction,
            &meta.config,
            &mut rng,
            device,
        )?;
        for (k, l) in model.net.layers.iter().enumerate() {
            l.weight.set(&take(
                &mut tensors,
                &wpath,
                &format!("layers.{k}.weight"),
                l.weight.as_tensor().dims(),
            )?)?;
            l.bias.set(&take(
                &mut tensors,
                &wpath,
                &format!("layers.{k}.bias"),
                l.bias.as_tensor().dims(),
            )?)?;
        }
        let out = meta.obs_dim + 1;
        model
            .max_logvar
            .set(&take(&mut tensors, &wpath, "max_logvar", &[1, out])?)?;
        model
            .min_logvar
            .set(&take(&mut tensors, &wpath, "min_logvar", &[1, out])?)?;
        Ok(Ensemble {
            normalizer: meta.normalizer,
            elites: meta.elites,
            report: meta.report,
            ..model
        })
    }
}

/// (softplus(x), σ(x)) from one exponential: softplus(x) = relu(x) + ln(1 + e^{−|x|}), as
/// [`cobimo_nn::softplus`] computes it, and σ(x) = 1/(1 + e^{−|x|}) or its complement.
fn softplus_and_sigmoid(x: f32) -> (f32, f32) {
    let e = (-x.abs()).exp();
    let sp = x.max(0.0) + (1.0 + e).ln();
    let s = if x >= 0.0 {
        1.0 / (1.0 + e)
    } else {
        e / (1.0 + e)
    };
    (sp, s)
}

/// Rows per block of the NLL head: its partial sums are added in block order, so the
/// same bytes come out on any thread count.
const HEAD_ROWS: usize = 64;

/// Rows per task of the training pass, a multiple of [`HEAD_ROWS`]: 14 tasks for the
/// paper's 7 members × 256 rows (one per member left a core idle for an eighth of the
/// step).
const TRAIN_BLOCK_ROWS: usize = 2 * HEAD_ROWS;

/// One block's share of Σ over members of the mean over their `b` rows and `out` outputs
/// of (μ − y)² e^{−lv} + lv, with lv = min + sp(max − sp(max − raw) − min) (MBPO's soft
/// bounds), and its gradients: `h` is the block's `[rows, 2·out]` network output (mean,
/// raw log-variance), `y` its `[rows, out]` targets; ∂/∂h goes into `g`, and the partial
/// sums (loss, ∂/∂max, ∂/∂min) are returned per [`HEAD_ROWS`] rows.
#[allow(clippy::too_many_arguments)]
fn gaussian_nll_block(
    h: &[f32],
    y: &[f32],
    g: &mut [f32],
    max: &[f32],
    min: &[f32],
    b: usize,
    out: usize,
) -> Vec<(f64, Vec<f32>, Vec<f32>)> {
    let scale = 1.0 / (b * out) as f32;
    h.chunks(2 * out * HEAD_ROWS)
        .zip(y.chunks(out * HEAD_ROWS))
        .zip(g.chunks_mut(2 * out * HEAD_ROWS))
        .map(|((hb, yb), gb)| {
            let (mut d_max, mut d_min) = (vec![0f32; out], vec![0f32; out]);
            let mut loss = 0f64;
            for ((hr, yr), gr) in hb
                .chunks_exact(2 * out)
                .zip(yb.chunks_exact(out))
                .zip(gb.chunks_exact_mut(2 * out))
            {
                let (mean, raw) = hr.split_at(out);
                let (g_mean, g_raw) = gr.split_at_mut(out);
                for j in 0..out {
                    // softplus and its derivative σ from one exponential each.
                    let upper = max[j] - raw[j];
                    let (sp_upper, s_upper) = softplus_and_sigmoid(upper);
                    let lv1 = max[j] - sp_upper;
                    let lower = lv1 - min[j];
                    let (sp_lower, s_lower) = softplus_and_sigmoid(lower);
                    let lv = min[j] + sp_lower;
                    let inv_var = (-lv).exp();
                    let err = mean[j] - yr[j];
                    let fit = err * err * inv_var;
                    loss += (fit + lv) as f64;
                    g_mean[j] = 2.0 * err * inv_var * scale;
                    // ∂/∂lv, then through both soft bounds (softplus' = σ).
                    let d_lv = (1.0 - fit) * scale;
                    let d_lv1 = d_lv * s_lower;
                    d_min[j] += d_lv * (1.0 - s_lower);
                    g_raw[j] = d_lv1 * s_upper;
                    d_max[j] += d_lv1 * (1.0 - s_upper);
                }
            }
            (loss, d_max, d_min)
        })
        .collect()
}
