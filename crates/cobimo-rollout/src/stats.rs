//! What a rollout reports: per direction, the transitions written, reconstruction errors,
//! how candidates ended; overall, the starts, trajectories and model queries. Recorded in
//! the buffer's manifest.

use serde::Serialize;

/// Statistics of one direction's rollouts, recorded in the buffer's manifest.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct DirectionStats {
    /// Transitions written.
    pub transitions: usize,
    /// Mean reconstruction error of the kept candidates and of all candidates.
    pub recon_error_chosen: f64,
    pub recon_error_all: f64,
    /// Fraction of candidate steps not taken: cut by a terminal state (forward) or ended by
    /// an invalid state (backward).
    pub cut_fraction: f64,
    /// How candidate rollouts ended before their k steps, one count per candidate:
    /// a non-finite state or reward, a state outside the data's range (backward), a
    /// terminal earlier state (backward), a terminal transition (forward, kept).
    pub ended: Endings,
    pub reward_mean: f64,
    pub reward_std: f64,
}

/// Counts of the ways candidate rollouts end early.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Endings {
    pub non_finite: usize,
    pub out_of_range: usize,
    pub terminal_state: usize,
    pub terminal: usize,
}

impl Endings {
    pub(crate) fn add(&mut self, o: &Endings) {
        self.non_finite += o.non_finite;
        self.out_of_range += o.out_of_range;
        self.terminal_state += o.terminal_state;
        self.terminal += o.terminal;
    }
}

#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct RolloutStats {
    /// Start states drawn.
    pub starts: usize,
    /// Joined trajectories in the buffer (the last may be cut short to make exactly N rows).
    pub trajectories: usize,
    pub forward: DirectionStats,
    pub backward: DirectionStats,
    /// Every model query: candidate steps plus reconstruction queries, both directions.
    pub model_queries: usize,
    /// Rows asked for but not made: the rollouts gave up after [`MAX_EMPTY_BATCHES`](crate::MAX_EMPTY_BATCHES)
    /// batches in a row without a valid transition (0 when the buffer is full).
    pub shortfall: usize,
}
