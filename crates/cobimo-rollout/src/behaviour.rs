//! The behaviour policy's own rollouts as a buffer (`source = "behaviour"`): a study
//! control that steps the simulator from D's states with the policy that collected D, as
//! it stood at each start row, and fresh action noise. Against D's own rows
//! ([`data_rows`](crate::data_rows)) it adds states D does not hold, reached by actions of
//! D's kind; against forward rollouts in the simulator under the forward CVAE it differs
//! in the actions alone.

use cobimo_data::{Dataset, TableKind};
use cobimo_env::{BehaviourLog, Env};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::RolloutConfig;
use crate::error::{Result, RolloutError};
use crate::replay::{Picked, direction_stats, provenance};
use crate::stats::RolloutStats;

/// The buffer of the behaviour policy's rollouts: from each start row o (uniform over D,
/// as the rollouts draw them), k1 steps of `env` from D's state at o, each action the
/// policy's as it stood at o ([`BehaviourLog::at`]: a maze controller's goal, plan and
/// waypoint) with the collection's noise drawn afresh, each next state, reward and
/// termination the simulator's (a terminal ends the rollout); cut to exactly N rows.
/// Forward-only. The provenance columns are [`data_rows`](crate::data_rows)'s; `origin`
/// is the start's row of D, and no row is a timeout.
pub fn behaviour_rows(
    ds: &Dataset,
    log: &BehaviourLog,
    env: &mut dyn Env,
    cfg: &RolloutConfig,
    seed: u64,
) -> Result<(Dataset, RolloutStats)> {
    // The config's rules refuse `source = "behaviour"` with any variant but forward-only.
    cobimo_check::check(cfg, &cobimo_check::Origin::flags(&[]))?;
    if log.len() != ds.len() {
        return Err(RolloutError::Settings(format!(
            "rollout.source = \"behaviour\": the behaviour log has {} rows, the dataset {}",
            log.len(),
            ds.len()
        )));
    }
    let (n, k1, target) = (ds.len(), cfg.k1, cfg.size.unwrap_or(ds.len()));
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut meta = ds.meta.clone();
    meta.kind = TableKind::Buffer;
    meta.source = format!(
        "behaviour:variant={},k1={},k2={},seed={seed}",
        cfg.variant.as_str(),
        cfg.k1,
        cfg.k2
    );
    let mut buf = Dataset::empty(meta);
    let mut picked: Vec<Picked> = Vec::with_capacity(target + k1);
    let mut stats = RolloutStats::default();
    let mut trajectory = 0i64;
    while buf.len() < target && n > 0 && k1 > 0 {
        let o = rng.random_range(0..n);
        stats.starts += 1;
        let mut at = log.at(o);
        let mut obs = ds.observation(o).to_vec();
        for t in 0..k1 {
            let a = log.act(&mut at, env, &obs, &mut rng);
            let step = env
                .step_from_observation(&obs, &a)
                .map_err(|e| RolloutError::Simulator(e.to_string()))?
                .ok_or_else(|| {
                    RolloutError::Simulator(format!(
                        "its observations do not determine its state (observation {obs:?})"
                    ))
                })?;
            buf.push(
                &obs,
                &a,
                step.reward,
                &step.observation,
                step.terminated,
                false,
            );
            picked.push(Picked {
                row: o,
                offset: t as i64,
                origin: o,
                trajectory,
            });
            if step.terminated {
                if t + 1 < k1 {
                    stats.forward.ended.terminal += 1;
                }
                break;
            }
            obs = step.observation;
        }
        trajectory += 1;
    }
    let steps = picked.len();
    picked.truncate(target);
    let mut buf = buf.take(&(0..picked.len()).collect::<Vec<_>>());
    stats.trajectories = picked.last().map_or(0, |p| p.trajectory as usize + 1);
    let forward = vec![true; picked.len()];
    stats.forward = direction_stats(&buf.rewards, &forward, true, steps, k1, &stats);
    provenance(&mut buf, &picked);
    buf.validate()?;
    Ok((buf, stats))
}
