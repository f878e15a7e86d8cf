//! Conservative bidirectional rollouts (Algorithm 4) into a model buffer.
//!
//! Start states s0 are drawn from D. For each direction, C candidates per start advance
//! together as one batch of B·C rows per step; each candidate's reconstruction error is the
//! mean over its steps of ‖s − ŝ‖ where the other direction's model re-predicts the state
//! from the candidate's own generated states (eq. 7 and 14: the norm, not its square); the
//! candidate of least error is kept per direction and the two are joined at s0.

use cobimo_data::{Column, Dataset, TableKind};
use cobimo_env::Termination;
use cobimo_models::{Ensemble, Sample};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::RolloutConfig;
use crate::error::{Result, RolloutError};
use crate::stats::{DirectionStats, Endings, RolloutStats};

/// A one-step model: from conditioning states and actions to sampled states, rewards and
/// the member that made each row. The forward model maps s → s', the backward s' → s.
pub trait Dynamics {
    fn sample(&self, states: &[f32], actions: &[f32], rng: &mut ChaCha8Rng) -> Result<Sample>;
}

impl Dynamics for Ensemble {
    fn sample(&self, states: &[f32], actions: &[f32], rng: &mut ChaCha8Rng) -> Result<Sample> {
        Ok(Ensemble::sample(self, states, actions, rng)?)
    }
}

/// A rollout policy: actions for conditioning states (s forward, s' backward).
pub trait Policy {
    fn sample(&self, states: &[f32], rng: &mut ChaCha8Rng) -> Result<Vec<f32>>;
}

impl Policy for cobimo_cvae::Cvae {
    fn sample(&self, states: &[f32], rng: &mut ChaCha8Rng) -> Result<Vec<f32>> {
        Ok(cobimo_cvae::Cvae::sample(self, states, rng)?)
    }
}

/// The four learned components and the environment's termination rule.
pub struct Components<'a> {
    /// Steps the forward candidates (unless `forward_steps` does) and scores the backward
    /// ones.
    pub forward_model: &'a dyn Dynamics,
    /// What steps the forward candidates instead of `forward_model`, where something does
    /// (a study control: [`SimulatorSteps`](crate::SimulatorSteps)); the forward model
    /// still scores the backward candidates.
    pub forward_steps: Option<&'a dyn Dynamics>,
    pub backward_model: &'a dyn Dynamics,
    pub forward_policy: &'a dyn Policy,
    pub backward_policy: &'a dyn Policy,
    pub termination: &'a dyn Termination,
}

/// Batches in a row without one valid transition before the rollouts give up: each retry
/// draws new start states.
pub const MAX_EMPTY_BATCHES: usize = 10;

/// One direction's candidates for R = starts · C rows, step t = 0..k.
pub(crate) struct Branch {
    k: usize,
    pub(crate) rows: usize,
    od: usize,
    ad: usize,
    /// `states[t]`: `[R, od]`; forward: s_t; backward: s_{−t} (so `states[0]` is s0).
    pub(crate) states: Vec<Vec<f32>>,
    /// `actions[t]`: `[R, ad]`, the action between `states[t]` and `states[t + 1]`.
    pub(crate) actions: Vec<Vec<f32>>,
    pub(crate) rewards: Vec<Vec<f32>>,
    members: Vec<Vec<usize>>,
    /// Valid transitions of each row.
    pub(crate) len: Vec<usize>,
    /// Forward: whether the row's last transition is terminal.
    pub(crate) terminal: Vec<bool>,
    /// Mean reconstruction error of each row (∞ when it has no transition).
    error: Vec<f64>,
    ended: Endings,
}

fn finite(x: &[f32]) -> bool {
    x.iter().all(|v| v.is_finite())
}

fn norm_diff(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| ((x - y) as f64).powi(2))
        .sum::<f64>()
        .sqrt()
}

