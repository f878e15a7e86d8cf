//! The CVAE's networks and losses, without a training loop: the rollout policies train them
//! in [`crate::Cvae::train`], BCQ and BEAR train them step by step beside their critics.

use candle_core::{D, Device, Tensor, Var};
use cobimo_nn::host_mlp::{Tape, with_host_slices};
use cobimo_nn::host_nets::{cat_rows, host_net, mlp_params, mlp_sizes};
use cobimo_nn::{Activation, Mlp, init};
use rand::Rng;

use crate::error::Result;

/// One training step's values and gradients from [`CvaeNet::host_step`].
pub struct CvaeStep {
    /// The reconstruction loss, as [`CvaeNet::losses`].
    pub reconstruction: f64,
    /// The KL term, as [`CvaeNet::losses`].
    pub kl: f64,
    /// ∂(reconstruction + kl_weight·kl)/∂θ in [`CvaeNet::vars`]' order.
    pub grads: Vec<Vec<f32>>,
}

/// Encoder E(s, a) → (μ, log σ) of z and decoder D(s, z) → a squashed into `[low, high]`.
#[derive(Debug, Clone)]
pub struct CvaeNet {
    encoder: Mlp,
    decoder: Mlp,
    pub latent_dim: usize,
    pub act_dim: usize,
    low: Vec<f32>,
    span: Vec<f32>,
    /// BCQ's clamp of the encoder's log σ, [−4, 15].
    log_std_min: f32,
    log_std_max: f32,
}

impl CvaeNet {
    /// `dims` = (state, action, latent); encoder and decoder get `hidden` ReLU layers each,
    /// PyTorch's default init, encoder first (the order fixes the generator's stream).
    pub fn new(
        rng: &mut impl Rng,
        dims: (usize, usize, usize),
        hidden: &[usize],
        low: &[f32],
        high: &[f32],
        device: &Device,
    ) -> Result<CvaeNet> {
        let (od, ad, ld) = dims;
        let sizes = |i: usize, o: usize| {
            let mut v = vec![i];
            v.extend(hidden);
            v.push(o);
            v
        };
        let encoder = Mlp::new(rng, &sizes(od + ad, 2 * ld), Activation::Relu, device)?;
        let decoder = Mlp::new(rng, &sizes(od + ld, ad), Activation::Relu, device)?;
        Ok(CvaeNet {
            encoder,
            decoder,
            latent_dim: ld,
            act_dim: ad,
            low: low.to_vec(),
            span: high.iter().zip(low).map(|(h, l)| h - l).collect(),
            log_std_min: -4.0,
            log_std_max: 15.0,
        })
    }

    pub fn with_log_std_clamp(mut self, min: f32, max: f32) -> Self {
        (self.log_std_min, self.log_std_max) = (min, max);
        self
    }

    pub fn device(&self) -> &Device {
        self.decoder.layers[0].weight.as_tensor().device()
    }

    /// (μ, log σ) of z for states `s` `[B, od]` and actions `a` `[B, ad]`.
    pub fn encode(&self, s: &Tensor, a: &Tensor) -> Result<(Tensor, Tensor)> {
        let ld = self.latent_dim;
        let h = self.encoder.forward(&Tensor::cat(&[s, a], 1)?)?;
        let log_std = h
            .narrow(D::Minus1, ld, ld)?
            .clamp(self.log_std_min, self.log_std_max)?;
        Ok((h.narrow(D::Minus1, 0, ld)?, log_std))
    }

    /// The decoder's output before the squash (BEAR measures its MMD there).
    pub fn decode_raw(&self, s: &Tensor, z: &Tensor) -> Result<Tensor> {
        Ok(self.decoder.forward(&Tensor::cat(&[s, z], 1)?)?)
    }

    /// Squashes raw decoder outputs into `[low, high]` (BCQ's max_action · tanh for
    /// symmetric bounds).
    pub fn squash(&self, raw: &Tensor) -> Result<Tensor> {
        let d = self.device();
        let low = Tensor::from_slice(&self.low, self.act_dim, d)?;
        let span = Tensor::from_slice(&self.span, self.act_dim, d)?;
        Ok(((raw.tanh()? + 1.0)? * 0.5)?
            .broadcast_mul(&span)?
            .broadcast_add(&low)?)
    }

