//! Exporters: a dataset or buffer out to D4RL's HDF5 layout or a Minari dataset folder,
//! each read back by the matching importer to the same rows.
//!
//! - D4RL: `observations`, `actions`, `rewards`, `terminals`, `timeouts` and
//!   `next_observations` (so that no transition is lost at an episode's end, where D4RL's
//!   own files have no successor row), `infos/qpos`, `infos/qvel` (from the `qpos`/`qvel`
//!   columns, or a MuJoCo `state` column split at `qpos_width`), `infos/goal`; any other
//!   float or integer column under `infos/`.
//! - Minari (`hdf5` data format, as minari 0.5 writes it): `data/main_data.hdf5` with one
//!   `episode_{i}` group per episode (T + 1 observations, T actions, rewards,
//!   `terminations`, `truncations`), `data/metadata.json` with the spaces and counts
//!   `minari.load_dataset` reads. Episodes are runs of rows each of whose next observation
//!   is the following row's observation, ended by a terminal or a timeout.

use std::path::Path;

use crate::dataset::Dataset;
use crate::error::{DataError, Result};

/// Options for [`export_d4rl`].
#[derive(Debug, Clone, Default)]
pub struct D4rlExport {
    /// Width of qpos in a `state` column (qpos then qvel, as cobimo's MuJoCo collection
    /// writes it); without it the column goes out whole as `infos/state`.
    pub qpos_width: Option<usize>,
}

/// Options for [`export_minari`].
#[derive(Debug, Clone, Default)]
pub struct MinariExport {
    /// `dataset_id` (default `cobimo/<env>-v0`).
    pub dataset_id: Option<String>,
}

/// Row ranges of the episodes a Minari file can hold: contiguous runs ended by a terminal,
/// a timeout, a change of the `episode` column or a next observation that is not the
/// following row's observation.
pub fn episode_ranges(ds: &Dataset) -> Vec<std::ops::Range<usize>> {
    let n = ds.len();
    let mut ranges = Vec::new();
    let mut start = 0;
    for i in 0..n {
        if !ds.continues(i) {
            ranges.push(start..i + 1);
            start = i + 1;
        }
    }
    ranges
}

#[cfg(not(feature = "hdf5"))]
fn no_hdf5(path: &Path, what: &str) -> DataError {
    DataError::NoHdf5 {
        path: path.to_path_buf(),
        what: format!("{what} writes HDF5, and this build has no HDF5 support"),
    }
}

/// Writes `ds` as a D4RL-layout HDF5 file, atomically.
pub fn export_d4rl(ds: &Dataset, path: &Path, opts: &D4rlExport) -> Result<()> {
    #[cfg(feature = "hdf5")]
    {
        hdf5_export::d4rl(ds, path, opts)
    }
    #[cfg(not(feature = "hdf5"))]
    {
        let _ = (ds, opts);
        Err(no_hdf5(path, "D4RL export"))
    }
}

/// Writes `ds` as a Minari dataset folder at `dir` (which must not exist), atomically.
pub fn export_minari(ds: &Dataset, dir: &Path, opts: &MinariExport) -> Result<()> {
    #[cfg(feature = "hdf5")]
    {
        hdf5_export::minari(ds, dir, opts)
    }
    #[cfg(not(feature = "hdf5"))]
    {
        let _ = (ds, opts);
        Err(no_hdf5(dir, "Minari export"))
    }
}

#[cfg(feature = "hdf5")]
/// A JSON list of the same number `n` times (Python's `Infinity` where infinite, as
/// Minari's own metadata has it).
fn repeated(value: f64, n: usize) -> String {
    let one = if value.is_infinite() {
        if value > 0.0 { "Infinity" } else { "-Infinity" }.to_string()
    } else {
        format!("{value:?}")
    };
    format!("[{}]", vec![one; n].join(", "))
}

