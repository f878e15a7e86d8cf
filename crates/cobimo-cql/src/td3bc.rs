//! TD3+BC (Fujimoto & Gu 2021): TD3's twin critics, target policy smoothing and delayed
//! deterministic actor, with the actor's loss −λ·Q1(s, π(s)) + mean (π(s) − a)², where
//! λ = α / mean |Q1(s, π(s))| (held constant in the gradient). Defaults are the authors'
//! code (`TD3_BC.py` and `main.py`): α = 2.5, policy noise 0.2·m clipped at 0.5·m, actor
//! and targets every 2 updates, τ = 0.005, γ = 0.99, 256-256 ReLU networks, lr 3e-4,
//! batch 256, states standardised with the training data's mean and std + 1e-3.
//!
//! On the CPU an update runs as host passes (the crate's host module): the targets without
//! gradients, both critics as one training pass, and the actor's loss through the frozen
//! critic differentiated by hand; elsewhere through candle's autograd.

use candle_core::{Device, Tensor};
use cobimo_check::{Validate, rule};
use cobimo_nn::host_mlp::{Tape, on_pool, with_host_slices};
use cobimo_nn::{Activation, Adam, Mlp, Normalizer};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::host::{
    HostBatch, cat_rows, critic_step, host_path, host_values, member_grads, not_host, outputs,
    target_min,
};
use crate::learner::{
    Algo, LearnerCore, LearnerState, Metrics, OfflineLearner, core_field, insert_by_origin,
    resolve_max_action, rows_of,
};
use crate::nets::{
    TwinCritic, host_net, mlp_params, mlp_sizes, resolve_state_norm, scalar, sizes, standardise,
};
use crate::sampler::Batch;

/// The rows of a batch that a term of TD3+BC's actor loss covers.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum BatchRows {
    /// Every row (TD3+BC's own loss).
    #[default]
    All,
    /// Only the rows from D, none of a model buffer's (ablations of the study).
    Data,
}

impl BatchRows {
    fn is_all(&self) -> bool {
        *self == BatchRows::All
    }

    /// Per row of `batch`: whether these rows include it.
    fn mask(self, batch: &Batch) -> Vec<bool> {
        match self {
            BatchRows::All => vec![true; batch.from_model.len()],
            BatchRows::Data => batch.from_model.iter().map(|m| !m).collect(),
        }
    }
}

/// The batch TD3+BC's actor step trains on.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum ActorBatch {
    /// The critics' batch (TD3+BC's own).
    #[default]
    Shared,
    /// A batch of its own, `batch_size` rows of D alone drawn at each actor step, so the
    /// actor sees what it sees on D alone (ablations of the study).
    Data,
}

