//! Importers: D4RL HDF5 files and Minari dataset folders into a [`Dataset`].
//!
//! The row selection of each format is a pure function ([`qlearning_rows`],
//! [`EpisodeArrays::append_to`]) so it is tested without HDF5; the HDF5 reading is behind
//! the `hdf5` feature.

use std::path::{Path, PathBuf};

use crate::dataset::Dataset;
use crate::error::{DataError, Result};

/// Options for [`import_d4rl`].
#[derive(Debug, Clone, Default)]
pub struct D4rlOptions {
    /// Environment id (`hopper-medium-v2`); default: the file name without extension.
    pub env: Option<String>,
    /// Episode length for files without a `timeouts` array (old D4RL files): a transition
    /// at this step is a time limit, as `qlearning_dataset` does with `env._max_episode_steps`.
    /// Default: the D4RL horizon of the environment when it is known.
    pub max_episode_steps: Option<usize>,
}

/// Options for [`import_minari`].
#[derive(Debug, Clone, Default)]
pub struct MinariOptions {
    /// Environment id; default: the dataset's `dataset_id`.
    pub env: Option<String>,
}

/// One kept transition of a D4RL file: the source row, its episode and step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KeptRow {
    pub row: usize,
    pub episode: i64,
    pub step: i64,
}

/// Which rows `d4rl.qlearning_dataset` (with `terminate_on_end=False`) keeps: every row but
/// the last, except rows flagged as a time limit, which are dropped (their successor is the
/// next episode's first observation). Without `timeouts`, a row is a time limit when its
/// episode step counter reaches `max_episode_steps − 1`; like D4RL's, that counter restarts
/// at 0 on a terminal and is then incremented, so it runs one ahead after a terminal.
pub fn qlearning_rows(
    terminals: &[bool],
    timeouts: Option<&[bool]>,
    max_episode_steps: usize,
) -> Vec<KeptRow> {
    let n = terminals.len();
    let mut kept = Vec::with_capacity(n.saturating_sub(1));
    let mut counter = 0usize; // D4RL's `episode_step`
    let (mut episode, mut step) = (0i64, 0i64); // ours: for the episode/step columns
    for i in 0..n.saturating_sub(1) {
        let done = terminals[i];
        let final_step = match timeouts {
            Some(t) => t[i],
            None => counter + 1 == max_episode_steps,
        };
        if final_step {
            counter = 0;
            episode += 1;
            step = 0;
            continue;
        }
        if done {
            counter = 0;
        }
        kept.push(KeptRow {
            row: i,
            episode,
            step,
        });
        counter += 1;
        step += 1;
        if done {
            episode += 1;
            step = 0;
        }
    }
    kept
}

/// D4RL's horizon for an environment id, for files without `timeouts`.
pub fn d4rl_horizon(env: &str) -> Option<usize> {
    let table: &[(&str, usize)] = &[
        ("maze2d-open", 150),
        ("maze2d-umaze", 300),
        ("maze2d-medium", 600),
        ("maze2d-large", 800),
        ("antmaze-umaze", 700),
        ("antmaze-", 1000),
        ("hopper-", 1000),
        ("walker2d-", 1000),
        ("halfcheetah-", 1000),
        ("ant-", 1000),
    ];
    table
        .iter()
        .find(|(p, _)| env.starts_with(p))
        .map(|&(_, h)| h)
}

/// One Minari episode's arrays: `observations` has one row more than the others.
#[derive(Debug, Clone, Default)]
pub struct EpisodeArrays {
    pub id: i64,
    /// `[T + 1, obs_dim]`
    pub observations: Vec<f32>,
    /// `[T, act_dim]`
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub terminations: Vec<bool>,
    pub truncations: Vec<bool>,
}

impl EpisodeArrays {
    /// Appends the episode's T transitions (s_t, a_t, r_t, s_{t+1}) with its id and steps.
    /// `field` names the episode in errors.
    pub fn append_to(&self, ds: &mut Dataset, field: &str) -> Result<()> {
        let (od, ad) = (ds.meta.obs_dim, ds.meta.act_dim);
        let t = self.rewards.len();
        let bad = |what: String| DataError::Invalid {
            field: field.to_string(),
            what,
        };
        if self.observations.len() != (t + 1) * od {
            return Err(bad(format!(
                "observations hold {} values, expected {} rows of {od} (one more than its {t} rewards)",
                self.observations.len(),
                t + 1
            )));
        }
        if self.actions.len() != t * ad {
            return Err(bad(format!(
                "actions hold {} values, expected {t} rows of {ad}",
                self.actions.len()
            )));
        }
        if self.terminations.len() != t || self.truncations.len() != t {
            return Err(bad(format!(
                "terminations/truncations have {}/{} rows, expected {t}",
                self.terminations.len(),
                self.truncations.len()
            )));
        }
        for i in 0..t {
            ds.push(
                &self.observations[i * od..(i + 1) * od],
                &self.actions[i * ad..(i + 1) * ad],
                self.rewards[i],
                &self.observations[(i + 1) * od..(i + 2) * od],
                self.terminations[i],
                self.truncations[i],
            );
            ds.episode.get_or_insert_with(Vec::new).push(self.id);
            ds.step.get_or_insert_with(Vec::new).push(i as i64);
        }
        Ok(())
    }
}

