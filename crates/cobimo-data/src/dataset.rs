//! The in-memory dataset: one row per transition, contiguous row-major `f32` arrays.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::error::{DataError, Result};
use crate::scores;

/// What a file of transitions is: a dataset D or a model buffer B.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TableKind {
    Dataset,
    Buffer,
}

impl TableKind {
    pub fn as_str(self) -> &'static str {
        match self {
            TableKind::Dataset => "dataset",
            TableKind::Buffer => "buffer",
        }
    }
}

/// Facts about a dataset that live in the Parquet file's key-value metadata.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetMeta {
    pub kind: TableKind,
    /// Environment id, e.g. `hopper-medium-v2` or `pointmaze-umaze`.
    pub env: String,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Where the rows came from: `d4rl:FILE`, `minari:ID`, `collect:…`.
    pub source: String,
    /// D4RL-style reference returns (random and expert) for normalised scores.
    pub ref_min_score: Option<f64>,
    pub ref_max_score: Option<f64>,
    /// Anything else worth keeping (importer details, recipe parameters).
    pub extra: BTreeMap<String, String>,
}

impl DatasetMeta {
    /// Metadata for `env`, with the D4RL reference scores filled in when the id is known.
    pub fn new(env: &str, obs_dim: usize, act_dim: usize, source: &str) -> Self {
        let refs = scores::reference_scores(env);
        DatasetMeta {
            kind: TableKind::Dataset,
            env: env.to_string(),
            obs_dim,
            act_dim,
            source: source.to_string(),
            ref_min_score: refs.map(|r| r.min),
            ref_max_score: refs.map(|r| r.max),
            extra: BTreeMap::new(),
        }
    }
}

/// An extra per-row column beyond the fixed transition columns.
#[derive(Debug, Clone, PartialEq)]
pub enum Column {
    /// `dim` floats per row (`FixedSizeList<Float32>`), or one (`Float32`) when `dim == 0`.
    F32 {
        dim: usize,
        values: Vec<f32>,
    },
    I64(Vec<i64>),
    Utf8(Vec<String>),
}

impl Column {
    pub fn rows(&self) -> usize {
        match self {
            Column::F32 { dim, values } => values.len() / (*dim).max(1),
            Column::I64(v) => v.len(),
            Column::Utf8(v) => v.len(),
        }
    }

    fn take(&self, rows: &[usize]) -> Column {
        match self {
            Column::F32 { dim, values } => {
                let w = (*dim).max(1);
                Column::F32 {
                    dim: *dim,
                    values: gather(values, w, rows),
                }
            }
            Column::I64(v) => Column::I64(rows.iter().map(|&r| v[r]).collect()),
            Column::Utf8(v) => Column::Utf8(rows.iter().map(|&r| v[r].clone()).collect()),
        }
    }
}

/// Transitions (s, a, r, s', terminal, timeout), row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    pub meta: DatasetMeta,
    /// `[rows, obs_dim]`
    pub observations: Vec<f32>,
    /// `[rows, act_dim]`
    pub actions: Vec<f32>,
    /// `[rows, obs_dim]`
    pub next_observations: Vec<f32>,
    pub rewards: Vec<f32>,
    /// The episode ended in a true terminal state (no bootstrapping from s').
    pub terminals: Vec<bool>,
    /// The episode was cut by a time limit after this transition (s' is not terminal).
    pub timeouts: Vec<bool>,
    /// Episode index of each row, where known.
    pub episode: Option<Vec<i64>>,
    /// Step within the episode, where known.
    pub step: Option<Vec<i64>>,
    /// Extra columns (simulator state, buffer provenance), by name.
    pub extra: BTreeMap<String, Column>,
}

/// Return and length of one episode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct EpisodeSummary {
    pub ret: f64,
    pub len: usize,
    /// Ended by a terminal or a timeout (not cut off by the end of the data).
    pub complete: bool,
}

impl Dataset {
    /// An empty dataset with this metadata, to be filled with [`Dataset::push`].
    pub fn empty(meta: DatasetMeta) -> Self {
        Dataset {
            meta,
            observations: Vec::new(),
            actions: Vec::new(),
            next_observations: Vec::new(),
            rewards: Vec::new(),
            terminals: Vec::new(),
            timeouts: Vec::new(),
            episode: None,
            step: None,
            extra: BTreeMap::new(),
        }
    }

    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    pub fn obs_dim(&self) -> usize {
        self.meta.obs_dim
    }

    pub fn act_dim(&self) -> usize {
        self.meta.act_dim
    }

    /// Appends one transition (no episode/step bookkeeping).
    pub fn push(
        &mut self,
        s: &[f32],
        a: &[f32],
        r: f32,
        s2: &[f32],
        terminal: bool,
        timeout: bool,
    ) {
        debug_assert_eq!(s.len(), self.meta.obs_dim);
        debug_assert_eq!(a.len(), self.meta.act_dim);
        self.observations.extend_from_slice(s);
        self.actions.extend_from_slice(a);
        self.rewards.push(r);
        self.next_observations.extend_from_slice(s2);
        self.terminals.push(terminal);
        self.timeouts.push(timeout);
    }

    pub fn observation(&self, row: usize) -> &[f32] {
        let d = self.meta.obs_dim;
        &self.observations[row * d..(row + 1) * d]
    }

    pub fn action(&self, row: usize) -> &[f32] {
        let d = self.meta.act_dim;
        &self.actions[row * d..(row + 1) * d]
    }

    pub fn next_observation(&self, row: usize) -> &[f32] {
        let d = self.meta.obs_dim;
        &self.next_observations[row * d..(row + 1) * d]
    }