impl ActorBatch {
    fn is_shared(&self) -> bool {
        *self == ActorBatch::Shared
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema, Validate)]
#[serde(deny_unknown_fields, default)]
pub struct Td3BcConfig {
    /// [256, 256] — actor and critic hidden layers (TD3+BC).
    #[garde(custom(rule::not_empty), inner(custom(rule::at_least(1))))]
    pub hidden: Vec<usize>,
    /// 3e-4 — the actor's learning rate (TD3+BC).
    #[garde(custom(rule::positive))]
    pub actor_lr: f64,
    /// 3e-4 — the critics' learning rate (TD3+BC).
    #[garde(custom(rule::positive))]
    pub critic_lr: f64,
    /// 2.5 — the weight α of the Q term against behaviour cloning (TD3+BC).
    #[garde(custom(rule::non_negative))]
    pub alpha: f64,
    /// 0.99 (TD3+BC).
    #[garde(custom(rule::fraction))]
    pub gamma: f64,
    /// 0.005 — Polyak rate of every target network (TD3+BC).
    #[garde(custom(rule::fraction))]
    pub tau: f64,
    /// 0.2 — σ of the target policy's smoothing noise, as a fraction of the action bound
    /// (TD3+BC).
    #[garde(custom(rule::non_negative))]
    pub policy_noise: f64,
    /// 0.5 — the smoothing noise is clipped to ±this fraction of the action bound (TD3+BC).
    #[garde(custom(rule::non_negative))]
    pub noise_clip: f64,
    /// 2 — the actor and the targets are updated every this many critic updates (TD3+BC).
    #[garde(custom(rule::at_least(1)))]
    pub policy_freq: u64,
    /// 256 (TD3+BC).
    #[garde(custom(rule::at_least(1)))]
    pub batch_size: usize,
    /// all — the rows the cloning term covers: all (TD3+BC) or data (D's rows only, none
    /// of a model buffer's). Left out of the config's JSON at its default, so keys made
    /// before it existed stay as they were.
    #[serde(skip_serializing_if = "BatchRows::is_all")]
    #[garde(skip)]
    pub clone_rows: BatchRows,
    /// all — the rows the whole actor loss covers (its Q term, λ and cloning term): all
    /// (TD3+BC) or data (D's rows only, so a model buffer reaches the actor only through
    /// the critic it trains). Left out of the config's JSON at its default, so keys made
    /// before it existed stay as they were.
    #[serde(skip_serializing_if = "BatchRows::is_all")]
    #[garde(skip)]
    pub actor_rows: BatchRows,
    /// shared — the batch the actor step trains on: shared (the critics' batch, TD3+BC)
    /// or data (`batch_size` rows of its own from D alone, drawn from the learner's
    /// generator after the critics' batch, so a model buffer reaches the actor only
    /// through the critic and the actor's batch is D alone's). `clone_rows` and
    /// `actor_rows` then apply to that batch. Left out of the config's JSON at its
    /// default, so keys made before it existed stay as they were.
    #[serde(skip_serializing_if = "ActorBatch::is_shared")]
    #[garde(skip)]
    pub actor_batch: ActorBatch,
    /// true — standardise states by the training data's mean and std (TD3+BC's
    /// `normalize`).
    #[garde(skip)]
    pub normalize_states: bool,
    /// The standardisation itself; `cobimo learn` fills it in from D ∪ B (std + 1e-3,
    /// as TD3+BC) when `normalize_states` is on and none is given.
    #[garde(skip)]
    pub state_norm: Option<Normalizer>,
    /// Action bounds m (actions in [−m, m]); none means 1 per dimension.
    #[garde(inner(inner(custom(rule::positive))))]
    pub max_action: Option<Vec<f32>>,
    /// Tests only: update through candle's autograd on the CPU too, to check the host
    /// passes against it. Never serialised, so never in a key.
    #[serde(skip)]
    #[garde(skip)]
    pub autograd: bool,
}

impl Default for Td3BcConfig {
    fn default() -> Self {
        Td3BcConfig {
            hidden: vec![256, 256],
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            alpha: 2.5,
            gamma: 0.99,
            tau: 0.005,
            policy_noise: 0.2,
            noise_clip: 0.5,
            policy_freq: 2,
            batch_size: 256,
            clone_rows: BatchRows::All,
            actor_rows: BatchRows::All,
            actor_batch: ActorBatch::Shared,
            normalize_states: true,
            state_norm: None,
            max_action: None,
            autograd: false,
        }
    }
}

/// The deterministic actor π(s) = m·tanh(f(s)) (TD3's).
#[derive(Debug, Clone)]
pub(crate) struct TanhActor {
    pub net: Mlp,
    pub max_action: Tensor,
}

impl TanhActor {
    pub fn new(
        rng: &mut ChaCha8Rng,
        obs_dim: usize,
        act_dim: usize,
        hidden: &[usize],
        max_action: &[f32],
        device: &Device,
    ) -> Result<Self> {
        Ok(TanhActor {
            net: Mlp::new(
                rng,
                &sizes(obs_dim, hidden, act_dim),
                Activation::Relu,
                device,
            )?,
            max_action: Tensor::from_slice(max_action, act_dim, device)?,
        })
    }

