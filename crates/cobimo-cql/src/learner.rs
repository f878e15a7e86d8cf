//! One trait for every offline learner, and the checkpoint format they share: a learner
//! lends out its parameters, optimisers, generator and step count ([`LearnerState`]), and
//! [`save`] / [`load`] write and restore them, so a resumed run continues bit for bit.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{Device, Var};
use cobimo_nn::Adam;
use cobimo_nn::io::{load_json, load_tensors, save_json, save_tensors, take};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::error::{LearnError, Result};
use crate::sampler::Batch;
use crate::{
    Bc, BcConfig, Bcq, BcqConfig, Bear, BearConfig, Cql, CqlConfig, Iql, IqlConfig, Td3Bc,
    Td3BcConfig,
};

/// The weights of a saved learner.
pub const WEIGHTS_FILE: &str = "learner.safetensors";
/// Algorithm, config, dimensions, step count and generator position of a saved learner.
pub const META_FILE: &str = "learner.json";

/// The offline learners this crate provides.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize, Default,
)]
#[serde(rename_all = "kebab-case")]
pub enum Algo {
    /// Conservative Q-learning on SAC (Kumar et al. 2020): the paper's Table 1 backbone.
    #[default]
    Cql,
    /// Batch-constrained Q-learning (Fujimoto et al. 2019): Table 3.
    Bcq,
    /// Bootstrapping error reduction with an MMD constraint (Kumar et al. 2019): Table 3.
    Bear,
    /// Behaviour cloning: the baseline of Tables 1–3.
    Bc,
    /// TD3 with a behaviour-cloning term (Fujimoto & Gu 2021).
    #[serde(rename = "td3bc")]
    Td3Bc,
    /// Implicit Q-learning (Kostrikov et al. 2021).
    Iql,
}

impl Algo {
    pub const ALL: [Algo; 6] = [
        Algo::Cql,
        Algo::Bcq,
        Algo::Bear,
        Algo::Bc,
        Algo::Td3Bc,
        Algo::Iql,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            Algo::Cql => "cql",
            Algo::Bcq => "bcq",
            Algo::Bear => "bear",
            Algo::Bc => "bc",
            Algo::Td3Bc => "td3bc",
            Algo::Iql => "iql",
        }
    }
}

impl std::fmt::Display for Algo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Per-step metrics: name → value (JSON lines in the training loop).
pub type Metrics = BTreeMap<String, f64>;

/// What a checkpoint holds, borrowed from a learner: every parameter (networks, targets,
/// learned temperatures) by name, every optimiser by name, the generator and the step count.
pub struct LearnerState<'a> {
    pub params: Vec<(String, Var)>,
    pub optimisers: Vec<(&'static str, &'a mut Adam)>,
    pub rng: &'a mut ChaCha8Rng,
    pub steps: &'a mut u64,
}

/// What every learner holds besides its networks: its algorithm, dimensions and batch size,
/// the generator every random draw comes from, the step count and the device.
#[derive(Debug, Clone)]
pub struct LearnerCore {
    pub algo: Algo,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub batch_size: usize,
    pub rng: ChaCha8Rng,
    pub steps: u64,
    pub device: Device,
}

impl LearnerCore {
    pub fn new(
        algo: Algo,
        obs_dim: usize,
        act_dim: usize,
        batch_size: usize,
        rng: ChaCha8Rng,
        device: &Device,
    ) -> Self {
        LearnerCore {
            algo,
            obs_dim,
            act_dim,
            batch_size,
            rng,
            steps: 0,
            device: device.clone(),
        }
    }
}

/// An offline learner: gradient steps on minibatches of D ∪ B, and a policy to act with.
/// The training loop, sampling, checkpoints and evaluation are written once, outside it
/// ([`crate::train`]).
pub trait OfflineLearner {
    fn core(&self) -> &LearnerCore;
    fn core_mut(&mut self) -> &mut LearnerCore;
    fn algo(&self) -> Algo {
        self.core().algo
    }
    /// (observation, action) dimensions.
    fn dims(&self) -> (usize, usize) {
        (self.core().obs_dim, self.core().act_dim)
    }
    /// The algorithm's config, as JSON (what [`build`] takes back).
    fn config_value(&self) -> Value;
    /// Rows per minibatch.
    fn batch_size(&self) -> usize {
        self.core().batch_size
    }
    /// One gradient step (of every network the algorithm trains) on `batch`.
    fn update(&mut self, batch: &Batch) -> Result<Metrics>;
    /// Actions for observation rows: the policy's mode or best candidate when
    /// `deterministic` (without touching the training generator), else a sample.
    fn act(&mut self, obs: &[f32], deterministic: bool) -> Result<Vec<f32>>;
    /// Gradient steps taken.
    fn steps(&self) -> u64 {
        self.core().steps
    }
    /// The learner's generator: minibatch sampling draws from it too, so a checkpoint
    /// resumes the exact stream.
    fn rng(&mut self) -> &mut ChaCha8Rng {
        &mut self.core_mut().rng
    }
    fn state(&mut self) -> LearnerState<'_>;
}

