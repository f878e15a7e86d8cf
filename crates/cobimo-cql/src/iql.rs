//! IQL (Kostrikov, Nair & Levine 2021): implicit Q-learning. V(s) is fitted to the
//! target critics' min Q̄(s, a) by expectile regression, the twin critics to
//! r + γ(1 − done)·V(s'), and the policy by advantage-weighted regression with weights
//! exp(β·(min Q̄ − V)) clipped at 100 — no action outside the data is ever evaluated.
//! Defaults are the authors' code and CORL's `iql.py` for locomotion: expectile τ = 0.7,
//! β = 3.0, 256-256 ReLU networks, every learning rate 3e-4, cosine decay of the actor's
//! rate over the run, Polyak 0.005, γ = 0.99, batch 256, a Gaussian actor with a
//! state-independent log σ, states standardised (CORL's `normalize`). [`IqlConfig::maze`]
//! is the authors' AntMaze setting (τ = 0.9, β = 10). The update runs in CORL's order:
//! V, then the critics, then the actor.
//!
//! On the CPU an update runs as host passes (the crate's host module): the value network,
//! the two critics and the actor each as one pass with its loss head differentiated by
//! hand; elsewhere through candle's autograd.

use candle_core::{D, Device, Tensor, Var};
use cobimo_check::{Validate, rule};
use cobimo_nn::host_mlp::{Tape, on_pool, with_host_slices};
use cobimo_nn::{Activation, Adam, Mlp, Normalizer};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::host::{
    HostBatch, cat_rows, critic_step, host_path, member_grads, not_host, outputs, target_min,
};
use crate::learner::{
    Algo, LearnerCore, LearnerState, Metrics, OfflineLearner, core_field, insert_by_origin,
    resolve_max_action, rows_of,
};
use crate::nets::{
    TwinCritic, host_net, mlp_params, mlp_sizes, resolve_state_norm, scalar, sizes, standardise,
};
use crate::sampler::Batch;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum IqlPolicy {
    /// N(m·tanh(f(s)), σ²) with a learned, state-independent log σ in [−20, 2]; loss the
    /// weighted negative log-likelihood (the authors' and CORL's default).
    Gaussian,
    /// m·tanh(f(s)); loss the weighted squared error summed over action dimensions
    /// (CORL's `DeterministicPolicy`).
    Deterministic,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema, Validate)]
#[serde(deny_unknown_fields, default)]
pub struct IqlConfig {
    /// gaussian — the policy head: `gaussian` (state-independent σ, weighted NLL; the
    /// authors' and CORL's) or `deterministic` (weighted squared error).
    #[garde(skip)]
    pub policy: IqlPolicy,
    /// [256, 256] — actor, critics and value network (IQL).
    #[garde(custom(rule::not_empty), inner(custom(rule::at_least(1))))]
    pub hidden: Vec<usize>,
    /// 3e-4 — the actor's learning rate (IQL).
    #[garde(custom(rule::positive))]
    pub actor_lr: f64,
    /// 3e-4 — the critics' learning rate (IQL).
    #[garde(custom(rule::positive))]
    pub critic_lr: f64,
    /// 3e-4 — the value network's learning rate (IQL).
    #[garde(custom(rule::positive))]
    pub value_lr: f64,
    /// The actor's rate decays as lr·(1 + cos(π t / T))/2 over T updates (IQL, CORL's
    /// `CosineAnnealingLR`); none means no decay. `cobimo learn` sets it to the run's
    /// step count when none is given.
    #[garde(inner(custom(rule::at_least(1))))]
    pub actor_lr_decay_steps: Option<u64>,
    /// 0.7 — the expectile τ of the value regression (IQL, locomotion).
    #[garde(custom(rule::open_fraction))]
    pub expectile: f64,
    /// 3.0 — inverse temperature β of the advantage weights (IQL, locomotion).
    #[garde(custom(rule::non_negative))]
    pub beta: f64,
    /// 100 — the advantage weights are clipped at this (IQL).
    #[garde(custom(rule::positive))]
    pub max_weight: f64,
    /// 0.99 (IQL).
    #[garde(custom(rule::fraction))]
    pub gamma: f64,
    /// 0.005 — Polyak rate of the target critics (IQL).
    #[garde(custom(rule::fraction))]
    pub tau: f64,
    /// 256 (IQL).
    #[garde(custom(rule::at_least(1)))]
    pub batch_size: usize,
    /// true — standardise states by the training data's mean and std (CORL's
    /// `normalize`).
    #[garde(skip)]
    pub normalize_states: bool,
    /// The standardisation; `cobimo learn` fits it on D ∪ B when none is given.
    #[garde(skip)]
    pub state_norm: Option<Normalizer>,
    /// Action bounds m; none means 1 per dimension.
    #[garde(inner(inner(custom(rule::positive))))]
    pub max_action: Option<Vec<f32>>,
    /// Tests only: update through candle's autograd on the CPU too, to check the host
    /// passes against it. Never serialised, so never in a key.
    #[serde(skip)]
    #[garde(skip)]
    pub autograd: bool,
}

