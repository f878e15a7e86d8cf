//! The rollout configuration and the ablation variants.

use serde::{Deserialize, Serialize};

/// The paper's method and its ablations (§5.2), one field apart.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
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

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RolloutConfig {
    pub variant: Variant,
    /// 5 — forward steps (paper §C.3; 1 for walker2d).
    pub k1: usize,
    /// 5 — backward steps (paper §C.3; 1 for walker2d).
    pub k2: usize,
    /// 5 — candidates C per direction (paper §C.3); `bimo` uses 1.
    pub candidates: usize,
    /// Transitions in the buffer, N; none means |D| (the paper gives no N).
    pub size: Option<usize>,
    /// 1 — samples of ŝ per step estimating the expectation in eq. 7/14. One sample is what
    /// Algorithm 4 computes (one reconstruction per candidate), and it keeps the
    /// reconstruction queries equal in number to the rollout steps.
    pub recon_samples: usize,
    /// 10000 — start states advanced together as one batch (× candidates rows).
    pub batch_starts: usize,
    /// 0.1 — a backward state is invalid if any dimension leaves the dataset's range by more
    /// than this fraction of that range (the paper says nothing of termination; impossible
    /// states end a backward rollout as terminal ones end a forward one).
    pub range_margin: f32,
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
            self.candidates.max(1)
        }
    }
}
