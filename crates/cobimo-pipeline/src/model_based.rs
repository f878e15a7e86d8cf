//! The model-based baselines on the run's cached forward ensemble (`method = "mopo"` or
//! `"combo"` in a run config): the dataset and the forward dynamics artifact are the ones a
//! COBiMO run of the same seed makes, so a difference in score is the method's, not the
//! model's. Both roll the learner's own policy out of dataset states during training
//! (MBPO's schedule) into a FIFO model buffer ([`cobimo_cql::train_with_rollouts`]).
//!
//! - MOPO (Yu et al. 2020): rewards penalised by λ·max over members of ‖σ‖
//!   ([`cobimo_rollout::PenalisedModel`]), SAC (`[learner.cql]` with its conservative
//!   weight 0) on 5 % real rows.
//! - MOBILE (Sun et al. 2023): no reward penalty in the rollouts; at each update the model
//!   rows' rewards are lowered by β times the spread, across the elites, of the learner's
//!   backup values at next states sampled from each elite
//!   ([`cobimo_rollout::bellman_spread`]); SAC with a deterministic backup on 5 % real rows.
//! - COMBO (Yu et al. 2021): no reward penalty; CQL (`[learner.cql]` as given) on half
//!   real, half model rows, so its penalty is taken over real and model states together —
//!   as OfflineRL-Kit's COMBO does with `rho_s = "mix"`, where the data term of the penalty
//!   is over the mixed batch too.

use cobimo_check::{Validate, rule};
use cobimo_cql::{OfflineLearner, PenaltyFn, PeriodicRollouts};
use cobimo_data::Dataset;
use cobimo_models::Ensemble;
use cobimo_rollout::{PenalisedModel, bellman_spread, elite_next_states, policy_rollouts};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

/// How a run turns its data into a policy.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// COBiMO: conservative bidirectional rollouts into a buffer made once, then the
    /// learner on D ∪ B (or on D alone with `use_buffer = false`).
    #[default]
    Cobimo,
    /// MOPO on the forward ensemble (`[mopo]`).
    Mopo,
    /// MOBILE on the forward ensemble (`[mobile]`).
    Mobile,
    /// COMBO on the forward ensemble (`[combo]`).
    Combo,
}

impl Method {
    pub fn as_str(self) -> &'static str {
        match self {
            Method::Cobimo => "cobimo",
            Method::Mopo => "mopo",
            Method::Mobile => "mobile",
            Method::Combo => "combo",
        }
    }

    /// Whether the method rolls the learner's policy out during training.
    pub fn is_model_based(self) -> bool {
        self != Method::Cobimo
    }
}

/// When and how much the learner's policy is rolled out, for every model-based method:
/// OfflineRL-Kit's schedule, the same in its `run_mopo.py`, `run_mobile.py` and
/// `run_combo.py`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema, Validate)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyRolloutsConfig {
    /// 1000 — updates between rollout batches (`rollout_freq`).
    #[garde(custom(rule::at_least(1)))]
    pub every: usize,
    /// 50 000 — start states per rollout batch (`rollout_batch_size`).
    #[garde(custom(rule::at_least(1)))]
    pub starts: usize,
    /// 5 — rollout batches the FIFO holds (`model_retain_epochs`): it keeps the newest
    /// starts · horizon · this many rows.
    #[garde(custom(rule::at_least(1)))]
    pub retain: usize,
}

impl Default for PolicyRolloutsConfig {
    fn default() -> Self {
        PolicyRolloutsConfig {
            every: 1000,
            starts: 50_000,
            retain: 5,
        }
    }
}

/// MOPO's settings; defaults from OfflineRL-Kit's `run_mopo.py` unless noted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema, Validate)]
#[serde(deny_unknown_fields, default)]
pub struct MopoConfig {
    /// Rollout horizon h; unset: the MOPO authors' value for the task ([`MOPO_TASKS`]), else 5.
    #[garde(inner(custom(rule::at_least(1))))]
    pub horizon: Option<usize>,
    /// Penalty coefficient λ; unset: the MOPO authors' value for the task, else 0.5.
    #[garde(inner(custom(rule::non_negative)))]
    pub penalty_coef: Option<f64>,
    /// 0.05 — fraction of real rows per batch.
    #[garde(custom(rule::fraction))]
    pub real_ratio: f64,
}