impl Default for IqlConfig {
    fn default() -> Self {
        IqlConfig {
            policy: IqlPolicy::Gaussian,
            hidden: vec![256, 256],
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            value_lr: 3e-4,
            actor_lr_decay_steps: None,
            expectile: 0.7,
            beta: 3.0,
            max_weight: 100.0,
            gamma: 0.99,
            tau: 0.005,
            batch_size: 256,
            normalize_states: true,
            state_norm: None,
            max_action: None,
            autograd: false,
        }
    }
}

impl IqlConfig {
    /// The authors' AntMaze setting: expectile 0.9, β = 10 (the rest as the default).
    pub fn maze() -> IqlConfig {
        IqlConfig {
            expectile: 0.9,
            beta: 10.0,
            ..IqlConfig::default()
        }
    }
}

/// The expectile loss of advantages u = Q − V: mean |τ − 1(u < 0)|·u². Its gradient in V
/// is −2|τ − 1(u < 0)|·u / n per row.
pub fn expectile_loss(u: &Tensor, tau: f64) -> Result<Tensor> {
    let below = u.lt(0f32)?.to_dtype(u.dtype())?;
    // |τ − 1(u < 0)| = τ + (1 − 2τ)·1(u < 0).
    let weight = ((below * (1.0 - 2.0 * tau))? + tau)?;
    Ok((weight * u.sqr()?)?.mean_all()?)
}

/// IQL's advantage weights min(exp(β·u), max): constants for the actor's loss.
pub fn advantage_weights(u: &Tensor, beta: f64, max: f64) -> Result<Tensor> {
    Ok((u * beta)?.exp()?.clamp(0f64, max)?.detach())
}

pub struct Iql {
    pub config: IqlConfig,
    core: LearnerCore,
    max_action: Vec<f32>,
    norm: Option<Normalizer>,
    actor: Mlp,
    log_std: Var,
    critic: TwinCritic,
    value: Mlp,
    actor_opt: Adam,
    critic_opt: Adam,
    value_opt: Adam,
    /// The host passes' buffers, kept between updates.
    tapes: [Tape; 3],
}

