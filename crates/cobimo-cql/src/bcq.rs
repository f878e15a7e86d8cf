//! BCQ (Fujimoto, Meger & Precup 2019), continuous version: a CVAE of the behaviour
//! policy proposes actions, a perturbation network ξ_φ(s, a) ∈ [−Φ, Φ]·m nudges them, and
//! twin critics pick among them. Defaults are the authors' code (`BCQ.py`): VAE 750-750 with
//! latent 2·|A|, actor and critics 400-300, all learning rates 1e-3, batch 100, γ = 0.99,
//! τ = 0.005, λ = 0.75, Φ = 0.05, 10 proposals for the target, 100 for acting.
//!
//! On the CPU an update runs as host passes (the crate's host module, [`CvaeNet::host_step`]):
//! the VAE's step, the target's proposals without gradients, both critics as one pass and
//! the actor's loss through the frozen critic differentiated by hand; elsewhere through
//! candle's autograd.

use candle_core::{D, Device, Tensor};
use cobimo_check::{Validate, rule};
use cobimo_cvae::CvaeNet;
use cobimo_nn::host_mlp::{Tape, on_pool, with_host_slices};
use cobimo_nn::{Activation, Adam, Mlp};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::host::{
    HostBatch, cat_rows, critic_step, host_path, host_values, member_grads, not_host, outputs,
    repeat_host_rows, soft_clipped,
};
use crate::learner::{
    Algo, LearnerCore, LearnerState, Metrics, OfflineLearner, core_field, insert_by_origin,
    resolve_max_action, rows_of,
};
use crate::nets::{TwinCritic, host_net, mlp_params, mlp_sizes, repeat_rows, scalar, sizes};
use crate::sampler::Batch;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema, Validate)]
#[serde(deny_unknown_fields, default)]
pub struct BcqConfig {
    /// [400, 300] — perturbation network and critics (BCQ).
    #[garde(custom(rule::not_empty), inner(custom(rule::at_least(1))))]
    pub hidden: Vec<usize>,
    /// [750, 750] — the behaviour CVAE's encoder and decoder (BCQ).
    #[garde(custom(rule::not_empty), inner(custom(rule::at_least(1))))]
    pub vae_hidden: Vec<usize>,
    /// None — latent size; none means 2·|A| (BCQ).
    #[garde(inner(custom(rule::at_least(1))))]
    pub latent_dim: Option<usize>,
    /// 1e-3 — the actor's learning rate (BCQ).
    #[garde(custom(rule::positive))]
    pub actor_lr: f64,
    /// 1e-3 — the critics' learning rate (BCQ).
    #[garde(custom(rule::positive))]
    pub critic_lr: f64,
    /// 1e-3 — the behaviour CVAE's learning rate (BCQ).
    #[garde(custom(rule::positive))]
    pub vae_lr: f64,
    /// 0.5 — KL weight of the VAE loss (BCQ).
    #[garde(custom(rule::non_negative))]
    pub kl_weight: f64,
    /// 0.99 (BCQ).
    #[garde(custom(rule::fraction))]
    pub gamma: f64,
    /// 0.005 (BCQ).
    #[garde(custom(rule::fraction))]
    pub tau: f64,
    /// 0.75 — weight of the minimum in the soft clipped double-Q target (BCQ).
    #[garde(custom(rule::fraction))]
    pub lambda: f64,
    /// 0.05 — the perturbation's bound Φ, as a fraction of the action bound (BCQ).
    #[garde(custom(rule::non_negative))]
    pub phi: f64,
    /// 100 (BCQ).
    #[garde(custom(rule::at_least(1)))]
    pub batch_size: usize,
    /// 10 — proposals per next state for the target (BCQ).
    #[garde(custom(rule::at_least(1)))]
    pub target_samples: usize,
    /// 100 — proposals per state when acting (BCQ's `select_action`).
    #[garde(custom(rule::at_least(1)))]
    pub act_samples: usize,
    /// 0.5 — z clipped to ±this when the VAE proposes (BCQ).
    #[garde(custom(rule::positive))]
    pub latent_clip: f32,
    /// Action bounds m (actions in [−m, m]); none means 1 per dimension.
    #[garde(inner(inner(custom(rule::positive))))]
    pub max_action: Option<Vec<f32>>,
    /// Tests only: update through candle's autograd on the CPU too, to check the host
    /// passes against it. Never serialised, so never in a key.
    #[serde(skip)]
    #[garde(skip)]
    pub autograd: bool,
}