/// The dataset's per-dimension bounds widened by `margin` of their range.
fn valid_box(ds: &Dataset, margin: f32) -> (Vec<f32>, Vec<f32>) {
    let (lo, hi) = ds.observation_bounds();
    lo.iter()
        .zip(&hi)
        .map(|(&l, &h)| {
            let w = (h - l) * margin;
            (l - w, h + w)
        })
        .unzip()
}

#[allow(clippy::too_many_arguments)]
pub(crate) fn grow(
    forward: bool,
    starts: &[f32],
    c: usize,
    k: usize,
    (od, ad): (usize, usize),
    model: &dyn Dynamics,
    policy: &dyn Policy,
    termination: &dyn Termination,
    bounds: &(Vec<f32>, Vec<f32>),
    rng: &mut ChaCha8Rng,
) -> Result<Branch> {
    let b = starts.len() / od;
    let rows = b * c;
    // Row r is candidate r % c of start r / c.
    let mut cur: Vec<f32> = Vec::with_capacity(rows * od);
    for s in starts.chunks_exact(od) {
        for _ in 0..c {
            cur.extend_from_slice(s);
        }
    }
    let mut br = Branch {
        k,
        rows,
        od,
        ad,
        states: vec![cur.clone()],
        actions: Vec::new(),
        rewards: Vec::new(),
        members: Vec::new(),
        len: vec![0; rows],
        terminal: vec![false; rows],
        error: vec![f64::INFINITY; rows],
        ended: Endings::default(),
    };
    let mut alive = vec![true; rows];
    for t in 0..k {
        let a = policy.sample(&cur, rng)?;
        let next = model.sample(&cur, &a, rng)?;
        for r in 0..rows {
            if !alive[r] {
                continue;
            }
            let (s, s2) = (
                &cur[r * od..(r + 1) * od],
                &next.states[r * od..(r + 1) * od],
            );
            let act = &a[r * ad..(r + 1) * ad];
            if forward {
                if !finite(s2) || !next.rewards[r].is_finite() {
                    br.ended.non_finite += 1;
                    alive[r] = false;
                    continue;
                }
                br.len[r] = t + 1;
                if termination.is_terminal(s, act, s2) {
                    br.ended.terminal += 1;
                    br.terminal[r] = true;
                    alive[r] = false;
                }
            } else {
                // `s2` is the generated earlier state; it must be a state the environment
                // could be in: finite, within the data's range, not terminal.
                let in_box = s2
                    .iter()
                    .zip(bounds.0.iter().zip(&bounds.1))
                    .all(|(v, (lo, hi))| v >= lo && v <= hi);
                let ended = &mut br.ended;
                let cut = if !finite(s2) || !next.rewards[r].is_finite() {
                    Some(&mut ended.non_finite)
                } else if !in_box {
                    Some(&mut ended.out_of_range)
                } else if termination.state_is_terminal(s2) {
                    Some(&mut ended.terminal_state)
                } else {
                    None
                };
                if let Some(count) = cut {
                    *count += 1;
                    alive[r] = false;
                    continue;
                }
                br.len[r] = t + 1;
            }
        }
        br.actions.push(a);
        br.rewards.push(next.rewards);
        br.members.push(next.members);
        cur = next.states;
        br.states.push(cur.clone());
        if !alive.iter().any(|&x| x) {
            break;
        }
    }
    Ok(br)
}