    pub fn forward(&self, s: &Tensor) -> Result<Tensor> {
        Ok(self
            .net
            .forward(s)?
            .tanh()?
            .broadcast_mul(&self.max_action)?)
    }
}

pub struct Td3Bc {
    pub config: Td3BcConfig,
    core: LearnerCore,
    max_action: Vec<f32>,
    norm: Option<Normalizer>,
    actor: TanhActor,
    actor_target: Mlp,
    critic: TwinCritic,
    actor_opt: Adam,
    critic_opt: Adam,
    /// The host passes' buffers, kept between updates.
    tapes: Tapes,
}

#[derive(Default)]
struct Tapes {
    target: Tape,
    critic: Tape,
    actor: Tape,
}

impl Td3Bc {
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        config: &Td3BcConfig,
        seed: u64,
        device: &Device,
    ) -> Result<Td3Bc> {
        let max_action = resolve_max_action(&config.max_action, act_dim)?;
        let norm = resolve_state_norm(config.normalize_states, &config.state_norm, obs_dim)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        // The authors' order: actor, its target copy, then the critics and theirs.
        let actor = TanhActor::new(
            &mut rng,
            obs_dim,
            act_dim,
            &config.hidden,
            &max_action,
            device,
        )?;
        let actor_target = actor.net.deep_copy()?;
        let critic = TwinCritic::new(&mut rng, obs_dim, act_dim, &config.hidden, device)?;
        Ok(Td3Bc {
            actor_opt: Adam::new(actor.net.vars(), config.actor_lr)?,
            critic_opt: Adam::new(critic.vars(), config.critic_lr)?,
            config: config.clone(),
            core: LearnerCore::new(
                Algo::Td3Bc,
                obs_dim,
                act_dim,
                config.batch_size,
                rng,
                device,
            ),
            max_action,
            norm,
            actor,
            actor_target,
            critic,
            tapes: Tapes::default(),
        })
    }

    fn normalise(&self, s: &Tensor) -> Result<Tensor> {
        standardise(&self.norm, s)
    }

    /// Q1(s, a) of the current critic for raw (unstandardised) states, one value per
    /// row (tests).
    pub fn q1(&self, obs: &[f32], actions: &[f32]) -> Result<Vec<f32>> {
        let rows = rows_of(obs, self.core.obs_dim)?;
        let s = Tensor::from_slice(obs, (rows, self.core.obs_dim), &self.core.device)?;
        let a = Tensor::from_slice(actions, (rows, self.core.act_dim), &self.core.device)?;
        Ok(TwinCritic::value(&self.critic.q[0], &self.normalise(&s)?, &a)?.to_vec1()?)
    }
}

/// TD3+BC's actor loss for Q1(s, π(s)) `[B]` and π(s), a `[B, ad]`: −λ·mean Q + mean
/// (π(s) − a)² with λ = α / mean |Q| held constant. Returns (loss, λ).
pub fn td3bc_actor_loss(q: &Tensor, pi: &Tensor, a: &Tensor, alpha: f64) -> Result<(Tensor, f64)> {
    actor_loss_on(q, pi, a, alpha, None, None)
}

/// [`td3bc_actor_loss`] with the Q term and λ over the rows `acted` marks and the
/// cloning term over those `cloned` marks (none: every row).
fn actor_loss_on(
    q: &Tensor,
    pi: &Tensor,
    a: &Tensor,
    alpha: f64,
    acted: Option<&[bool]>,
    cloned: Option<&[bool]>,
) -> Result<(Tensor, f64)> {
    let lambda = alpha / mean_over(&q.abs()?, acted)?.to_scalar::<f32>()? as f64;
    let bc = mean_over(&(pi - a)?.sqr()?, cloned)?;
    Ok((((mean_over(q, acted)? * -lambda)? + bc)?, lambda))
}