impl Default for BcqConfig {
    fn default() -> Self {
        BcqConfig {
            hidden: vec![400, 300],
            vae_hidden: vec![750, 750],
            latent_dim: None,
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            vae_lr: 1e-3,
            kl_weight: 0.5,
            gamma: 0.99,
            tau: 0.005,
            lambda: 0.75,
            phi: 0.05,
            batch_size: 100,
            target_samples: 10,
            act_samples: 100,
            latent_clip: 0.5,
            max_action: None,
            autograd: false,
        }
    }
}

/// ξ_φ(s, a) = a + Φ·m·tanh(f(s, a)), clamped to [−m, m].
#[derive(Debug, Clone)]
struct Perturbation {
    net: Mlp,
    target: Mlp,
}

pub struct Bcq {
    pub config: BcqConfig,
    core: LearnerCore,
    max_action: Vec<f32>,
    actor: Perturbation,
    critic: TwinCritic,
    vae: CvaeNet,
    actor_opt: Adam,
    critic_opt: Adam,
    vae_opt: Adam,
    /// The host passes' buffers, kept between updates: the VAE's encoder and decoder,
    /// then the target's, the critics' and the actor's passes.
    vae_tapes: [Tape; 2],
    tapes: [Tape; 3],
}

impl Bcq {
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        config: &BcqConfig,
        seed: u64,
        device: &Device,
    ) -> Result<Bcq> {
        let max_action = resolve_max_action(&config.max_action, act_dim)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let net = Mlp::new(
            &mut rng,
            &sizes(obs_dim + act_dim, &config.hidden, act_dim),
            Activation::Relu,
            device,
        )?;
        let actor = Perturbation {
            target: net.deep_copy()?,
            net,
        };
        let critic = TwinCritic::new(&mut rng, obs_dim, act_dim, &config.hidden, device)?;
        let low: Vec<f32> = max_action.iter().map(|m| -m).collect();
        let vae = CvaeNet::new(
            &mut rng,
            (obs_dim, act_dim, config.latent_dim.unwrap_or(2 * act_dim)),
            &config.vae_hidden,
            &low,
            &max_action,
            device,
        )?;
        Ok(Bcq {
            actor_opt: Adam::new(actor.net.vars(), config.actor_lr)?,
            critic_opt: Adam::new(critic.vars(), config.critic_lr)?,
            vae_opt: Adam::new(vae.vars(), config.vae_lr)?,
            config: config.clone(),
            core: LearnerCore::new(Algo::Bcq, obs_dim, act_dim, config.batch_size, rng, device),
            max_action,
            actor,
            critic,
            vae,
            vae_tapes: Default::default(),
            tapes: Default::default(),
        })
    }

    fn perturb(&self, net: &Mlp, s: &Tensor, a: &Tensor) -> Result<Tensor> {
        let m = Tensor::from_slice(&self.max_action, self.core.act_dim, &self.core.device)?;
        let delta = net
            .forward(&Tensor::cat(&[s, a], 1)?)?
            .tanh()?
            .broadcast_mul(&(&m * self.config.phi)?)?;
        Ok((a + delta)?
            .broadcast_maximum(&m.neg()?)?
            .broadcast_minimum(&m)?)
    }

    /// VAE proposals for states `s` (one per row), z from `rng`.
    fn propose(&self, s: &Tensor, rng: &mut ChaCha8Rng) -> Result<Tensor> {
        let z = self
            .vae
            .clipped_latent(rng, s.dims2()?.0, self.config.latent_clip)?;
        Ok(self.vae.decode(s, &z)?)
    }

    /// Perturbed proposals: `[B, od]` → `[B·n, ad]` candidates and their Q1, `[B, n]`.
    fn candidates(&self, s: &Tensor, n: usize, rng: &mut ChaCha8Rng) -> Result<(Tensor, Tensor)> {
        let b = s.dims2()?.0;
        let s_rep = repeat_rows(s, n)?;
        let a = self.perturb(&self.actor.net, &s_rep, &self.propose(&s_rep, rng)?)?;
        let q = TwinCritic::value(&self.critic.q[0], &s_rep, &a)?.reshape((b, n))?;
        Ok((a, q))
    }
}

