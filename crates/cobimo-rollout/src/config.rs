//! The rollout configuration and the ablation variants.

use cobimo_check::{Validate, rule};
use cobimo_data::memory::gib;
use serde::{Deserialize, Serialize};

/// The most transitions a config may ask for (4.3e9, hundreds of GB at any dimension): a
/// bound on typos. What this machine can hold is checked against the dataset's
/// dimensions before any rollout ([`check_buffer_fits`]).
pub const MAX_BUFFER_ROWS: usize = u32::MAX as usize;

/// k1 (forward) and k2 (backward), as far as the variant uses them, must make at least one step.
fn makes_steps(cfg: &RolloutConfig) -> impl FnOnce(&usize, &()) -> garde::Result + '_ {
    move |_, _| {
        let k1 = if cfg.variant.forward() { cfg.k1 } else { 0 };
        let k2 = if cfg.variant.backward() { cfg.k2 } else { 0 };
        if k1 + k2 > 0 {
            Ok(())
        } else {
            Err(garde::Error::new(format!(
                "variant {} with k1 = {} and k2 = {} makes no transitions",
                cfg.variant.as_str(),
                cfg.k1,
                cfg.k2
            )))
        }
    }
}

/// The paper's method and its ablations (§5.2), one field apart.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    /// Conservative bidirectional rollouts: C candidates per direction, keep the one of
    /// least reconstruction error (Algorithm 4).
    Cobimo,
    /// Bidirectional rollouts without selection: one candidate per direction.
    Bimo,
    /// Forward rollouts only, with selection. The paper calls this "COBiMO-bwd" (without
    /// backward rollouts): §5.2's reading of COBiMO-fwd beating it as ROMI's trust in
    /// backward models makes COBiMO-fwd the backward-only variant.
    ForwardOnly,
    /// Backward rollouts only, with selection: the paper's "COBiMO-fwd".
    BackwardOnly,
}

impl Variant {
    pub fn as_str(self) -> &'static str {
        match self {
            Variant::Cobimo => "cobimo",
            Variant::Bimo => "bimo",
            Variant::ForwardOnly => "forward-only",
            Variant::BackwardOnly => "backward-only",
        }
    }
    pub fn forward(self) -> bool {
        self != Variant::BackwardOnly
    }
    pub fn backward(self) -> bool {
        self != Variant::ForwardOnly
    }
}

/// Where a buffer's rewards come from.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum RewardSource {
    /// The dynamics ensembles' predicted rewards, as the paper's models give them.
    #[default]
    Model,
    /// The true reward at each model transition: its state set in the dataset's simulator
    /// and its action stepped once. A control for studying what the model's rewards
    /// contribute; it needs the simulator, which an offline user does not have.
    Simulator,
    /// The task's reward function at each model transition's own (s, a, s′) (a maze's goal
    /// test on the model's next state), so the reward goes with the state the critic
    /// bootstraps from. A control like `simulator`, for tasks whose reward is a function
    /// of the observations (the mazes, the pendulum).
    Task,
}

/// Where a buffer's next states come from.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum SuccessorSource {
    /// The models' predictions, as the paper's rollouts make them.
    #[default]
    Model,
    /// The simulator's step from each row's state and action: its next state, reward and
    /// termination replace the row's, so the buffer holds true transitions from the
    /// models' states and the CVAEs' actions. A study control, like the simulator's
    /// rewards; it needs `rewards = "simulator"`.
    Simulator,
}

/// What steps the forward candidates.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum ForwardDynamics {
    /// The forward ensemble, as the paper's rollouts do.
    #[default]
    Model,
    /// The simulator, from the state each observation stands for: the forward half of the
    /// buffer is then whole true rollouts from D's states with the forward CVAE's actions,
    /// each next state the next row's state. The backward half, and the forward model's
    /// scoring of backward candidates, stay the models'. A study control; it needs
    /// `rewards = "simulator"`, so that both halves carry true rewards.
    Simulator,
}

/// What fills the buffer.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum BufferSource {
    /// The components' rollouts (Algorithm 4), as the paper makes the buffer.
    #[default]
    Rollouts,
    /// D's own rows: from each start state, drawn as the rollouts draw them, the k2 rows
    /// before it and the k1 rows from it along D's own trajectory (as far as the variant
    /// uses each direction and the trajectory runs). What forward rollouts in the
    /// simulator would make with D's logged actions in place of the CVAEs': a study
    /// control for what the CVAEs' actions cost, with true dynamics, rewards and
    /// terminations, and for what more rows of D's own kind do to the learner.
    Data,
    /// The behaviour policy's own forward rollouts: from each start state, k1 steps of the
    /// dataset's environment with the policy that collected D as it stood at that row, its
    /// noise drawn afresh. Forward-only; needs data collected by `[data.collect]` (the
    /// collection is replayed from its seed) in a task whose observations determine its
    /// state. A study control for what the forward CVAE's actions cost against actions
    /// of D's kind, both on states D does not hold.
    Behaviour,
}