/// The mean of `x` (`[B]` or `[B, k]`) over the rows `rows` marks (none: every row).
fn mean_over(x: &Tensor, rows: Option<&[bool]>) -> Result<Tensor> {
    let Some(rows) = rows else {
        return Ok(x.mean_all()?);
    };
    let n = rows.iter().filter(|r| **r).count().max(1);
    let keep: Vec<f32> = rows.iter().map(|r| *r as u8 as f32).collect();
    let per_row = x.elem_count() / rows.len().max(1);
    let keep = match x.rank() {
        1 => Tensor::from_vec(keep, rows.len(), x.device())?,
        _ => Tensor::from_vec(keep, (rows.len(), 1), x.device())?,
    };
    Ok((x.broadcast_mul(&keep)?.sum_all()? / (n * per_row) as f64)?)
}

/// Per row of the actor's batch: Q1(s, π(s)) and the behaviour-cloning error
/// mean_j (π(s)_j − a_j)², logged by origin ([`insert_by_origin`]).
struct ActorRows {
    q: Vec<f32>,
    bc: Vec<f32>,
}

/// mean_j (π_j − a_j)² per row of `[B, ad]` actions.
fn bc_per_row(pi: &[f32], a: &[f32], ad: usize) -> Vec<f32> {
    pi.chunks(ad)
        .zip(a.chunks(ad))
        .map(|(p, x)| p.iter().zip(x).map(|(p, x)| (p - x) * (p - x)).sum::<f32>() / ad as f32)
        .collect()
}

impl Td3Bc {
    /// The update of [`OfflineLearner::update`] on host buffers: the same arithmetic as the
    /// tensor path, in the same order, drawing the same noise.
    fn update_host(&mut self, batch: &Batch) -> Result<Metrics> {
        let cfg = self.config.clone();
        let (b, od, ad) = (batch.rewards.dims1()?, self.core.obs_dim, self.core.act_dim);
        let hb = HostBatch::new(
            batch,
            &self.normalise(&batch.obs)?,
            &self.normalise(&batch.next_obs)?,
        )?;
        let (s, s2, a) = (&hb.s, &hb.s2, &hb.a);
        let eps = host_values(&self.core.noise(b, ad)?)?;
        let m = &self.max_action;
        let mut metrics = Metrics::new();

        // y = r + γ(1 − done)·min Q̄(s', clip(π̄(s') + clip(ε, ±c·m), ±m)), ε ~ N(0, (σm)²).
        let mut a2 = outputs(&[&self.actor_target], s2, b, &mut self.tapes.target)?;
        for (k, v) in a2.iter_mut().enumerate() {
            let mj = m[k % ad];
            let (sigma, clip) = (mj * cfg.policy_noise as f32, mj * cfg.noise_clip as f32);
            let smooth = (eps[k] * sigma).max(-clip).min(clip);
            *v = (v.tanh() * mj + smooth).max(-mj).min(mj);
        }
        let q2 = target_min(
            &self.critic,
            &cat_rows(s2, od, &a2, ad),
            b,
            &mut self.tapes.target,
        )?;
        let y = hb.td_targets(&q2, cfg.gamma);
        let step = critic_step(
            &self.critic,
            &cat_rows(s, od, a, ad),
            &y,
            1.0,
            &mut self.tapes.critic,
        )?;
        let none = vec![0.0; step.grads.len()];
        self.critic_opt.apply_host_grads(step.grads, &none)?;
        metrics.insert("q1".into(), step.q_mean[0]);
        metrics.insert("q2".into(), step.q_mean[1]);
        insert_by_origin(&mut metrics, "q1", &step.q1, &batch.from_model);
        metrics.insert("critic_loss".into(), step.loss);

        self.core.steps += 1;
        if self.core.steps.is_multiple_of(cfg.policy_freq.max(1)) {
            let own = match self.actor_batch_of(batch)? {
                Some(ab) => Some((
                    ab,
                    host_values(&self.normalise(&ab.obs)?)?,
                    host_values(&ab.actions)?,
                )),
                None => None,
            };
            let (ab, s, a) = match &own {
                Some((ab, s, a)) => (*ab, s.as_slice(), a.as_slice()),
                None => (batch, s.as_slice(), a.as_slice()),
            };
            let (acted, cloned) = self.actor_masks(ab);
            let b = acted.len();
            let (loss, lambda, grads, rows) = self.host_actor_step(s, a, b, &acted, &cloned)?;
            insert_by_origin(&mut metrics, "q_pi", &rows.q, &ab.from_model);
            insert_by_origin(&mut metrics, "bc", &rows.bc, &ab.from_model);
            let none = vec![0.0; grads.len()];
            self.actor_opt.apply_host_grads(grads, &none)?;
            self.critic.soft_update(cfg.tau)?;
            self.actor_target.soft_update(&self.actor.net, cfg.tau)?;
            metrics.insert("actor_loss".into(), loss);
            metrics.insert("lambda".into(), lambda);
        }
        metrics.insert("model_fraction".into(), batch.model_fraction());
        Ok(metrics)
    }