/// Fills `br.error`: for each valid step, ‖s − ŝ‖ with ŝ from `other` re-predicting the
/// step's far state (forward: ŝ_t ~ T_b(s_{t+1}, a_t); backward: ŝ_{t+1} ~ T_f(s_t, a_t)),
/// averaged over `samples` draws and then over the row's steps. All queries are one batch.
fn reconstruct(
    br: &mut Branch,
    other: &dyn Dynamics,
    samples: usize,
    rng: &mut ChaCha8Rng,
) -> Result<usize> {
    let (od, ad) = (br.od, br.ad);
    // Query q = (t, r) for every taken step; condition on states[t + 1] and compare with
    // states[t] in both directions, since `states` runs away from s0 either way.
    let steps = br.actions.len();
    let mut cond = Vec::new();
    let mut acts = Vec::new();
    let mut index = Vec::new();
    for t in 0..steps {
        for r in (0..br.rows).filter(|&r| br.len[r] > t) {
            cond.extend_from_slice(&br.states[t + 1][r * od..(r + 1) * od]);
            acts.extend_from_slice(&br.actions[t][r * ad..(r + 1) * ad]);
            index.push((t, r));
        }
    }
    if index.is_empty() {
        return Ok(0);
    }
    let mut total = vec![0f64; br.rows];
    for _ in 0..samples.max(1) {
        let s = other.sample(&cond, &acts, rng)?;
        for (q, &(t, r)) in index.iter().enumerate() {
            total[r] += norm_diff(
                &br.states[t][r * od..(r + 1) * od],
                &s.states[q * od..(q + 1) * od],
            );
        }
    }
    for ((err, &len), sum) in br.error.iter_mut().zip(&br.len).zip(&total) {
        if len > 0 {
            *err = sum / (len * samples.max(1)) as f64;
        }
    }
    Ok(index.len() * samples.max(1))
}

/// The kept candidate of each start: the one of least error among those with at least one
/// transition (lowest index on ties), or none.
pub fn select(errors: &[f64], lens: &[usize], candidates: usize) -> Vec<Option<usize>> {
    errors
        .chunks(candidates)
        .zip(lens.chunks(candidates))
        .map(|(e, l)| {
            (0..candidates)
                .filter(|&c| l[c] > 0)
                .min_by(|&a, &b| e[a].total_cmp(&e[b]).then(a.cmp(&b)))
        })
        .collect()
}

/// Rows of the buffer under construction, column by column.
#[derive(Default)]
struct Rows {
    s: Vec<f32>,
    a: Vec<f32>,
    r: Vec<f32>,
    s2: Vec<f32>,
    terminal: Vec<bool>,
    direction: Vec<String>,
    offset: Vec<i64>,
    origin: Vec<i64>,
    candidate: Vec<i64>,
    recon: Vec<f32>,
    member: Vec<i64>,
    trajectory: Vec<i64>,
}