impl Default for MopoConfig {
    fn default() -> Self {
        MopoConfig {
            horizon: None,
            penalty_coef: None,
            real_ratio: 0.05,
        }
    }
}

/// MOBILE's settings; defaults from OfflineRL-Kit's `run_mobile.py` (the MOBILE authors'
/// code).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema, Validate)]
#[serde(deny_unknown_fields, default)]
pub struct MobileConfig {
    /// 1 — rollout horizon.
    #[garde(custom(rule::at_least(1)))]
    pub horizon: usize,
    /// 1.5 — β, the weight of the Bellman targets' spread.
    #[garde(custom(rule::non_negative))]
    pub penalty_coef: f64,
    /// 10 — next states drawn per elite for each model row.
    #[garde(custom(rule::at_least(1)))]
    pub samples: usize,
    /// 0.05 — fraction of real rows per batch.
    #[garde(custom(rule::fraction))]
    pub real_ratio: f64,
}

impl Default for MobileConfig {
    fn default() -> Self {
        MobileConfig {
            horizon: 1,
            penalty_coef: 1.5,
            samples: 10,
            real_ratio: 0.05,
        }
    }
}

/// COMBO's settings; defaults from OfflineRL-Kit's `run_combo.py`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema, Validate)]
#[serde(deny_unknown_fields, default)]
pub struct ComboConfig {
    /// 5 — rollout horizon.
    #[garde(custom(rule::at_least(1)))]
    pub horizon: usize,
    /// 0.5 — fraction of real rows per batch.
    #[garde(custom(rule::fraction))]
    pub real_ratio: f64,
}

impl Default for ComboConfig {
    fn default() -> Self {
        ComboConfig {
            horizon: 5,
            real_ratio: 0.5,
        }
    }
}

/// (task, h, λ) from the MOPO authors' D4RL configs (`examples/config/d4rl/*.py` of their
/// repository; `mixed` there is D4RL's medium-replay). A task matches a dataset whose
/// environment id, or recipe `<env>-<kind>`, starts with it (longest first).
pub const MOPO_TASKS: [(&str, usize, f64); 12] = [
    ("halfcheetah-random", 5, 0.5),
    ("halfcheetah-medium-replay", 5, 1.0),
    ("halfcheetah-medium-expert", 5, 5.0),
    ("halfcheetah-medium", 1, 1.0),
    ("hopper-random", 5, 1.0),
    ("hopper-medium-replay", 5, 1.0),
    ("hopper-medium-expert", 5, 1.0),
    ("hopper-medium", 5, 5.0),
    ("walker2d-random", 1, 1.0),
    ("walker2d-medium-replay", 1, 1.0),
    ("walker2d-medium-expert", 1, 2.0),
    ("walker2d-medium", 5, 5.0),
];

/// MOPO's (h, λ) for a task: the table's row, else OfflineRL-Kit's defaults (5, 0.5).
pub fn mopo_task_defaults(task: &str) -> (usize, f64) {
    MOPO_TASKS
        .iter()
        .find(|(t, _, _)| task.starts_with(t))
        .map_or((5, 0.5), |&(_, h, l)| (h, l))
}

/// A model-based method's settings with every default resolved: what enters the policy's
/// key, and what the training loop runs.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Resolved {
    pub method: Method,
    pub horizon: usize,
    /// MOPO's λ or MOBILE's β; 0 for COMBO.
    pub penalty_coef: f64,
    /// MOBILE's next states per elite; 0 for the others.
    pub samples: usize,
    pub real_ratio: f64,
    pub rollout_every: usize,
    pub rollout_starts: usize,
    pub retain: usize,
}