impl Bcq {
    /// The update of [`OfflineLearner::update`] on host buffers: the same arithmetic in
    /// the same order, drawing the same noise.
    fn update_host(&mut self, batch: &Batch) -> Result<Metrics> {
        let cfg = self.config.clone();
        let (b, od, ad) = (batch.rewards.dims1()?, self.core.obs_dim, self.core.act_dim);
        let (ld, n) = (self.vae.latent_dim, cfg.target_samples);
        let hb = HostBatch::new(batch, &batch.obs, &batch.next_obs)?;
        let (s, s2, a) = (&hb.s, &hb.s2, &hb.a);
        let mut tapes = std::mem::take(&mut self.tapes);
        let [t_target, t_critic, t_actor] = &mut tapes;
        let mut metrics = Metrics::new();

        let eps = host_values(&self.core.noise(b, ld)?)?;
        let vae = self
            .vae
            .host_step(s, a, &eps, cfg.kl_weight as f32, &mut self.vae_tapes)
            .ok_or_else(not_host)?;
        let none = vec![0.0; vae.grads.len()];
        self.vae_opt.apply_host_grads(vae.grads, &none)?;
        metrics.insert("vae_reconstruction".into(), vae.reconstruction);
        metrics.insert("vae_kl".into(), vae.kl);

        // y = r + γ(1 − done)·max over n proposals of λ·min Q̄ + (1 − λ)·max Q̄.
        let s2_rep = repeat_host_rows(s2, od, n);
        let z = host_values(&self.vae.clipped_latent(
            &mut self.core.rng,
            b * n,
            cfg.latent_clip,
        )?)?;
        let proposal = self
            .vae
            .host_decode(&s2_rep, &z, t_target)
            .ok_or_else(not_host)?;
        let pre = outputs(
            &[&self.actor.target],
            &cat_rows(&s2_rep, od, &proposal, ad),
            b * n,
            t_target,
        )?;
        let a2 = self.perturbed(&proposal, &pre);
        let q = outputs(
            &[&self.critic.target[0], &self.critic.target[1]],
            &cat_rows(&s2_rep, od, &a2, ad),
            b * n,
            t_target,
        )?;
        let lambda = cfg.lambda as f32;
        let best: Vec<f32> = (0..b)
            .map(|i| {
                (0..n)
                    .map(|j| soft_clipped(q[i * n + j], q[b * n + i * n + j], lambda))
                    .fold(f32::NEG_INFINITY, f32::max)
            })
            .collect();
        let y = hb.td_targets(&best, cfg.gamma);
        let step = critic_step(&self.critic, &cat_rows(s, od, a, ad), &y, 1.0, t_critic)?;
        let none = vec![0.0; step.grads.len()];
        self.critic_opt.apply_host_grads(step.grads, &none)?;
        metrics.insert("q1".into(), step.q_mean[0]);
        metrics.insert("q2".into(), step.q_mean[1]);
        insert_by_origin(&mut metrics, "q1", &step.q1, &batch.from_model);
        metrics.insert("critic_loss".into(), step.loss);

        // Actor: maximise Q1 of the perturbed proposal; the VAE is not trained by it.
        let z = host_values(
            &self
                .vae
                .clipped_latent(&mut self.core.rng, b, cfg.latent_clip)?,
        )?;
        let proposal = self.vae.host_decode(s, &z, t_target).ok_or_else(not_host)?;
        let (actor_loss, grads) = self.host_actor_step(s, &proposal, [t_actor, t_critic])?;
        let none = vec![0.0; grads.len()];
        self.actor_opt.apply_host_grads(grads, &none)?;
        metrics.insert("actor_loss".into(), actor_loss);

        self.critic.soft_update(cfg.tau)?;
        self.actor.target.soft_update(&self.actor.net, cfg.tau)?;
        metrics.insert("model_fraction".into(), batch.model_fraction());
        self.core.steps += 1;
        self.tapes = tapes;
        Ok(metrics)
    }

