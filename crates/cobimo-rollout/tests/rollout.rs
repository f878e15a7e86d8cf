//! Rollouts with exact models whose answers are known in closed form.

use cobimo_data::{Column, Dataset, DatasetMeta, read_parquet, write_parquet};
use cobimo_env::{NeverTerminal, Termination};
use cobimo_models::Sample;
use cobimo_rollout::{
    Components, Dynamics, Policy, Result, RolloutConfig, Variant, rollout, select,
};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// s' = A s + B a with A = [[1, 0.1], [0, 1]], B = [0, 0.1]ᵀ; reward r = s[0].
fn forward_exact(s: &[f32], a: f32) -> [f32; 2] {
    [s[0] + 0.1 * s[1], s[1] + 0.1 * a]
}

/// The exact inverse: s = A⁻¹(s' − B a), A⁻¹ = [[1, −0.1], [0, 1]].
fn backward_exact(s2: &[f32], a: f32) -> [f32; 2] {
    let y1 = s2[1] - 0.1 * a;
    [s2[0] - 0.1 * y1, y1]
}

/// A closed-form model; `noise` adds U(0, noise)·e₁ to every forward prediction.
struct Linear {
    forward: bool,
    noise: f32,
}

impl Dynamics for Linear {
    fn sample(&self, states: &[f32], actions: &[f32], rng: &mut ChaCha8Rng) -> Result<Sample> {
        let mut out = Sample {
            states: vec![],
            rewards: vec![],
            members: vec![],
        };
        for (s, a) in states.chunks_exact(2).zip(actions) {
            let mut x = if self.forward {
                forward_exact(s, *a)
            } else {
                backward_exact(s, *a)
            };
            if self.noise > 0.0 {
                x[0] += rng.random_range(0.0..self.noise);
            }
            out.rewards.push(if self.forward { s[0] } else { x[0] });
            out.states.extend_from_slice(&x);
            out.members.push(0);
        }
        Ok(out)
    }
}

/// Deterministic policies: forward −0.5·s[1], backward 0.3.
struct Fixed(bool);

impl Policy for Fixed {
    fn sample(&self, states: &[f32], _: &mut ChaCha8Rng) -> Result<Vec<f32>> {
        Ok(states
            .chunks_exact(2)
            .map(|s| if self.0 { -0.5 * s[1] } else { 0.3 })
            .collect())
    }
}

fn data(rows: usize) -> Dataset {
    let mut ds = Dataset::empty(DatasetMeta::new("linear", 2, 1, "test"));
    for i in 0..rows {
        let s = [i as f32 * 0.1, 1.0 - i as f32 * 0.05];
        ds.push(&s, &[0.0], s[0], &forward_exact(&s, 0.0), false, false);
    }
    ds
}

fn i64s(ds: &Dataset, name: &str) -> Vec<i64> {
    match &ds.extra[name] {
        Column::I64(v) => v.clone(),
        other => panic!("{name}: {other:?}"),
    }
}

fn strings(ds: &Dataset, name: &str) -> Vec<String> {
    match &ds.extra[name] {
        Column::Utf8(v) => v.clone(),
        other => panic!("{name}: {other:?}"),
    }
}

fn f32col(ds: &Dataset, name: &str) -> Vec<f32> {
    match &ds.extra[name] {
        Column::F32 { values, .. } => values.clone(),
        other => panic!("{name}: {other:?}"),
    }
}

fn run(
    ds: &Dataset,
    fm: &dyn Dynamics,
    bm: &dyn Dynamics,
    term: &dyn Termination,
    cfg: &RolloutConfig,
) -> (Dataset, cobimo_rollout::RolloutStats) {
    let comps = Components {
        forward_model: fm,
        forward_steps: None,
        backward_model: bm,
        forward_policy: &Fixed(true),
        backward_policy: &Fixed(false),
        termination: term,
    };
    rollout(ds, &comps, cfg, 11).unwrap()
}

fn close(a: &[f32], b: &[f32]) -> bool {
    a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5)
}

