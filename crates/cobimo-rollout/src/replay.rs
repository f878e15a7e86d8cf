//! D's own rows as a buffer (`source = "data"`): a study control that puts D's logged
//! trajectories where the rollouts' would be, around start states drawn as the rollouts
//! draw them. From a state of D, forward rollouts in a deterministic simulator with D's
//! logged actions would retrace D's own rows, so against forward rollouts in the
//! simulator with the CVAE's actions this buffer differs in the actions alone.

use cobimo_data::{Column, Dataset, TableKind};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::RolloutConfig;
use crate::error::{Result, RolloutError};
use crate::simulator::SIMULATOR_MEMBER;
use crate::stats::{DirectionStats, RolloutStats};

/// Start draws in a row that add no row before the buffer gives up (a backward-only
/// buffer of data whose trajectories are all one row long has none to add).
pub const MAX_EMPTY_STARTS: usize = 10_000;

/// One buffer row: the row of D it copies, its offset from the start state, the start's
/// row and the trajectory's index.
pub(crate) struct Picked {
    pub(crate) row: usize,
    pub(crate) offset: i64,
    pub(crate) origin: usize,
    pub(crate) trajectory: i64,
}

/// The buffer of D's own rows: from each start row o (uniform over D), the rows
/// o − k2 … o − 1 and o … o + k1 − 1 (as far as the variant uses each direction) for as
/// long as D's trajectory runs on ([`Dataset::continues`]), backward rows first, earliest
/// first, as [`rollout`](crate::rollout()) orders them; cut to exactly N rows. The
/// provenance columns are the rollouts': `direction`, `offset`, `origin`, `trajectory`,
/// with `candidate` 0, `recon_error` 0 (nothing is reconstructed) and `member` −1 (no
/// ensemble member made the row). Each row keeps D's reward and terminal flag; no row is
/// a timeout (each trajectory stops at one, as forward rollouts stop at a terminal).
pub fn data_rows(ds: &Dataset, cfg: &RolloutConfig, seed: u64) -> Result<(Dataset, RolloutStats)> {
    cobimo_check::check(cfg, &cobimo_check::Origin::flags(&[]))?;
    let v = cfg.variant;
    let (k1, k2) = (
        if v.forward() { cfg.k1 } else { 0 },
        if v.backward() { cfg.k2 } else { 0 },
    );
    let (n, target) = (ds.len(), cfg.size.unwrap_or(ds.len()));
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut picked: Vec<Picked> = Vec::with_capacity(target + k1 + k2);
    let mut stats = RolloutStats::default();
    let (mut forward_steps, mut backward_steps, mut trajectory, mut empty) = (0, 0, 0i64, 0);
    while picked.len() < target && n > 0 {
        let o = rng.random_range(0..n);
        stats.starts += 1;
        let mut back = 0;
        while back < k2 && back < o && ds.continues(o - back - 1) {
            back += 1;
        }
        let mut fwd = k1.min(1);
        while fwd > 0 && fwd < k1 && ds.continues(o + fwd - 1) {
            fwd += 1;
        }
        if fwd > 0 && fwd < k1 && ds.terminals[o + fwd - 1] {
            stats.forward.ended.terminal += 1;
        }
        if back + fwd == 0 {
            empty += 1;
            if empty == MAX_EMPTY_STARTS {
                break;
            }
            continue;
        }
        empty = 0;
        (forward_steps, backward_steps) = (forward_steps + fwd, backward_steps + back);
        let start = |row, offset| Picked {
            row,
            offset,
            origin: o,
            trajectory,
        };
        picked.extend((1..=back).rev().map(|j| start(o - j, -(j as i64))));
        picked.extend((0..fwd).map(|t| start(o + t, t as i64)));
        trajectory += 1;
    }
    let why = || {
        format!(
            "rollout.source = \"data\": {MAX_EMPTY_STARTS} start states in a row gave no row \
             of D's {n} (a backward-only buffer needs rows with a row before them on their \
             trajectory)"
        )
    };
    if picked.is_empty() {
        return Err(RolloutError::Settings(why()));
    }
    picked.truncate(target);
    stats.shortfall = target - picked.len();
    if stats.shortfall > 0 {
        tracing::warn!(
            "the buffer holds {} of the {target} rows asked for: {}",
            picked.len(),
            why()
        );
    }
    stats.trajectories = picked.last().map_or(0, |p| p.trajectory as usize + 1);
    let rows: Vec<usize> = picked.iter().map(|p| p.row).collect();
    let mut buf = ds.take(&rows);
    let forward: Vec<bool> = picked.iter().map(|p| p.offset >= 0).collect();
    stats.forward = direction_stats(&buf.rewards, &forward, true, forward_steps, k1, &stats);
    stats.backward = direction_stats(&buf.rewards, &forward, false, backward_steps, k2, &stats);
    buf.meta.kind = TableKind::Buffer;
    buf.meta.source = format!(
        "data:variant={},k1={},k2={},seed={seed}",
        v.as_str(),
        cfg.k1,
        cfg.k2
    );
    buf.timeouts = vec![false; rows.len()];
    buf.episode = None;
    buf.step = None;
    buf.extra.clear();
    provenance(&mut buf, &picked);
    buf.validate()?;
    Ok((buf, stats))
}

/// The rollouts' provenance columns for rows no model made: `direction` and `offset`,
/// `origin` and `trajectory` from `picked`, `candidate` 0, `recon_error` 0 (nothing is
/// reconstructed) and `member` −1.
pub(crate) fn provenance(buf: &mut Dataset, picked: &[Picked]) {
    let ints = |f: &dyn Fn(&Picked) -> i64| Column::I64(picked.iter().map(f).collect());
    let direction = picked
        .iter()
        .map(|p| if p.offset >= 0 { "forward" } else { "backward" }.to_string())
        .collect();
    buf.extra
        .insert("direction".into(), Column::Utf8(direction));
    buf.extra.insert("offset".into(), ints(&|p| p.offset));
    buf.extra
        .insert("origin".into(), ints(&|p| p.origin as i64));
    buf.extra.insert("candidate".into(), ints(&|_| 0));
    buf.extra.insert(
        "recon_error".into(),
        Column::F32 {
            dim: 0,
            values: vec![0.0; picked.len()],
        },
    );
    buf.extra
        .insert("member".into(), ints(&|_| SIMULATOR_MEMBER as i64));
    buf.extra
        .insert("trajectory".into(), ints(&|p| p.trajectory));
}

/// One direction's statistics: its rows' rewards, the fraction of the k steps per start
/// the trajectories did not run, and its endings (counted during the draw).
pub(crate) fn direction_stats(
    rewards: &[f32],
    forward: &[bool],
    want_forward: bool,
    steps: usize,
    k: usize,
    stats: &RolloutStats,
) -> DirectionStats {
    let mine: Vec<f64> = rewards
        .iter()
        .zip(forward)
        .filter(|(_, f)| **f == want_forward)
        .map(|(r, _)| *r as f64)
        .collect();
    let count = mine.len().max(1) as f64;
    let mean = mine.iter().sum::<f64>() / count;
    let var = mine.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / count;
    let possible = stats.starts * k;
    DirectionStats {
        transitions: mine.len(),
        recon_error_chosen: 0.0,
        recon_error_all: 0.0,
        cut_fraction: if possible == 0 {
            0.0
        } else {
            1.0 - steps as f64 / possible as f64
        },
        ended: if want_forward {
            stats.forward.ended
        } else {
            stats.backward.ended
        },
        reward_mean: mean,
        reward_std: var.sqrt(),
    }
}