    /// D(s, z) in the action bounds.
    pub fn decode(&self, s: &Tensor, z: &Tensor) -> Result<Tensor> {
        self.squash(&self.decode_raw(s, z)?)
    }

    /// z ~ N(0, I) clipped to ±`clip` (BCQ's sampling), `[rows, latent]`.
    pub fn clipped_latent(&self, rng: &mut impl Rng, rows: usize, clip: f32) -> Result<Tensor> {
        Ok(
            init::standard_normal(rng, &[rows, self.latent_dim], self.device())?
                .clamp(-clip, clip)?,
        )
    }

    /// Reconstruction (mean squared error, BCQ's `F.mse_loss`) and KL (mean over elements of
    /// −½(1 + log σ² − μ² − σ²)) for states `s`, actions `a` and standard normal `noise`.
    pub fn losses(&self, s: &Tensor, a: &Tensor, noise: &Tensor) -> Result<(Tensor, Tensor)> {
        let (mean, log_std) = self.encode(s, a)?;
        let std = log_std.exp()?;
        let z = (&mean + (&std * noise)?)?;
        let rec = (self.decode(s, &z)? - a)?.sqr()?.mean_all()?;
        let kl = (((((log_std * 2.0)? + 1.0)? - mean.sqr()?)? - std.sqr()?)?.mean_all()? * -0.5)?;
        Ok((rec, kl))
    }

    /// [`CvaeNet::losses`] and the gradients of reconstruction + `kl_weight`·KL on host
    /// buffers, for states `s` `[B, od]`, actions `a` `[B, ad]` and standard normal `noise`
    /// `[B, latent]` (host values), differentiated by hand: the squash's
    /// ∂out/∂raw = span/2·(1 − tanh²), the decoder's input gradient gives ∂/∂z, and
    /// z = μ + σε with the KL's own terms gives ∂/∂μ = ∂/∂z + w·μ/(B·L) and
    /// ∂/∂log σ = ∂/∂z·σε − w·(1 − σ²)/(B·L) (zero where log σ sits outside its clamp).
    /// `None` where the parameters are not CPU f32.
    pub fn host_step(
        &self,
        s: &[f32],
        a: &[f32],
        noise: &[f32],
        kl_weight: f32,
        tapes: &mut [Tape; 2],
    ) -> Option<CvaeStep> {
        let (ad, ld) = (self.act_dim, self.latent_dim);
        let b = a.len() / ad;
        let od = s.len() / b;
        let (e_sizes, d_sizes) = (
            mlp_sizes(&self.encoder, od + ad),
            mlp_sizes(&self.decoder, od + ld),
        );
        let e_params = 2 * (e_sizes.len() - 1);
        let [t_enc, t_dec] = tapes;
        with_host_slices(&mlp_params(&[&self.encoder, &self.decoder]), |sl| {
            let enc = host_net(&[&self.encoder], &e_sizes, &sl[..e_params]);
            let dec = host_net(&[&self.decoder], &d_sizes, &sl[e_params..]);
            enc.forward(&cat_rows(s, od, a, ad), b, false, t_enc);
            let h = t_enc.output();
            let (mut z, mut sigma) = (vec![0f32; b * ld], vec![0f32; b * ld]);
            let mut kl = 0f64;
            for i in 0..b {
                for j in 0..ld {
                    let (mu, raw) = (h[i * 2 * ld + j], h[i * 2 * ld + ld + j]);
                    let ls = raw.clamp(self.log_std_min, self.log_std_max);
                    let sd = ls.exp();
                    sigma[i * ld + j] = sd;
                    z[i * ld + j] = mu + sd * noise[i * ld + j];
                    kl += (1.0 + 2.0 * ls - mu * mu - sd * sd) as f64;
                }
            }
            let kl = -0.5 * kl / (b * ld) as f64;
            dec.forward(&cat_rows(s, od, &z, ld), b, false, t_dec);
            let raw = t_dec.output();
            let k_rec = 2.0 / (b * ad) as f32;
            let mut rec = 0f64;
            let d_raw: Vec<f32> = (0..b * ad)
                .map(|k| {
                    let j = k % ad;
                    let t = raw[k].tanh();
                    let err = (t + 1.0) * 0.5 * self.span[j] + self.low[j] - a[k];
                    rec += (err * err) as f64;
                    k_rec * err * 0.5 * self.span[j] * (1.0 - t * t)
                })
                .collect();
            let dg = dec.backward(t_dec, d_raw, true);
            let dx = dg.input.as_ref().expect("asked for");
            let w = kl_weight / (b * ld) as f32;
            let h = t_enc.output();
            let mut d_h = vec![0f32; b * 2 * ld];
            for i in 0..b {
                for j in 0..ld {
                    let (k, dz) = (i * ld + j, dx[i * (od + ld) + od + j]);
                    let (mu, raw) = (h[i * 2 * ld + j], h[i * 2 * ld + ld + j]);
                    let sd = sigma[k];
                    d_h[i * 2 * ld + j] = dz + w * mu;
                    d_h[i * 2 * ld + ld + j] = if raw > self.log_std_min && raw < self.log_std_max {
                        dz * sd * noise[k] - w * (1.0 - sd * sd)
                    } else {
                        0.0
                    };
                }
            }
            let eg = enc.backward(t_enc, d_h, false);
            let mut grads = Vec::with_capacity(sl.len());
            for g in [&eg, &dg] {
                for (dw, db) in g.weight.iter().zip(&g.bias) {
                    grads.push(dw.clone());
                    grads.push(db.clone());
                }
            }
            CvaeStep {
                reconstruction: rec / (b * ad) as f64,
                kl,
                grads,
            }
        })
    }