/// A gymnasium `Box` space as Minari serialises it.
#[cfg(feature = "hdf5")]
fn box_space(shape: usize, low: &[f64], high: &[f64]) -> String {
    let list = |v: &[f64]| {
        let items: Vec<String> = v
            .iter()
            .map(|&x| repeated(x, 1).trim_matches(['[', ']']).to_string())
            .collect();
        format!("[{}]", items.join(", "))
    };
    format!(
        r#"{{"type": "Box", "dtype": "float32", "shape": [{shape}], "low": {}, "high": {}}}"#,
        list(low),
        list(high)
    )
}

#[cfg(feature = "hdf5")]
mod hdf5_export {
    use super::*;
    use crate::dataset::Column;
    use hdf5::{Group, H5Type};

    fn h5_err(path: &Path, e: hdf5::Error) -> DataError {
        DataError::Hdf5 {
            path: path.to_path_buf(),
            what: e.to_string(),
        }
    }

    fn put<T: H5Type>(
        path: &Path,
        group: &Group,
        name: &str,
        shape: &[usize],
        values: &[T],
    ) -> Result<()> {
        let ds = group
            .new_dataset::<T>()
            .shape(shape)
            .create(name)
            .map_err(|e| h5_err(path, e))?;
        ds.write_raw(values).map_err(|e| h5_err(path, e))
    }

    /// A temporary sibling of `path`, renamed over it once `write` succeeds; removed if not.
    fn atomically(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
        let name = path.file_name().unwrap_or_default().to_string_lossy();
        let tmp = path.with_file_name(format!(".{name}.partial"));
        let _ = std::fs::remove_dir_all(&tmp);
        let _ = std::fs::remove_file(&tmp);
        let done = write(&tmp).and_then(|()| {
            std::fs::rename(&tmp, path).map_err(|source| DataError::Io {
                path: path.to_path_buf(),
                source,
            })
        });
        if done.is_err() {
            let _ = std::fs::remove_dir_all(&tmp);
            let _ = std::fs::remove_file(&tmp);
        }
        done
    }

    pub(super) fn d4rl(ds: &Dataset, path: &Path, opts: &D4rlExport) -> Result<()> {
        atomically(path, |tmp| {
            let f = hdf5::File::create(tmp).map_err(|e| h5_err(path, e))?;
            let (n, od, ad) = (ds.len(), ds.obs_dim(), ds.act_dim());
            put(path, &f, "observations", &[n, od], &ds.observations)?;
            put(path, &f, "actions", &[n, ad], &ds.actions)?;
            put(
                path,
                &f,
                "next_observations",
                &[n, od],
                &ds.next_observations,
            )?;
            put(path, &f, "rewards", &[n], &ds.rewards)?;
            put(path, &f, "terminals", &[n], &ds.terminals)?;
            put(path, &f, "timeouts", &[n], &ds.timeouts)?;
            let infos = f.create_group("infos").map_err(|e| h5_err(path, e))?;
            for (name, col) in &ds.extra {
                match (name.as_str(), col, opts.qpos_width) {
                    ("state", Column::F32 { dim, values }, Some(q)) if q < *dim => {
                        let (qpos, qvel): (Vec<Vec<f32>>, Vec<Vec<f32>>) = values
                            .chunks_exact(*dim)
                            .map(|r| (r[..q].to_vec(), r[q..].to_vec()))
                            .unzip();
                        put(path, &infos, "qpos", &[n, q], &qpos.concat())?;
                        put(path, &infos, "qvel", &[n, dim - q], &qvel.concat())?;
                    }
                    (_, Column::F32 { dim: 0, values }, _) => {
                        put(path, &infos, name, &[n], values)?
                    }
                    (_, Column::F32 { dim, values }, _) => {
                        put(path, &infos, name, &[n, *dim], values)?
                    }
                    (_, Column::I64(values), _) => put(path, &infos, name, &[n], values)?,
                    (_, Column::Utf8(_), _) => {}
                }
            }
            Ok(())
        })
    }

