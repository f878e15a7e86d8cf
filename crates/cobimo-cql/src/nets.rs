//! Networks more than one learner uses: the tanh-Gaussian actor (CQL, BEAR, Gaussian BC)
//! and twin critics with Polyak targets (CQL, BCQ, BEAR).

use candle_core::{D, Device, Tensor, Var};
use cobimo_nn::host_mlp::{Tape, with_host_slices};
pub(crate) use cobimo_nn::host_nets::{host_net, mlp_params, mlp_sizes};
use cobimo_nn::{Activation, Mlp, Normalizer, softplus};
use rand::Rng;

use crate::error::{LearnError, Result};

/// `[input, hidden…, output]`.
pub(crate) fn sizes(input: usize, hidden: &[usize], output: usize) -> Vec<usize> {
    let mut v = vec![input];
    v.extend(hidden);
    v.push(output);
    v
}

/// Rows of `x` `[B, d]` repeated `n` times each, row-major: `[B·n, d]` (row i·n + j is
/// row i of `x`), the layout every `[B, n]` reshape below relies on.
pub(crate) fn repeat_rows(x: &Tensor, n: usize) -> Result<Tensor> {
    let (b, d) = x.dims2()?;
    Ok(x.unsqueeze(1)?.repeat((1, n, 1))?.reshape((b * n, d))?)
}

/// What a tanh-Gaussian sample gives: the action, its log-probability and the
/// pre-squash value u (BEAR's MMD is measured on u).
pub struct Sample {
    pub action: Tensor,
    pub log_prob: Tensor,
    pub raw: Tensor,
}

/// π(a|s) = m·tanh(u), u ~ N(μ(s), σ(s)²), log σ clamped to [−20, 2] (SAC).
#[derive(Debug, Clone)]
pub(crate) struct TanhGaussian {
    pub net: Mlp,
    pub act_dim: usize,
    pub max_action: Vec<f32>,
}

impl TanhGaussian {
    pub fn new(
        rng: &mut impl Rng,
        obs_dim: usize,
        act_dim: usize,
        hidden: &[usize],
        max_action: Vec<f32>,
        device: &Device,
    ) -> Result<Self> {
        let net = Mlp::new(
            rng,
            &sizes(obs_dim, hidden, 2 * act_dim),
            Activation::Relu,
            device,
        )?;
        Ok(TanhGaussian {
            net,
            act_dim,
            max_action,
        })
    }

    pub fn max_action_tensor(&self) -> Result<Tensor> {
        let dev = self.net.layers[0].weight.as_tensor().device();
        Ok(Tensor::from_slice(&self.max_action, self.act_dim, dev)?)
    }

    /// (μ, log σ) for states `[N, od]`.
    pub fn params(&self, s: &Tensor) -> Result<(Tensor, Tensor)> {
        let ad = self.act_dim;
        let h = self.net.forward(s)?;
        let log_std = h.narrow(D::Minus1, ad, ad)?.clamp(-20f32, 2f32)?;
        Ok((h.narrow(D::Minus1, 0, ad)?, log_std))
    }

    /// Samples for states `s` `[N, od]` with standard normal `noise` `[N, ad]`:
    /// a = m·tanh(μ + σε), log π = Σ log N(u) − Σ log(m(1 − tanh²u)), the latter as
    /// 2(log 2 − u − softplus(−2u)) + log m for stability.
    pub fn sample(&self, s: &Tensor, noise: &Tensor) -> Result<Sample> {
        let (mu, log_std) = self.params(s)?;
        self.sample_from(&mu, &log_std, noise)
    }

    /// [`TanhGaussian::sample`] from (μ, log σ) already computed: several samples of one
    /// state share its network pass.
    pub fn sample_from(&self, mu: &Tensor, log_std: &Tensor, noise: &Tensor) -> Result<Sample> {
        let u = (mu + (log_std.exp()? * noise)?)?;
        let m = self.max_action_tensor()?;
        let action = u.tanh()?.broadcast_mul(&m)?;
        let gauss =
            (((noise.sqr()? * -0.5)? - log_std)? - 0.5 * (2.0 * std::f64::consts::PI).ln())?;
        let squash = ((((u.neg()? + std::f64::consts::LN_2)? - softplus(&(&u * -2.0)?)?)? * 2.0)?
            .broadcast_add(&m.log()?))?;
        Ok(Sample {
            action,
            log_prob: (gauss - squash)?.sum(D::Minus1)?,
            raw: u,
        })
    }

