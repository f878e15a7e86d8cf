//! CQL (Kumar et al. 2020) on a SAC backbone (Haarnoja et al. 2018). Defaults follow
//! OfflineRL-Kit's CQL, which uses the CQL paper's: twin critics and Polyak targets
//! (τ = 0.005), tanh-Gaussian actor, automatic entropy tuning to −|A|, γ = 0.99, CQL(H)
//! with importance-sampled log-sum-exp over 10 uniform, 10 current-policy and 10
//! next-policy actions, temperature 1, weight 5, actor lr 1e-4, critic lr 3e-4, batch 256,
//! 3 × 256 hidden units.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{D, Device, Tensor, Var};
use cobimo_nn::io::{load_json, load_tensors, save_json, save_tensors, take};
use cobimo_nn::{Activation, Adam, Mlp, init, softplus};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{LearnError, Result};
use crate::sampler::Batch;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CqlConfig {
    /// [256, 256, 256] — actor and critic hidden layers (CQL, OfflineRL-Kit).
    pub hidden: Vec<usize>,
    /// 1e-4 — actor learning rate (OfflineRL-Kit's CQL).
    pub actor_lr: f64,
    /// 3e-4 — critic learning rate (CQL).
    pub critic_lr: f64,
    /// 1e-4 — entropy-temperature learning rate (OfflineRL-Kit).
    pub alpha_lr: f64,
    /// 0.99 (CQL).
    pub gamma: f64,
    /// 0.005 — Polyak rate of the target critics (SAC).
    pub tau: f64,
    /// 256 (CQL).
    pub batch_size: usize,
    /// 10 — actions per state in each of the three groups of the penalty (CQL).
    pub num_actions: usize,
    /// 1.0 — log-sum-exp temperature (CQL).
    pub temperature: f64,
    /// 5.0 — conservative weight α (the default; CQL used 5 or 10 on Gym tasks).
    pub cql_weight: f64,
    /// false — tune the conservative weight by a Lagrange multiplier (CQL's variant).
    pub with_lagrange: bool,
    /// 10.0 — the Lagrange version's threshold τ on the penalty (OfflineRL-Kit).
    pub lagrange_threshold: f64,
    /// true — learn the entropy temperature towards `target_entropy` (SAC).
    pub auto_alpha: bool,
    /// Target entropy; none means −|A| (SAC).
    pub target_entropy: Option<f64>,
    /// 0.2 — the temperature when `auto_alpha` is off (SAC).
    pub alpha: f64,
    /// true — subtract α log π in the critic target (OfflineRL-Kit's `deterministic_backup`
    /// is false for Gym tasks).
    pub backup_entropy: bool,
    /// Actions are `max_action · tanh(u)`; none means 1 in every dimension (D4RL's bounds).
    pub max_action: Option<Vec<f32>>,
}

impl Default for CqlConfig {
    fn default() -> Self {
        CqlConfig {
            hidden: vec![256; 3],
            actor_lr: 1e-4,
            critic_lr: 3e-4,
            alpha_lr: 1e-4,
            gamma: 0.99,
            tau: 0.005,
            batch_size: 256,
            num_actions: 10,
            temperature: 1.0,
            cql_weight: 5.0,
            with_lagrange: false,
            lagrange_threshold: 10.0,
            auto_alpha: true,
            target_entropy: None,
            alpha: 0.2,
            backup_entropy: true,
            max_action: None,
        }
    }
}

/// What the CQL(H) penalty of one critic is computed from. Shapes: `q_data` `[B]`, the
/// rest `[B, N]`; `log_uniform` is the log density of the uniform proposal.
pub struct PenaltyInputs<'a> {
    pub q_data: &'a Tensor,
    pub q_rand: &'a Tensor,
    pub log_uniform: f64,
    pub q_next: &'a Tensor,
    pub logp_next: &'a Tensor,
    pub q_curr: &'a Tensor,
    pub logp_curr: &'a Tensor,
}