#[test]
fn exact_models_reproduce_the_true_trajectory_with_zero_reconstruction_error() {
    let ds = data(10);
    let cfg = RolloutConfig {
        k1: 3,
        k2: 3,
        candidates: 3,
        size: Some(60),
        range_margin: 10.0,
        ..Default::default()
    };
    let (buf, stats) = run(
        &ds,
        &Linear {
            forward: true,
            noise: 0.0,
        },
        &Linear {
            forward: false,
            noise: 0.0,
        },
        &NeverTerminal,
        &cfg,
    );
    assert_eq!(buf.len(), 60);
    assert!(
        f32col(&buf, "recon_error").iter().all(|e| e.abs() < 1e-5),
        "reconstruction error of exact models"
    );
    assert!(stats.forward.recon_error_all < 1e-5 && stats.backward.recon_error_all < 1e-5);
    let (dir, off, origin, traj) = (
        strings(&buf, "direction"),
        i64s(&buf, "offset"),
        i64s(&buf, "origin"),
        i64s(&buf, "trajectory"),
    );
    for i in 0..buf.len() {
        let (s, a, s2) = (
            buf.observation(i),
            buf.action(i)[0],
            buf.next_observation(i),
        );
        // Every row, either direction, is a true transition s' = A s + B a, with the
        // policy's action and the true reward s[0].
        assert!(
            close(&forward_exact(s, a), s2),
            "row {i}: {s:?} -{a}-> {s2:?}"
        );
        assert!((buf.rewards[i] - s[0]).abs() < 1e-5);
        match dir[i].as_str() {
            "forward" => assert!((a + 0.5 * s[1]).abs() < 1e-6 && off[i] >= 0),
            _ => assert!((a - 0.3).abs() < 1e-6 && off[i] < 0),
        }
        // Contiguous trajectories: offsets −3…2 in order, s' of a row is s of the next,
        // across the join, and s at offset 0 is the dataset row it started from.
        if i + 1 < buf.len() && traj[i + 1] == traj[i] {
            assert_eq!(off[i + 1], off[i] + 1);
            assert_eq!(buf.next_observation(i), buf.observation(i + 1), "row {i}");
        }
        if off[i] == 0 {
            assert_eq!(buf.observation(i), ds.observation(origin[i] as usize));
        }
    }
    assert_eq!(&off[..6], &[-3, -2, -1, 0, 1, 2]);
    assert_eq!(stats.trajectories, 10, "60 rows of 6-row trajectories");
}

#[test]
fn select_picks_the_least_error_candidate() {
    let errors = [
        0.5, 0.2, 0.9, /* start 2 */ 0.1, 0.1, 0.3, /* start 3 */ 0.0, 1.0, 2.0,
    ];
    let lens = [3, 3, 3, 3, 3, 3, 0, 2, 0];
    assert_eq!(select(&errors, &lens, 3), vec![Some(1), Some(0), Some(1)]);
    assert_eq!(select(&[1.0, 2.0], &[0, 0], 2), vec![None]);
}

#[test]
fn conservative_selection_keeps_the_most_consistent_candidate() {
    // One forward step with U(0, 1)·e₁ model noise: with the exact backward model, a
    // candidate's reconstruction error is exactly its noise |δ| (A⁻¹e₁ = e₁). Keeping the
    // least of C = 5 gives E[min] = 1/6 against 1/2 for any candidate.
    let ds = data(50);
    let cfg = RolloutConfig {
        variant: Variant::ForwardOnly,
        k1: 1,
        candidates: 5,
        size: Some(4000),
        range_margin: 10.0,
        ..Default::default()
    };
    let (buf, stats) = run(
        &ds,
        &Linear {
            forward: true,
            noise: 1.0,
        },
        &Linear {
            forward: false,
            noise: 0.0,
        },
        &NeverTerminal,
        &cfg,
    );
    let recon = f32col(&buf, "recon_error");
    for (i, e) in recon.iter().enumerate() {
        let delta =
            buf.next_observation(i)[0] - forward_exact(buf.observation(i), buf.action(i)[0])[0];
        assert!(
            (delta - e).abs() < 1e-4,
            "row {i}: noise {delta}, error {e}"
        );
    }
    let chosen = stats.forward.recon_error_chosen;
    assert!((chosen - 1.0 / 6.0).abs() < 0.02, "chosen {chosen}");
    assert!(
        (stats.forward.recon_error_all - 0.5).abs() < 0.02,
        "all {}",
        stats.forward.recon_error_all
    );
    // bimo: one candidate, so no selection: the mean error is that of any candidate.
    let cfg = RolloutConfig {
        variant: Variant::Bimo,
        k1: 1,
        k2: 1,
        size: Some(4000),
        range_margin: 10.0,
        ..Default::default()
    };
    let (buf, stats) = run(
        &ds,
        &Linear {
            forward: true,
            noise: 1.0,
        },
        &Linear {
            forward: false,
            noise: 0.0,
        },
        &NeverTerminal,
        &cfg,
    );
    assert!(i64s(&buf, "candidate").iter().all(|&c| c == 0));
    assert!((stats.forward.recon_error_chosen - 0.5).abs() < 0.03);
}

