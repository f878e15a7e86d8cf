//! TD3+BC and IQL: their losses against hand computations, and on an MDP whose optimum
//! is known, each recovers the optimal action from data that also holds a wrong one.

mod common;

use candle_core::{Device, Tensor, Var};
use cobimo_cql::{
    ActorBatch, BatchRows, Iql, IqlConfig, IqlPolicy, OfflineLearner, Td3Bc, Td3BcConfig,
    UnionSampler, advantage_weights, expectile_loss, insert_by_origin, lagrange_loss,
    td3bc_actor_loss,
};
use cobimo_data::Dataset;
use common::two_state_mdp;

fn vec1(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

#[test]
fn td3bc_actor_loss_and_lambda_by_hand() {
    // Q = [1, −3]: mean |Q| = 2, so λ = 2.5 / 2 = 1.25; mean Q = −1; the BC term is
    // mean((0.5 − 0)², (0 − 1)²) = 0.625; loss = 1.25 + 0.625 = 1.875.
    let dev = Device::Cpu;
    let q = Var::new(&[1f32, -3.0], &dev).unwrap();
    let pi = Var::new(&[[0.5f32], [0.0]], &dev).unwrap();
    let a = Tensor::new(&[[0f32], [1.0]], &dev).unwrap();
    let (loss, lambda) = td3bc_actor_loss(q.as_tensor(), pi.as_tensor(), &a, 2.5).unwrap();
    assert!((lambda - 1.25).abs() < 1e-6, "λ {lambda}");
    let l = loss.to_scalar::<f32>().unwrap();
    assert!((l - 1.875).abs() < 1e-6, "loss {l}");
    // λ is a constant in the gradient: ∂/∂Qᵢ = −λ/B = −0.625 for every row (were λ
    // differentiated, the rows would differ through |Q|).
    let g = loss.backward().unwrap();
    assert_eq!(vec1(g.get(q.as_tensor()).unwrap()), vec![-0.625, -0.625]);
    // ∂/∂π = 2(π − a)/(B·|A|) = [0.5, −1].
    assert_eq!(vec1(g.get(pi.as_tensor()).unwrap()), vec![0.5, -1.0]);
}

#[test]
fn expectile_loss_is_asymmetric_with_the_right_gradient() {
    let dev = Device::Cpu;
    // u = [2, −1], τ = 0.7: weights 0.7 above zero, 0.3 below; (0.7·4 + 0.3·1)/2 = 1.55.
    let u = Var::new(&[2f32, -1.0], &dev).unwrap();
    let loss = expectile_loss(u.as_tensor(), 0.7).unwrap();
    assert!((loss.to_scalar::<f32>().unwrap() - 1.55).abs() < 1e-6);
    // ∂/∂u = 2·w·u/n = [1.4, −0.3].
    let g = vec1(loss.backward().unwrap().get(u.as_tensor()).unwrap());
    assert!(
        (g[0] - 1.4).abs() < 1e-6 && (g[1] + 0.3).abs() < 1e-6,
        "{g:?}"
    );
    // τ = 0.5 is half the squared error: symmetric.
    let sym = |x: f32| {
        expectile_loss(&Tensor::new(&[x], &dev).unwrap(), 0.5)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    assert_eq!(sym(1.5), sym(-1.5));
    assert!((sym(2.0) - 2.0).abs() < 1e-6);
    // τ = 0.9 punishes V below Q (u > 0) nine times more than above.
    let hi = |x: f32| {
        expectile_loss(&Tensor::new(&[x], &dev).unwrap(), 0.9)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    assert!((hi(1.0) / hi(-1.0) - 9.0).abs() < 1e-4);
}

#[test]
fn advantage_weights_by_hand() {
    let u = Tensor::new(&[0f32, 1.0, 10.0, -2.0], &Device::Cpu).unwrap();
    let w = vec1(&advantage_weights(&u, 3.0, 100.0).unwrap());
    let want = [1.0, 3f32.exp(), 100.0, (-6f32).exp()];
    for (g, w) in w.iter().zip(want) {
        assert!((g - w).abs() < 1e-4 * w.max(1.0), "{g} vs {w}");
    }
}

#[test]
fn lagrange_multiplier_gradient_by_hand() {
    // log α′ = ln 2, gaps (penalty − threshold) 3 and 5: ∂/∂ log α′ of −½ α′ (3 + 5)
    // is −½ · 2 · 8 = −8 (multiplying the gaps by α′ once more would give −16).
    let log_alpha = Var::new(&[2f32.ln()], &Device::Cpu).unwrap();
    let loss = lagrange_loss(log_alpha.as_tensor(), [3.0, 5.0]).unwrap();
    assert!((loss.to_scalar::<f32>().unwrap() + 8.0).abs() < 1e-5);
    let g = vec1(loss.backward().unwrap().get(log_alpha.as_tensor()).unwrap());
    assert!((g[0] + 8.0).abs() < 1e-5, "{g:?}");
}

fn fit(l: &mut dyn OfflineLearner, sampler: &UnionSampler, steps: usize) {
    for _ in 0..steps {
        let b = sampler.sample(l.batch_size(), l.rng()).unwrap();
        l.update(&b).unwrap();
    }
}

/// The deterministic actions in A and in B after training.
fn actions(l: &mut dyn OfflineLearner) -> (f32, f32) {
    let a = l.act(&[0.0, 1.0], true).unwrap();
    (a[0], a[1])
}

fn mdp() -> Dataset {
    two_state_mdp(4000)
}

#[test]
fn td3bc_recovers_the_optimal_action() {
    let ds = mdp();
    let sampler = UnionSampler::new(&ds, None, None, &Device::Cpu).unwrap();
    let cfg = Td3BcConfig {
        hidden: vec![64, 64],
        actor_lr: 1e-3,
        critic_lr: 1e-3,
        state_norm: Some(sampler.state_norm()),
        ..Default::default()
    };
    let mut l = Td3Bc::new(1, 1, &cfg, 0, &Device::Cpu).unwrap();
    fit(&mut l, &sampler, 3000);
    let (a, b) = actions(&mut l);
    println!(
        "TD3+BC: A {a:.3}, B {b:.3}; Q1(A, ±0.5) {:?}",
        l.q1(&[0.0, 0.0], &[0.5, -0.5])
    );
    assert!(a > 0.2, "TD3+BC in A took {a}: the optimum is a > 0");
    assert!(b.abs() < 0.25, "TD3+BC in B took {b}: the optimum is 0");
    let q = l.q1(&[0.0, 0.0], &[0.5, -0.5]).unwrap();
    assert!(
        (q[0] - 0.99).abs() < 0.15 && (q[1] - 0.3).abs() < 0.15,
        "{q:?}"
    );
}

#[test]
fn iql_recovers_the_optimal_action() {
    let ds = mdp();
    let sampler = UnionSampler::new(&ds, None, None, &Device::Cpu).unwrap();
    for policy in [IqlPolicy::Deterministic, IqlPolicy::Gaussian] {
        let cfg = IqlConfig {
            policy,
            hidden: vec![64, 64],
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            value_lr: 1e-3,
            actor_lr_decay_steps: Some(3000),
            state_norm: Some(sampler.state_norm()),
            ..Default::default()
        };
        let mut l = Iql::new(1, 1, &cfg, 0, &Device::Cpu).unwrap();
        fit(&mut l, &sampler, 3000);
        let (a, b) = actions(&mut l);
        let v = l.values(&[0.0, 1.0]).unwrap();
        println!("IQL {policy:?}: A {a:.3}, B {b:.3}; V {v:?}");
        assert!(
            a > 0.2,
            "IQL ({policy:?}) in A took {a}: the optimum is a > 0"
        );
        assert!(
            b.abs() < 0.25,
            "IQL ({policy:?}) in B took {b}: the optimum is 0"
        );
        // The 0.7-expectile of Q in A lies between the two choices' values (0.3, 0.99);
        // V(B) between the mean reward 2/3 and the best, 1.
        assert!(v[0] > 0.45 && v[0] < 0.99, "V(A) {}", v[0]);
        assert!(v[1] > 0.67 && v[1] < 1.0, "V(B) {}", v[1]);
        // Sampled actions stay in the bounds.
        assert!(
            l.act(&[0.0; 8], false)
                .unwrap()
                .iter()
                .all(|a| a.abs() <= 1.0)
        );
    }
}

#[test]
fn normalised_learners_need_a_standardisation_of_the_right_width() {
    let err = Td3Bc::new(3, 1, &Td3BcConfig::default(), 0, &Device::Cpu)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("state_norm"), "{err}");
    let ds = mdp();
    let sampler = UnionSampler::new(&ds, None, None, &Device::Cpu).unwrap();
    let cfg = IqlConfig {
        state_norm: Some(sampler.state_norm()),
        ..Default::default()
    };
    let err = Iql::new(2, 1, &cfg, 0, &Device::Cpu)
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("state_norm") && err.contains("dimensions"),
        "{err}"
    );
    // The fitted standardisation: mean ½ (half the rows in each state), std ½ + 1e-3.
    let n = sampler.state_norm();
    assert!(
        (n.mean[0] - 0.5).abs() < 1e-6 && (n.std[0] - 0.501).abs() < 1e-6,
        "{n:?}"
    );
    // Switched off, none is needed.
    let cfg = Td3BcConfig {
        normalize_states: false,
        ..Default::default()
    };
    assert!(Td3Bc::new(3, 1, &cfg, 0, &Device::Cpu).is_ok());
}

#[test]
fn metrics_by_origin_are_the_means_of_each_part() {
    let mut m = cobimo_cql::Metrics::new();
    insert_by_origin(
        &mut m,
        "q",
        &[1.0, 2.0, 4.0, 8.0],
        &[false, true, false, true],
    );
    assert_eq!((m["q_data"], m["q_model"]), (2.5, 5.0));
    let mut only_d = cobimo_cql::Metrics::new();
    insert_by_origin(&mut only_d, "q", &[1.0, 3.0], &[false, false]);
    assert_eq!(only_d.len(), 1, "no B rows, no q_model: {only_d:?}");
    assert_eq!(only_d["q_data"], 2.0);
}

/// A TD3+BC update on D ∪ B logs Q1(s, a) of the critic before its step, Q1(s, π(s)) of
/// the critic the actor steps through, and the cloning error of the actor before its
/// step, each averaged over the batch's D rows and its B rows, as recomputed here.
#[test]
fn td3bc_logs_its_values_and_cloning_error_by_origin() {
    let ds = mdp();
    let mut buffer = two_state_mdp(600);
    buffer.rewards.iter_mut().for_each(|r| *r += 5.0);
    let sampler = UnionSampler::new(&ds, Some(&buffer), None, &Device::Cpu).unwrap();
    let cfg = Td3BcConfig {
        hidden: vec![16, 16],
        state_norm: Some(sampler.state_norm()),
        ..Default::default()
    };
    let mut l = Td3Bc::new(1, 1, &cfg, 0, &Device::Cpu).unwrap();
    let mean_by = |values: &[f32], from_model: &[bool], model: bool| {
        let part: Vec<f64> = values
            .iter()
            .zip(from_model)
            .filter(|(_, m)| **m == model)
            .map(|(v, _)| *v as f64)
            .collect();
        part.iter().sum::<f64>() / part.len() as f64
    };
    let close = |what: &str, got: f64, want: f64| {
        assert!(
            (got - want).abs() < 1e-5,
            "{what}: logged {got}, recomputed {want}"
        )
    };
    // Update 1: the critics' step only.
    let b1 = sampler.sample(256, l.rng()).unwrap();
    let (s1, a1) = (vec1(&b1.obs), vec1(&b1.actions));
    let q_before = l.q1(&s1, &a1).unwrap();
    let m1 = l.update(&b1).unwrap();
    assert!(b1.from_model.iter().any(|m| *m) && b1.from_model.iter().any(|m| !*m));
    close(
        "q1_data",
        m1["q1_data"],
        mean_by(&q_before, &b1.from_model, false),
    );
    close(
        "q1_model",
        m1["q1_model"],
        mean_by(&q_before, &b1.from_model, true),
    );
    assert!(!m1.contains_key("q_pi_data"), "no actor step at update 1");
    // Update 2: the critics' step, then the actor's through the stepped critic.
    let b2 = sampler.sample(256, l.rng()).unwrap();
    let (s2, a2) = (vec1(&b2.obs), vec1(&b2.actions));
    let pi = l.act(&s2, true).unwrap();
    let bc: Vec<f32> = pi.iter().zip(&a2).map(|(p, a)| (p - a) * (p - a)).collect();
    let m2 = l.update(&b2).unwrap();
    let q_pi = l.q1(&s2, &pi).unwrap();
    for (name, values) in [("q_pi", &q_pi), ("bc", &bc)] {
        for (part, model) in [("data", false), ("model", true)] {
            let key = format!("{name}_{part}");
            close(&key, m2[&key], mean_by(values, &b2.from_model, model));
        }
    }
}

/// The actor's loss is −λ·mean Q1(s, π(s)) plus the cloning error, the Q term over the rows
/// `actor_rows` names and the cloning term over those both it and `clone_rows` name: all
/// of them (TD3+BC), or D's alone.
#[test]
fn td3bc_clones_the_rows_it_is_told_to() {
    let ds = mdp();
    // The buffer's actions all at the bound, so that the two parts' cloning errors differ.
    let mut buffer = two_state_mdp(600);
    buffer.actions.iter_mut().for_each(|a| *a = 1.0);
    let sampler = UnionSampler::new(&ds, Some(&buffer), None, &Device::Cpu).unwrap();
    for (clone_rows, actor_rows) in [
        (BatchRows::All, BatchRows::All),
        (BatchRows::Data, BatchRows::All),
        (BatchRows::All, BatchRows::Data),
    ] {
        let cfg = Td3BcConfig {
            hidden: vec![16, 16],
            state_norm: Some(sampler.state_norm()),
            clone_rows,
            actor_rows,
            ..Default::default()
        };
        let mut l = Td3Bc::new(1, 1, &cfg, 0, &Device::Cpu).unwrap();
        let b1 = sampler.sample(256, l.rng()).unwrap();
        l.update(&b1).unwrap();
        let b2 = sampler.sample(256, l.rng()).unwrap();
        let s2 = vec1(&b2.obs);
        let pi = l.act(&s2, true).unwrap();
        let m = l.update(&b2).unwrap();
        // λ = α / mean |Q1(s, π(s))| over the rows the Q term covers (the stepped critic,
        // the actor before its step).
        let q = l.q1(&s2, &pi).unwrap();
        let abs_mean = |data_only: bool| {
            let rows: Vec<f64> = q
                .iter()
                .zip(&b2.from_model)
                .filter(|(_, model)| !(data_only && **model))
                .map(|(v, _)| v.abs() as f64)
                .collect();
            rows.iter().sum::<f64>() / rows.len() as f64
        };
        let data_only = actor_rows == BatchRows::Data;
        assert!((abs_mean(true) - abs_mean(false)).abs() > 1e-3 * abs_mean(false));
        let lambda = 2.5 / abs_mean(data_only);
        assert!(
            (m["lambda"] - lambda).abs() < 1e-4 * lambda,
            "{actor_rows:?}: λ {} against {lambda}",
            m["lambda"]
        );
        let n_model = b2.from_model.iter().filter(|x| **x).count() as f64;
        let n_data = 256.0 - n_model;
        let q_all = (n_data * m["q_pi_data"] + n_model * m["q_pi_model"]) / 256.0;
        let bc_all = (n_data * m["bc_data"] + n_model * m["bc_model"]) / 256.0;
        let (q_pi, bc) = match (clone_rows, actor_rows) {
            (BatchRows::All, BatchRows::All) => (q_all, bc_all),
            (BatchRows::Data, BatchRows::All) => (q_all, m["bc_data"]),
            (_, BatchRows::Data) => (m["q_pi_data"], m["bc_data"]),
        };
        let want = -m["lambda"] * q_pi + bc;
        assert!(
            (m["actor_loss"] - want).abs() < 1e-4,
            "{clone_rows:?}, {actor_rows:?}: actor loss {} against {want}",
            m["actor_loss"]
        );
        // The two parts differ enough that each formula gives its own expected loss.
        assert!(
            (m["bc_data"] - m["bc_model"]).abs() > 0.05,
            "the parts differ: {m:?}"
        );
        assert!(
            (m["lambda"] * (q_all - m["q_pi_data"])).abs() > 1e-3,
            "the parts' values differ: {m:?}"
        );
    }
}

/// With `actor_batch = data` the actor steps on a batch of its own from D: its loss, λ,
/// values and cloning error are those of that batch's rows, recomputed here, while the
/// critics step on the batch of D ∪ B; the learner asks the loop for that batch only
/// before an actor step, and an actor step without one is an error naming the field.
#[test]
fn td3bc_actor_trains_on_its_own_batch_of_d() {
    let ds = mdp();
    // The buffer's actions all at the bound, so that a buffer row in the actor's batch
    // would show in its cloning error.
    let mut buffer = two_state_mdp(600);
    buffer.actions.iter_mut().for_each(|a| *a = 1.0);
    let sampler = UnionSampler::new(&ds, Some(&buffer), None, &Device::Cpu).unwrap();
    let cfg = Td3BcConfig {
        hidden: vec![16, 16],
        state_norm: Some(sampler.state_norm()),
        actor_batch: ActorBatch::Data,
        batch_size: 128,
        ..Default::default()
    };
    let mut l = Td3Bc::new(1, 1, &cfg, 0, &Device::Cpu).unwrap();
    assert_eq!(l.actor_batch(), None, "update 1 steps only the critics");
    let b1 = sampler.sample(128, l.rng()).unwrap();
    let m1 = l.update(&b1).unwrap();
    assert!(m1.contains_key("q1_model"), "the critics train on D ∪ B");
    assert_eq!(l.actor_batch(), Some(128), "update 2 steps the actor");
    let b2 = sampler.sample(128, l.rng()).unwrap();
    let err = l.update(&b2).unwrap_err().to_string();
    assert!(err.contains("learner.td3bc.actor_batch"), "{err}");

    let mut l = Td3Bc::new(1, 1, &cfg, 0, &Device::Cpu).unwrap();
    let b1 = sampler.sample(128, l.rng()).unwrap();
    l.update(&b1).unwrap();
    let mut b2 = sampler.sample(128, l.rng()).unwrap();
    let own = sampler.sample_data(128, l.rng()).unwrap();
    assert!(
        own.from_model.iter().all(|m| !m),
        "the actor's batch is D's"
    );
    assert!(b2.from_model.iter().any(|m| *m));
    let (s, a) = (vec1(&own.obs), vec1(&own.actions));
    let pi = l.act(&s, true).unwrap();
    b2.actor = Some(Box::new(own));
    let m = l.update(&b2).unwrap();
    let q = l.q1(&s, &pi).unwrap();
    let mean = |x: &mut dyn Iterator<Item = f64>| {
        let v: Vec<f64> = x.collect();
        v.iter().sum::<f64>() / v.len() as f64
    };
    let lambda = 2.5 / mean(&mut q.iter().map(|v| v.abs() as f64));
    let q_mean = mean(&mut q.iter().map(|v| *v as f64));
    let bc = mean(&mut pi.iter().zip(&a).map(|(p, x)| ((p - x) * (p - x)) as f64));
    for (what, got, want) in [
        ("λ", m["lambda"], lambda),
        ("q_pi_data", m["q_pi_data"], q_mean),
        ("bc_data", m["bc_data"], bc),
        ("actor_loss", m["actor_loss"], -lambda * q_mean + bc),
    ] {
        assert!(
            (got - want).abs() < 1e-4 * (1.0 + want.abs()),
            "{what}: logged {got}, recomputed {want}"
        );
    }
    assert!(
        !m.contains_key("bc_model"),
        "no buffer row in the actor's batch"
    );
    assert!(m.contains_key("q1_model"), "the critics train on D ∪ B");
    assert_eq!(l.actor_batch(), None, "update 3 steps only the critics");
}
