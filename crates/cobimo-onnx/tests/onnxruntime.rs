//! Every exportable learner's ONNX graph, run in onnxruntime (PyPI; `cargo xtask setup`),
//! gives the learner's own deterministic actions to 1e-5; so does the graph's host
//! reference. BCQ and BEAR have no single acting network and say so.

use std::path::{Path, PathBuf};
use std::process::Command;

use candle_core::Device;
use cobimo_cql::{AlgoConfig, BcConfig, BcqConfig, BearConfig, CqlConfig, IqlConfig, Td3BcConfig};
use cobimo_nn::Normalizer;

const OBS: usize = 5;
const ACT: usize = 3;

fn onnxruntime_actions(model: &Path, obs: &[f32], dir: &Path) -> (Vec<f32>, serde_json::Value) {
    let (spec, out) = (dir.join("obs.json"), dir.join("actions.json"));
    std::fs::write(
        &spec,
        serde_json::json!({"obs_dim": OBS, "obs": obs}).to_string(),
    )
    .unwrap();
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/py/run_onnx.py");
    let o = Command::new("python3")
        .arg(script)
        .args([model, &spec, &out])
        .output()
        .expect("python3 with onnx and onnxruntime (cargo xtask setup)");
    assert!(
        o.status.success(),
        "run_onnx.py: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out).unwrap()).unwrap();
    let actions = v["action"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect();
    (actions, v["metadata"].clone())
}

fn close(a: &[f32], b: &[f32], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() <= 1e-5, "{what}: value {i}: {x} vs {y}");
    }
}

#[test]
fn exported_policies_act_in_onnxruntime_as_in_cobimo() {
    let dir = tempfile::tempdir().unwrap();
    let max_action = vec![2.0, 0.5, 1.0];
    let norm = Normalizer {
        mean: vec![0.3, -1.0, 2.0, 0.0, 0.5],
        std: vec![1.5, 0.2, 3.0, 1.0, 0.7],
    };
    // Observations across the range, standardised ones up to a few σ out.
    let obs: Vec<f32> = (0..64 * OBS)
        .map(|i| ((i * 37 % 101) as f32 / 101.0 - 0.5) * 8.0)
        .collect();
    let configs = [
        AlgoConfig::Cql(CqlConfig {
            hidden: vec![64, 48],
            ..Default::default()
        }),
        AlgoConfig::Td3Bc(Td3BcConfig {
            hidden: vec![64, 64],
            state_norm: Some(norm.clone()),
            ..Default::default()
        }),
        AlgoConfig::Iql(IqlConfig {
            hidden: vec![32, 32],
            state_norm: Some(norm.clone()),
            ..Default::default()
        }),
        AlgoConfig::Bc(BcConfig::default()),
    ];
    for mut config in configs {
        config.fill_from_data(&max_action, || norm.clone(), 1000);
        let algo = config.algo();
        let mut learner = cobimo_cql::build(&config, OBS, ACT, 3, &Device::Cpu).unwrap();
        let ours = learner.act(&obs, true).unwrap();
        let graph = learner.acting_graph().unwrap().expect("one acting network");
        close(
            &graph.act(&obs),
            &ours,
            &format!("{algo:?}: host reference"),
        );
        let model = dir.path().join(format!("{algo:?}.onnx"));
        cobimo_onnx::write_onnx(&graph, &[("cobimo.algo", &format!("{algo:?}"))], &model).unwrap();
        let (theirs, meta) = onnxruntime_actions(&model, &obs, dir.path());
        close(&theirs, &ours, &format!("{algo:?}: onnxruntime"));
        assert_eq!(meta["cobimo.algo"], format!("{algo:?}"));
        // The squash bounds every action.
        assert!(
            theirs
                .chunks_exact(ACT)
                .all(|a| a.iter().zip(&max_action).all(|(v, m)| v.abs() <= *m))
        );
    }
    for config in [
        AlgoConfig::Bcq(BcqConfig::default()),
        AlgoConfig::Bear(BearConfig::default()),
    ] {
        let mut config = config;
        config.fill_from_data(&max_action, || norm.clone(), 1000);
        let learner = cobimo_cql::build(&config, OBS, ACT, 3, &Device::Cpu).unwrap();
        assert!(learner.acting_graph().unwrap().is_none());
    }
}