    /// Whether row `row`'s trajectory runs on into the next row: it is not the last row,
    /// not terminal, not a timeout, the `episode` column (where present) does not change,
    /// and its next observation is the next row's observation.
    pub fn continues(&self, row: usize) -> bool {
        row + 1 < self.len()
            && !self.terminals[row]
            && !self.timeouts[row]
            && self.episode.as_ref().is_none_or(|e| e[row] == e[row + 1])
            && self.next_observation(row) == self.observation(row + 1)
    }

    /// Checks that every column has `len()` rows of the right width, that dimensions are
    /// positive and that every float is finite. Errors name the field and the first bad row.
    pub fn validate(&self) -> Result<()> {
        let n = self.len();
        let (od, ad) = (self.meta.obs_dim, self.meta.act_dim);
        if od == 0 || ad == 0 {
            return Err(invalid(
                "observations",
                format!("dimensions must be positive (obs {od}, action {ad})"),
            ));
        }
        let widths: [(&str, usize, usize); 5] = [
            ("observations", self.observations.len(), n * od),
            ("actions", self.actions.len(), n * ad),
            ("next_observations", self.next_observations.len(), n * od),
            ("terminals", self.terminals.len(), n),
            ("timeouts", self.timeouts.len(), n),
        ];
        for (field, got, want) in widths {
            if got != want {
                return Err(invalid(
                    field,
                    format!("has {got} values, expected {want} ({n} rows)"),
                ));
            }
        }
        for (field, col) in [("episode", &self.episode), ("step", &self.step)] {
            if let Some(c) = col
                && c.len() != n
            {
                return Err(invalid(
                    field,
                    format!("has {} rows, expected {n}", c.len()),
                ));
            }
        }
        for (name, col) in &self.extra {
            if let Column::F32 { dim, values } = col
                && values.len() % (*dim).max(1) != 0
            {
                return Err(invalid(
                    name,
                    format!(
                        "{} values is not a whole number of rows of {dim}",
                        values.len()
                    ),
                ));
            }
            if col.rows() != n {
                return Err(invalid(
                    name,
                    format!("has {} rows, expected {n}", col.rows()),
                ));
            }
        }
        check_finite("observations", &self.observations, od)?;
        check_finite("actions", &self.actions, ad)?;
        check_finite("next_observations", &self.next_observations, od)?;
        check_finite("rewards", &self.rewards, 1)?;
        for (name, col) in &self.extra {
            if let Column::F32 { dim, values } = col {
                check_finite(name, values, (*dim).max(1))?;
            }
        }
        Ok(())
    }

    /// Rows `rows` of this dataset, in that order (metadata kept).
    pub fn take(&self, rows: &[usize]) -> Dataset {
        let (od, ad) = (self.meta.obs_dim, self.meta.act_dim);
        Dataset {
            meta: self.meta.clone(),
            observations: gather(&self.observations, od, rows),
            actions: gather(&self.actions, ad, rows),
            next_observations: gather(&self.next_observations, od, rows),
            rewards: rows.iter().map(|&r| self.rewards[r]).collect(),
            terminals: rows.iter().map(|&r| self.terminals[r]).collect(),
            timeouts: rows.iter().map(|&r| self.timeouts[r]).collect(),
            episode: self
                .episode
                .as_ref()
                .map(|e| rows.iter().map(|&r| e[r]).collect()),
            step: self
                .step
                .as_ref()
                .map(|e| rows.iter().map(|&r| e[r]).collect()),
            extra: self
                .extra
                .iter()
                .map(|(k, c)| (k.clone(), c.take(rows)))
                .collect(),
        }
    }

    /// Episodes in row order: by the `episode` column where present, otherwise split after
    /// every terminal or timeout. The last one is incomplete if the data stops mid-episode.
    pub fn episodes(&self) -> Vec<EpisodeSummary> {
        let mut out = Vec::new();
        let mut cur = EpisodeSummary {
            ret: 0.0,
            len: 0,
            complete: false,
        };
        for i in 0..self.len() {
            if let Some(ep) = &self.episode
                && i > 0
                && ep[i] != ep[i - 1]
                && cur.len > 0
            {
                out.push(cur);
                cur = EpisodeSummary {
                    ret: 0.0,
                    len: 0,
                    complete: false,
                };
            }
            cur.ret += self.rewards[i] as f64;
            cur.len += 1;
            if self.terminals[i] || self.timeouts[i] {
                cur.complete = true;
                out.push(cur);
                cur = EpisodeSummary {
                    ret: 0.0,
                    len: 0,
                    complete: false,
                };
            }
        }
        if cur.len > 0 {
            out.push(cur);
        }
        out
    }

    /// Per-dimension minimum and maximum over observations and next observations.
    pub fn observation_bounds(&self) -> (Vec<f32>, Vec<f32>) {
        let d = self.meta.obs_dim;
        let mut lo = vec![f32::INFINITY; d];
        let mut hi = vec![f32::NEG_INFINITY; d];
        for chunk in self
            .observations
            .chunks_exact(d)
            .chain(self.next_observations.chunks_exact(d))
        {
            for j in 0..d {
                lo[j] = lo[j].min(chunk[j]);
                hi[j] = hi[j].max(chunk[j]);
            }
        }
        (lo, hi)
    }
}

fn gather(values: &[f32], width: usize, rows: &[usize]) -> Vec<f32> {
    let mut out = Vec::with_capacity(rows.len() * width);
    for &r in rows {
        out.extend_from_slice(&values[r * width..(r + 1) * width]);
    }
    out
}

fn invalid(field: &str, what: String) -> DataError {
    DataError::Invalid {
        field: field.to_string(),
        what,
    }
}

fn check_finite(field: &str, values: &[f32], width: usize) -> Result<()> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(invalid(
            field,
            format!("non-finite value {} at row {}", values[i], i / width.max(1)),
        )),
    }
}