/// Builds a fresh learner of `algo` from its JSON config (unknown fields are an error).
pub fn build(
    algo: Algo,
    obs_dim: usize,
    act_dim: usize,
    config: &Value,
    seed: u64,
    device: &Device,
) -> Result<Box<dyn OfflineLearner>> {
    fn parse<T: serde::de::DeserializeOwned>(algo: Algo, v: &Value) -> Result<T> {
        serde_json::from_value(v.clone()).map_err(|e| LearnError::Config {
            field: algo.as_str().into(),
            what: e.to_string(),
        })
    }
    Ok(match algo {
        Algo::Cql => Box::new(Cql::new(
            obs_dim,
            act_dim,
            &parse::<CqlConfig>(algo, config)?,
            seed,
            device,
        )?),
        Algo::Bcq => Box::new(Bcq::new(
            obs_dim,
            act_dim,
            &parse::<BcqConfig>(algo, config)?,
            seed,
            device,
        )?),
        Algo::Bear => Box::new(Bear::new(
            obs_dim,
            act_dim,
            &parse::<BearConfig>(algo, config)?,
            seed,
            device,
        )?),
        Algo::Bc => Box::new(Bc::new(
            obs_dim,
            act_dim,
            &parse::<BcConfig>(algo, config)?,
            seed,
            device,
        )?),
        Algo::Td3Bc => Box::new(Td3Bc::new(
            obs_dim,
            act_dim,
            &parse::<Td3BcConfig>(algo, config)?,
            seed,
            device,
        )?),
        Algo::Iql => Box::new(Iql::new(
            obs_dim,
            act_dim,
            &parse::<IqlConfig>(algo, config)?,
            seed,
            device,
        )?),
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

/// The algorithm of a saved learner, without loading its weights.
pub fn saved_algo(dir: &Path) -> Result<Algo> {
    Ok(load_json::<Meta>(&dir.join(META_FILE))?.algo)
}

/// Restores a learner written by [`save`]; training continues exactly where it stopped.
pub fn load(dir: &Path, device: &Device) -> Result<Box<dyn OfflineLearner>> {
    let meta_path = dir.join(META_FILE);
    let meta: Meta = load_json(&meta_path)?;
    let path = dir.join(WEIGHTS_FILE);
    let mut t = load_tensors(&path, device)?;
    let mut learner = build(
        meta.algo,
        meta.obs_dim,
        meta.act_dim,
        &meta.config,
        0,
        device,
    )?;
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

/// Checks a config's action bounds against the action dimension; none means 1 everywhere
/// (D4RL's action space).
pub(crate) fn resolve_max_action(
    max_action: &Option<Vec<f32>>,
    act_dim: usize,
) -> Result<Vec<f32>> {
    let m = max_action.clone().unwrap_or_else(|| vec![1.0; act_dim]);
    if m.len() != act_dim {
        return Err(LearnError::Config {
            field: "max_action".into(),
            what: format!("has {} values, actions have {act_dim}", m.len()),
        });
    }
    if m.iter().any(|x| !(x.is_finite() && *x > 0.0)) {
        return Err(LearnError::Config {
            field: "max_action".into(),
            what: "every bound must be positive and finite".into(),
        });
    }
    Ok(m)
}

/// Checks that `obs` holds whole rows of `obs_dim` values; returns the row count.
pub(crate) fn rows_of(obs: &[f32], obs_dim: usize) -> Result<usize> {
    if obs.is_empty() || !obs.len().is_multiple_of(obs_dim) {
        return Err(LearnError::Dims(format!(
            "got {} observation values; the policy takes rows of {obs_dim}",
            obs.len()
        )));
    }
    Ok(obs.len() / obs_dim)
}