/// The CQL(H) penalty (CQL's importance-sampled estimate of log ∫ exp Q): per state,
/// log-sum-exp at temperature T over the 3N values
/// `[Q(s, a_rand) − log U, Q(s, a_next) − log π(a_next|s'), Q(s, a_curr) − log π(a_curr|s)]`,
/// averaged over states, minus the mean Q of the data actions.
pub fn cql_penalty(p: &PenaltyInputs, temperature: f64) -> Result<Tensor> {
    let cat = Tensor::cat(
        &[
            (p.q_rand - p.log_uniform)?,
            (p.q_next - p.logp_next)?,
            (p.q_curr - p.logp_curr)?,
        ],
        1,
    )?;
    let x = (cat / temperature)?;
    let m = x.max_keepdim(1)?;
    let lse = (x.broadcast_sub(&m)?.exp()?.sum_keepdim(1)?.log()? + m)?.squeeze(1)?;
    Ok(((lse * temperature)?.mean_all()? - p.q_data.mean_all()?)?)
}

/// Checkpointed state beyond the weights.
#[derive(Debug, Serialize, Deserialize)]
struct Meta {
    config: CqlConfig,
    obs_dim: usize,
    act_dim: usize,
    steps: u64,
    rng_seed: String,
    rng_word_pos: String,
    opt_steps: [u64; 4],
}

