//! The learners' host passes (their CPU path) against candle's autograd of the same
//! update: the same losses, and the same networks after several updates, to rounding.
//! Several state and action dimensions, action bounds other than 1 and a batch that is
//! not a multiple of the passes' blocks, so that no index can hide behind a size of one.
//! Adam divides each gradient by its own magnitude, which would hide a gradient off by a
//! factor; so the optimisers here are set to plain gradient descent (β1 = 0 and an ε far
//! above every gradient: a step is lr/ε · g), and a gradient off by any factor moves the
//! networks differently.

mod common;

use candle_core::Device;
use cobimo_cql::{
    ActorBatch, BatchRows, Bcq, BcqConfig, Bear, BearConfig, Iql, IqlConfig, IqlPolicy, Metrics,
    OfflineLearner, Td3Bc, Td3BcConfig, UnionSampler,
};
use common::random_transitions;

const MAX_ACTION: [f32; 2] = [1.0, 2.0];
const OBS: usize = 3;
/// Not a multiple of the critics' 64-row blocks.
const BATCH: usize = 200;

fn close(what: &str, a: f64, b: f64) {
    assert!(
        (a - b).abs() <= 1e-4 * (1.0 + a.abs()),
        "{what}: host {a} vs autograd {b}"
    );
}

/// ε of the optimisers: far above any gradient here.
const EPS: f64 = 1e4;
/// Every learning rate: gradient descent with step 0.05 (lr/ε).
const LR: f64 = 0.05 * EPS;

/// Makes every optimiser of `l` gradient descent with step lr/ε.
fn gradient_descent(l: &mut dyn OfflineLearner) {
    for (_, opt) in l.state().optimisers {
        opt.beta1 = 0.0;
        opt.eps = EPS;
    }
}

/// Runs `updates` updates of both learners on batches each draws with its own generator
/// (the same draws while the two agree), with the actor's batch of D where a learner asks
/// for one (as the training loop draws it), comparing every metric both report, then
/// (where `actions`) the policies' actions.
fn same_updates(
    host: &mut dyn OfflineLearner,
    auto: &mut dyn OfflineLearner,
    updates: usize,
    actions: bool,
) {
    let d = random_transitions(1000, OBS, &MAX_ACTION);
    // A model buffer too, so that the metrics by origin have both parts.
    let buffer = random_transitions(400, OBS, &MAX_ACTION);
    let sampler = UnionSampler::new(&d, Some(&buffer), None, &Device::Cpu).unwrap();
    gradient_descent(host);
    gradient_descent(auto);
    for step in 0..updates {
        let draw = |l: &mut dyn OfflineLearner| {
            let mut b = sampler.sample(BATCH, l.rng()).unwrap();
            if let Some(n) = l.actor_batch() {
                b.actor = Some(Box::new(sampler.sample_data(n, l.rng()).unwrap()));
            }
            b
        };
        let (b1, b2) = (draw(&mut *host), draw(&mut *auto));
        let (m1, m2): (Metrics, Metrics) = (host.update(&b1).unwrap(), auto.update(&b2).unwrap());
        assert_eq!(
            m1.keys().collect::<Vec<_>>(),
            m2.keys().collect::<Vec<_>>(),
            "update {step}: the same metrics"
        );
        for (k, v) in &m1 {
            close(&format!("update {step}, {k}"), *v, m2[k]);
        }
    }
    if !actions {
        return;
    }
    // The networks after the updates: the policy's actions on fresh states.
    let probe: Vec<f32> = (0..OBS * 16)
        .map(|i| (i as f32 * 0.37).sin() * 2.0)
        .collect();
    let (a1, a2) = (
        host.act(&probe, true).unwrap(),
        auto.act(&probe, true).unwrap(),
    );
    for (i, (x, y)) in a1.iter().zip(&a2).enumerate() {
        close(&format!("action {i}"), *x as f64, *y as f64);
    }
}

fn state_norm() -> cobimo_nn::Normalizer {
    let d = random_transitions(1000, OBS, &MAX_ACTION);
    UnionSampler::new(&d, None, None, &Device::Cpu)
        .unwrap()
        .state_norm()
}

#[test]
fn td3bc_host_passes_match_autograd() {
    for (clone_rows, actor_rows, actor_batch) in [
        (BatchRows::All, BatchRows::All, ActorBatch::Shared),
        (BatchRows::Data, BatchRows::All, ActorBatch::Shared),
        (BatchRows::All, BatchRows::Data, ActorBatch::Shared),
        (BatchRows::All, BatchRows::All, ActorBatch::Data),
    ] {
        td3bc_matches(clone_rows, actor_rows, actor_batch);
    }
}

