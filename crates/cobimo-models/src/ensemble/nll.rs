//! The Gaussian negative log-likelihood head and its gradient, by hand on host buffers.

use candle_core::Tensor;
use cobimo_nn::host_mlp::{HostLayer, HostNet, Tape, with_host_slices};

use crate::error::{ModelError, Result};

use super::*;

/// (softplus(x), σ(x)) from one exponential: softplus(x) = relu(x) + ln(1 + e^{−|x|}), as
/// [`cobimo_nn::softplus`] computes it, and σ(x) = 1/(1 + e^{−|x|}) or its complement.
pub(super) fn softplus_and_sigmoid(x: f32) -> (f32, f32) {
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
pub(super) const HEAD_ROWS: usize = 64;

/// Rows per task of the training pass, a multiple of [`HEAD_ROWS`]: 14 tasks for the
/// paper's 7 members × 256 rows (one per member left a core idle for an eighth of the
/// step).
pub(super) const TRAIN_BLOCK_ROWS: usize = 2 * HEAD_ROWS;

/// One block's share of Σ over members of the mean over their `b` rows and `out` outputs
/// of (μ − y)² e^{−lv} + lv, with lv = min + sp(max − sp(max − raw) − min) (MBPO's soft
/// bounds), and its gradients: `h` is the block's `[rows, 2·out]` network output (mean,
/// raw log-variance), `y` its `[rows, out]` targets; ∂/∂h goes into `g`, and the partial
/// sums (loss, ∂/∂max, ∂/∂min) are returned per [`HEAD_ROWS`] rows.
#[allow(clippy::too_many_arguments)]
pub(super) fn gaussian_nll_block(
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

impl Ensemble {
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
    pub(super) fn host_nll_and_grads(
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
}