#[test]
fn single_direction_variants_write_only_their_direction() {
    let ds = data(10);
    let exact = (
        Linear {
            forward: true,
            noise: 0.0,
        },
        Linear {
            forward: false,
            noise: 0.0,
        },
    );
    for (variant, want, sign) in [
        (Variant::ForwardOnly, "forward", 1),
        (Variant::BackwardOnly, "backward", -1),
    ] {
        let cfg = RolloutConfig {
            variant,
            k1: 2,
            k2: 2,
            size: Some(20),
            range_margin: 10.0,
            ..Default::default()
        };
        let (buf, stats) = run(&ds, &exact.0, &exact.1, &NeverTerminal, &cfg);
        assert!(
            strings(&buf, "direction").iter().all(|d| d == want),
            "{variant:?}"
        );
        assert!(i64s(&buf, "offset").iter().all(|&o| (o >= 0) == (sign > 0)));
        assert_eq!(stats.forward.transitions + stats.backward.transitions, 20);
    }
}

/// s' = s + e₁ forward, s = s' − e₁ backward; zero action.
struct Shift(f32);

impl Dynamics for Shift {
    fn sample(&self, states: &[f32], _: &[f32], _: &mut ChaCha8Rng) -> Result<Sample> {
        let n = states.len() / 2;
        let st = states
            .chunks_exact(2)
            .flat_map(|s| [s[0] + self.0, s[1]])
            .collect();
        Ok(Sample {
            states: st,
            rewards: vec![0.0; n],
            members: vec![0; n],
        })
    }
}

struct Above(f32);

impl Termination for Above {
    fn state_is_terminal(&self, s: &[f32]) -> bool {
        s[0] > self.0
    }
}

struct Below(f32);

impl Termination for Below {
    fn state_is_terminal(&self, s: &[f32]) -> bool {
        s[0] < self.0
    }
}

fn origin_data(lo: f32) -> Dataset {
    let mut ds = Dataset::empty(DatasetMeta::new("shift", 2, 1, "test"));
    ds.push(&[0.0, 0.0], &[0.0], 0.0, &[lo, 0.0], false, false);
    ds
}

#[test]
fn termination_cuts_forward_candidates_at_the_right_step() {
    // s₀ = 0 → 1 → 2 → 3: the third step lands above 2.5, is kept as terminal, and ends it.
    let ds = origin_data(0.0);
    let cfg = RolloutConfig {
        variant: Variant::ForwardOnly,
        k1: 5,
        candidates: 2,
        size: Some(6),
        range_margin: 100.0,
        ..Default::default()
    };
    let (buf, stats) = run(&ds, &Shift(1.0), &Shift(-1.0), &Above(2.5), &cfg);
    assert_eq!(i64s(&buf, "offset"), vec![0, 1, 2, 0, 1, 2]);
    assert_eq!(buf.terminals, vec![false, false, true, false, false, true]);
    assert_eq!(buf.next_observation(2), &[3.0, 0.0]);
    assert!(
        (stats.forward.cut_fraction - 0.4).abs() < 1e-9,
        "2 of 5 steps cut: {}",
        stats.forward.cut_fraction
    );
}

