//! The CVAE's networks and losses, without a training loop: the rollout policies train them
//! in [`crate::Cvae::train`], BCQ and BEAR train them step by step beside their critics.

use candle_core::{D, Device, Tensor, Var};
use cobimo_models::Result;
use cobimo_nn::{Activation, Mlp, init};
use rand::Rng;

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