    /// [`td3bc_actor_loss`] of π(s) = m·tanh(f(s)) through Q1 held constant, and the
    /// actor's gradients: ∂/∂Q1 = −λ/n_q on the n_q rows the Q term covers (`acted`),
    /// ∂/∂π = ∂Q1/∂a·∂/∂Q1 + 2(π − a)/(n·ad) on the n rows the cloning term covers
    /// (`cloned`; all B in both for TD3+BC), then through
    /// the squash, m(1 − tanh²). Returns (loss, λ, gradients, the rows' Q1 and
    /// behaviour-cloning errors).
    fn host_actor_step(
        &mut self,
        s: &[f32],
        a: &[f32],
        b: usize,
        acted: &[bool],
        cloned: &[bool],
    ) -> Result<(f64, f64, Vec<Vec<f32>>, ActorRows)> {
        let (od, ad) = (self.core.obs_dim, self.core.act_dim);
        let nets = [&self.actor.net, &self.critic.q[0]];
        let (a_sizes, c_sizes) = (mlp_sizes(nets[0], od), mlp_sizes(nets[1], od + ad));
        let a_params = 2 * (a_sizes.len() - 1);
        let params = mlp_params(&nets);
        let (alpha, m) = (self.config.alpha, &self.max_action);
        let Tapes {
            actor: tape_a,
            critic: tape_c,
            ..
        } = &mut self.tapes;
        with_host_slices(&params, |sl| {
            let actor = host_net(&nets[..1], &a_sizes, &sl[..a_params]);
            let critic = host_net(&nets[1..], &c_sizes, &sl[a_params..]);
            actor.forward(s, b, false, tape_a);
            let (tanh, pi): (Vec<f32>, Vec<f32>) = tape_a
                .output()
                .iter()
                .enumerate()
                .map(|(k, f)| {
                    let t = f.tanh();
                    (t, t * m[k % ad])
                })
                .unzip();
            critic.forward(&cat_rows(s, od, &pi, ad), b, false, tape_c);
            let q = tape_c.output().to_vec();
            let n_q = acted.iter().filter(|r| **r).count().max(1);
            let q_acted = || q.iter().zip(acted).filter(|(_, r)| **r).map(|(v, _)| *v);
            let abs_mean = q_acted().map(f32::abs).sum::<f32>() / n_q as f32;
            let lambda = alpha / abs_mean as f64;
            let q_mean = q_acted().sum::<f32>() / n_q as f32;
            let n = cloned.iter().filter(|c| **c).count().max(1);
            let bc = pi
                .iter()
                .zip(a)
                .enumerate()
                .filter(|(k, _)| cloned[k / ad])
                .map(|(_, (p, x))| (p - x) * (p - x))
                .sum::<f32>()
                / (n * ad) as f32;
            let loss = -lambda * q_mean as f64 + bc as f64;
            let d_q = (-lambda / n_q as f64) as f32;
            let dx = critic.input_gradient(
                tape_c,
                acted.iter().map(|r| if *r { d_q } else { 0.0 }).collect(),
            );
            let k_bc = 2.0 / (n * ad) as f32;
            let d_out: Vec<f32> = (0..b * ad)
                .map(|k| {
                    let (i, j) = (k / ad, k % ad);
                    let d_bc = if cloned[i] {
                        k_bc * (pi[k] - a[k])
                    } else {
                        0.0
                    };
                    let d_pi = dx[i * (od + ad) + od + j] + d_bc;
                    d_pi * m[j] * (1.0 - tanh[k] * tanh[k])
                })
                .collect();
            let g = actor.backward(tape_a, d_out, false);
            let rows = ActorRows {
                q,
                bc: bc_per_row(&pi, a, ad),
            };
            (loss, lambda, member_grads(&g, &a_sizes, 0), rows)
        })
        .ok_or_else(not_host)
    }