#[test]
fn invalid_backward_states_are_never_written() {
    // Backward: 0 → −1 → −2 → −3 … The data range in dimension 0 is [−2.05, 0] (margin 0):
    // −3 leaves it, so only offsets −2, −1 are written.
    let ds = origin_data(-2.05);
    let cfg = RolloutConfig {
        variant: Variant::BackwardOnly,
        k2: 5,
        candidates: 1,
        size: Some(4),
        range_margin: 0.0,
        ..Default::default()
    };
    let (buf, stats) = run(&ds, &Shift(1.0), &Shift(-1.0), &NeverTerminal, &cfg);
    assert_eq!(i64s(&buf, "offset"), vec![-2, -1, -2, -1]);
    // Each of the two candidates ended out of range at its third step.
    assert_eq!(stats.backward.ended.out_of_range, 2);
    assert_eq!(stats.backward.ended.non_finite, 0);
    assert!(buf.observations.chunks(2).all(|s| s[0] >= -2.05));
    // A state the environment calls terminal ends the branch too: below −1.5 is terminal.
    let wide = origin_data(-10.0);
    let (buf, stats) = run(
        &wide,
        &Shift(1.0),
        &Shift(-1.0),
        &Below(-1.5),
        &RolloutConfig {
            range_margin: 0.0,
            size: Some(2),
            ..cfg.clone()
        },
    );
    assert_eq!(i64s(&buf, "offset"), vec![-1, -1]);
    assert_eq!(stats.backward.ended.terminal_state, 2);
    // Non-finite predictions are invalid: batch after batch (each from new starts) writes
    // nothing, which is an error that says how the candidates ended.
    let comps = Components {
        forward_model: &Shift(1.0),
        forward_steps: None,
        backward_model: &Shift(f32::NAN),
        forward_policy: &Fixed(true),
        backward_policy: &Fixed(false),
        termination: &NeverTerminal,
    };
    let err = rollout(&wide, &comps, &cfg, 0).unwrap_err().to_string();
    assert!(
        err.contains("no valid transition in 10 batches in a row")
            && err.contains("backward 10 non-finite"),
        "{err}"
    );
}

/// Finite predictions for the first `good` calls, NaN after.
struct Failing {
    good: usize,
    calls: std::cell::Cell<usize>,
}

impl Dynamics for Failing {
    fn sample(&self, states: &[f32], actions: &[f32], rng: &mut ChaCha8Rng) -> Result<Sample> {
        let n = self.calls.get();
        self.calls.set(n + 1);
        let mut out = Shift(-1.0).sample(states, actions, rng)?;
        if n >= self.good {
            out.states.iter_mut().for_each(|x| *x = f32::NAN);
        }
        Ok(out)
    }
}

#[test]
fn rollouts_that_stop_producing_leave_a_shorter_buffer() {
    // Backward only, one step, one candidate: the first batch (one model call, then one
    // reconstruction) writes its rows; every later one writes none.
    let ds = origin_data(-10.0);
    let cfg = RolloutConfig {
        variant: Variant::BackwardOnly,
        k2: 1,
        candidates: 1,
        size: Some(50),
        batch_starts: 10,
        range_margin: 0.0,
        ..Default::default()
    };
    let failing = Failing {
        good: 1,
        calls: std::cell::Cell::new(0),
    };
    let (buf, stats) = run(&ds, &Shift(1.0), &failing, &NeverTerminal, &cfg);
    assert_eq!(buf.len(), 10);
    assert_eq!(stats.shortfall, 40);
    assert_eq!(stats.starts, 10 * (1 + cobimo_rollout::MAX_EMPTY_BATCHES));
}

#[test]
fn same_seed_same_buffer_bytes() {
    let ds = data(30);
    let cfg = RolloutConfig {
        k1: 2,
        k2: 2,
        size: Some(200),
        range_margin: 10.0,
        ..Default::default()
    };
    let dir = tempfile::tempdir().unwrap();
    let bytes = |seed: u64| {
        let comps = Components {
            forward_model: &Linear {
                forward: true,
                noise: 0.5,
            },
            forward_steps: None,
            backward_model: &Linear {
                forward: false,
                noise: 0.0,
            },
            forward_policy: &Fixed(true),
            backward_policy: &Fixed(false),
            termination: &NeverTerminal,
        };
        let (buf, _) = rollout(&ds, &comps, &cfg, seed).unwrap();
        let p = dir.path().join(format!("b{seed}.parquet"));
        write_parquet(&buf, &p).unwrap();
        assert_eq!(read_parquet(&p).unwrap(), buf);
        std::fs::read(p).unwrap()
    };
    assert_eq!(bytes(1), bytes(1));
    assert_ne!(bytes(1), bytes(2));
}

/// Terminal once s[0] reaches 1.
struct PastOne;

impl Termination for PastOne {
    fn state_is_terminal(&self, obs: &[f32]) -> bool {
        obs[0] >= 1.0
    }
}