    /// clamp(a + Φ·m·tanh(f), ±m) of proposals `a` and the perturbation net's outputs `f`.
    fn perturbed(&self, a: &[f32], f: &[f32]) -> Vec<f32> {
        let (ad, phi) = (self.core.act_dim, self.config.phi as f32);
        a.iter()
            .zip(f)
            .enumerate()
            .map(|(k, (x, f))| {
                let m = self.max_action[k % ad];
                (x + f.tanh() * (m * phi)).max(-m).min(m)
            })
            .collect()
    }

    /// The actor's loss −mean Q1(s, ξ(s, a)) for proposals `a` and its gradients: Q1's
    /// input gradient (its weights held constant), through the clamp (zero where it
    /// binds) and the perturbation's Φ·m·(1 − tanh²).
    fn host_actor_step(
        &self,
        s: &[f32],
        proposal: &[f32],
        [t_actor, t_critic]: [&mut Tape; 2],
    ) -> Result<(f64, Vec<Vec<f32>>)> {
        let (od, ad, phi) = (self.core.obs_dim, self.core.act_dim, self.config.phi as f32);
        let b = s.len() / od;
        let nets = [&self.actor.net, &self.critic.q[0]];
        let (a_sizes, c_sizes) = (mlp_sizes(nets[0], od + ad), mlp_sizes(nets[1], od + ad));
        let a_params = 2 * (a_sizes.len() - 1);
        with_host_slices(&mlp_params(&nets), |sl| {
            let actor = host_net(&nets[..1], &a_sizes, &sl[..a_params]);
            let critic = host_net(&nets[1..], &c_sizes, &sl[a_params..]);
            actor.forward(&cat_rows(s, od, proposal, ad), b, false, t_actor);
            let f = t_actor.output().to_vec();
            let act = self.perturbed(proposal, &f);
            critic.forward(&cat_rows(s, od, &act, ad), b, false, t_critic);
            let loss = -(t_critic.output().iter().sum::<f32>() / b as f32) as f64;
            let dx = critic.input_gradient(t_critic, vec![-1.0 / b as f32; b]);
            let d_out: Vec<f32> = (0..b * ad)
                .map(|k| {
                    let (i, j) = (k / ad, k % ad);
                    let m = self.max_action[j];
                    let unclamped = proposal[k] + f[k].tanh() * (m * phi);
                    if unclamped > -m && unclamped < m {
                        let t = f[k].tanh();
                        dx[i * (od + ad) + od + j] * m * phi * (1.0 - t * t)
                    } else {
                        0.0
                    }
                })
                .collect();
            let g = actor.backward(t_actor, d_out, false);
            (loss, member_grads(&g, &a_sizes, 0))
        })
        .ok_or_else(not_host)
    }

    /// The update through candle's autograd (devices other than the CPU).
    fn update_tensors(&mut self, batch: &Batch) -> Result<Metrics> {
        let cfg = self.config.clone();
        let b = batch.rewards.dims1()?;
        let (s, a) = (&batch.obs, &batch.actions);
        let mut metrics = Metrics::new();

        let eps = self.core.noise(b, self.vae.latent_dim)?;
        let (rec, kl) = self.vae.losses(s, a, &eps)?;
        self.vae_opt
            .backward_step(&(&rec + (&kl * cfg.kl_weight)?)?)?;
        metrics.insert("vae_reconstruction".into(), scalar(&rec)?);
        metrics.insert("vae_kl".into(), scalar(&kl)?);

        // y = r + γ(1 − done)·max over n proposals of λ·min Q̄ + (1 − λ)·max Q̄.
        let n = cfg.target_samples;
        let mut rng = self.core.rng.clone();
        let s2_rep = repeat_rows(&batch.next_obs, n)?;
        let a2 = self.perturb(
            &self.actor.target,
            &s2_rep,
            &self.propose(&s2_rep, &mut rng)?,
        )?;
        self.core.rng = rng;
        let q2 = TwinCritic::mix(&self.critic.targets(&s2_rep, &a2)?, cfg.lambda)?
            .reshape((b, n))?
            .max(D::Minus1)?;
        let not_done = (batch.dones.neg()? + 1.0)?;
        let y = (&batch.rewards + ((not_done * q2)? * cfg.gamma)?)?.detach();
        let [q1, q2] = self.critic.both(s, a)?;
        let critic_loss = ((&q1 - &y)?.sqr()?.mean_all()? + (&q2 - &y)?.sqr()?.mean_all()?)?;
        self.critic_opt.backward_step(&critic_loss)?;
        metrics.insert("q1".into(), scalar(&q1.mean_all()?)?);
        metrics.insert("q2".into(), scalar(&q2.mean_all()?)?);
        insert_by_origin(&mut metrics, "q1", &q1.to_vec1::<f32>()?, &batch.from_model);
        metrics.insert("critic_loss".into(), scalar(&critic_loss)?);

        // Actor: maximise Q1 of the perturbed proposal; the VAE is not trained by it.
        let mut rng = self.core.rng.clone();
        let proposal = self.propose(s, &mut rng)?.detach();
        self.core.rng = rng;
        let perturbed = self.perturb(&self.actor.net, s, &proposal)?;
        let actor_loss = TwinCritic::value(&self.critic.q[0], s, &perturbed)?
            .mean_all()?
            .neg()?;
        let grads = actor_loss.backward()?;
        self.actor_opt.apply(&grads)?;
        metrics.insert("actor_loss".into(), scalar(&actor_loss)?);

        self.critic.soft_update(cfg.tau)?;
        self.actor.target.soft_update(&self.actor.net, cfg.tau)?;
        metrics.insert("model_fraction".into(), batch.model_fraction());
        self.core.steps += 1;
        Ok(metrics)
    }
}