    pub(super) fn minari(ds: &Dataset, dir: &Path, opts: &MinariExport) -> Result<()> {
        if dir.exists() {
            return Err(DataError::Io {
                path: dir.to_path_buf(),
                source: std::io::Error::new(
                    std::io::ErrorKind::AlreadyExists,
                    "already exists (a Minari dataset is written into a new folder)",
                ),
            });
        }
        let (od, ad) = (ds.obs_dim(), ds.act_dim());
        let episodes = episode_ranges(ds);
        atomically(dir, |tmp| {
            let data = tmp.join("data");
            std::fs::create_dir_all(&data).map_err(|source| DataError::Io {
                path: data.clone(),
                source,
            })?;
            let h5 = data.join("main_data.hdf5");
            let f = hdf5::File::create(&h5).map_err(|e| h5_err(&h5, e))?;
            for (id, rows) in episodes.iter().enumerate() {
                let g = f
                    .create_group(&format!("episode_{id}"))
                    .map_err(|e| h5_err(&h5, e))?;
                let t = rows.len();
                for (attr, value) in [("id", id as i64), ("total_steps", t as i64)] {
                    g.new_attr::<i64>()
                        .create(attr)
                        .and_then(|a| a.write_scalar(&value))
                        .map_err(|e| h5_err(&h5, e))?;
                }
                let mut obs = ds.observations[rows.start * od..rows.end * od].to_vec();
                obs.extend_from_slice(ds.next_observation(rows.end - 1));
                put(&h5, &g, "observations", &[t + 1, od], &obs)?;
                put(
                    &h5,
                    &g,
                    "actions",
                    &[t, ad],
                    &ds.actions[rows.start * ad..rows.end * ad],
                )?;
                put(&h5, &g, "rewards", &[t], &ds.rewards[rows.clone()])?;
                put(&h5, &g, "terminations", &[t], &ds.terminals[rows.clone()])?;
                put(&h5, &g, "truncations", &[t], &ds.timeouts[rows.clone()])?;
                g.create_group("infos").map_err(|e| h5_err(&h5, e))?;
            }
            drop(f);
            // The action bounds: the data's largest |a| per dimension, at least 1 (D4RL's).
            let mut m = vec![1f64; ad];
            for a in ds.actions.chunks_exact(ad) {
                m.iter_mut()
                    .zip(a)
                    .for_each(|(m, &v)| *m = m.max(v.abs() as f64));
            }
            let neg: Vec<f64> = m.iter().map(|v| -v).collect();
            let id = opts
                .dataset_id
                .clone()
                .unwrap_or_else(|| format!("cobimo/{}-v0", ds.meta.env));
            let mut meta = serde_json::json!({
                "dataset_id": id,
                "total_episodes": episodes.len(),
                "total_steps": ds.len(),
                "data_format": "hdf5",
                "minari_version": "0.5.4",
                "algorithm_name": ds.meta.source,
                "observation_space": box_space(od, &vec![f64::NEG_INFINITY; od], &vec![f64::INFINITY; od]),
                "action_space": box_space(ad, &neg, &m),
            });
            if let (Some(lo), Some(hi)) = (ds.meta.ref_min_score, ds.meta.ref_max_score) {
                meta["ref_min_score"] = lo.into();
                meta["ref_max_score"] = hi.into();
            }
            let path = data.join("metadata.json");
            std::fs::write(
                &path,
                serde_json::to_string_pretty(&meta).expect("serialisable"),
            )
            .map_err(|source| DataError::Io { path, source })
        })
    }
}

#[cfg(all(test, feature = "hdf5"))]
mod tests {
    use super::*;

    #[test]
    fn spaces_use_pythons_infinity() {
        assert_eq!(repeated(f64::INFINITY, 2), "[Infinity, Infinity]");
        assert_eq!(
            box_space(2, &[f64::NEG_INFINITY, -1.0], &[f64::INFINITY, 1.5]),
            r#"{"type": "Box", "dtype": "float32", "shape": [2], "low": [-Infinity, -1.0], "high": [Infinity, 1.5]}"#
        );
    }
}