impl Resolved {
    /// `method`'s settings for the task named `task` (see [`MOPO_TASKS`]); none for COBiMO.
    pub fn new(method: Method, cfg: &Methods, task: &str) -> Option<Self> {
        let (mopo, mobile, combo) = (&cfg.mopo, &cfg.mobile, &cfg.combo);
        let (rollout_every, rollout_starts, retain) =
            (cfg.schedule.every, cfg.schedule.starts, cfg.schedule.retain);
        Some(match method {
            Method::Cobimo => return None,
            Method::Mopo => {
                let (h, l) = mopo_task_defaults(task);
                Resolved {
                    method,
                    horizon: mopo.horizon.unwrap_or(h),
                    penalty_coef: mopo.penalty_coef.unwrap_or(l),
                    samples: 0,
                    real_ratio: mopo.real_ratio,
                    rollout_every,
                    rollout_starts,
                    retain,
                }
            }
            Method::Mobile => Resolved {
                method,
                horizon: mobile.horizon,
                penalty_coef: mobile.penalty_coef,
                samples: mobile.samples,
                real_ratio: mobile.real_ratio,
                rollout_every,
                rollout_starts,
                retain,
            },
            Method::Combo => Resolved {
                method,
                horizon: combo.horizon,
                penalty_coef: 0.0,
                samples: 0,
                real_ratio: combo.real_ratio,
                rollout_every,
                rollout_starts,
                retain,
            },
        })
    }

    pub fn keyed(&self) -> Value {
        json!(self)
    }

    /// The training loop's rollouts: `ensemble` steps, the learner's stochastic policy acts,
    /// from start states of `data`, ending at `termination`'s terminal transitions.
    pub fn rollouts<'a>(
        &self,
        data: &'a Dataset,
        ensemble: &'a Ensemble,
        termination: &'a dyn cobimo_env::Termination,
    ) -> PeriodicRollouts<'a> {
        let (starts, horizon) = (self.rollout_starts, self.horizon);
        let model = PenalisedModel {
            ensemble,
            coef: match self.method {
                Method::Mopo => self.penalty_coef as f32,
                _ => 0.0,
            },
        };
        let generate = move |l: &mut dyn OfflineLearner| -> Result<Dataset, String> {
            let mut rng = ChaCha8Rng::seed_from_u64(l.rng().random());
            let mut act = |o: &[f32]| l.act(o, false).map_err(|e| e.to_string());
            policy_rollouts(
                data,
                starts,
                horizon,
                &model,
                &mut act,
                termination,
                &mut rng,
            )
            .map_err(|e| e.to_string())
        };
        let (samples, beta) = (self.samples, self.penalty_coef as f32);
        let spread =
            move |l: &mut dyn OfflineLearner, s: &[f32], a: &[f32]| -> Result<Vec<f32>, String> {
                let pred = ensemble.predict(s, a).map_err(|e| e.to_string())?;
                let mut rng = ChaCha8Rng::seed_from_u64(l.rng().random());
                let next = elite_next_states(&pred, &ensemble.elites, samples, &mut rng);
                let values = l
                    .backup_values(&next)
                    .map_err(|e| e.to_string())?
                    .ok_or("the learner has no target critics to take MOBILE's penalty from")?;
                let spread = bellman_spread(&values, samples, ensemble.elites.len(), pred.rows);
                Ok(spread.into_iter().map(|x| beta * x).collect())
            };
        PeriodicRollouts {
            every: self.rollout_every as u64,
            real_ratio: self.real_ratio,
            fifo: cobimo_cql::ModelFifo::new(data.meta.clone(), starts * horizon * self.retain),
            generate: Box::new(generate),
            penalty: (self.method == Method::Mobile).then(|| Box::new(spread) as Box<PenaltyFn>),
        }
    }
}