impl BufferSource {
    pub fn is_rollouts(&self) -> bool {
        *self == BufferSource::Rollouts
    }

    /// The name configs spell.
    pub fn name(&self) -> &'static str {
        match self {
            BufferSource::Rollouts => "rollouts",
            BufferSource::Data => "data",
            BufferSource::Behaviour => "behaviour",
        }
    }
}

/// D's own rows and the behaviour policy's steps keep their own rewards and next states:
/// the fields that would replace them stay at their defaults with `source` other than
/// `rollouts`; the behaviour policy's rollouts are forward-only.
fn data_keeps_its_own(
    cfg: &RolloutConfig,
) -> impl FnOnce(&BufferSource, &()) -> garde::Result + '_ {
    move |source, _| {
        if source.is_rollouts() {
            return Ok(());
        }
        if *source == BufferSource::Behaviour && cfg.variant != Variant::ForwardOnly {
            return Err(garde::Error::new(format!(
                "source = \"behaviour\" rolls the behaviour policy forward only; set \
                 variant = \"forward-only\" (got \"{}\")",
                cfg.variant.as_str()
            )));
        }
        let replaced: Vec<&str> = [
            ("rewards", cfg.rewards.is_model()),
            ("successors", cfg.successors.is_model()),
            ("forward_dynamics", cfg.forward_dynamics.is_model()),
        ]
        .into_iter()
        .filter(|(_, default)| !default)
        .map(|(name, _)| name)
        .collect();
        if replaced.is_empty() {
            Ok(())
        } else {
            Err(garde::Error::new(format!(
                "source = \"{}\" keeps its own rewards and next states; leave {} at \"model\"",
                source.name(),
                replaced.join(", ")
            )))
        }
    }
}

impl ForwardDynamics {
    pub fn is_model(&self) -> bool {
        *self == ForwardDynamics::Model
    }
}

impl SuccessorSource {
    pub fn is_model(&self) -> bool {
        *self == SuccessorSource::Model
    }
}

impl RewardSource {
    pub fn is_model(&self) -> bool {
        *self == RewardSource::Model
    }
    /// Its name in configs (and in a buffer manifest's `<name>_rewards`).
    pub fn name(self) -> &'static str {
        match self {
            RewardSource::Model => "model",
            RewardSource::Simulator => "simulator",
            RewardSource::Task => "task",
        }
    }
}

impl std::str::FromStr for Variant {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "cobimo" => Ok(Variant::Cobimo),
            "bimo" => Ok(Variant::Bimo),
            "forward-only" => Ok(Variant::ForwardOnly),
            "backward-only" => Ok(Variant::BackwardOnly),
            other => Err(format!(
                "unknown variant '{other}' (expected cobimo, bimo, forward-only or backward-only)"
            )),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema, Validate)]
