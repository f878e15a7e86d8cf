//! The model buffer of the model-based baselines (MOPO, MOBILE, COMBO): rollouts of the
//! learner's current policy, made every `every` updates during training and kept in a FIFO
//! of the newest rows (OfflineRL-Kit's `fake_buffer` of `rollout_batch_size ·
//! rollout_length · model_retain_epochs` rows), sampled beside D at a fixed real ratio.

use cobimo_data::{Dataset, DatasetMeta, TableKind};

use crate::learner::OfflineLearner;

/// Transitions that keep only the newest `capacity` rows.
#[derive(Debug, Clone)]
pub struct ModelFifo {
    pub rows: Dataset,
    pub capacity: usize,
}

impl ModelFifo {
    /// An empty FIFO whose rows carry `meta` (the dataset's, as kind `buffer`).
    pub fn new(mut meta: DatasetMeta, capacity: usize) -> Self {
        meta.kind = TableKind::Buffer;
        meta.source = format!("model-fifo:capacity={capacity}");
        ModelFifo {
            rows: Dataset::empty(meta),
            capacity,
        }
    }

    pub fn len(&self) -> usize {
        self.rows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// Appends `new`'s transitions, then drops the oldest rows beyond the capacity.
    pub fn push(&mut self, new: &Dataset) {
        let (od, ad) = (self.rows.obs_dim(), self.rows.act_dim());
        let r = &mut self.rows;
        r.observations.extend_from_slice(&new.observations);
        r.actions.extend_from_slice(&new.actions);
        r.rewards.extend_from_slice(&new.rewards);
        r.next_observations
            .extend_from_slice(&new.next_observations);
        r.terminals.extend_from_slice(&new.terminals);
        r.timeouts.extend(std::iter::repeat_n(false, new.len()));
        let over = r.rewards.len().saturating_sub(self.capacity);
        if over > 0 {
            r.observations.drain(..over * od);
            r.actions.drain(..over * ad);
            r.rewards.drain(..over);
            r.next_observations.drain(..over * od);
            r.terminals.drain(..over);
            r.timeouts.drain(..over);
        }
    }
}

/// Makes one batch of rollouts with the learner's current policy (drawing every random
/// number from the learner's generator, so a checkpoint resumes the stream).
pub type RolloutFn<'a> =
    dyn FnMut(&mut dyn OfflineLearner) -> std::result::Result<Dataset, String> + 'a;

/// A reward penalty taken at update time (MOBILE's): for the model rows of a minibatch
/// (observations, actions), the amount to subtract from each row's reward, computed with
/// the learner as it is before the update.
pub type PenaltyFn<'a> = dyn FnMut(&mut dyn OfflineLearner, &[f32], &[f32]) -> std::result::Result<Vec<f32>, String>
    + 'a;

/// Rollouts refreshed while the learner trains: before the update after every `every`-th
/// (step 0 included), `generate` adds a batch to `fifo`; each minibatch then takes
/// round(`real_ratio` · batch) rows from D (its first rows) and the rest from the FIFO,
/// whose rewards `penalty`, where given, lowers.
pub struct PeriodicRollouts<'a> {
    pub every: u64,
    pub real_ratio: f64,
    pub fifo: ModelFifo,
    pub generate: Box<RolloutFn<'a>>,
    pub penalty: Option<Box<PenaltyFn<'a>>>,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows(first: f32, n: usize) -> Dataset {
        let mut d = Dataset::empty(DatasetMeta::new("t", 1, 1, "test"));
        for i in 0..n {
            let x = first + i as f32;
            d.observations.push(x);
            d.actions.push(x);
            d.rewards.push(x);
            d.next_observations.push(x);
            d.terminals.push(false);
            d.timeouts.push(false);
        }
        d
    }

    #[test]
    fn the_fifo_keeps_the_newest_rows_in_order() {
        let mut f = ModelFifo::new(DatasetMeta::new("t", 1, 1, "test"), 5);
        f.push(&rows(0.0, 3));
        assert_eq!(f.rows.rewards, [0.0, 1.0, 2.0]);
        f.push(&rows(10.0, 4));
        assert_eq!(f.rows.rewards, [2.0, 10.0, 11.0, 12.0, 13.0]);
        assert_eq!(f.rows.observations, f.rows.rewards);
        assert_eq!(f.rows.terminals.len(), 5);
        f.push(&rows(20.0, 7));
        assert_eq!(f.rows.rewards, [22.0, 23.0, 24.0, 25.0, 26.0]);
        assert_eq!(f.rows.meta.kind, TableKind::Buffer);
    }
}