/// Generates the model buffer B from `ds` (Algorithm 1 lines 17–22 with Algorithm 4):
/// batches of `batch_starts` start states drawn uniformly from D until B holds N rows.
/// Returns the buffer as a table (kind `buffer`) and its statistics.
pub fn rollout(
    ds: &Dataset,
    comps: &Components,
    cfg: &RolloutConfig,
    seed: u64,
) -> Result<(Dataset, RolloutStats)> {
    let (od, ad) = (ds.obs_dim(), ds.act_dim());
    let target = cfg.size.unwrap_or(ds.len());
    let c = cfg.effective_candidates();
    let v = cfg.variant;
    let (k1, k2) = (
        if v.forward() { cfg.k1 } else { 0 },
        if v.backward() { cfg.k2 } else { 0 },
    );
    cobimo_check::check(cfg, &cobimo_check::Origin::flags(&[]))?;
    let bounds = valid_box(ds, cfg.range_margin);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Rows::default();
    let mut stats = RolloutStats::default();
    let (mut fsum, mut bsum) = (Sums::default(), Sums::default());
    let mut trajectory = 0i64;
    let mut empty_batches = 0;
    while out.r.len() < target && empty_batches < MAX_EMPTY_BATCHES {
        // No more starts than the rows still missing need (full-length trajectories).
        let b = cfg
            .batch_starts
            .min((target - out.r.len()).div_ceil(k1 + k2));
        let origins: Vec<usize> = (0..b).map(|_| rng.random_range(0..ds.len())).collect();
        let starts: Vec<f32> = origins
            .iter()
            .flat_map(|&o| ds.observation(o).iter().copied())
            .collect();
        // Candidates of one direction, scored by the other direction's model.
        let branch = |forward: bool,
                      k: usize,
                      rng: &mut ChaCha8Rng,
                      queries: &mut usize|
         -> Result<Option<Branch>> {
            if k == 0 {
                return Ok(None);
            }
            let (model, policy, other) = if forward {
                (
                    comps.forward_steps.unwrap_or(comps.forward_model),
                    comps.forward_policy,
                    comps.backward_model,
                )
            } else {
                (
                    comps.backward_model,
                    comps.backward_policy,
                    comps.forward_model,
                )
            };
            let mut br = grow(
                forward,
                &starts,
                c,
                k,
                (od, ad),
                model,
                policy,
                comps.termination,
                &bounds,
                rng,
            )?;
            *queries += br.len.iter().sum::<usize>();
            *queries += reconstruct(&mut br, other, cfg.recon_samples, rng)?;
            Ok(Some(br))
        };
        let fwd = branch(true, k1, &mut rng, &mut stats.model_queries)?;
        let bwd = branch(false, k2, &mut rng, &mut stats.model_queries)?;
        let fsel = fwd.as_ref().map(|br| select(&br.error, &br.len, c));
        let bsel = bwd.as_ref().map(|br| select(&br.error, &br.len, c));
        if let Some(br) = &fwd {
            fsum.add_candidates(br);
        }
        if let Some(br) = &bwd {
            bsum.add_candidates(br);
        }
        let before = out.r.len();
        for (i, &origin) in origins.iter().enumerate() {
            let chosen_b = bsel.as_ref().and_then(|s| s[i]);
            let chosen_f = fsel.as_ref().and_then(|s| s[i]);
            if chosen_b.is_none() && chosen_f.is_none() {
                continue;
            }
            if let (Some(br), Some(cand)) = (&bwd, chosen_b) {
                let row = i * c + cand;
                bsum.chosen(br.error[row]);
                // From the earliest generated state forwards to s0: offsets −len … −1.
                for t in (0..br.len[row]).rev() {
                    out.push(
                        br,
                        t,
                        row,
                        (&br.states[t + 1], &br.states[t]),
                        -(t as i64) - 1,
                        "backward",
                        origin,
                        cand,
                        trajectory,
                        false,
                    );
                }
            }
            if let (Some(br), Some(cand)) = (&fwd, chosen_f) {
                let row = i * c + cand;
                fsum.chosen(br.error[row]);
                for t in 0..br.len[row] {
                    let terminal = br.terminal[row] && t + 1 == br.len[row];
                    out.push(
                        br,
                        t,
                        row,
                        (&br.states[t], &br.states[t + 1]),
                        t as i64,
                        "forward",
                        origin,
                        cand,
                        trajectory,
                        terminal,
                    );
                }
            }
            trajectory += 1;
        }
        stats.starts += b;
        empty_batches = if out.r.len() == before {
            empty_batches + 1
        } else {
            0
        };
    }
    let n = out.r.len().min(target);
    let why = || {
        let e = |s: &Sums| {
            let x = &s.ended;
            format!(
                "{} non-finite, {} out of range, {} terminal states, {} terminal transitions",
                x.non_finite, x.out_of_range, x.terminal_state, x.terminal
            )
        };
        format!(
            "candidate endings over {} starts: forward {}; backward {}",
            stats.starts,
            e(&fsum),
            e(&bsum)
        )
    };
    if n == 0 {
        return Err(RolloutError::NoValidTransition {
            batches: empty_batches,
            why: why(),
        });
    }
    if n < target {
        tracing::warn!(
            "rollouts gave up after {empty_batches} batches in a row without a valid transition: the buffer holds {n} of the {target} rows asked for ({})",
            why()
        );
        stats.shortfall = target - n;
    }
    stats.trajectories = out.trajectory[n - 1] as usize + 1;
    for (dir, sums, st) in [
        ("forward", &fsum, &mut stats.forward),
        ("backward", &bsum, &mut stats.backward),
    ] {
        *st = sums.finish(&out, dir, n);
    }
    let mut meta = ds.meta.clone();
    meta.kind = TableKind::Buffer;
    meta.source = format!(
        "rollout:variant={},k1={},k2={},candidates={c},seed={seed}",
        v.as_str(),
        cfg.k1,
        cfg.k2
    );
    let mut buf = Dataset::empty(meta);
    buf.observations = out.s[..n * od].to_vec();
    buf.actions = out.a[..n * ad].to_vec();
    buf.rewards = out.r[..n].to_vec();
    buf.next_observations = out.s2[..n * od].to_vec();
    buf.terminals = out.terminal[..n].to_vec();
    buf.timeouts = vec![false; n];
    buf.extra.insert(
        "direction".into(),
        Column::Utf8(out.direction[..n].to_vec()),
    );
    buf.extra
        .insert("offset".into(), Column::I64(out.offset[..n].to_vec()));
    buf.extra
        .insert("origin".into(), Column::I64(out.origin[..n].to_vec()));
    buf.extra
        .insert("candidate".into(), Column::I64(out.candidate[..n].to_vec()));
    buf.extra.insert(
        "recon_error".into(),
        Column::F32 {
            dim: 0,
            values: out.recon[..n].to_vec(),
        },
    );
    buf.extra
        .insert("member".into(), Column::I64(out.member[..n].to_vec()));
    buf.extra.insert(
        "trajectory".into(),
        Column::I64(out.trajectory[..n].to_vec()),
    );
    buf.validate()?;
    Ok((buf, stats))
}