    /// log π(a|s) of given actions a `[N, ad]` (the data's): u = atanh(a/m), with a/m
    /// clipped to ±(1 − 1e-6) as rlkit's `TanhNormal` does for actions on the bound.
    pub fn log_prob_of(&self, s: &Tensor, a: &Tensor) -> Result<Tensor> {
        let (mu, log_std) = self.params(s)?;
        let m = self.max_action_tensor()?;
        let x = a.broadcast_div(&m)?.clamp(-1.0 + 1e-6, 1.0 - 1e-6)?;
        let u = (((&x + 1.0)?.log()? - (x.neg()? + 1.0)?.log()?)? * 0.5)?;
        let z = (u.broadcast_sub(&mu)? / log_std.exp()?)?;
        let gauss = (((z.sqr()? * -0.5)? - &log_std)? - 0.5 * (2.0 * std::f64::consts::PI).ln())?;
        let squash = ((((u.neg()? + std::f64::consts::LN_2)? - softplus(&(&u * -2.0)?)?)? * 2.0)?
            .broadcast_add(&m.log()?))?;
        Ok((gauss - squash)?.sum(D::Minus1)?)
    }

    /// m·tanh(μ): the deterministic action.
    pub fn mode(&self, s: &Tensor) -> Result<Tensor> {
        let (mu, _) = self.params(s)?;
        Ok(mu.tanh()?.broadcast_mul(&self.max_action_tensor()?)?)
    }
}

/// Two critics Q(s, a) → ℝ and their Polyak-averaged targets.
#[derive(Debug, Clone)]
pub(crate) struct TwinCritic {
    pub q: [Mlp; 2],
    pub target: [Mlp; 2],
}

impl TwinCritic {
    /// Both critics are drawn before the targets are copied (CQL's and BCQ's order).
    pub fn new(
        rng: &mut impl Rng,
        obs_dim: usize,
        act_dim: usize,
        hidden: &[usize],
        device: &Device,
    ) -> Result<Self> {
        let layout = sizes(obs_dim + act_dim, hidden, 1);
        let q1 = Mlp::new(rng, &layout, Activation::Relu, device)?;
        let q2 = Mlp::new(rng, &layout, Activation::Relu, device)?;
        let target = [q1.deep_copy()?, q2.deep_copy()?];
        Ok(TwinCritic {
            q: [q1, q2],
            target,
        })
    }

    pub fn value(net: &Mlp, s: &Tensor, a: &Tensor) -> Result<Tensor> {
        Ok(net.forward(&Tensor::cat(&[s, a], 1)?)?.squeeze(1)?)
    }

    /// [Q1(s, a), Q2(s, a)], each `[N]`.
    pub fn both(&self, s: &Tensor, a: &Tensor) -> Result<[Tensor; 2]> {
        Ok([
            Self::value(&self.q[0], s, a)?,
            Self::value(&self.q[1], s, a)?,
        ])
    }

    /// [Q1(s, a), Q2(s, a)] with the critics' weights held constant: gradients reach the
    /// inputs only (the actor's loss needs ∂Q/∂a, never ∂Q/∂θ).
    pub fn both_frozen(&self, s: &Tensor, a: &Tensor) -> Result<[Tensor; 2]> {
        let x = Tensor::cat(&[s, a], 1)?;
        Ok([
            self.q[0].forward_frozen(&x)?.squeeze(1)?,
            self.q[1].forward_frozen(&x)?.squeeze(1)?,
        ])
    }

    /// [Q̄1(s, a), Q̄2(s, a)] of the targets.
    pub fn targets(&self, s: &Tensor, a: &Tensor) -> Result<[Tensor; 2]> {
        Ok([
            Self::value(&self.target[0], s, a)?,
            Self::value(&self.target[1], s, a)?,
        ])
    }