impl Iql {
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        config: &IqlConfig,
        seed: u64,
        device: &Device,
    ) -> Result<Iql> {
        let max_action = resolve_max_action(&config.max_action, act_dim)?;
        let norm = resolve_state_norm(config.normalize_states, &config.state_norm, obs_dim)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        // CORL's order: critics (and their targets), value, actor; log σ starts at 0.
        let critic = TwinCritic::new(&mut rng, obs_dim, act_dim, &config.hidden, device)?;
        let value = Mlp::new(
            &mut rng,
            &sizes(obs_dim, &config.hidden, 1),
            Activation::Relu,
            device,
        )?;
        let actor = Mlp::new(
            &mut rng,
            &sizes(obs_dim, &config.hidden, act_dim),
            Activation::Relu,
            device,
        )?;
        let log_std = Var::zeros(act_dim, candle_core::DType::F32, device)?;
        let mut actor_vars = actor.vars();
        if config.policy == IqlPolicy::Gaussian {
            actor_vars.push(log_std.clone());
        }
        Ok(Iql {
            actor_opt: Adam::new(actor_vars, config.actor_lr)?,
            critic_opt: Adam::new(critic.vars(), config.critic_lr)?,
            value_opt: Adam::new(value.vars(), config.value_lr)?,
            config: config.clone(),
            core: LearnerCore::new(Algo::Iql, obs_dim, act_dim, config.batch_size, rng, device),
            max_action,
            norm,
            actor,
            log_std,
            critic,
            value,
            tapes: Default::default(),
        })
    }

    fn normalise(&self, s: &Tensor) -> Result<Tensor> {
        standardise(&self.norm, s)
    }

    fn mean_action(&self, s: &Tensor) -> Result<Tensor> {
        let m = Tensor::from_slice(&self.max_action, self.core.act_dim, &self.core.device)?;
        Ok(self.actor.forward(s)?.tanh()?.broadcast_mul(&m)?)
    }

    fn clamped_log_std(&self) -> Result<Tensor> {
        Ok(self.log_std.as_tensor().clamp(-20f32, 2f32)?)
    }

    /// V(s) for raw (unstandardised) states (tests).
    pub fn values(&self, obs: &[f32]) -> Result<Vec<f32>> {
        let rows = rows_of(obs, self.core.obs_dim)?;
        let s = Tensor::from_slice(obs, (rows, self.core.obs_dim), &self.core.device)?;
        Ok(self
            .value
            .forward(&self.normalise(&s)?)?
            .squeeze(1)?
            .to_vec1()?)
    }

    /// The actor's learning rate at update `t` (0-based).
    fn actor_lr_at(&self, t: u64) -> f64 {
        match self.config.actor_lr_decay_steps {
            Some(total) if total > 0 => {
                let frac = t.min(total) as f64 / total as f64;
                self.config.actor_lr * 0.5 * (1.0 + (std::f64::consts::PI * frac).cos())
            }
            _ => self.config.actor_lr,
        }
    }
}

/// The value step's block results: Σ weighted u², Σ V, and u = Q̄ − V per row.
type ValueBlock = (f64, f64, Vec<f32>);