pub struct Cql {
    pub config: CqlConfig,
    obs_dim: usize,
    act_dim: usize,
    actor: Mlp,
    q: [Mlp; 2],
    q_target: [Mlp; 2],
    log_alpha: Var,
    log_cql_alpha: Var,
    actor_opt: Adam,
    critic_opt: Adam,
    alpha_opt: Adam,
    cql_alpha_opt: Adam,
    max_action: Vec<f32>,
    rng: ChaCha8Rng,
    steps: u64,
    device: Device,
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

impl Cql {
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        config: &CqlConfig,
        seed: u64,
        device: &Device,
    ) -> Result<Cql> {
        let max_action = config
            .max_action
            .clone()
            .unwrap_or_else(|| vec![1.0; act_dim]);
        if max_action.len() != act_dim {
            return Err(LearnError::Config {
                field: "max_action".into(),
                what: format!("has {} values, actions have {act_dim}", max_action.len()),
            });
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let sizes = |i: usize, o: usize| {
            let mut v = vec![i];
            v.extend(&config.hidden);
            v.push(o);
            v
        };
        let actor = Mlp::new(
            &mut rng,
            &sizes(obs_dim, 2 * act_dim),
            Activation::Relu,
            device,
        )?;
        let q1 = Mlp::new(
            &mut rng,
            &sizes(obs_dim + act_dim, 1),
            Activation::Relu,
            device,
        )?;
        let q2 = Mlp::new(
            &mut rng,
            &sizes(obs_dim + act_dim, 1),
            Activation::Relu,
            device,
        )?;
        let copy = |m: &Mlp| -> Result<Mlp> {
            let mut c = m.clone();
            for l in c.layers.iter_mut() {
                l.weight = Var::from_tensor(&l.weight.as_tensor().copy()?)?;
                l.bias = Var::from_tensor(&l.bias.as_tensor().copy()?)?;
            }
            Ok(c)
        };
        let q_target = [copy(&q1)?, copy(&q2)?];
        let log_alpha = Var::from_tensor(&Tensor::new(
            &[config.alpha.ln() as f32 * (!config.auto_alpha) as u8 as f32],
            device,
        )?)?;
        let log_cql_alpha = Var::from_tensor(&Tensor::new(&[0f32], device)?)?;
        let mut critic_vars = q1.vars();
        critic_vars.extend(q2.vars());
        Ok(Cql {
            actor_opt: Adam::new(actor.vars(), config.actor_lr)?,
            critic_opt: Adam::new(critic_vars, config.critic_lr)?,
            alpha_opt: Adam::new(vec![log_alpha.clone()], config.alpha_lr)?,
            cql_alpha_opt: Adam::new(vec![log_cql_alpha.clone()], config.critic_lr)?,
            config: config.clone(),
            obs_dim,
            act_dim,
            actor,
            q: [q1, q2],
            q_target,
            log_alpha,
            log_cql_alpha,
            max_action,
            rng,
            steps: 0,
            device: device.clone(),
        })
    }

    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// The learner's generator: minibatch sampling draws from it too, so a checkpoint
    /// resumes the exact stream.
    pub fn rng(&mut self) -> &mut ChaCha8Rng {
        &mut self.rng
    }

    fn max_action_tensor(&self) -> Result<Tensor> {
        Ok(Tensor::from_slice(
            &self.max_action,
            self.act_dim,
            &self.device,
        )?)
    }

    /// Tanh-Gaussian actions and their log-probabilities for states `s` `[N, od]` with
    /// standard normal `noise` `[N, ad]`: a = m·tanh(μ + σε), log π = Σ log N(u) −
    /// Σ log(m(1 − tanh²u)), the latter as 2(log 2 − u − softplus(−2u)) for stability.
    fn policy(&self, s: &Tensor, noise: &Tensor) -> Result<(Tensor, Tensor)> {
        let ad = self.act_dim;
        let h = self.actor.forward(s)?;
        let mu = h.narrow(D::Minus1, 0, ad)?;
        let log_std = h.narrow(D::Minus1, ad, ad)?.clamp(-20f32, 2f32)?;
        let u = (&mu + (log_std.exp()? * noise)?)?;
        let m = self.max_action_tensor()?;
        let a = u.tanh()?.broadcast_mul(&m)?;
        let gauss =
            (((noise.sqr()? * -0.5)? - &log_std)? - 0.5 * (2.0 * std::f64::consts::PI).ln())?;
        let squash = ((((u.neg()? + std::f64::consts::LN_2)? - softplus(&(u * -2.0)?)?)? * 2.0)?
            .broadcast_add(&m.log()?))?;
        Ok((a, (gauss - squash)?.sum(D::Minus1)?))
    }

    fn q_value(net: &Mlp, s: &Tensor, a: &Tensor) -> Result<Tensor> {
        Ok(net.forward(&Tensor::cat(&[s, a], 1)?)?.squeeze(1)?)
    }

    fn noise(&mut self, rows: usize) -> Result<Tensor> {
        Ok(init::standard_normal(
            &mut self.rng,
            &[rows, self.act_dim],
            &self.device,
        )?)
    }

    fn alpha(&self) -> Result<Tensor> {
        Ok(self.log_alpha.as_tensor().exp()?)
    }

    /// One gradient step of actor, temperature and critics, then the target update.
    /// Returns the step's metrics.
    pub fn update(&mut self, batch: &Batch) -> Result<BTreeMap<String, f64>> {
        let cfg = self.config.clone();
        let b = batch.rewards.dims1()?;
        let (od, ad, n) = (self.obs_dim, self.act_dim, cfg.num_actions);
        let s = &batch.obs;
        let mut metrics = BTreeMap::new();

        // Actor and temperature (SAC), against the critics before their update.
        let noise = self.noise(b)?;
        let (a_pi, logp_pi) = self.policy(s, &noise)?;
        let alpha = self.alpha()?.detach();
        let q_pi =
            Self::q_value(&self.q[0], s, &a_pi)?.minimum(&Self::q_value(&self.q[1], s, &a_pi)?)?;
        let actor_loss = (logp_pi.broadcast_mul(&alpha)? - &q_pi)?.mean_all()?;
        let grads = actor_loss.backward()?;
        self.actor_opt.apply(&grads)?;
        let target_entropy = cfg.target_entropy.unwrap_or(-(ad as f64));
        if cfg.auto_alpha {
            let alpha_loss = (self
                .log_alpha
                .as_tensor()
                .broadcast_mul(&(logp_pi.detach() + target_entropy)?)?
                .mean_all()?
                * -1.0)?;
            self.alpha_opt.backward_step(&alpha_loss)?;
        }
        metrics.insert("actor_loss".into(), actor_loss.to_scalar::<f32>()? as f64);
        metrics.insert(
            "entropy".into(),
            -(logp_pi.mean_all()?.to_scalar::<f32>()? as f64),
        );
        let alpha = self.alpha()?.detach();
        metrics.insert("alpha".into(), alpha.to_vec1::<f32>()?[0] as f64);

        // One actor pass, without gradients, for the target's next actions and the
        // penalty's current- and next-policy actions: [s' (B); s ×N (BN); s' ×N (BN)].
        let rep = |x: &Tensor| -> Result<Tensor> {
            Ok(x.unsqueeze(1)?.repeat((1, n, 1))?.reshape((b * n, od))?)
        };
        let s_rep = rep(s)?;
        let s2_rep = rep(&batch.next_obs)?;
        let inputs = Tensor::cat(&[&batch.next_obs, &s_rep, &s2_rep], 0)?;
        let noise = self.noise(b + 2 * b * n)?;
        let (acts, logps) = self.policy(&inputs, &noise)?;
        let (acts, logps) = (acts.detach(), logps.detach());
        let a2 = acts.narrow(0, 0, b)?;
        let a_curr = acts.narrow(0, b, b * n)?;
        let a_next = acts.narrow(0, b + b * n, b * n)?;
        let logp2 = logps.narrow(0, 0, b)?;
        let logp_curr = logps.narrow(0, b, b * n)?.reshape((b, n))?;
        let logp_next = logps.narrow(0, b + b * n, b * n)?.reshape((b, n))?;

        // Target: r + γ(1 − done)(min Q̄(s', a') − α log π(a'|s')).
        let mut q_next_t = Self::q_value(&self.q_target[0], &batch.next_obs, &a2)?
            .minimum(&Self::q_value(&self.q_target[1], &batch.next_obs, &a2)?)?;
        if cfg.backup_entropy {
            q_next_t = (q_next_t - logp2.broadcast_mul(&alpha)?)?;
        }
        let not_done = (batch.dones.neg()? + 1.0)?;
        let y = (&batch.rewards + ((not_done * q_next_t)? * cfg.gamma)?)?.detach();

        // Uniform actions in the box, density Π 1/(2 m_j).
        let rand: Vec<f32> = (0..b * n)
            .flat_map(|_| self.max_action.clone())
            .map(|m| self.rng.random_range(-m..=m))
            .collect();
        let a_rand = Tensor::from_vec(rand, (b * n, ad), &self.device)?;
        let log_uniform: f64 = self
            .max_action
            .iter()
            .map(|m| -(2.0 * *m as f64).ln())
            .sum();

        // One critic pass per critic over [data; uniform; current; next] actions.
        let s_all = Tensor::cat(&[s, &s_rep, &s_rep, &s_rep], 0)?;
        let a_all = Tensor::cat(&[&batch.actions, &a_rand, &a_curr, &a_next], 0)?;
        let mut critic_loss = Tensor::zeros((), candle_core::DType::F32, &self.device)?;
        let cql_alpha = self
            .log_cql_alpha
            .as_tensor()
            .exp()?
            .clamp(0f32, 1e6f32)?
            .squeeze(0)?;
        let mut penalties = Vec::new();
        for (i, net) in self.q.iter().enumerate() {
            let q = Self::q_value(net, &s_all, &a_all)?;
            let q_data = q.narrow(0, 0, b)?;
            let q_rand = q.narrow(0, b, b * n)?.reshape((b, n))?;
            let q_curr = q.narrow(0, b + b * n, b * n)?.reshape((b, n))?;
            let q_nxt = q.narrow(0, b + 2 * b * n, b * n)?.reshape((b, n))?;
            let mse = (&q_data - &y)?.sqr()?.mean_all()?;
            let inputs = PenaltyInputs {
                q_data: &q_data,
                q_rand: &q_rand,
                log_uniform,
                q_next: &q_nxt,
                logp_next: &logp_next,
                q_curr: &q_curr,
                logp_curr: &logp_curr,
            };
            let pen = (cql_penalty(&inputs, cfg.temperature)? * cfg.cql_weight)?;
            let pen = if cfg.with_lagrange {
                (pen - cfg.lagrange_threshold)?.broadcast_mul(&cql_alpha.detach())?
            } else {
                pen
            };
            metrics.insert(
                format!("q{}", i + 1),
                q_data.mean_all()?.to_scalar::<f32>()? as f64,
            );
            metrics.insert(
                format!("cql_penalty{}", i + 1),
                pen.to_scalar::<f32>()? as f64,
            );
            critic_loss = ((critic_loss + mse)? + &pen)?;
            penalties.push(pen.detach());
        }
        metrics.insert("critic_loss".into(), critic_loss.to_scalar::<f32>()? as f64);
        let grads = critic_loss.backward()?;
        self.critic_opt.apply(&grads)?;
        if cfg.with_lagrange {
            // Raise the multiplier while the penalty exceeds the threshold.
            let lag = ((&penalties[0] + &penalties[1])? * -0.5)?.broadcast_mul(&cql_alpha)?;
            self.cql_alpha_opt.backward_step(&lag)?;
        }
        for (t, q) in self.q_target.iter().zip(&self.q) {
            for (lt, lq) in t.layers.iter().zip(&q.layers) {
                for (vt, vq) in [(&lt.weight, &lq.weight), (&lt.bias, &lq.bias)] {
                    vt.set(&((vt.as_tensor() * (1.0 - cfg.tau))? + (vq.as_tensor() * cfg.tau)?)?)?;
                }
            }
        }
        metrics.insert("model_fraction".into(), batch.model_fraction);
        self.steps += 1;
        Ok(metrics)
    }

    /// Actions for observations `[B, od]`: the tanh of the mean, or a sample.
    pub fn act(&mut self, obs: &[f32], deterministic: bool) -> Result<Vec<f32>> {
        let od = self.obs_dim;
        if obs.is_empty() || !obs.len().is_multiple_of(od) {
            return Err(LearnError::Dims(format!(
                "got {} observation values; the policy takes rows of {od}",
                obs.len()
            )));
        }
        let rows = obs.len() / od;
        let s = Tensor::from_slice(obs, (rows, od), &self.device)?;
        let a = if deterministic {
            let mu = self.actor.forward(&s)?.narrow(D::Minus1, 0, self.act_dim)?;
            mu.tanh()?.broadcast_mul(&self.max_action_tensor()?)?
        } else {
            let noise = self.noise(rows)?;
            self.policy(&s, &noise)?.0
        };
        Ok(a.flatten_all()?.to_vec1()?)
    }

    fn named(&self) -> BTreeMap<String, Tensor> {
        let mut t = BTreeMap::new();
        t.extend(self.actor.named("actor"));
        t.extend(self.q[0].named("q1"));
        t.extend(self.q[1].named("q2"));
        t.extend(self.q_target[0].named("q1_target"));
        t.extend(self.q_target[1].named("q2_target"));
        t.insert("log_alpha".into(), self.log_alpha.as_tensor().clone());
        t.insert(
            "log_cql_alpha".into(),
            self.log_cql_alpha.as_tensor().clone(),
        );
        for (name, opt) in [
            ("actor", &self.actor_opt),
            ("critic", &self.critic_opt),
            ("alpha", &self.alpha_opt),
            ("cql_alpha", &self.cql_alpha_opt),
        ] {
            let (m, v) = opt.moments();
            for (i, (m, v)) in m.iter().zip(v).enumerate() {
                t.insert(format!("opt.{name}.m.{i}"), m.clone());
                t.insert(format!("opt.{name}.v.{i}"), v.clone());
            }
        }
        t
    }

    /// Writes weights, targets, temperatures, optimiser moments (`cql.safetensors`) and
    /// config, step count and generator position (`cql.json`): a full checkpoint.
    pub fn save(&self, dir: &Path) -> Result<()> {
        save_tensors(&self.named(), &dir.join("cql.safetensors"))?;
        let meta = Meta {
            config: self.config.clone(),
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            steps: self.steps,
            rng_seed: hex(&self.rng.get_seed()),
            rng_word_pos: self.rng.get_word_pos().to_string(),
            opt_steps: [
                self.actor_opt.step,
                self.critic_opt.step,
                self.alpha_opt.step,
                self.cql_alpha_opt.step,
            ],
        };
        save_json(&meta, &dir.join("cql.json"))?;
        Ok(())
    }

    /// Restores a checkpoint written by [`Cql::save`]; training continues exactly.
    pub fn load(dir: &Path, device: &Device) -> Result<Cql> {
        let meta: Meta = load_json(&dir.join("cql.json"))?;
        let path = dir.join("cql.safetensors");
        let mut t = load_tensors(&path, device)?;
        let mut cql = Cql::new(meta.obs_dim, meta.act_dim, &meta.config, 0, device)?;
        let mut fill = |name: &str, var: &Var| -> Result<()> {
            let dims = var.as_tensor().dims().to_vec();
            var.set(&take(&mut t, &path, name, &dims)?)?;
            Ok(())
        };
        for (prefix, net) in [
            ("actor", &cql.actor),
            ("q1", &cql.q[0]),
            ("q2", &cql.q[1]),
            ("q1_target", &cql.q_target[0]),
            ("q2_target", &cql.q_target[1]),
        ] {
            for (i, l) in net.layers.iter().enumerate() {
                fill(&format!("{prefix}.{i}.weight"), &l.weight)?;
                fill(&format!("{prefix}.{i}.bias"), &l.bias)?;
            }
        }
        fill("log_alpha", &cql.log_alpha)?;
        fill("log_cql_alpha", &cql.log_cql_alpha)?;
        for (k, (name, opt)) in [
            ("actor", &mut cql.actor_opt),
            ("critic", &mut cql.critic_opt),
            ("alpha", &mut cql.alpha_opt),
            ("cql_alpha", &mut cql.cql_alpha_opt),
        ]
        .into_iter()
        .enumerate()
        {
            let (m0, _) = opt.moments();
            let count = m0.len();
            let mut m = Vec::new();
            let mut v = Vec::new();
            for i in 0..count {
                let dims = opt.moments().0[i].dims().to_vec();
                m.push(take(&mut t, &path, &format!("opt.{name}.m.{i}"), &dims)?);
                v.push(take(&mut t, &path, &format!("opt.{name}.v.{i}"), &dims)?);
            }
            opt.set_moments(m, v, meta.opt_steps[k]);
        }
        let bad = |what: &str| LearnError::Config {
            field: "cql.json".into(),
            what: what.into(),
        };
        let seed_bytes: Vec<u8> = (0..32)
            .map(|i| u8::from_str_radix(meta.rng_seed.get(2 * i..2 * i + 2).unwrap_or("zz"), 16))
            .collect::<std::result::Result<_, _>>()
            .map_err(|_| bad("bad rng_seed"))?;
        let mut seed = [0u8; 32];
        seed.copy_from_slice(&seed_bytes);
        cql.rng = ChaCha8Rng::from_seed(seed);
        cql.rng.set_word_pos(
            meta.rng_word_pos
                .parse()
                .map_err(|_| bad("bad rng_word_pos"))?,
        );
        cql.steps = meta.steps;
        Ok(cql)
    }

    /// Mean of min(Q1, Q2) at the given states and actions (for tests and diagnostics).
    pub fn q_values(&self, obs: &[f32], actions: &[f32]) -> Result<Vec<f32>> {
        let rows = obs.len() / self.obs_dim;
        let s = Tensor::from_slice(obs, (rows, self.obs_dim), &self.device)?;
        let a = Tensor::from_slice(actions, (rows, self.act_dim), &self.device)?;
        Ok(Self::q_value(&self.q[0], &s, &a)?
            .minimum(&Self::q_value(&self.q[1], &s, &a)?)?
            .to_vec1()?)
    }
}
