//! Linear layers and MLPs, plain and ensemble-batched, over `Var`s created from seeded
//! tensors (see `init`). Whoever trains owns the `Var`s through `vars()`.

use candle_core::{Device, Tensor, Var};
use rand::Rng;

use crate::activation::Activation;
use crate::error::Result;
use crate::init::{truncated_normal, uniform};
use crate::ops::affine;
use crate::simd::{Level, multiversion};

/// E independent affine maps run as one batched matmul: weight `[E, in, out]`, bias
/// `[E, 1, out]`.
#[derive(Debug, Clone)]
pub struct EnsembleLinear {
    pub weight: Var,
    pub bias: Var,
}

impl EnsembleLinear {
    /// MBPO's init: weights N(0, 1/(2√in)²) truncated at 2 std, biases zero.
    pub fn new(
        rng: &mut impl Rng,
        members: usize,
        din: usize,
        dout: usize,
        device: &Device,
    ) -> Result<Self> {
        let std = 1.0 / (2.0 * (din as f32).sqrt());
        let w = Tensor::from_vec(
            truncated_normal(rng, members * din * dout, std),
            (members, din, dout),
            device,
        )?;
        let b = Tensor::zeros((members, 1, dout), candle_core::DType::F32, device)?;
        Ok(EnsembleLinear {
            weight: Var::from_tensor(&w)?,
            bias: Var::from_tensor(&b)?,
        })
    }

    /// `x`: `[E, B, in]` → `[E, B, out]`; `act` is applied to `x` first (the previous
    /// layer's activation, fused into this layer's op).
    pub fn forward(&self, x: &Tensor, act: Option<Activation>) -> Result<Tensor> {
        affine(x, self.weight.as_tensor(), self.bias.as_tensor(), act)
    }

    /// Only the members `idx` (`[K]` u32): `x` `[K, B, in]` → `[K, B, out]`.
    pub fn forward_members(
        &self,
        x: &Tensor,
        idx: &Tensor,
        act: Option<Activation>,
    ) -> Result<Tensor> {
        let w = self.weight.as_tensor().index_select(idx, 0)?;
        let b = self.bias.as_tensor().index_select(idx, 0)?;
        affine(x, &w, &b, act)
    }
}

/// An ensemble MLP: activation after every layer but the last.
#[derive(Debug, Clone)]
pub struct EnsembleMlp {
    pub layers: Vec<EnsembleLinear>,
    pub activation: Activation,
}

impl EnsembleMlp {
    pub fn new(
        rng: &mut impl Rng,
        members: usize,
        sizes: &[usize],
        activation: Activation,
        device: &Device,
    ) -> Result<Self> {
        let layers = sizes
            .windows(2)
            .map(|w| EnsembleLinear::new(rng, members, w[0], w[1], device))
            .collect::<Result<Vec<_>>>()?;
        Ok(EnsembleMlp { layers, activation })
    }

    /// `x`: `[E, B, in]` → `[E, B, out]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        chain(&self.layers, self.activation, x, |l, h, act| {
            l.forward(h, act)
        })
    }

    /// Only the members `idx` (`[K]` u32), each on its own rows: `[K, B, in]` → `[K, B, out]`.
    pub fn forward_members(&self, x: &Tensor, idx: &Tensor) -> Result<Tensor> {
        chain(&self.layers, self.activation, x, |l, h, act| {
            l.forward_members(h, idx, act)
        })
    }

    pub fn vars(&self) -> Vec<Var> {
        self.layers
            .iter()
            .flat_map(|l| [l.weight.clone(), l.bias.clone()])
            .collect()
    }
}

/// One affine map: weight `[in, out]`, bias `[out]`.
#[derive(Debug, Clone)]
pub struct Linear {
    pub weight: Var,
    pub bias: Var,
}

impl Linear {
    /// PyTorch's default init (U(±1/√in) for weight and bias), as BCQ and CQL use.
    pub fn new(rng: &mut impl Rng, din: usize, dout: usize, device: &Device) -> Result<Self> {
        let bound = 1.0 / (din as f32).sqrt();
        let w = Tensor::from_vec(uniform(rng, din * dout, bound), (din, dout), device)?;
        let b = Tensor::from_vec(uniform(rng, dout, bound), dout, device)?;
        Ok(Linear {
            weight: Var::from_tensor(&w)?,
            bias: Var::from_tensor(&b)?,
        })
    }

    /// `x`: `[B, in]` → `[B, out]`; `act` is applied to `x` first (fused, see [`affine`]).
    pub fn forward(&self, x: &Tensor, act: Option<Activation>) -> Result<Tensor> {
        affine(x, self.weight.as_tensor(), self.bias.as_tensor(), act)
    }
}

/// A plain MLP: activation after every layer but the last.
#[derive(Debug, Clone)]
pub struct Mlp {
    pub layers: Vec<Linear>,
    pub activation: Activation,
}

impl Mlp {
    pub fn new(
        rng: &mut impl Rng,
        sizes: &[usize],
        activation: Activation,
        device: &Device,
    ) -> Result<Self> {
        let layers = sizes
            .windows(2)
            .map(|w| Linear::new(rng, w[0], w[1], device))
            .collect::<Result<Vec<_>>>()?;
        Ok(Mlp { layers, activation })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        chain(&self.layers, self.activation, x, |l, h, act| {
            l.forward(h, act)
        })
    }