impl Rows {
    #[allow(clippy::too_many_arguments)]
    fn push(
        &mut self,
        br: &Branch,
        t: usize,
        row: usize,
        (from, to): (&[f32], &[f32]),
        offset: i64,
        direction: &str,
        origin: usize,
        candidate: usize,
        trajectory: i64,
        terminal: bool,
    ) {
        let (od, ad) = (br.od, br.ad);
        self.s.extend_from_slice(&from[row * od..(row + 1) * od]);
        self.a
            .extend_from_slice(&br.actions[t][row * ad..(row + 1) * ad]);
        self.r.push(br.rewards[t][row]);
        self.s2.extend_from_slice(&to[row * od..(row + 1) * od]);
        self.terminal.push(terminal);
        self.direction.push(direction.to_string());
        self.offset.push(offset);
        self.origin.push(origin as i64);
        self.candidate.push(candidate as i64);
        self.recon.push(br.error[row] as f32);
        self.member.push(br.members[t][row] as i64);
        self.trajectory.push(trajectory);
    }
}

/// Running sums for one direction's statistics.
#[derive(Default)]
struct Sums {
    all_error: f64,
    all_count: usize,
    chosen_error: f64,
    chosen_count: usize,
    steps_taken: usize,
    steps_possible: usize,
    ended: Endings,
}

impl Sums {
    fn add_candidates(&mut self, br: &Branch) {
        for r in 0..br.rows {
            if br.len[r] > 0 {
                self.all_error += br.error[r];
                self.all_count += 1;
            }
            self.steps_taken += br.len[r];
        }
        self.steps_possible += br.rows * br.k;
        self.ended.add(&br.ended);
    }
    fn chosen(&mut self, e: f64) {
        self.chosen_error += e;
        self.chosen_count += 1;
    }
    fn finish(&self, rows: &Rows, direction: &str, n: usize) -> DirectionStats {
        let rewards: Vec<f64> = (0..n)
            .filter(|&i| rows.direction[i] == direction)
            .map(|i| rows.r[i] as f64)
            .collect();
        let mean = rewards.iter().sum::<f64>() / rewards.len().max(1) as f64;
        let var =
            rewards.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / rewards.len().max(1) as f64;
        DirectionStats {
            transitions: rewards.len(),
            recon_error_chosen: self.chosen_error / self.chosen_count.max(1) as f64,
            recon_error_all: self.all_error / self.all_count.max(1) as f64,
            cut_fraction: 1.0 - self.steps_taken as f64 / self.steps_possible.max(1) as f64,
            ended: self.ended,
            reward_mean: mean,
            reward_std: var.sqrt(),
        }
    }
}