impl OfflineLearner for Bcq {
    core_field!();

    fn config_value(&self) -> serde_json::Value {
        let mut c = self.config.clone();
        c.max_action = Some(self.max_action.clone());
        serde_json::to_value(c).expect("serialisable")
    }

    /// BCQ's `train` step: VAE, critics, actor, then both targets.
    fn update(&mut self, batch: &Batch) -> Result<Metrics> {
        if host_path(&self.core.device) && !self.config.autograd {
            on_pool(|| self.update_host(batch))
        } else {
            self.update_tensors(batch)
        }
    }

    /// BCQ's `select_action`: `act_samples` perturbed proposals per state, the one of
    /// highest Q1. Deterministic mode draws the proposals from a generator seeded by the
    /// step count, so it is repeatable and leaves the training stream alone.
    fn act(&mut self, obs: &[f32], deterministic: bool) -> Result<Vec<f32>> {
        let rows = rows_of(obs, self.core.obs_dim)?;
        let s = Tensor::from_slice(obs, (rows, self.core.obs_dim), &self.core.device)?;
        let n = self.config.act_samples.max(1);
        let mut rng = if deterministic {
            ChaCha8Rng::seed_from_u64(self.core.steps)
        } else {
            self.core.rng.clone()
        };
        let (a, q) = self.candidates(&s, n, &mut rng)?;
        if !deterministic {
            self.core.rng = rng;
        }
        pick_best(&a, &q, self.core.act_dim)
    }

    fn state(&mut self) -> LearnerState<'_> {
        let mut params = self.actor.net.named_vars("actor");
        params.extend(self.actor.target.named_vars("actor_target"));
        params.extend(self.critic.named_vars());
        params.extend(self.vae.named_vars("vae."));
        LearnerState {
            params,
            optimisers: vec![
                ("actor", &mut self.actor_opt),
                ("critic", &mut self.critic_opt),
                ("vae", &mut self.vae_opt),
            ],
            rng: &mut self.core.rng,
            steps: &mut self.core.steps,
        }
    }
}

/// Per state, the candidate of highest value: `a` `[B·n, ad]`, `q` `[B, n]` → `B·ad`
/// values.
pub(crate) fn pick_best(a: &Tensor, q: &Tensor, act_dim: usize) -> Result<Vec<f32>> {
    let (b, n) = q.dims2()?;
    let best = q.argmax(D::Minus1)?.to_vec1::<u32>()?;
    let idx: Vec<u32> = best
        .iter()
        .enumerate()
        .map(|(i, j)| (i * n) as u32 + j)
        .collect();
    let idx = Tensor::from_vec(idx, b, a.device())?;
    let out = a.index_select(&idx, 0)?;
    debug_assert_eq!(out.dims(), &[b, act_dim]);
    Ok(out.flatten_all()?.to_vec1()?)
}