    /// [`Mlp::forward`] with the parameters as constants: backward computes input
    /// gradients only, skipping every weight and bias gradient.
    pub fn forward_frozen(&self, x: &Tensor) -> Result<Tensor> {
        chain(&self.layers, self.activation, x, |l, h, act| {
            affine(
                h,
                &l.weight.as_tensor().detach(),
                &l.bias.as_tensor().detach(),
                act,
            )
        })
    }

    pub fn vars(&self) -> Vec<Var> {
        self.layers
            .iter()
            .flat_map(|l| [l.weight.clone(), l.bias.clone()])
            .collect()
    }

    /// Parameters by name, `{prefix}.{i}.weight` and `{prefix}.{i}.bias`: what checkpoints
    /// save and fill back in place.
    pub fn named_vars(&self, prefix: &str) -> Vec<(String, Var)> {
        self.layers
            .iter()
            .enumerate()
            .flat_map(|(i, l)| {
                [
                    (format!("{prefix}.{i}.weight"), l.weight.clone()),
                    (format!("{prefix}.{i}.bias"), l.bias.clone()),
                ]
            })
            .collect()
    }

    /// Named tensors for saving.
    pub fn named(&self, prefix: &str) -> Vec<(String, Tensor)> {
        self.named_vars(prefix)
            .into_iter()
            .map(|(n, v)| (n, v.as_tensor().clone()))
            .collect()
    }

    /// A copy with its own storage (target networks start as one).
    pub fn deep_copy(&self) -> Result<Mlp> {
        let mut c = self.clone();
        for l in c.layers.iter_mut() {
            l.weight = Var::from_tensor(&l.weight.as_tensor().copy()?)?;
            l.bias = Var::from_tensor(&l.bias.as_tensor().copy()?)?;
        }
        Ok(c)
    }

    /// Polyak averaging towards `source`: θ ← (1 − τ)θ + τθ_source.
    /// On the CPU in place, one pass per parameter with the stock composition's f32
    /// arithmetic (the same bits).
    pub fn soft_update(&self, source: &Mlp, tau: f64) -> Result<()> {
        for (lt, ls) in self.layers.iter().zip(&source.layers) {
            for (vt, vs) in [(&lt.weight, &ls.weight), (&lt.bias, &ls.bias)] {
                let (t, s) = (vt.as_tensor(), vs.as_tensor());
                let host = !crate::ops::unfused()
                    && [t, s].iter().all(|x| {
                        x.device().is_cpu()
                            && x.dtype() == candle_core::DType::F32
                            && x.is_contiguous()
                    })
                    && t.shape() == s.shape();
                if host {
                    t.inplace_op2(s, &Polyak { tau })?;
                } else {
                    vt.set(&((t * (1.0 - tau))? + (s * tau)?)?)?;
                }
            }
        }
        Ok(())
    }
}

/// Applies `layer` through `layers` with `activation` between them (not after the last):
/// each layer after the first applies it to its input, inside its fused op.
fn chain<L>(
    layers: &[L],
    activation: Activation,
    x: &Tensor,
    layer: impl Fn(&L, &Tensor, Option<Activation>) -> Result<Tensor>,
) -> Result<Tensor> {
    let mut h = x.clone();
    for (i, l) in layers.iter().enumerate() {
        h = layer(l, &h, (i > 0).then_some(activation))?;
    }
    Ok(h)
}

/// Numerically stable softplus: relu(x) + log(1 + exp(−|x|)).
pub fn softplus(x: &Tensor) -> Result<Tensor> {
    Ok((x.relu()? + ((x.abs()?.neg()?.exp()? + 1.0)?.log()?))?)
}

/// θ ← θ·(1 − τ) + θ_source·τ in place, each product an affine x·a + 0 in f32 as candle's.
struct Polyak {
    tau: f64,
}

impl candle_core::InplaceOp2 for Polyak {
    fn name(&self) -> &'static str {
        "cobimo-polyak"
    }

    fn cpu_fwd(
        &self,
        s1: &mut candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
    ) -> candle_core::Result<()> {
        let (Some((a1, b1)), Some((a2, b2))) = (l1.contiguous_offsets(), l2.contiguous_offsets())
        else {
            candle_core::bail!("polyak: operands not contiguous");
        };
        let candle_core::CpuStorage::F32(t) = s1 else {
            candle_core::bail!("polyak: not f32");
        };
        let src = &s2.as_slice::<f32>()?[a2..b2];
        let (keep, take) = ((1.0 - self.tau) as f32, self.tau as f32);
        polyak(Level::active(), &mut t[a1..b1], src, keep, take);
        Ok(())
    }
}

#[inline(always)]
fn polyak_block(t: &mut [f32], s: &[f32], keep: f32, take: f32) {
    t.iter_mut()
        .zip(s)
        .for_each(|(t, &s)| *t = (*t * keep + 0.0) + (s * take + 0.0));
}

multiversion! {
    /// t ← t·keep + s·take, at a vector level (the same bits on every level).
    fn polyak(t: &mut [f32], s: &[f32], keep: f32, take: f32) = polyak_block;
}