#[serde(deny_unknown_fields, default)]
pub struct RolloutConfig {
    /// cobimo — the rollout kind: `cobimo` (both directions, selection by reconstruction
    /// error), `bimo` (both, no selection), `forward-only`, `backward-only` (the paper's
    /// ablation, Table 2).
    #[garde(skip)]
    pub variant: Variant,
    /// 5 — forward steps (paper §C.3; 1 for walker2d).
    #[garde(custom(makes_steps(self)))]
    pub k1: usize,
    /// 5 — backward steps (paper §C.3; 1 for walker2d).
    #[garde(skip)]
    pub k2: usize,
    /// 5 — candidates C per direction (paper §C.3); `bimo` uses 1.
    #[garde(custom(rule::at_least(1)))]
    pub candidates: usize,
    /// Transitions in the buffer, N; none means |D| (the paper gives no N).
    #[garde(inner(custom(rule::between(1, MAX_BUFFER_ROWS))))]
    pub size: Option<usize>,
    /// 1 — samples of ŝ per step estimating the expectation in eq. 7/14. One sample is what
    /// Algorithm 4 computes (one reconstruction per candidate), and it keeps the
    /// reconstruction queries equal in number to the rollout steps.
    #[garde(custom(rule::at_least(1)))]
    pub recon_samples: usize,
    /// 10000 — start states advanced together as one batch (× candidates rows).
    #[garde(custom(rule::at_least(1)))]
    pub batch_starts: usize,
    /// 0.1 — a backward state is invalid if any dimension leaves the dataset's range by more
    /// than this fraction of that range (the paper says nothing of termination; impossible
    /// states end a backward rollout as terminal ones end a forward one).
    #[garde(custom(rule::non_negative))]
    pub range_margin: f32,
    /// model — the buffer's rewards: `model` (the ensembles' predictions, the paper's),
    /// `simulator` (the true reward of each model transition's state and action, stepped in
    /// the dataset's environment; rows whose observation the simulator cannot take as a
    /// state keep the model's) or `task` (the task's reward function at each row's own
    /// (s, a, s′): the mazes and the pendulum). Left out of the buffer's key when `model`,
    /// so buffers keep their keys.
    #[garde(skip)]
    #[serde(skip_serializing_if = "RewardSource::is_model")]
    #[schemars(extend("default" = "model"))]
    pub rewards: RewardSource,
    /// model — the buffer's next states: `model` (the models' predictions, the paper's)
    /// or `simulator` (the simulator's step from each row's state and action, its next
    /// state, reward and termination replacing the row's; needs `rewards = "simulator"`;
    /// rows whose observation the simulator cannot take as a state keep the model's).
    /// Left out of the buffer's key when `model`, so buffers keep their keys.
    #[garde(skip)]
    #[serde(skip_serializing_if = "SuccessorSource::is_model")]
    #[schemars(extend("default" = "model"))]
    pub successors: SuccessorSource,
    /// model — what steps the forward candidates: `model` (the forward ensemble, the
    /// paper's) or `simulator` (the dataset's environment from the state each observation
    /// stands for; needs `rewards = "simulator"` and a task whose observations determine
    /// its state; the `member` column holds −1 on those rows). Left out of the buffer's key
    /// when `model`, so buffers keep their keys.
    #[garde(skip)]
    #[serde(skip_serializing_if = "ForwardDynamics::is_model")]
    #[schemars(extend("default" = "model"))]
    pub forward_dynamics: ForwardDynamics,
    /// rollouts — what fills the buffer: `rollouts` (the components' rollouts, the
    /// paper's), `data` (D's own rows around each start state: k2 before it and k1 from
    /// it along D's trajectory, as far as the variant uses each direction) or `behaviour`
    /// (k1 steps of the dataset's environment from each start state with the policy that
    /// collected D as it stood at that row, its noise drawn afresh; forward-only; needs
    /// `[data.collect]`). `data` and `behaviour` are study controls: `rewards`,
    /// `successors` and `forward_dynamics` stay at `model`, no component is trained, and
    /// the buffer's key names the dataset alone. Left out of the buffer's key when
    /// `rollouts`, so buffers keep their keys.
    #[garde(custom(data_keeps_its_own(self)))]
    #[serde(skip_serializing_if = "BufferSource::is_rollouts")]
    #[schemars(extend("default" = "rollouts"))]
    pub source: BufferSource,
}

impl Default for RolloutConfig {
    fn default() -> Self {
        RolloutConfig {
            variant: Variant::Cobimo,
            k1: 5,
            k2: 5,
            candidates: 5,
            size: None,
            recon_samples: 1,
            batch_starts: 10_000,
            range_margin: 0.1,
            rewards: RewardSource::Model,
            successors: SuccessorSource::Model,
            forward_dynamics: ForwardDynamics::Model,
            source: BufferSource::Rollouts,
        }
    }
}

impl RolloutConfig {
    /// The paper's rollout lengths for an environment: k1 = k2 = 1 for walker2d, else 5.
    pub fn for_env(env: &str) -> RolloutConfig {
        let k = if env.starts_with("walker2d") { 1 } else { 5 };
        RolloutConfig {
            k1: k,
            k2: k,
            ..Default::default()
        }
    }

    /// Candidates actually generated per direction.
    pub fn effective_candidates(&self) -> usize {
        if self.variant == Variant::Bimo {
            1
        } else {
            self.candidates
        }
    }
}

/// Bytes a buffer of `rows` transitions needs while it is made: its columns twice (the
/// rows collected, then the table written) with the per-row bookkeeping (direction,
/// offsets, origin, candidate, member, trajectory). An estimate to refuse a size no machine
/// holds before any component is trained, not an exact account.
pub fn buffer_bytes(rows: usize, obs_dim: usize, act_dim: usize) -> u64 {
    let floats = (2 * obs_dim + act_dim + 2) as u64;
    rows as u64 * 2 * (floats * 4 + 85)
}

/// Refuses a buffer size this machine cannot hold (with the estimate), where the memory
/// available is known (Linux's `MemAvailable`).
pub fn check_buffer_fits(
    cfg: &RolloutConfig,
    data_rows: usize,
    obs_dim: usize,
    act_dim: usize,
) -> Result<(), String> {
    let rows = cfg.size.unwrap_or(data_rows);
    let need = buffer_bytes(rows, obs_dim, act_dim);
    match cobimo_data::memory::available() {
        Some(have) if need > have => Err(format!(
            "rollout.size: a buffer of {rows} rows needs about {} and this machine has {} available",
            gib(need),
            gib(have)
        )),
        _ => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reward_sources_are_named_as_configs_spell_them() {
        for source in [
            RewardSource::Model,
            RewardSource::Simulator,
            RewardSource::Task,
        ] {
            assert_eq!(serde_json::to_value(source).unwrap(), source.name());
            let back: RewardSource = serde_json::from_value(source.name().into()).unwrap();
            assert_eq!(back, source);
        }
    }
}
