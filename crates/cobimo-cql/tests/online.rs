//! Online SAC (CQL with `cql_weight = 0`) through `train_online`: it learns a task whose
//! optimum is known, its SAC step is exactly the TD regression (nothing of the penalty), and
//! its replay, checkpoints and weights are reproducible.

use std::path::Path;

use candle_core::Device;
use cobimo_cql::{
    Cql, CqlConfig, EnvStep, Interaction, OfflineLearner, OnlineConfig, UnionSampler, pick_medium,
    train_online,
};

/// One-step episodes: observation [0], reward −(a − 0.5)², optimum a = 0.5 with return 0;
/// a uniform random policy averages −(1/3 + 0.25) ≈ −0.58.
struct Bandit;

impl Interaction for Bandit {
    fn id(&self) -> String {
        "bandit".into()
    }
    fn reset(&mut self, _: Option<u64>) -> Vec<f32> {
        vec![0.0]
    }
    fn step(&mut self, a: &[f32]) -> Result<EnvStep, String> {
        Ok(EnvStep {
            observation: vec![0.0],
            reward: -(a[0] - 0.5).powi(2),
            terminated: true,
            truncated: false,
        })
    }
    fn action_bounds(&self) -> (Vec<f32>, Vec<f32>) {
        (vec![-1.0], vec![1.0])
    }
}

fn sac() -> CqlConfig {
    CqlConfig {
        hidden: vec![32, 32],
        actor_lr: 3e-3,
        critic_lr: 3e-3,
        alpha_lr: 3e-3,
        batch_size: 64,
        cql_weight: 0.0,
        ..Default::default()
    }
}

/// The deterministic action's reward: the evaluation hook.
fn greedy_return(l: &mut dyn OfflineLearner) -> Result<f64, String> {
    let a = l.act(&[0.0], true).map_err(|e| e.to_string())?;
    Ok(-((a[0] as f64) - 0.5).powi(2))
}

fn run(dir: &Path, steps: u64) -> (cobimo_cql::OnlineRun, Cql) {
    let mut learner = Cql::new(1, 1, &sac(), 3, &Device::Cpu).unwrap();
    let cfg = OnlineConfig {
        steps,
        start_steps: 100,
        update_after: 100,
        checkpoint_every: 200,
    };
    let run = train_online(&mut learner, &mut Bandit, &cfg, 0, dir, &mut greedy_return).unwrap();
    (run, learner)
}

#[test]
fn online_sac_learns_the_bandit_and_checkpoints_along_the_way() {
    let dir = tempfile::tempdir().unwrap();
    let (run, mut learner) = run(dir.path(), 1000);
    assert_eq!(run.replay.len(), 1000, "every environment step is stored");
    assert!(run.replay.terminals.iter().all(|&t| t));
    let steps: Vec<u64> = run.checkpoints.iter().map(|c| c.step).collect();
    assert_eq!(steps, [200, 400, 600, 800, 1000]);
    for c in &run.checkpoints {
        assert!(c.dir.join("learner.safetensors").exists() && c.dir.join("eval.json").exists());
    }
    // The first 100 actions are uniform over [−1, 1]: about −0.58 on average.
    let warmup: f64 = run.replay.rewards[..100]
        .iter()
        .map(|&r| r as f64)
        .sum::<f64>()
        / 100.0;
    assert!(
        (-0.8..-0.4).contains(&warmup),
        "warm-up mean reward {warmup}"
    );
    let a = learner.act(&[0.0], true).unwrap()[0];
    assert!((a - 0.5).abs() < 0.1, "SAC's action {a}, optimum 0.5");
    let last = run.checkpoints.last().unwrap().mean_return;
    assert!(last > -0.01, "final greedy return {last}");
    // A saved checkpoint is the policy it evaluated.
    let mut back = cobimo_cql::load(&run.checkpoints[4].dir, &Device::Cpu).unwrap();
    assert_eq!(back.act(&[0.0], true).unwrap()[0], a);
    // "Medium": the first checkpoint a third of the way from the floor to the best.
    let m = pick_medium(&run.checkpoints, -0.58, 1.0 / 3.0).unwrap();
    let best = run
        .checkpoints
        .iter()
        .map(|c| c.mean_return)
        .fold(f64::MIN, f64::max);
    assert!(m.mean_return >= -0.58 + (best + 0.58) / 3.0);
}

#[test]
fn online_runs_are_reproducible() {
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let (ra, mut la) = run(a.path(), 300);
    let (rb, mut lb) = run(b.path(), 300);
    assert_eq!(ra.replay.actions, rb.replay.actions);
    assert_eq!(la.act(&[0.0], true).unwrap(), lb.act(&[0.0], true).unwrap());
    let bytes = |d: &Path| std::fs::read(d.join("step-300/learner.safetensors")).unwrap();
    assert_eq!(bytes(a.path()), bytes(b.path()));
}

#[test]
fn the_sac_step_is_the_td_regression_alone() {
    // With cql_weight 0 the critic loss is the two critics' TD errors and nothing else: no
    // penalty is computed, and the loss equals the sum of the two MSEs it reports via Q.
    let mut ds = cobimo_data::Dataset::empty(cobimo_data::DatasetMeta::new("t", 1, 1, "t"));
    for i in 0..64 {
        let a = (i as f32 / 32.0) - 1.0;
        ds.push(&[0.0], &[a], -(a - 0.5).powi(2), &[0.0], true, false);
    }
    let mut learner = Cql::new(1, 1, &sac(), 0, &Device::Cpu).unwrap();
    let sampler = UnionSampler::new(&ds, None, None, &Device::Cpu).unwrap();
    let batch = sampler.sample(64, learner.rng()).unwrap();
    // Terminal rows: the target is the reward, so the loss is Σ_critics mean (Q − r)².
    let acts: Vec<f32> = batch.actions.flatten_all().unwrap().to_vec1().unwrap();
    let rewards: Vec<f32> = batch.rewards.to_vec1().unwrap();
    let q = learner.critic_values(&vec![0.0; 64], &acts).unwrap();
    let want: f64 = q
        .iter()
        .map(|qc| {
            qc.iter()
                .zip(&rewards)
                .map(|(q, r)| ((q - r) as f64).powi(2))
                .sum::<f64>()
                / 64.0
        })
        .sum();
    let m = learner.update(&batch).unwrap();
    assert!(!m.keys().any(|k| k.starts_with("cql_penalty")), "{m:?}");
    assert!(
        (m["critic_loss"] - want).abs() < 1e-5,
        "{} vs {want}",
        m["critic_loss"]
    );
}

#[test]
fn mismatched_environments_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let mut learner = Cql::new(2, 1, &sac(), 0, &Device::Cpu).unwrap();
    let cfg = OnlineConfig {
        steps: 10,
        ..Default::default()
    };
    let err = train_online(
        &mut learner,
        &mut Bandit,
        &cfg,
        0,
        dir.path(),
        &mut greedy_return,
    )
    .err()
    .unwrap()
    .to_string();
    assert!(err.contains("observations"), "{err}");
}
