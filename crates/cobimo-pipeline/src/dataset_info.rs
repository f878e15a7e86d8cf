//! What `cobimo data info` reports of a dataset: its shape, episodes, returns and, where the
//! environment has D4RL reference scores, the normalised return. One typed value serves the
//! `--json` form and the table people read.

use std::collections::BTreeMap;
use std::fmt;
use std::path::Path;

use cobimo_data::{Column, Dataset, RefScores, normalize};
use serde::Serialize;

use crate::stats::mean_std;

#[derive(Debug, Clone, Serialize)]
pub struct DatasetInfo {
    pub file: String,
    pub kind: &'static str,
    pub env: String,
    pub source: String,
    pub rows: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub terminals: usize,
    pub timeouts: usize,
    pub episodes: usize,
    pub complete_episodes: usize,
    /// Over complete episodes; a dataset of only partial ones reports those.
    pub returns: Returns,
    pub reward: MeanReward,
    pub ref_min_score: Option<f64>,
    pub ref_max_score: Option<f64>,
    pub normalized_return: Option<MeanStd>,
    /// Extra columns by name, with their type (`float32`, `float32[dim]`, `int64`, `string`).
    pub extra_columns: BTreeMap<String, String>,
    pub metadata: BTreeMap<String, String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Returns {
    pub mean: f64,
    pub std: f64,
    pub min: f64,
    pub max: f64,
    /// How many episodes the statistics are over.
    pub over: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct MeanReward {
    pub mean: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct MeanStd {
    pub mean: f64,
    pub std: f64,
}

impl DatasetInfo {
    pub fn of(file: &Path, ds: &Dataset) -> DatasetInfo {
        let episodes = ds.episodes();
        let complete: Vec<f64> = episodes
            .iter()
            .filter(|e| e.complete)
            .map(|e| e.ret)
            .collect();
        let returns: Vec<f64> = if complete.is_empty() {
            episodes.iter().map(|e| e.ret).collect()
        } else {
            complete.clone()
        };
        let (mean, std) = mean_std(&returns);
        let refs = ds.meta.ref_min_score.zip(ds.meta.ref_max_score);
        let normalized_return = refs.map(|(min, max)| {
            let n: Vec<f64> = returns
                .iter()
                .map(|&x| normalize(RefScores { min, max }, x))
                .collect();
            let (mean, std) = mean_std(&n);
            MeanStd { mean, std }
        });
        let extra_columns = ds
            .extra
            .iter()
            .map(|(name, c)| {
                let t = match c {
                    Column::F32 { dim: 0, .. } => "float32".to_string(),
                    Column::F32 { dim, .. } => format!("float32[{dim}]"),
                    Column::I64(_) => "int64".into(),
                    Column::Utf8(_) => "string".into(),
                };
                (name.clone(), t)
            })
            .collect();
        let rewards: Vec<f64> = ds.rewards.iter().map(|&r| r as f64).collect();
        DatasetInfo {
            file: file.display().to_string(),
            kind: ds.meta.kind.as_str(),
            env: ds.meta.env.clone(),
            source: ds.meta.source.clone(),
            rows: ds.len(),
            obs_dim: ds.obs_dim(),
            act_dim: ds.act_dim(),
            terminals: ds.terminals.iter().filter(|t| **t).count(),
            timeouts: ds.timeouts.iter().filter(|t| **t).count(),
            episodes: episodes.len(),
            complete_episodes: complete.len(),
            returns: Returns {
                mean,
                std,
                min: returns.iter().copied().fold(f64::INFINITY, f64::min),
                max: returns.iter().copied().fold(f64::NEG_INFINITY, f64::max),
                over: returns.len(),
            },
            reward: MeanReward {
                mean: mean_std(&rewards).0,
            },
            ref_min_score: ds.meta.ref_min_score,
            ref_max_score: ds.meta.ref_max_score,
            normalized_return,
            extra_columns,
            metadata: ds.meta.extra.clone(),
        }
    }
}

/// Three decimals, or `-` for a value that is not finite (an empty dataset's returns).
fn num(x: f64) -> String {
    if x.is_finite() {
        format!("{x:.3}")
    } else {
        "-".into()
    }
}

impl fmt::Display for DatasetInfo {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "{}", self.file)?;
        writeln!(f, "  kind        {}", self.kind)?;
        writeln!(f, "  env         {}", self.env)?;
        writeln!(f, "  source      {}", self.source)?;
        writeln!(f, "  rows        {}", self.rows)?;
        writeln!(
            f,
            "  dimensions  observations {}, actions {}",
            self.obs_dim, self.act_dim
        )?;
        writeln!(
            f,
            "  episodes    {} ({} complete; {} terminals, {} timeouts)",
            self.episodes, self.complete_episodes, self.terminals, self.timeouts
        )?;
        let r = &self.returns;
        writeln!(
            f,
            "  returns     {} ± {} (min {}, max {}, over {} episodes)",
            num(r.mean),
            num(r.std),
            num(r.min),
            num(r.max),
            r.over
        )?;
        match (
            self.ref_min_score,
            self.ref_max_score,
            &self.normalized_return,
        ) {
            (Some(min), Some(max), Some(n)) => writeln!(
                f,
                "  reference   random {}, expert {} → normalised return {} ± {}",
                num(min),
                num(max),
                num(n.mean),
                num(n.std)
            )?,
            _ => writeln!(f, "  reference   none known for this environment")?,
        }
        if !self.extra_columns.is_empty() {
            let cols: Vec<String> = self
                .extra_columns
                .iter()
                .map(|(k, v)| format!("{k}: {v}"))
                .collect();
            writeln!(f, "  extra       {}", cols.join(", "))?;
        }
        Ok(())
    }
}
