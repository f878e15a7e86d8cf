//! Training an ensemble: the loop to early stopping (MBPO's rule), the loss, each step,
//! and the held-out figures that pick the elites.

use candle_core::{D, Device, Tensor};
use cobimo_data::Dataset;
use cobimo_nn::host_mlp::{Tape, on_pool};
use cobimo_nn::{Adam, Normalizer, init};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::EnsembleConfig;
use crate::error::{ModelError, Result};
use cobimo_data::Direction;

use super::*;

/// The (condition, other) states of a dataset for a direction.
pub(super) fn sides(ds: &Dataset, direction: Direction) -> (&[f32], &[f32]) {
    match direction {
        Direction::Forward => (&ds.observations, &ds.next_observations),
        Direction::Backward => (&ds.next_observations, &ds.observations),
    }
}

/// Row-major `[N, od + ad]` inputs and `[N, od + 1]` targets (Δstate, reward).
pub(super) fn inputs_targets(ds: &Dataset, direction: Direction) -> (Vec<f32>, Vec<f32>) {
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

pub(super) fn gather_rows(values: &[f32], width: usize, rows: &[usize]) -> Vec<f32> {
    rows.iter()
        .flat_map(|&r| values[r * width..(r + 1) * width].iter().copied())
        .collect()
}

impl Ensemble {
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
        config.check()?;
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
            .map_or_else(cobimo_nn::Progress::hidden, |m| {
                cobimo_nn::Progress::new(m as u64, 0)
            });
        let started = std::time::Instant::now();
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
            let train_loss = loss_sum / batches as f64;
            if !train_loss.is_finite() || !nll.is_finite() || mse.iter().any(|m| !m.is_finite()) {
                return Err(ModelError::Diverged(format!(
                    "the {} ensemble diverged in epoch {}: train loss {train_loss}, holdout nll {nll} (a smaller learning_rate, or check the data's scale)",
                    direction.as_str(),
                    epoch + 1
                )));
            }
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
                train_loss,
                holdout_nll: nll,
                holdout_mse: mse.clone(),
            });
            // The periodic line of a long stage (the paper trains to early stopping). Of a cap, the epoch count and the time left if it is reached; of early stopping
            // alone, how many epochs without improvement end it.
            let (of, left) = match config.max_epochs {
                Some(m) => {
                    let per = started.elapsed().as_secs_f64() / (epoch + 1) as f64;
                    let left = per * m.saturating_sub(epoch + 1) as f64;
                    (format!("/{m}"), format!(", at most {left:.0}s left"))
                }
                None => (String::new(), String::new()),
            };
            bar.suspend(|| {
                tracing::info!(
                    "{} ensemble epoch {}{of}: train loss {:.4}, holdout nll {nll:.4}, best member mse {:.5}, {since_update}/{} epochs without improvement{left}",
                    direction.as_str(),
                    epoch + 1,
                    train_loss,
                    mse.iter().copied().fold(f64::INFINITY, f64::min),
                    config.early_stop_epochs + 1
                )
            });
            epoch += 1;
            bar.draw(epoch as u64);
            if since_update > config.early_stop_epochs {
                break;
            }
        }
        if snapshot.iter().flatten().any(|w| !w.is_finite()) {
            return Err(ModelError::Diverged(format!(
                "the {} ensemble's weights are not finite after {epoch} epochs",
                direction.as_str()
            )));
        }
        model.set_host_weights(&snapshot)?;
        model.report.train_rows = n_train;
        model.report.holdout_rows = n_hold;
        bar.finish();
        model.report.epochs = epoch;
        model.report.best_holdout_mse = best;
        // Elites: least model error of sampled predictions (eq. 38/39) on the holdout split.
        let errors = model.model_error(&x_hold, &y_hold, &mut rng)?;
        if errors.iter().any(|x| !x.is_finite()) {
            return Err(ModelError::Diverged(format!(
                "the {} ensemble's model error on the holdout is not finite",
                direction.as_str()
            )));
        }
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
    pub(super) fn decay_per_var(&self) -> Vec<f32> {
        let mut d: Vec<f32> = self
            .config
            .weight_decay
            .iter()
            .flat_map(|&wd| [wd as f32, 0.0])
            .collect();
        d.extend([0.0, 0.0]);
        d
    }

    pub(super) fn broadcast_members(&self, x: &Tensor) -> Result<Tensor> {
        let e = self.config.members;
        Ok(x.unsqueeze(0)?.repeat((e, 1, 1))?)
    }

    /// Per-member holdout MSE of the means, and the mean holdout NLL.
    pub(super) fn holdout(&self, x: &Tensor, y: &Tensor) -> Result<(Vec<f64>, f64)> {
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
    pub(super) fn model_error(
        &self,
        x: &Tensor,
        y: &Tensor,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<f64>> {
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

    pub(super) fn host_weights(&self) -> Result<Vec<Vec<f32>>> {
        let mut out = Vec::new();
        for l in &self.net.layers {
            out.push(l.weight.as_tensor().flatten_all()?.to_vec1()?);
            out.push(l.bias.as_tensor().flatten_all()?.to_vec1()?);
        }
        Ok(out)
    }

    /// Copies member `i`'s block of every parameter from `from` into `to` (host copies of
    /// the stacked `[E, …]` tensors).
    pub(super) fn copy_member(&self, from: &[Vec<f32>], to: &mut [Vec<f32>], i: usize) {
        let e = self.config.members;
        for (src, dst) in from.iter().zip(to.iter_mut()) {
            let per = src.len() / e;
            dst[i * per..(i + 1) * per].copy_from_slice(&src[i * per..(i + 1) * per]);
        }
    }

    pub(super) fn set_host_weights(&self, w: &[Vec<f32>]) -> Result<()> {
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
}