#[test]
fn policy_rollouts_follow_the_model_in_step_order_and_stop_at_terminals() {
    // Starts from s = (0.1·i, 1 − 0.05·i); the policy acts a = 2 everywhere.
    let ds = data(20);
    let model = Linear {
        forward: true,
        noise: 0.0,
    };
    let mut calls = 0;
    let mut act = |s: &[f32]| -> std::result::Result<Vec<f32>, String> {
        calls += 1;
        Ok(vec![2.0; s.len() / 2])
    };
    let mut rng = rand::SeedableRng::seed_from_u64(4);
    let b =
        cobimo_rollout::policy_rollouts(&ds, 8, 3, &model, &mut act, &PastOne, &mut rng).unwrap();
    assert_eq!(calls, 3, "one batched policy call per step");
    assert_eq!(b.meta.kind, cobimo_data::TableKind::Buffer);
    // Every transition is the exact model's, its reward s[0].
    for i in 0..b.len() {
        let (s, s2) = (b.observation(i), b.next_observation(i));
        assert_eq!(b.action(i), [2.0]);
        assert_eq!(s2, forward_exact(s, 2.0));
        assert_eq!(b.rewards[i], s[0]);
        assert_eq!(b.terminals[i], s2[0] >= 1.0);
    }
    // Step order: the first 8 rows are the starts (states of D), and a row that ended at a
    // terminal transition takes no further step.
    let starts: Vec<&[f32]> = (0..8).map(|i| b.observation(i)).collect();
    for s in &starts {
        assert!(
            (0..20).any(|j| ds.observation(j) == *s),
            "{s:?} is not a state of D"
        );
    }
    let terminal_at_first = (0..8).filter(|&i| b.terminals[i]).count();
    let second_step = b.len() - 8;
    assert!(second_step <= 2 * (8 - terminal_at_first));
    assert!(b.len() > 8);
}

#[test]
fn policy_rollouts_refuse_settings_that_cannot_run() {
    let ds = data(4);
    let model = Linear {
        forward: true,
        noise: 0.0,
    };
    let mut act =
        |s: &[f32]| -> std::result::Result<Vec<f32>, String> { Ok(vec![0.0; s.len() / 2]) };
    let mut rng = rand::SeedableRng::seed_from_u64(0);
    let e = cobimo_rollout::policy_rollouts(&ds, 0, 3, &model, &mut act, &NeverTerminal, &mut rng)
        .unwrap_err();
    assert!(e.to_string().contains("starts"), "{e}");
    let mut failing =
        |_: &[f32]| -> std::result::Result<Vec<f32>, String> { Err("no actor".into()) };
    let e =
        cobimo_rollout::policy_rollouts(&ds, 2, 3, &model, &mut failing, &NeverTerminal, &mut rng)
            .unwrap_err();
    assert!(e.to_string().contains("rollout policy: no actor"), "{e}");
}

#[test]
fn mopo_lowers_each_reward_by_lambda_times_the_ensembles_uncertainty() {
    // An untrained ensemble: the same generator gives the same elite and noise per row for
    // any λ, so the states agree and the rewards differ by exactly (λ₂ − λ₁)·u(s, a).
    let ens = cobimo_models::Ensemble::new(
        2,
        1,
        cobimo_data::Direction::Forward,
        &cobimo_models::EnsembleConfig::default(),
        0,
        &candle_core::Device::Cpu,
    )
    .unwrap();
    let (s, a) = ([0.1f32, -0.2, 0.5, 0.3, -1.0, 0.0], [0.4f32, -0.7, 0.1]);
    let u = cobimo_rollout::mopo_uncertainty(&ens.predict(&s, &a).unwrap());
    let draw = |coef: f32| {
        let model = cobimo_rollout::PenalisedModel {
            ensemble: &ens,
            coef,
        };
        let mut rng = rand::SeedableRng::seed_from_u64(9);
        Dynamics::sample(&model, &s, &a, &mut rng).unwrap()
    };
    let (low, high) = (draw(0.5), draw(2.0));
    assert_eq!(low.states, high.states);
    assert_eq!(low.members, high.members);
    assert!(low.members.iter().all(|m| ens.elites.contains(m)));
    assert_eq!(u.len(), 3);
    for (i, u) in u.iter().enumerate() {
        assert!(*u > 0.0);
        let d = low.rewards[i] - high.rewards[i];
        assert!(
            (d - 1.5 * u).abs() < 1e-5,
            "row {i}: {d} against {}",
            1.5 * u
        );
    }
}