impl Iql {
    /// The update of [`OfflineLearner::update`] on host buffers, in the same order.
    fn update_host(&mut self, batch: &Batch) -> Result<Metrics> {
        let cfg = self.config.clone();
        let (b, od, ad) = (batch.rewards.dims1()?, self.core.obs_dim, self.core.act_dim);
        let hb = HostBatch::new(
            batch,
            &self.normalise(&batch.obs)?,
            &self.normalise(&batch.next_obs)?,
        )?;
        let (s, s2, a) = (&hb.s, &hb.s2, &hb.a);
        // Taken for the update (an error leaves fresh ones behind).
        let mut tapes = std::mem::take(&mut self.tapes);
        let [t_value, t_critic, t_actor] = &mut tapes;
        let mut metrics = Metrics::new();

        // V towards the expectile of min Q̄(s, a): ∂/∂V = −2|τ − 1(u < 0)|·u / B.
        let next_v = outputs(&[&self.value], s2, b, t_value)?;
        let x = cat_rows(s, od, a, ad);
        let q_target = target_min(&self.critic, &x, b, t_critic)?;
        let sizes = mlp_sizes(&self.value, od);
        let tau = cfg.expectile as f32;
        let (value_grads, value_loss, v_mean, adv) =
            with_host_slices(&mlp_params(&[&self.value]), |sl| {
                let net = host_net(&[&self.value], &sizes, sl);
                let (g, blocks) = net.train_pass(s, b, false, t_value, 64, |blk| -> ValueBlock {
                    let (mut loss, mut v_sum) = (0f64, 0f64);
                    let mut u_blk = Vec::with_capacity(blk.output.len());
                    for (i, (v, d)) in blk.output.iter().zip(blk.grad.iter_mut()).enumerate() {
                        let u = q_target[blk.first_row + i] - v;
                        let w = if u < 0.0 { 1.0 - tau } else { tau };
                        loss += (w * u * u) as f64;
                        v_sum += *v as f64;
                        *d = -2.0 * w * u / b as f32;
                        u_blk.push(u);
                    }
                    (loss, v_sum, u_blk)
                });
                let (mut loss, mut v_sum, mut adv) = (0f64, 0f64, Vec::with_capacity(b));
                for (l, v, u) in blocks {
                    loss += l;
                    v_sum += v;
                    adv.extend(u);
                }
                (
                    member_grads(&g, &sizes, 0),
                    loss / b as f64,
                    v_sum / b as f64,
                    adv,
                )
            })
            .ok_or_else(not_host)?;
        let none = vec![0.0; value_grads.len()];
        self.value_opt.apply_host_grads(value_grads, &none)?;
        metrics.insert("value_loss".into(), value_loss);
        metrics.insert("v".into(), v_mean);

        // Critics towards r + γ(1 − done)·V(s'), the loss averaged over the two.
        let y = hb.td_targets(&next_v, cfg.gamma);
        let step = critic_step(&self.critic, &x, &y, 0.5, t_critic)?;
        let none = vec![0.0; step.grads.len()];
        self.critic_opt.apply_host_grads(step.grads, &none)?;
        self.critic.soft_update(cfg.tau)?;
        metrics.insert("q1".into(), step.q_mean[0]);
        metrics.insert("q2".into(), step.q_mean[1]);
        insert_by_origin(&mut metrics, "q1", &step.q1, &batch.from_model);
        metrics.insert("critic_loss".into(), step.loss);

        // Advantage-weighted regression of the policy on the data's actions.
        let (beta, max_w) = (cfg.beta as f32, cfg.max_weight as f32);
        let w: Vec<f32> = adv
            .iter()
            .map(|u| (u * beta).exp().clamp(0.0, max_w))
            .collect();
        let (actor_loss, grads) = self.host_actor_step(s, a, &w, t_actor)?;
        self.actor_opt.lr = self.actor_lr_at(self.core.steps);
        let none = vec![0.0; grads.len()];
        self.actor_opt.apply_host_grads(grads, &none)?;
        metrics.insert("actor_loss".into(), actor_loss);
        metrics.insert("actor_lr".into(), self.actor_opt.lr);
        metrics.insert("model_fraction".into(), batch.model_fraction());
        self.core.steps += 1;
        self.tapes = tapes;
        Ok(metrics)
    }

