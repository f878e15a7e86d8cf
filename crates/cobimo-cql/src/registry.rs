//! Every learner by its algorithm: the typed config of each ([`AlgoConfig`]), [`build`] a
//! fresh learner from one, and the checkpoint format they share — [`save`] and [`load`]
//! write and restore weights, optimiser moments, generator position and step count.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::Device;
use cobimo_nn::Normalizer;
use cobimo_nn::io::{load_json, load_tensors, save_json, save_tensors, take};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::bc::{Bc, BcConfig};
use crate::bcq::{Bcq, BcqConfig};
use crate::bear::{Bear, BearConfig};
use crate::cql::{Cql, CqlConfig};
use crate::error::{LearnError, Result};
use crate::iql::{Iql, IqlConfig};
use crate::learner::{Algo, OfflineLearner};
use crate::td3bc::{Td3Bc, Td3BcConfig};

/// The weights of a saved learner.
pub const WEIGHTS_FILE: &str = "learner.safetensors";
/// Algorithm, config, dimensions, step count and generator position of a saved learner.
pub const META_FILE: &str = "learner.json";

/// One learner's config, of its algorithm.
#[derive(Debug, Clone, PartialEq)]
pub enum AlgoConfig {
    Cql(CqlConfig),
    Bcq(BcqConfig),
    Bear(BearConfig),
    Bc(BcConfig),
    Td3Bc(Td3BcConfig),
    Iql(IqlConfig),
}

impl AlgoConfig {
    pub fn algo(&self) -> Algo {
        match self {
            AlgoConfig::Cql(_) => Algo::Cql,
            AlgoConfig::Bcq(_) => Algo::Bcq,
            AlgoConfig::Bear(_) => Algo::Bear,
            AlgoConfig::Bc(_) => Algo::Bc,
            AlgoConfig::Td3Bc(_) => Algo::Td3Bc,
            AlgoConfig::Iql(_) => Algo::Iql,
        }
    }

    /// `algo`'s config from its JSON form (unknown fields are an error naming the algorithm).
    pub fn from_value(algo: Algo, v: &Value) -> Result<AlgoConfig> {
        fn parse<T: serde::de::DeserializeOwned>(algo: Algo, v: &Value) -> Result<T> {
            serde_json::from_value(v.clone()).map_err(|e| LearnError::Config {
                field: algo.as_str().into(),
                what: e.to_string(),
            })
        }
        Ok(match algo {
            Algo::Cql => AlgoConfig::Cql(parse(algo, v)?),
            Algo::Bcq => AlgoConfig::Bcq(parse(algo, v)?),
            Algo::Bear => AlgoConfig::Bear(parse(algo, v)?),
            Algo::Bc => AlgoConfig::Bc(parse(algo, v)?),
            Algo::Td3Bc => AlgoConfig::Td3Bc(parse(algo, v)?),
            Algo::Iql => AlgoConfig::Iql(parse(algo, v)?),
        })
    }

    /// Fills in what the training data decides where the config leaves it open: tanh's
    /// bounds (`max_action`, D4RL's largest |action| per dimension), the state normaliser
    /// TD3+BC and IQL fit on the training rows, and IQL's actor-rate decay over the whole
    /// run (`steps`).
    pub fn fill_from_data(
        &mut self,
        max_action: &[f32],
        state_norm: impl FnOnce() -> Normalizer,
        steps: u64,
    ) {
        let bounds = match self {
            AlgoConfig::Cql(c) => &mut c.max_action,
            AlgoConfig::Bcq(c) => &mut c.max_action,
            AlgoConfig::Bear(c) => &mut c.max_action,
            AlgoConfig::Bc(c) => &mut c.max_action,
            AlgoConfig::Td3Bc(c) => &mut c.max_action,
            AlgoConfig::Iql(c) => &mut c.max_action,
        };
        bounds.get_or_insert_with(|| max_action.to_vec());
        let norm = match self {
            AlgoConfig::Td3Bc(c) if c.normalize_states => Some(&mut c.state_norm),
            AlgoConfig::Iql(c) if c.normalize_states => Some(&mut c.state_norm),
            _ => None,
        };
        if let Some(n) = norm {
            n.get_or_insert_with(state_norm);
        }
        if let AlgoConfig::Iql(c) = self {
            c.actor_lr_decay_steps.get_or_insert(steps);
        }
    }
}