    /// The decoder's outputs before the squash on host buffers ([`CvaeNet::decode_raw`]):
    /// `s` `[n, od]`, `z` `[n, latent]`, `n·ad` values. `None` where the parameters are
    /// not CPU f32.
    pub fn host_decode_raw(&self, s: &[f32], z: &[f32], tape: &mut Tape) -> Option<Vec<f32>> {
        let ld = self.latent_dim;
        let n = z.len() / ld;
        let od = s.len() / n;
        let sizes = mlp_sizes(&self.decoder, od + ld);
        with_host_slices(&mlp_params(&[&self.decoder]), |sl| {
            host_net(&[&self.decoder], &sizes, sl).forward(&cat_rows(s, od, z, ld), n, false, tape);
            tape.output().to_vec()
        })
    }

    /// The decoder's actions D(s, z) in the action bounds on host buffers
    /// ([`CvaeNet::decode`]).
    pub fn host_decode(&self, s: &[f32], z: &[f32], tape: &mut Tape) -> Option<Vec<f32>> {
        let ad = self.act_dim;
        let raw = self.host_decode_raw(s, z, tape)?;
        Some(
            raw.iter()
                .enumerate()
                .map(|(k, r)| (r.tanh() + 1.0) * 0.5 * self.span[k % ad] + self.low[k % ad])
                .collect(),
        )
    }

    pub fn vars(&self) -> Vec<Var> {
        let mut v = self.encoder.vars();
        v.extend(self.decoder.vars());
        v
    }

    /// Parameters by name: `{prefix}encoder.{i}.weight`, …, `{prefix}decoder.{i}.bias`.
    pub fn named_vars(&self, prefix: &str) -> Vec<(String, Var)> {
        let mut out = self.encoder.named_vars(&format!("{prefix}encoder"));
        out.extend(self.decoder.named_vars(&format!("{prefix}decoder")));
        out
    }

    pub fn named(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = self.encoder.named(&format!("{prefix}encoder"));
        out.extend(self.decoder.named(&format!("{prefix}decoder")));
        out
    }
}
