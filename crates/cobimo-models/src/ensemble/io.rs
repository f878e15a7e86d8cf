//! An ensemble on disk: its weights (safetensors) and its config, normaliser and elites.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::Device;
use cobimo_nn::Normalizer;
use cobimo_nn::io::{load_json, load_tensors, save_json, save_tensors, take};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::config::EnsembleConfig;
use crate::error::Result;
use cobimo_data::Direction;

use super::*;

pub const WEIGHTS_FILE: &str = "model.safetensors";

pub const META_FILE: &str = "model.json";

#[derive(Debug, Serialize, Deserialize)]
pub(super) struct Meta {
    direction: Direction,
    obs_dim: usize,
    act_dim: usize,
    config: EnsembleConfig,
    normalizer: Normalizer,
    elites: Vec<usize>,
    report: TrainReport,
}

impl Ensemble {
    /// Writes `model.safetensors` (stacked `[E, in, out]` weights as `layers.K.weight`,
    /// `layers.K.bias`, `max_logvar`, `min_logvar`) and `model.json` (config, normaliser,
    /// elites, training report) into `dir`.
    pub fn save(&self, dir: &Path) -> Result<()> {
        let mut t = BTreeMap::new();
        for (k, l) in self.net.layers.iter().enumerate() {
            t.insert(format!("layers.{k}.weight"), l.weight.as_tensor().clone());
            t.insert(format!("layers.{k}.bias"), l.bias.as_tensor().clone());
        }
        t.insert("max_logvar".into(), self.max_logvar.as_tensor().clone());
        t.insert("min_logvar".into(), self.min_logvar.as_tensor().clone());
        save_tensors(&t, &dir.join(WEIGHTS_FILE))?;
        let meta = Meta {
            direction: self.direction,
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            config: self.config.clone(),
            normalizer: self.normalizer.clone(),
            elites: self.elites.clone(),
            report: self.report.clone(),
        };
        save_json(&meta, &dir.join(META_FILE))?;
        Ok(())
    }

    /// Reads what [`Ensemble::save`] wrote, checking every tensor's shape.
    pub fn load(dir: &Path, device: &Device) -> Result<Ensemble> {
        let meta: Meta = load_json(&dir.join(META_FILE))?;
        let wpath = dir.join(WEIGHTS_FILE);
        let mut tensors = load_tensors(&wpath, device)?;
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let model = Ensemble::new_untrained(
            (meta.obs_dim, meta.act_dim),
            meta.direction,
            &meta.config,
            &mut rng,
            device,
        )?;
        for (k, l) in model.net.layers.iter().enumerate() {
            l.weight.set(&take(
                &mut tensors,
                &wpath,
                &format!("layers.{k}.weight"),
                l.weight.as_tensor().dims(),
            )?)?;
            l.bias.set(&take(
                &mut tensors,
                &wpath,
                &format!("layers.{k}.bias"),
                l.bias.as_tensor().dims(),
            )?)?;
        }
        let out = meta.obs_dim + 1;
        model
            .max_logvar
            .set(&take(&mut tensors, &wpath, "max_logvar", &[1, out])?)?;
        model
            .min_logvar
            .set(&take(&mut tensors, &wpath, "min_logvar", &[1, out])?)?;
        Ok(Ensemble {
            normalizer: meta.normalizer,
            elites: meta.elites,
            report: meta.report,
            ..model
        })
    }
}