fn td3bc_matches(clone_rows: BatchRows, actor_rows: BatchRows, actor_batch: ActorBatch) {
    let cfg = Td3BcConfig {
        clone_rows,
        actor_rows,
        actor_batch,
        hidden: vec![48, 40],
        batch_size: BATCH,
        max_action: Some(MAX_ACTION.to_vec()),
        state_norm: Some(state_norm()),
        actor_lr: LR,
        critic_lr: LR,
        ..Default::default()
    };
    let auto_cfg = Td3BcConfig {
        autograd: true,
        ..cfg.clone()
    };
    let mut host = Td3Bc::new(OBS, 2, &cfg, 5, &Device::Cpu).unwrap();
    let mut auto = Td3Bc::new(OBS, 2, &auto_cfg, 5, &Device::Cpu).unwrap();
    // Six updates: three actor steps (every second update) and their target updates.
    same_updates(&mut host, &mut auto, 6, true);
    let probe_s: Vec<f32> = (0..OBS * 8).map(|i| (i as f32 * 0.71).cos()).collect();
    let probe_a: Vec<f32> = (0..16).map(|i| (i as f32 * 0.3).sin()).collect();
    let (q1, q2) = (
        host.q1(&probe_s, &probe_a).unwrap(),
        auto.q1(&probe_s, &probe_a).unwrap(),
    );
    for (x, y) in q1.iter().zip(&q2) {
        close("Q1 after 6 updates", *x as f64, *y as f64);
    }
}

#[test]
fn iql_host_passes_match_autograd_for_both_policies() {
    for policy in [IqlPolicy::Gaussian, IqlPolicy::Deterministic] {
        let cfg = IqlConfig {
            policy,
            hidden: vec![48, 40],
            batch_size: BATCH,
            max_action: Some(MAX_ACTION.to_vec()),
            state_norm: Some(state_norm()),
            actor_lr_decay_steps: Some(10),
            // A β large enough that some weights reach the clip.
            beta: 10.0,
            actor_lr: LR,
            critic_lr: LR,
            value_lr: LR,
            ..Default::default()
        };
        let auto_cfg = IqlConfig {
            autograd: true,
            ..cfg.clone()
        };
        let mut host = Iql::new(OBS, 2, &cfg, 9, &Device::Cpu).unwrap();
        let mut auto = Iql::new(OBS, 2, &auto_cfg, 9, &Device::Cpu).unwrap();
        same_updates(&mut host, &mut auto, 5, true);
        let probe: Vec<f32> = (0..OBS * 8).map(|i| (i as f32 * 0.71).cos()).collect();
        let (v1, v2) = (host.values(&probe).unwrap(), auto.values(&probe).unwrap());
        for (x, y) in v1.iter().zip(&v2) {
            close(
                &format!("{policy:?}: V after 5 updates"),
                *x as f64,
                *y as f64,
            );
        }
    }
}

#[test]
fn bcq_host_passes_match_autograd() {
    let cfg = BcqConfig {
        hidden: vec![48, 40],
        vae_hidden: vec![64, 56],
        batch_size: BATCH,
        max_action: Some(MAX_ACTION.to_vec()),
        actor_lr: LR,
        critic_lr: LR,
        vae_lr: LR,
        // A perturbation large enough that the clamp to the bounds binds for some rows.
        phi: 0.5,
        ..Default::default()
    };
    let auto_cfg = BcqConfig {
        autograd: true,
        ..cfg.clone()
    };
    let mut host = Bcq::new(OBS, 2, &cfg, 4, &Device::Cpu).unwrap();
    let mut auto = Bcq::new(OBS, 2, &auto_cfg, 4, &Device::Cpu).unwrap();
    // Each update's losses are those of the networks the updates before it made. BCQ acts
    // by the argmax of Q1 over proposals, which rounding may flip between near-equal
    // candidates, so its actions are not compared.
    same_updates(&mut host, &mut auto, 6, false);
}

#[test]
fn bear_host_passes_match_autograd() {
    let cfg = BearConfig {
        hidden: vec![48, 40],
        vae_hidden: vec![64, 56],
        batch_size: BATCH,
        max_action: Some(MAX_ACTION.to_vec()),
        actor_lr: LR,
        critic_lr: LR,
        vae_lr: LR,
        // Both of the actor's losses: the constraint alone, then the full one.
        warmup_steps: 3,
        ..Default::default()
    };
    let auto_cfg = BearConfig {
        autograd: true,
        ..cfg.clone()
    };
    let mut host = Bear::new(OBS, 2, &cfg, 6, &Device::Cpu).unwrap();
    let mut auto = Bear::new(OBS, 2, &auto_cfg, 6, &Device::Cpu).unwrap();
    // As BCQ, BEAR acts by an argmax over samples: its actions are not compared.
    same_updates(&mut host, &mut auto, 6, false);
}