    /// The actor step's own batch where `actor_batch` asks for one (none: it trains on
    /// the critics' batch).
    fn actor_batch_of<'b>(&self, batch: &'b Batch) -> Result<Option<&'b Batch>> {
        if self.config.actor_batch.is_shared() {
            return Ok(None);
        }
        match batch.actor.as_deref() {
            Some(ab) => Ok(Some(ab)),
            None => Err(crate::error::LearnError::Config {
                field: "learner.td3bc.actor_batch".into(),
                what: "is data, and the update was given no batch of D for the actor".into(),
            }),
        }
    }

    /// Per row of `batch`: whether the actor loss's Q term covers it, and whether its
    /// cloning term does (only rows the actor loss covers at all).
    fn actor_masks(&self, batch: &Batch) -> (Vec<bool>, Vec<bool>) {
        let acted = self.config.actor_rows.mask(batch);
        let cloned = self.config.clone_rows.mask(batch);
        let cloned = cloned.iter().zip(&acted).map(|(c, a)| *c && *a).collect();
        (acted, cloned)
    }

    /// The update through candle's autograd (devices other than the CPU).
    fn update_tensors(&mut self, batch: &Batch) -> Result<Metrics> {
        let cfg = &self.config;
        let b = batch.rewards.dims1()?;
        let ad = self.core.act_dim;
        let (s, s2) = (
            self.normalise(&batch.obs)?,
            self.normalise(&batch.next_obs)?,
        );
        let m = &self.actor.max_action;
        let mut metrics = Metrics::new();

        // y = r + γ(1 − done)·min Q̄(s', clip(π̄(s') + clip(ε, ±c·m), ±m)), ε ~ N(0, (σm)²).
        let eps = self.core.noise(b, ad)?;
        let clip = (m * cfg.noise_clip)?;
        let smooth = (eps.broadcast_mul(&(m * cfg.policy_noise)?)?)
            .broadcast_maximum(&clip.neg()?)?
            .broadcast_minimum(&clip)?;
        let a2 = (self.actor_target.forward(&s2)?.tanh()?.broadcast_mul(m)? + smooth)?
            .broadcast_maximum(&m.neg()?)?
            .broadcast_minimum(m)?;
        let q2 = TwinCritic::mix(&self.critic.targets(&s2, &a2)?, 1.0)?;
        let not_done = (batch.dones.neg()? + 1.0)?;
        let y = (&batch.rewards + ((not_done * q2)? * cfg.gamma)?)?.detach();
        let [q1, q2] = self.critic.both(&s, &batch.actions)?;
        let critic_loss = ((&q1 - &y)?.sqr()?.mean_all()? + (&q2 - &y)?.sqr()?.mean_all()?)?;
        self.critic_opt.backward_step(&critic_loss)?;
        metrics.insert("q1".into(), scalar(&q1.mean_all()?)?);
        metrics.insert("q2".into(), scalar(&q2.mean_all()?)?);
        insert_by_origin(&mut metrics, "q1", &q1.to_vec1::<f32>()?, &batch.from_model);
        metrics.insert("critic_loss".into(), scalar(&critic_loss)?);

        self.core.steps += 1;
        if self.core.steps.is_multiple_of(cfg.policy_freq.max(1)) {
            let (batch, s) = match self.actor_batch_of(batch)? {
                Some(ab) => (ab, self.normalise(&ab.obs)?),
                None => (batch, s),
            };
            let pi = self.actor.forward(&s)?;
            let x = Tensor::cat(&[&s, &pi], 1)?;
            let q = self.critic.q[0].forward_frozen(&x)?.squeeze(1)?;
            // Both masks are left out where they cover every row: TD3+BC's own arithmetic.
            let (acted, cloned) = self.actor_masks(batch);
            let (acted, cloned) = (
                (!cfg.actor_rows.is_all()).then_some(acted),
                (!(cfg.actor_rows.is_all() && cfg.clone_rows.is_all())).then_some(cloned),
            );
            let (actor_loss, lambda) = actor_loss_on(
                &q,
                &pi,
                &batch.actions,
                cfg.alpha,
                acted.as_deref(),
                cloned.as_deref(),
            )?;
            let pi_rows = host_values(&pi)?;
            let bc = bc_per_row(&pi_rows, &host_values(&batch.actions)?, ad);
            insert_by_origin(
                &mut metrics,
                "q_pi",
                &q.to_vec1::<f32>()?,
                &batch.from_model,
            );
            insert_by_origin(&mut metrics, "bc", &bc, &batch.from_model);
            self.actor_opt.backward_step(&actor_loss)?;
            self.critic.soft_update(cfg.tau)?;
            self.actor_target.soft_update(&self.actor.net, cfg.tau)?;
            metrics.insert("actor_loss".into(), scalar(&actor_loss)?);
            metrics.insert("lambda".into(), lambda);
        }
        metrics.insert("model_fraction".into(), batch.model_fraction());
        Ok(metrics)
    }
}