    /// The weighted regression loss mean_i w_i·ℓ_i of the mean action μ = m·tanh(f(s))
    /// and its gradients (the actor's, then log σ's for the Gaussian policy):
    /// deterministic ℓ = Σ_j (μ − a)², ∂ℓ/∂μ = 2(μ − a); Gaussian
    /// ℓ = Σ_j ½((μ − a)/σ)² + log σ + ½ log 2π, ∂ℓ/∂μ = (μ − a)/σ², ∂ℓ/∂log σ =
    /// 1 − ((μ − a)/σ)² (zero where log σ sits outside its clamp [−20, 2]).
    fn host_actor_step(
        &self,
        s: &[f32],
        a: &[f32],
        w: &[f32],
        tape: &mut Tape,
    ) -> Result<(f64, Vec<Vec<f32>>)> {
        let (b, od, ad) = (w.len(), self.core.obs_dim, self.core.act_dim);
        let sizes = mlp_sizes(&self.actor, od);
        let gaussian = self.config.policy == IqlPolicy::Gaussian;
        let mut tensors = mlp_params(&[&self.actor]);
        tensors.push(self.log_std.as_tensor());
        let m = &self.max_action;
        with_host_slices(&tensors, |sl| {
            let net = host_net(&[&self.actor], &sizes, &sl[..sl.len() - 1]);
            let raw_ls = sl[sl.len() - 1];
            let ls: Vec<f32> = raw_ls.iter().map(|v| v.clamp(-20.0, 2.0)).collect();
            let inv_var: Vec<f32> = ls.iter().map(|l| (-2.0 * l).exp()).collect();
            let half_log_2pi = 0.5 * (2.0 * std::f32::consts::PI).ln();
            net.forward(s, b, false, tape);
            let f = tape.output();
            let mut d_out = vec![0f32; b * ad];
            let mut d_ls = vec![0f32; ad];
            let mut loss = 0f64;
            for (i, &wi) in w.iter().enumerate() {
                let mut row = 0f32;
                for j in 0..ad {
                    let k = i * ad + j;
                    let t = f[k].tanh();
                    let err = t * m[j] - a[k];
                    let d_mu = if gaussian {
                        let z2 = err * err * inv_var[j];
                        row += 0.5 * z2 + ls[j] + half_log_2pi;
                        d_ls[j] += wi * (1.0 - z2) / b as f32;
                        wi * err * inv_var[j] / b as f32
                    } else {
                        row += err * err;
                        2.0 * wi * err / b as f32
                    };
                    d_out[k] = d_mu * m[j] * (1.0 - t * t);
                }
                loss += (wi * row) as f64;
            }
            let g = net.backward(tape, d_out, false);
            let mut grads = member_grads(&g, &sizes, 0);
            if gaussian {
                for (d, raw) in d_ls.iter_mut().zip(raw_ls) {
                    if !(*raw > -20.0 && *raw < 2.0) {
                        *d = 0.0;
                    }
                }
                grads.push(d_ls);
            }
            (loss / b as f64, grads)
        })
        .ok_or_else(not_host)
    }

    /// The update through candle's autograd (devices other than the CPU).
    fn update_tensors(&mut self, batch: &Batch) -> Result<Metrics> {
        let cfg = self.config.clone();
        let (s, s2) = (
            self.normalise(&batch.obs)?,
            self.normalise(&batch.next_obs)?,
        );
        let a = &batch.actions;
        let mut metrics = Metrics::new();

        // V towards the expectile of min Q̄(s, a).
        let next_v = self.value.forward(&s2)?.squeeze(1)?.detach();
        let q_target = TwinCritic::mix(&self.critic.targets(&s, a)?, 1.0)?.detach();
        let v = self.value.forward(&s)?.squeeze(1)?;
        let adv = (&q_target - &v)?;
        let value_loss = expectile_loss(&adv, cfg.expectile)?;
        self.value_opt.backward_step(&value_loss)?;
        let adv = adv.detach();
        metrics.insert("value_loss".into(), scalar(&value_loss)?);
        metrics.insert("v".into(), scalar(&v.mean_all()?)?);

        // Critics towards r + γ(1 − done)·V(s'), the loss averaged over the two.
        let not_done = (batch.dones.neg()? + 1.0)?;
        let y = (&batch.rewards + ((not_done * next_v)? * cfg.gamma)?)?.detach();
        let [q1, q2] = self.critic.both(&s, a)?;
        let critic_loss =
            (((&q1 - &y)?.sqr()?.mean_all()? + (&q2 - &y)?.sqr()?.mean_all()?)? * 0.5)?;
        self.critic_opt.backward_step(&critic_loss)?;
        self.critic.soft_update(cfg.tau)?;
        metrics.insert("q1".into(), scalar(&q1.mean_all()?)?);
        metrics.insert("q2".into(), scalar(&q2.mean_all()?)?);
        insert_by_origin(&mut metrics, "q1", &q1.to_vec1::<f32>()?, &batch.from_model);
        metrics.insert("critic_loss".into(), scalar(&critic_loss)?);

        // Advantage-weighted regression of the policy on the data's actions.
        let w = advantage_weights(&adv, cfg.beta, cfg.max_weight)?;
        let mean = self.mean_action(&s)?;
        let err = (mean - a)?;
        let per_row = match cfg.policy {
            IqlPolicy::Deterministic => err.sqr()?.sum(D::Minus1)?,
            IqlPolicy::Gaussian => {
                let log_std = self.clamped_log_std()?;
                let z2 = err.broadcast_div(&log_std.exp()?)?.sqr()?;
                let nll = ((z2 * 0.5)?.broadcast_add(&log_std)?
                    + 0.5 * (2.0 * std::f64::consts::PI).ln())?;
                nll.sum(D::Minus1)?
            }
        };
        let actor_loss = (w * per_row)?.mean_all()?;
        self.actor_opt.lr = self.actor_lr_at(self.core.steps);
        self.actor_opt.backward_step(&actor_loss)?;
        metrics.insert("actor_loss".into(), scalar(&actor_loss)?);
        metrics.insert("actor_lr".into(), self.actor_opt.lr);
        metrics.insert("model_fraction".into(), batch.model_fraction());
        self.core.steps += 1;
        Ok(metrics)
    }
}