    /// λ·min + (1 − λ)·max of two critics' values (BCQ's and BEAR's soft clipped double
    /// Q; λ = 1 is the plain minimum).
    pub fn mix(q: &[Tensor; 2], lambda: f64) -> Result<Tensor> {
        let lo = q[0].minimum(&q[1])?;
        if lambda == 1.0 {
            return Ok(lo);
        }
        let hi = q[0].maximum(&q[1])?;
        Ok(((lo * lambda)? + (hi * (1.0 - lambda))?)?)
    }

    pub fn vars(&self) -> Vec<Var> {
        let mut v = self.q[0].vars();
        v.extend(self.q[1].vars());
        v
    }

    pub fn soft_update(&self, tau: f64) -> Result<()> {
        for (t, q) in self.target.iter().zip(&self.q) {
            t.soft_update(q, tau)?;
        }
        Ok(())
    }

    /// `q1`, `q2`, `q1_target`, `q2_target` parameters.
    pub fn named_vars(&self) -> Vec<(String, Var)> {
        let mut v = self.q[0].named_vars("q1");
        v.extend(self.q[1].named_vars("q2"));
        v.extend(self.target[0].named_vars("q1_target"));
        v.extend(self.target[1].named_vars("q2_target"));
        v
    }
}

/// The outputs of several MLPs of one shape on the same input `x` `[n, in]`, as one host
/// pass without gradients ([`cobimo_nn::host_mlp`]): `[E, n, out]` as a tensor, or `None`
/// where the tensors are not CPU f32 (the caller then runs the networks itself).
pub(crate) fn host_forward(nets: &[&Mlp], x: &Tensor, tape: &mut Tape) -> Result<Option<Tensor>> {
    let (n, din) = x.dims2()?;
    let sizes = mlp_sizes(nets[0], din);
    let x = x.contiguous()?;
    let mut tensors = vec![&x];
    tensors.extend(mlp_params(nets));
    let out = with_host_slices(&tensors, |sl| {
        host_net(nets, &sizes, &sl[1..]).forward(sl[0], n, true, tape);
        tape.output().to_vec()
    });
    Ok(match out {
        Some(v) => Some(Tensor::from_vec(
            v,
            (nets.len(), n, sizes[sizes.len() - 1]),
            x.device(),
        )?),
        None => None,
    })
}

/// A tensor's single value as f64 (metrics).
pub(crate) fn scalar(t: &Tensor) -> Result<f64> {
    Ok(t.to_dtype(candle_core::DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?[0] as f64)
}

/// The state standardisation a learner with a `normalize_states` switch uses: the given
/// one when on (its width checked), none when off.
pub(crate) fn resolve_state_norm(
    on: bool,
    norm: &Option<Normalizer>,
    obs_dim: usize,
) -> Result<Option<Normalizer>> {
    if !on {
        return Ok(None);
    }
    let n = norm.as_ref().ok_or_else(|| LearnError::Config {
        field: "state_norm".into(),
        what: "normalize_states is on but no state_norm is given (cobimo learn fits one on \
               the training data; UnionSampler::state_norm does the same)"
            .into(),
    })?;
    if n.dim() != obs_dim || n.std.len() != obs_dim {
        return Err(LearnError::Config {
            field: "state_norm".into(),
            what: format!("has {} dimensions, observations have {obs_dim}", n.dim()),
        });
    }
    if n.std.iter().chain(&n.mean).any(|x| !x.is_finite()) || n.std.iter().any(|s| *s <= 0.0) {
        return Err(LearnError::Config {
            field: "state_norm".into(),
            what: "every mean must be finite and every std positive and finite".into(),
        });
    }
    Ok(Some(n.clone()))
}

/// States standardised by `norm`, or as they are without one.
pub(crate) fn standardise(norm: &Option<Normalizer>, s: &Tensor) -> Result<Tensor> {
    Ok(match norm {
        Some(n) => n.apply(s)?,
        None => s.clone(),
    })
}