/// What a Minari `metadata.json` says that the import uses.
#[derive(Debug, Clone, PartialEq)]
pub struct MinariMetadata {
    pub dataset_id: String,
    pub data_format: Option<String>,
    pub total_steps: Option<u64>,
    pub total_episodes: Option<u64>,
    pub ref_min_score: Option<f64>,
    pub ref_max_score: Option<f64>,
    pub env_id: Option<String>,
    pub max_episode_steps: Option<u64>,
}

/// Reads a Minari `metadata.json` (Python JSON, with `Infinity` where spaces are unbounded).
pub fn read_minari_metadata(path: &Path) -> Result<MinariMetadata> {
    let text = std::fs::read_to_string(path).map_err(|source| DataError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let field = |f: &str, what: String| DataError::Field {
        path: path.to_path_buf(),
        field: f.to_string(),
        what,
    };
    let v = crate::python_json::parse(&text).map_err(|e| field(".", format!("not JSON: {e}")))?;
    let dataset_id = v
        .get("dataset_id")
        .and_then(|x| x.as_str())
        .ok_or_else(|| field("dataset_id", "missing".into()))?
        .to_string();
    let spec = match v.get("env_spec").and_then(|x| x.as_str()) {
        Some(s) => Some(
            crate::python_json::parse(s)
                .map_err(|e| field("env_spec", format!("not JSON: {e}")))?,
        ),
        None => None,
    };
    Ok(MinariMetadata {
        dataset_id,
        data_format: v
            .get("data_format")
            .and_then(|x| x.as_str())
            .map(String::from),
        total_steps: v.get("total_steps").and_then(|x| x.as_u64()),
        total_episodes: v.get("total_episodes").and_then(|x| x.as_u64()),
        ref_min_score: v.get("ref_min_score").and_then(crate::python_json::finite),
        ref_max_score: v.get("ref_max_score").and_then(crate::python_json::finite),
        env_id: spec
            .as_ref()
            .and_then(|s| s.get("id")?.as_str().map(String::from)),
        max_episode_steps: spec
            .as_ref()
            .and_then(|s| s.get("max_episode_steps")?.as_u64()),
    })
}

/// The `data/` folder of a Minari dataset, given the dataset folder or `data/` itself.
pub fn minari_data_dir(dir: &Path) -> Result<PathBuf> {
    for cand in [dir.join("data"), dir.to_path_buf()] {
        if cand.join("metadata.json").is_file() {
            return Ok(cand);
        }
    }
    Err(DataError::NotOurs {
        path: dir.to_path_buf(),
        what: "not a Minari dataset: no data/metadata.json".into(),
    })
}

/// Imports a D4RL HDF5 file (`observations`, `actions`, `rewards`, `terminals`, optional
/// `timeouts`, optional `infos/qpos`, `infos/qvel`, `infos/goal`) with `qlearning_dataset`'s
/// row selection (see [`qlearning_rows`]); a file with `next_observations` (cobimo's own
/// export) keeps every row as it is.
pub fn import_d4rl(path: &Path, opts: &D4rlOptions) -> Result<Dataset> {
    #[cfg(feature = "hdf5")]
    {
        crate::guard::guarded(path, || hdf5_import::d4rl(path, opts))
    }
    #[cfg(not(feature = "hdf5"))]
    {
        let _ = opts;
        Err(DataError::NoHdf5 {
            path: path.to_path_buf(),
            what: "D4RL import reads HDF5, and this build has no HDF5 support".into(),
        })
    }
}

/// Imports a Minari dataset folder with the `hdf5` data format: one group per episode,
/// `observations` with T+1 rows (a `Dict` space is flattened in key order), `actions`,
/// `rewards`, `terminations`, `truncations`.
pub fn import_minari(dir: &Path, opts: &MinariOptions) -> Result<Dataset> {
    #[cfg(feature = "hdf5")]
    {
        crate::guard::guarded(dir, || hdf5_import::minari(dir, opts))
    }
    #[cfg(not(feature = "hdf5"))]
    {
        let _ = opts;
        Err(DataError::NoHdf5 {
            path: dir.to_path_buf(),
            what: "Minari import reads HDF5, and this build has no HDF5 support".into(),
        })
    }
}

#[cfg(feature = "hdf5")]
mod hdf5_import {
    use super::*;
    use crate::dataset::DatasetMeta;
    use crate::tabular::{D4rlArrays, dataset_from_d4rl};

    fn file_stem(path: &Path) -> String {
        path.file_stem()
            .map(|s| s.to_string_lossy().to_string())
            .unwrap_or_default()
    }
    use crate::h5::{field_err, flags, floats, open, rows_and_width};

    pub(super) fn d4rl(path: &Path, opts: &D4rlOptions) -> Result<Dataset> {
        let file = open(path)?;
        let env = opts.env.clone().unwrap_or_else(|| file_stem(path));
        let (obs, obs_shape) = floats(path, &file, "observations")?;
        let (n, od) = match obs_shape.as_slice() {
            [n, d] => (*n, *d),
            other => {
                return Err(field_err(
                    path,
                    "observations",
                    format!("has shape {other:?}, expected (N, obs_dim)"),
                ));
            }
        };
        let (act, act_shape) = floats(path, &file, "actions")?;
        let (na, ad) = rows_and_width(path, "actions", &act_shape)?;
        let (rew, rew_shape) = floats(path, &file, "rewards")?;
        let (nr, rw) = rows_and_width(path, "rewards", &rew_shape)?;
        let (term, term_shape) = flags(path, &file, "terminals")?;
        let (nt, tw) = rows_and_width(path, "terminals", &term_shape)?;
        if rw != 1 || tw != 1 {
            return Err(field_err(
                path,
                if rw != 1 { "rewards" } else { "terminals" },
                "expected one value per row",
            ));
        }
        for (field, rows) in [("actions", na), ("rewards", nr), ("terminals", nt)] {
            if rows != n {
                return Err(field_err(
                    path,
                    field,
                    format!("has {rows} rows, observations have {n}"),
                ));
            }
        }
        let timeouts = if file.link_exists("timeouts") {
            let (t, shape) = flags(path, &file, "timeouts")?;
            if rows_and_width(path, "timeouts", &shape)? != (n, 1) {
                return Err(field_err(
                    path,
                    "timeouts",
                    format!("has shape {shape:?}, expected ({n},)"),
                ));
            }
            Some(t)
        } else {
            None
        };
        // cobimo's own D4RL export keeps every transition's successor here.
        let next_observations = if file.link_exists("next_observations") {
            let (v, shape) = floats(path, &file, "next_observations")?;
            if rows_and_width(path, "next_observations", &shape)? != (n, od) {
                return Err(field_err(
                    path,
                    "next_observations",
                    format!("has shape {shape:?}, observations ({n}, {od})"),
                ));
            }
            Some(v)
        } else {
            None
        };
        let mut infos = Vec::new();
        if let Ok(group) = file.group("infos") {
            for name in ["qpos", "qvel", "goal"] {
                if !group.link_exists(name) {
                    continue;
                }
                let field = format!("infos/{name}");
                let (values, shape) = floats(path, &group, name)?;
                let (rows, width) = rows_and_width(path, &field, &shape)?;
                if rows != n {
                    return Err(field_err(
                        path,
                        &field,
                        format!("has {rows} rows, observations have {n}"),
                    ));
                }
                infos.push((name.to_string(), width, values));
            }
        }
        let arrays = D4rlArrays {
            rows: n,
            obs_dim: od,
            act_dim: ad,
            observations: obs,
            actions: act,
            rewards: rew,
            terminals: term,
            timeouts,
            next_observations,
            infos,
        };
        let source = format!(
            "d4rl:{}",
            path.file_name().unwrap_or_default().to_string_lossy()
        );
        dataset_from_d4rl(path, arrays, &env, source, opts.max_episode_steps)
    }

    /// Reads an observation (or action) entry that is either an array or a group of arrays
    /// (a `Dict` space), flattening groups in sorted key order. Returns values, rows, width.
    fn flat_rows(
        path: &Path,
        group: &hdf5::Group,
        name: &str,
        keys: &mut Vec<String>,
    ) -> Result<(Vec<f32>, usize, usize)> {
        if let Ok(sub) = group.group(name) {
            let mut names = sub
                .member_names()
                .map_err(|e| field_err(path, name, e.to_string()))?;
            names.sort();
            let mut parts = Vec::new();
            for n in &names {
                keys.push(format!("{name}/{n}"));
                parts.push(flat_rows(path, &sub, n, keys)?);
            }
            let rows = parts.first().map(|p| p.1).unwrap_or(0);
            if let Some(p) = parts.iter().find(|p| p.1 != rows) {
                return Err(field_err(
                    path,
                    name,
                    format!("dict entries have {} and {rows} rows", p.1),
                ));
            }
            let width: usize = parts.iter().map(|p| p.2).sum();
            let mut out = Vec::with_capacity(rows * width);
            for r in 0..rows {
                for (v, _, w) in &parts {
                    out.extend_from_slice(&v[r * w..(r + 1) * w]);
                }
            }
            return Ok((out, rows, width));
        }
        let (v, shape) = floats(path, group, name)?;
        let (rows, width) = match shape.as_slice() {
            [n] => (*n, 1),
            [n, rest @ ..] => (*n, rest.iter().product()),
            [] => {
                return Err(field_err(
                    path,
                    name,
                    "is a scalar, expected one row per step",
                ));
            }
        };
        Ok((v, rows, width))
    }

    pub(super) fn minari(dir: &Path, opts: &MinariOptions) -> Result<Dataset> {
        let data = minari_data_dir(dir)?;
        let meta_path = data.join("metadata.json");
        let md = read_minari_metadata(&meta_path)?;
        if let Some(fmt) = md.data_format.as_deref().filter(|f| *f != "hdf5") {
            return Err(field_err(
                &meta_path,
                "data_format",
                format!("is '{fmt}'; only the hdf5 format is supported"),
            ));
        }
        let h5_path = data.join("main_data.hdf5");
        let file = open(&h5_path)?;
        let mut episodes: Vec<(i64, String)> = file
            .member_names()
            .map_err(|e| field_err(&h5_path, "/", e.to_string()))?
            .into_iter()
            .filter_map(|n| Some((n.strip_prefix("episode_")?.parse().ok()?, n)))
            .collect();
        episodes.sort();
        if episodes.is_empty() {
            return Err(DataError::Empty { path: h5_path });
        }
        let env = opts.env.clone().unwrap_or_else(|| md.dataset_id.clone());
        let mut ds: Option<Dataset> = None;
        let mut obs_keys = Vec::new();
        for (id, name) in &episodes {
            let g = file
                .group(name)
                .map_err(|e| field_err(&h5_path, name, e.to_string()))?;
            let mut keys = Vec::new();
            let (observations, _, od) = flat_rows(&h5_path, &g, "observations", &mut keys)?;
            let (actions, _, ad) = flat_rows(&h5_path, &g, "actions", &mut Vec::new())?;
            let (rewards, _) = floats(&h5_path, &g, "rewards")?;
            let (terminations, _) = flags(&h5_path, &g, "terminations")?;
            let (truncations, _) = flags(&h5_path, &g, "truncations")?;
            let ds = ds.get_or_insert_with(|| {
                obs_keys = keys.clone();
                let mut meta = DatasetMeta::new(&env, od, ad, &format!("minari:{}", md.dataset_id));
                if md.ref_min_score.is_some() && md.ref_max_score.is_some() {
                    meta.ref_min_score = md.ref_min_score;
                    meta.ref_max_score = md.ref_max_score;
                }
                if let Some(id) = &md.env_id {
                    meta.extra.insert("gymnasium_id".into(), id.clone());
                }
                if let Some(h) = md.max_episode_steps {
                    meta.extra.insert("max_episode_steps".into(), h.to_string());
                }
                Dataset::empty(meta)
            });
            if (od, ad) != (ds.meta.obs_dim, ds.meta.act_dim) || keys != obs_keys {
                return Err(field_err(
                    &h5_path,
                    name,
                    format!(
                        "has {od}-dim observations and {ad}-dim actions, earlier episodes {} and {}",
                        ds.meta.obs_dim, ds.meta.act_dim
                    ),
                ));
            }
            EpisodeArrays {
                id: *id,
                observations,
                actions,
                rewards,
                terminations,
                truncations,
            }
            .append_to(ds, name)
            .map_err(|e| e.in_file(&h5_path))?;
        }
        let mut ds = ds.expect("at least one episode");
        if !obs_keys.is_empty() {
            ds.meta
                .extra
                .insert("observation_keys".into(), obs_keys.join(","));
        }
        if let Some(total) = md.total_steps
            && total as usize != ds.len()
        {
            return Err(field_err(
                &meta_path,
                "total_steps",
                format!(
                    "says {total}, the episodes in main_data.hdf5 hold {}",
                    ds.len()
                ),
            ));
        }
        ds.validate().map_err(|e| e.in_file(&h5_path))?;
        Ok(ds)
    }
}