/// Every model-based method's settings, as the run config holds them.
#[derive(Debug, Clone, Copy)]
pub struct Methods<'a> {
    pub schedule: &'a PolicyRolloutsConfig,
    pub mopo: &'a MopoConfig,
    pub mobile: &'a MobileConfig,
    pub combo: &'a ComboConfig,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mopo_defaults_follow_the_task_table() {
        assert_eq!(mopo_task_defaults("hopper-medium-v2"), (5, 5.0));
        assert_eq!(mopo_task_defaults("hopper-medium-replay"), (5, 1.0));
        assert_eq!(mopo_task_defaults("walker2d-medium-expert-v2"), (1, 2.0));
        assert_eq!(mopo_task_defaults("halfcheetah-medium"), (1, 1.0));
        assert_eq!(mopo_task_defaults("pointmaze-umaze"), (5, 0.5));
        let given = MopoConfig {
            penalty_coef: Some(2.5),
            ..Default::default()
        };
        let (mobile, combo) = (MobileConfig::default(), ComboConfig::default());
        let schedule = PolicyRolloutsConfig::default();
        let all = Methods {
            schedule: &schedule,
            mopo: &given,
            mobile: &mobile,
            combo: &combo,
        };
        let r = Resolved::new(Method::Mopo, &all, "hopper-medium").unwrap();
        assert_eq!((r.horizon, r.penalty_coef, r.real_ratio), (5, 2.5, 0.05));
        let c = Resolved::new(Method::Combo, &all, "x").unwrap();
        assert_eq!((c.horizon, c.penalty_coef, c.real_ratio), (5, 0.0, 0.5));
        let m = Resolved::new(Method::Mobile, &all, "x").unwrap();
        assert_eq!((m.horizon, m.penalty_coef, m.samples), (1, 1.5, 10));
        assert!(Resolved::new(Method::Cobimo, &all, "x").is_none());
    }

    #[test]
    fn mopo_trains_sac_and_both_need_cql() {
        use crate::policy::{LearnerConfig, method_learner};
        use cobimo_cql::Algo;
        let (schedule, mopo, mobile, combo) = Default::default();
        let all = Methods {
            schedule: &schedule,
            mopo: &mopo,
            mobile: &mobile,
            combo: &combo,
        };
        let r = Resolved::new(Method::Mopo, &all, "t").unwrap();
        let sac = method_learner(&r, &LearnerConfig::default()).unwrap();
        assert_eq!(sac.cql.cql_weight, 0.0);
        assert!(sac.cql.backup_entropy, "MOPO's SAC backs up the entropy");
        // The actor anneals over the run's epochs of 1000 updates (2500 steps: 3 epochs).
        let short = LearnerConfig {
            steps: 2500,
            ..Default::default()
        };
        let annealed = method_learner(&r, &short).unwrap().cql.actor_lr_cosine;
        assert_eq!(
            annealed,
            Some(cobimo_cql::CosineLr {
                epochs: 3,
                epoch_updates: 1000
            })
        );
        let mut own = short.clone();
        own.cql.actor_lr_cosine = Some(cobimo_cql::CosineLr {
            epochs: 7,
            epoch_updates: 10,
        });
        assert_eq!(
            method_learner(&r, &own).unwrap().cql.actor_lr_cosine,
            own.cql.actor_lr_cosine,
            "a schedule the config gives is kept"
        );
        let m = Resolved::new(Method::Mobile, &all, "t").unwrap();
        let sac = method_learner(&m, &LearnerConfig::default()).unwrap();
        assert_eq!((sac.cql.cql_weight, sac.cql.backup_entropy), (0.0, false));
        assert!(sac.cql.actor_lr_cosine.is_some());
        let c = Resolved::new(Method::Combo, &all, "t").unwrap();
        let combo = method_learner(&c, &LearnerConfig::default()).unwrap().cql;
        assert_eq!(combo.cql_weight, 5.0);
        assert_eq!(combo.actor_lr_cosine, None, "COMBO's actor keeps its rate");
        let bc = LearnerConfig {
            algo: Algo::Bc,
            ..Default::default()
        };
        assert!(format!("{:#}", method_learner(&r, &bc).unwrap_err()).contains("learner.algo"));
    }
}
