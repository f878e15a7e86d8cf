//! Short forward rollouts with the learner's own policy (MBPO's branched rollouts, as MOPO,
//! MOBILE and COMBO make them): start states from D, one candidate per start, `horizon`
//! steps with the forward model, in the batched code path of [`crate::rollout`](mod@crate::rollout) (one
//! elite per row, a row ends at a terminal transition or a non-finite prediction).
//! The methods' penalties are in [`crate::penalty`].

use std::cell::RefCell;

use cobimo_data::{Dataset, TableKind};
use cobimo_env::Termination;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::error::{Result, RolloutError};
use crate::rollout::{Dynamics, MAX_EMPTY_BATCHES, Policy, grow};

/// A caller's policy (the learner being trained) as a rollout [`Policy`]: observation rows
/// to action rows, drawing from the caller's own generator.
pub type ActFn<'a> = dyn FnMut(&[f32]) -> std::result::Result<Vec<f32>, String> + 'a;

struct CallerPolicy<'a, 'b>(RefCell<&'a mut ActFn<'b>>);

impl Policy for CallerPolicy<'_, '_> {
    fn sample(&self, states: &[f32], _: &mut ChaCha8Rng) -> Result<Vec<f32>> {
        (self.0.borrow_mut())(states).map_err(RolloutError::Acting)
    }
}

/// `starts` rollouts of at most `horizon` steps from start states drawn uniformly from `ds`,
/// with `policy` acting and `model` stepping; the transitions in step order (every row's
/// first step, then every second, …), as a table of kind `buffer`. Errors when no start
/// gives one valid transition in [`MAX_EMPTY_BATCHES`] tries.
pub fn policy_rollouts(
    ds: &Dataset,
    starts: usize,
    horizon: usize,
    model: &dyn Dynamics,
    policy: &mut ActFn<'_>,
    termination: &dyn Termination,
    rng: &mut ChaCha8Rng,
) -> Result<Dataset> {
    if starts == 0 || horizon == 0 || ds.is_empty() {
        return Err(RolloutError::Settings(format!(
            "policy rollouts need starts ≥ 1, horizon ≥ 1 and a dataset with rows (got {starts}, {horizon}, {} rows)",
            ds.len()
        )));
    }
    let (od, ad) = (ds.obs_dim(), ds.act_dim());
    let policy = CallerPolicy(RefCell::new(policy));
    // Forward rows never leave the data's box check: only backward rows take it.
    let no_box = (Vec::new(), Vec::new());
    let mut meta = ds.meta.clone();
    meta.kind = TableKind::Buffer;
    meta.source = format!("policy-rollout:starts={starts},horizon={horizon}");
    let mut buf = Dataset::empty(meta);
    for _ in 0..MAX_EMPTY_BATCHES {
        let s0: Vec<f32> = (0..starts)
            .flat_map(|_| ds.observation(rng.random_range(0..ds.len())).to_vec())
            .collect();
        let br = grow(
            true,
            &s0,
            1,
            horizon,
            (od, ad),
            model,
            &policy,
            termination,
            &no_box,
            rng,
        )?;
        for t in 0..br.actions.len() {
            for r in (0..br.rows).filter(|&r| br.len[r] > t) {
                buf.observations
                    .extend_from_slice(&br.states[t][r * od..(r + 1) * od]);
                buf.actions
                    .extend_from_slice(&br.actions[t][r * ad..(r + 1) * ad]);
                buf.rewards.push(br.rewards[t][r]);
                buf.next_observations
                    .extend_from_slice(&br.states[t + 1][r * od..(r + 1) * od]);
                buf.terminals.push(br.terminal[r] && t + 1 == br.len[r]);
            }
        }
        if !buf.rewards.is_empty() {
            buf.timeouts = vec![false; buf.rewards.len()];
            return Ok(buf);
        }
    }
    Err(RolloutError::NoValidTransition {
        batches: MAX_EMPTY_BATCHES,
        why: format!(
            "every one of {starts} policy rollouts per batch ended before its first step (non-finite predictions)"
        ),
    })
}