/// Builds a fresh learner from its config.
pub fn build(
    config: &AlgoConfig,
    obs_dim: usize,
    act_dim: usize,
    seed: u64,
    device: &Device,
) -> Result<Box<dyn OfflineLearner>> {
    Ok(match config {
        AlgoConfig::Cql(c) => Box::new(Cql::new(obs_dim, act_dim, c, seed, device)?),
        AlgoConfig::Bcq(c) => Box::new(Bcq::new(obs_dim, act_dim, c, seed, device)?),
        AlgoConfig::Bear(c) => Box::new(Bear::new(obs_dim, act_dim, c, seed, device)?),
        AlgoConfig::Bc(c) => Box::new(Bc::new(obs_dim, act_dim, c, seed, device)?),
        AlgoConfig::Td3Bc(c) => Box::new(Td3Bc::new(obs_dim, act_dim, c, seed, device)?),
        AlgoConfig::Iql(c) => Box::new(Iql::new(obs_dim, act_dim, c, seed, device)?),
    })
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Meta {
    algo: Algo,
    obs_dim: usize,
    act_dim: usize,
    config: Value,
    steps: u64,
    /// The generator's 32-byte seed (hex) and word position: its exact place in the stream.
    rng_seed: String,
    rng_word_pos: String,
    optimiser_steps: BTreeMap<String, u64>,
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Writes a full checkpoint of `learner` into `dir`: [`WEIGHTS_FILE`] (parameters and
/// optimiser moments) and [`META_FILE`]. Each file is written atomically.
pub fn save(learner: &mut dyn OfflineLearner, dir: &Path) -> Result<()> {
    let (algo, (obs_dim, act_dim), config) =
        (learner.algo(), learner.dims(), learner.config_value());
    let st = learner.state();
    let mut tensors = BTreeMap::new();
    for (name, var) in &st.params {
        tensors.insert(name.clone(), var.as_tensor().clone());
    }
    let mut optimiser_steps = BTreeMap::new();
    for (name, opt) in &st.optimisers {
        let (m, v) = opt.moments()?;
        for (i, (m, v)) in m.into_iter().zip(v).enumerate() {
            tensors.insert(format!("opt.{name}.m.{i}"), m);
            tensors.insert(format!("opt.{name}.v.{i}"), v);
        }
        optimiser_steps.insert(name.to_string(), opt.step);
    }
    save_tensors(&tensors, &dir.join(WEIGHTS_FILE))?;
    let meta = Meta {
        algo,
        obs_dim,
        act_dim,
        config,
        steps: *st.steps,
        rng_seed: hex(&st.rng.get_seed()),
        rng_word_pos: st.rng.get_word_pos().to_string(),
        optimiser_steps,
    };
    save_json(&meta, &dir.join(META_FILE))?;
    Ok(())
}

/// Restores a learner written by [`save`]; training continues exactly where it stopped.
pub fn load(dir: &Path, device: &Device) -> Result<Box<dyn OfflineLearner>> {
    let meta_path = dir.join(META_FILE);
    let meta: Meta = load_json(&meta_path)?;
    let path = dir.join(WEIGHTS_FILE);
    let mut t = load_tensors(&path, device)?;
    let config = AlgoConfig::from_value(meta.algo, &meta.config)?;
    let mut learner = build(&config, meta.obs_dim, meta.act_dim, 0, device)?;
    let bad = |what: String| LearnError::Checkpoint {
        path: meta_path.clone(),
        what,
    };
    let st = learner.state();
    for (name, var) in &st.params {
        var.set(&take(&mut t, &path, name, var.as_tensor().dims())?)?;
    }
    for (name, opt) in st.optimisers {
        let (m0, v0) = opt.moments()?;
        let dims: Vec<Vec<usize>> = m0.iter().map(|m| m.dims().to_vec()).collect();
        debug_assert_eq!(m0.len(), v0.len());
        let (mut m, mut v) = (Vec::new(), Vec::new());
        for (i, d) in dims.iter().enumerate() {
            m.push(take(&mut t, &path, &format!("opt.{name}.m.{i}"), d)?);
            v.push(take(&mut t, &path, &format!("opt.{name}.v.{i}"), d)?);
        }
        let step = *meta
            .optimiser_steps
            .get(name)
            .ok_or_else(|| bad(format!("no step count for optimiser '{name}'")))?;
        opt.set_moments(m, v, step)?;
    }
    if let Some(extra) = t.keys().next() {
        return Err(bad(format!(
            "{} holds a tensor '{extra}' this {} learner does not have",
            path.display(),
            meta.algo
        )));
    }
    let seed: Vec<u8> = (0..32)
        .map(|i| {
            meta.rng_seed
                .get(2 * i..2 * i + 2)
                .and_then(|h| u8::from_str_radix(h, 16).ok())
        })
        .collect::<Option<_>>()
        .ok_or_else(|| bad("bad rng_seed".into()))?;
    let seed: [u8; 32] = seed.try_into().expect("32 bytes");
    *st.rng = <ChaCha8Rng as rand::SeedableRng>::from_seed(seed);
    st.rng.set_word_pos(
        meta.rng_word_pos
            .parse()
            .map_err(|_| bad("bad rng_word_pos".into()))?,
    );
    *st.steps = meta.steps;
    Ok(learner)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn norm() -> Normalizer {
        Normalizer {
            mean: vec![1.0],
            std: vec![2.0],
        }
    }

    #[test]
    fn the_data_fills_only_what_the_config_leaves_open() {
        let mut iql = AlgoConfig::Iql(IqlConfig::default());
        iql.fill_from_data(&[2.0], norm, 500);
        let AlgoConfig::Iql(c) = &iql else {
            unreachable!()
        };
        assert_eq!(c.max_action, Some(vec![2.0]));
        assert_eq!(c.state_norm, Some(norm()));
        assert_eq!(c.actor_lr_decay_steps, Some(500));

        // Given bounds stay; a learner that does not normalise gets no normaliser.
        let mut td3 = AlgoConfig::Td3Bc(Td3BcConfig {
            max_action: Some(vec![0.5]),
            normalize_states: false,
            ..Default::default()
        });
        td3.fill_from_data(&[2.0], || panic!("not asked for"), 500);
        let AlgoConfig::Td3Bc(c) = &td3 else {
            unreachable!()
        };
        assert_eq!(c.max_action, Some(vec![0.5]));
        assert_eq!(c.state_norm, None);

        let mut cql = AlgoConfig::Cql(CqlConfig::default());
        cql.fill_from_data(&[3.0, 1.0], || panic!("not asked for"), 500);
        assert_eq!(cql.algo(), Algo::Cql);
        let AlgoConfig::Cql(c) = &cql else {
            unreachable!()
        };
        assert_eq!(c.max_action, Some(vec![3.0, 1.0]));
    }

    #[test]
    fn a_config_survives_its_json_form() {
        let c = AlgoConfig::Bcq(BcqConfig::default());
        let AlgoConfig::Bcq(inner) = &c else {
            unreachable!()
        };
        let v = serde_json::to_value(inner).unwrap();
        assert_eq!(AlgoConfig::from_value(Algo::Bcq, &v).unwrap(), c);
        let err = AlgoConfig::from_value(Algo::Iql, &serde_json::json!({ "expectilee": 0.7 }))
            .unwrap_err()
            .to_string();
        assert!(err.contains("iql") && err.contains("expectilee"), "{err}");
    }
}