impl OfflineLearner for Iql {
    core_field!();

    fn config_value(&self) -> serde_json::Value {
        let mut c = self.config.clone();
        c.max_action = Some(self.max_action.clone());
        c.state_norm = self.norm.clone();
        serde_json::to_value(c).expect("serialisable")
    }

    /// One update of V, the critics (and their targets) and the actor, in CORL's order.
    fn update(&mut self, batch: &Batch) -> Result<Metrics> {
        if host_path(&self.core.device) && !self.config.autograd {
            on_pool(|| self.update_host(batch))
        } else {
            self.update_tensors(batch)
        }
    }

    /// The mean action, or (Gaussian) a sample clipped to the action bounds.
    fn act(&mut self, obs: &[f32], deterministic: bool) -> Result<Vec<f32>> {
        let rows = rows_of(obs, self.core.obs_dim)?;
        let s = Tensor::from_slice(obs, (rows, self.core.obs_dim), &self.core.device)?;
        let mean = self.mean_action(&self.normalise(&s)?)?;
        let a = if deterministic || self.config.policy == IqlPolicy::Deterministic {
            mean
        } else {
            let m = Tensor::from_slice(&self.max_action, self.core.act_dim, &self.core.device)?;
            let eps = self.core.noise(rows, self.core.act_dim)?;
            (mean + eps.broadcast_mul(&self.clamped_log_std()?.exp()?)?)?
                .broadcast_maximum(&m.neg()?)?
                .broadcast_minimum(&m)?
        };
        Ok(a.flatten_all()?.to_vec1()?)
    }

    fn acting_graph(&self) -> Result<Option<crate::acting::ActingGraph>> {
        Ok(Some(crate::acting::ActingGraph::from_mlp(
            &self.actor,
            self.core.act_dim,
            self.norm.clone(),
            &self.max_action,
        )?))
    }

    fn state(&mut self) -> LearnerState<'_> {
        let mut params = self.actor.named_vars("actor");
        params.push(("actor_log_std".into(), self.log_std.clone()));
        params.extend(self.critic.named_vars());
        params.extend(self.value.named_vars("value"));
        LearnerState {
            params,
            optimisers: vec![
                ("actor", &mut self.actor_opt),
                ("critic", &mut self.critic_opt),
                ("value", &mut self.value_opt),
            ],
            rng: &mut self.core.rng,
            steps: &mut self.core.steps,
        }
    }
}