impl OfflineLearner for Td3Bc {
    core_field!();

    fn config_value(&self) -> serde_json::Value {
        let mut c = self.config.clone();
        c.max_action = Some(self.max_action.clone());
        c.state_norm = self.norm.clone();
        serde_json::to_value(c).expect("serialisable")
    }

    /// TD3+BC's `train` step: the critics every update; the actor and all targets every
    /// `policy_freq`-th (the authors count updates from 1).
    fn update(&mut self, batch: &Batch) -> Result<Metrics> {
        if host_path(&self.core.device) && !self.config.autograd {
            on_pool(|| self.update_host(batch))
        } else {
            self.update_tensors(batch)
        }
    }

    /// `batch_size` rows of D where `actor_batch` is data and the next update steps the
    /// actor.
    fn actor_batch(&self) -> Option<usize> {
        let actor_step = (self.core.steps + 1).is_multiple_of(self.config.policy_freq.max(1));
        (!self.config.actor_batch.is_shared() && actor_step).then_some(self.config.batch_size)
    }

    /// π(s); TD3+BC evaluates without exploration noise, so a sample is the same action.
    fn act(&mut self, obs: &[f32], _deterministic: bool) -> Result<Vec<f32>> {
        let rows = rows_of(obs, self.core.obs_dim)?;
        let s = Tensor::from_slice(obs, (rows, self.core.obs_dim), &self.core.device)?;
        let a = self.actor.forward(&self.normalise(&s)?)?;
        Ok(a.flatten_all()?.to_vec1()?)
    }

    fn acting_graph(&self) -> Result<Option<crate::acting::ActingGraph>> {
        Ok(Some(crate::acting::ActingGraph::from_mlp(
            &self.actor.net,
            self.core.act_dim,
            self.norm.clone(),
            &self.max_action,
        )?))
    }

    fn state(&mut self) -> LearnerState<'_> {
        let mut params = self.actor.net.named_vars("actor");
        params.extend(self.actor_target.named_vars("actor_target"));
        params.extend(self.critic.named_vars());
        LearnerState {
            params,
            optimisers: vec![
                ("actor", &mut self.actor_opt),
                ("critic", &mut self.critic_opt),
            ],
            rng: &mut self.core.rng,
            steps: &mut self.core.steps,
        }
    }
}
