//! Tables written by other tools — Parquet from pandas, pyarrow or polars, NumPy `.npz`
//! from `np.savez` — with D4RL's names: `observations`, `actions`, `rewards`, `terminals`,
//! optional `timeouts`, optional `next_observations`, optional `infos/qpos`, `infos/qvel`,
//! `infos/goal`. Vectors may be fixed-size or variable lists (Parquet) or 2-D arrays (npz),
//! float32 or float64; flags may be booleans or 0/1 numbers.
//!
//! With `next_observations` every row is a transition, kept as it is (the layout of
//! `d4rl.qlearning_dataset`'s output; an episode ends at a terminal, a timeout, or where a
//! row's successor is not the next row's observation); without it the arrays are D4RL's raw layout and the
//! rows are chosen as `qlearning_dataset` chooses them ([`crate::import::qlearning_rows`]).

use std::fs::File;
use std::path::Path;

use arrow_array::{
    Array, ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, Int8Array,
    Int16Array, Int32Array, Int64Array, LargeListArray, ListArray, UInt8Array,
};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use crate::dataset::{Column, Dataset, DatasetMeta};
use crate::error::{DataError, Result};
use crate::import::{d4rl_horizon, qlearning_rows};

/// Options for [`import_parquet_table`] and [`import_npz`].
#[derive(Debug, Clone, Default)]
pub struct TableOptions {
    /// Environment id; default: the file name without its extension (or the table's own,
    /// for a cobimo table).
    pub env: Option<String>,
    /// For tables without `timeouts` or `next_observations`: the episode horizon (default:
    /// D4RL's for the environment), as [`crate::D4rlOptions::max_episode_steps`].
    pub max_episode_steps: Option<usize>,
}

/// D4RL's arrays as read from any container, row-major, before any row is chosen.
#[derive(Debug, Clone, Default)]
pub(crate) struct D4rlArrays {
    pub rows: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub observations: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub terminals: Vec<bool>,
    pub timeouts: Option<Vec<bool>>,
    pub next_observations: Option<Vec<f32>>,
    /// (name, width, values): `qpos`, `qvel`, `goal`.
    pub infos: Vec<(String, usize, Vec<f32>)>,
}

/// The environment a file's rows belong to: `given`, else the file name without extension.
pub(crate) fn env_or_stem(given: Option<&str>, path: &Path) -> String {
    given.map(str::to_string).unwrap_or_else(|| {
        path.file_stem()
            .map(|s| s.to_string_lossy().to_string())
            .unwrap_or_default()
    })
}

fn field_err(path: &Path, field: &str, what: impl Into<String>) -> DataError {
    DataError::Field {
        path: path.to_path_buf(),
        field: field.to_string(),
        what: what.into(),
    }
}

/// The dataset D4RL's arrays make: with next observations every row as it is, else
/// `qlearning_dataset`'s rows (time-limit rows dropped; the horizon from
/// `max_episode_steps` or D4RL's table where there are no timeouts).
pub(crate) fn dataset_from_d4rl(
    path: &Path,
    a: D4rlArrays,
    env: &str,
    source: String,
    max_episode_steps: Option<usize>,
) -> Result<Dataset> {
    let (n, od, ad) = (a.rows, a.obs_dim, a.act_dim);
    let mut meta = DatasetMeta::new(env, od, ad, &source);
    meta.extra.insert("source_rows".into(), n.to_string());
    let kept: Vec<(usize, i64, i64, bool)> = if a.next_observations.is_some() {
        meta.extra.insert(
            "importer".into(),
            "rows as given (next_observations)".into(),
        );
        let timeouts = a.timeouts.clone().unwrap_or_else(|| vec![false; n]);
        let next = a.next_observations.as_deref().expect("this branch");
        let (mut episode, mut step) = (0i64, 0i64);
        (0..n)
            .map(|i| {
                let row = (i, episode, step, timeouts[i]);
                step += 1;
                // An episode ends at a terminal, a timeout, or where the next row does not
                // start at this row's successor (a dropped time-limit row, say).
                let cut = i + 1 < n
                    && next[i * od..(i + 1) * od] != a.observations[(i + 1) * od..(i + 2) * od];
                if a.terminals[i] || timeouts[i] || cut {
                    (episode, step) = (episode + 1, 0);
                }
                row
            })
            .collect()
    } else {
        meta.extra.insert(
            "importer".into(),
            "d4rl.qlearning_dataset(terminate_on_end=False)".into(),
        );
        let horizon = match (&a.timeouts, max_episode_steps.or_else(|| d4rl_horizon(env))) {
            (Some(_), h) => h.unwrap_or(usize::MAX),
            (None, Some(h)) => {
                meta.extra.insert("max_episode_steps".into(), h.to_string());
                h
            }
            (None, None) => {
                return Err(field_err(
                    path,
                    "timeouts",
                    format!(
                        "missing (and no next_observations), and the horizon of '{env}' is \
                         unknown: pass --max-episode-steps"
                    ),
                ));
            }
        };
        qlearning_rows(&a.terminals, a.timeouts.as_deref(), horizon)
            .into_iter()
            .map(|k| (k.row, k.episode, k.step, false))
            .collect()
    };
    if kept.is_empty() {
        return Err(DataError::Empty {
            path: path.to_path_buf(),
        });
    }
    let mut ds = Dataset::empty(meta);
    for &(i, _, _, timeout) in &kept {
        let next = match &a.next_observations {
            Some(next) => &next[i * od..(i + 1) * od],
            None => &a.observations[(i + 1) * od..(i + 2) * od],
        };
        ds.push(
            &a.observations[i * od..(i + 1) * od],
            &a.actions[i * ad..(i + 1) * ad],
            a.rewards[i],
            next,
            a.terminals[i],
            timeout,
        );
    }
    ds.episode = Some(kept.iter().map(|k| k.1).collect());
    ds.step = Some(kept.iter().map(|k| k.2).collect());
    for (name, width, values) in &a.infos {
        let taken: Vec<f32> = kept
            .iter()
            .flat_map(|k| values[k.0 * width..(k.0 + 1) * width].iter().copied())
            .collect();
        ds.extra.insert(
            name.clone(),
            Column::F32 {
                dim: *width,
                values: taken,
            },
        );
    }
    ds.validate().map_err(|e| e.in_file(path))?;
    Ok(ds)
}

/// One column's values, whatever container they came from: `width` values per row.
struct Values {
    rows: usize,
    width: usize,
    values: Vec<f64>,
}

impl Values {
    fn floats(self) -> Vec<f32> {
        self.values.into_iter().map(|v| v as f32).collect()
    }

    /// 0/1 numbers or booleans as flags; anything else is refused with its row.
    fn flags(self, path: &Path, field: &str) -> Result<Vec<bool>> {
        if self.width != 1 {
            return Err(field_err(
                path,
                field,
                format!("has {} values per row, expected one", self.width),
            ));
        }
        self.values
            .iter()
            .enumerate()
            .map(|(i, &v)| match v {
                0.0 => Ok(false),
                1.0 => Ok(true),
                _ => Err(field_err(
                    path,
                    field,
                    format!("row {i} is {v}, expected a flag (0 or 1, false or true)"),
                )),
            })
            .collect()
    }
}

/// Gathers the named arrays into D4RL's, checking that every one has the observations'
/// rows and that scalars have one value per row.
fn gather(path: &Path, mut take: impl FnMut(&str) -> Result<Option<Values>>) -> Result<D4rlArrays> {
    let mut need = |name: &str| -> Result<Values> {
        take(name)?.ok_or_else(|| field_err(path, name, "missing (D4RL's names are expected)"))
    };
    let obs = need("observations")?;
    let (n, od) = (obs.rows, obs.width);
    let act = need("actions")?;
    let rew = need("rewards")?;
    let term = need("terminals")?;
    let check_rows = |name: &str, v: &Values| -> Result<()> {
        if v.rows != n {
            return Err(field_err(
                path,
                name,
                format!("has {} rows, observations have {n}", v.rows),
            ));
        }
        Ok(())
    };
    for (name, v) in [("actions", &act), ("rewards", &rew), ("terminals", &term)] {
        check_rows(name, v)?;
    }
    if rew.width != 1 {
        return Err(field_err(
            path,
            "rewards",
            format!("has {} values per row, expected one", rew.width),
        ));
    }
    let ad = act.width;
    let timeouts = match take("timeouts")? {
        Some(t) => {
            check_rows("timeouts", &t)?;
            Some(t.flags(path, "timeouts")?)
        }
        None => None,
    };
    let next_observations = match take("next_observations")? {
        Some(v) => {
            check_rows("next_observations", &v)?;
            if v.width != od {
                return Err(field_err(
                    path,
                    "next_observations",
                    format!("has {} values per row, observations have {od}", v.width),
                ));
            }
            Some(v.floats())
        }
        None => None,
    };
    let mut infos = Vec::new();
    for name in ["qpos", "qvel", "goal"] {
        let field = format!("infos/{name}");
        if let Some(v) = take(&field)? {
            check_rows(&field, &v)?;
            infos.push((name.to_string(), v.width, v.floats()));
        }
    }
    Ok(D4rlArrays {
        rows: n,
        obs_dim: od,
        act_dim: ad,
        observations: obs.floats(),
        actions: act.floats(),
        rewards: rew.floats(),
        terminals: term.flags(path, "terminals")?,
        timeouts,
        next_observations,
        infos,
    })
}

/// Imports a Parquet table with D4RL's column names, with or without cobimo's metadata (a
/// cobimo table is read as it is, `env` replacing its environment when given).
pub fn import_parquet_table(path: &Path, opts: &TableOptions) -> Result<Dataset> {
    crate::guard::guarded(path, || {
        if crate::parquet_io::has_cobimo_metadata(path)? {
            let mut ds = crate::read_parquet(path)?;
            if let Some(env) = &opts.env {
                ds.meta.env = env.clone();
            }
            return Ok(ds);
        }
        let env = env_or_stem(opts.env.as_deref(), path);
        let columns = read_columns(path)?;
        let arrays = gather(path, |name| {
            columns
                .iter()
                .find(|(n, _)| n == name)
                .map(|(_, parts)| column_values(path, name, parts))
                .transpose()
        })?;
        let source = format!(
            "parquet:{}",
            path.file_name().unwrap_or_default().to_string_lossy()
        );
        dataset_from_d4rl(path, arrays, &env, source, opts.max_episode_steps)
    })
}

/// Every column of a Parquet file, as its record batches' arrays.
fn read_columns(path: &Path) -> Result<Vec<(String, Vec<ArrayRef>)>> {
    let parquet_err = |source| DataError::Parquet {
        path: path.to_path_buf(),
        source,
    };
    let file = File::open(path).map_err(|source| DataError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(parquet_err)?;
    let names: Vec<String> = builder
        .schema()
        .fields()
        .iter()
        .map(|f| f.name().clone())
        .collect();
    let mut columns: Vec<(String, Vec<ArrayRef>)> =
        names.into_iter().map(|n| (n, Vec::new())).collect();
    for batch in builder.build().map_err(parquet_err)? {
        let batch = batch.map_err(|e| parquet_err(e.into()))?;
        for (i, (_, parts)) in columns.iter_mut().enumerate() {
            parts.push(batch.column(i).clone());
        }
    }
    Ok(columns)
}

/// A column's values: a number per row, or a (fixed-size or variable) list of equal length
/// per row; floats, integers or booleans; no nulls.
fn column_values(path: &Path, name: &str, parts: &[ArrayRef]) -> Result<Values> {
    let err = |what: String| field_err(path, name, what);
    let mut out = Values {
        rows: 0,
        width: 0,
        values: Vec::new(),
    };
    for part in parts {
        if part.null_count() > 0 {
            return Err(err(format!("{} null values", part.null_count())));
        }
        let any = part.as_any();
        let (width, items): (Option<usize>, ArrayRef) =
            if let Some(l) = any.downcast_ref::<FixedSizeListArray>() {
                let w = l.value_length() as usize;
                let start = if l.is_empty() {
                    0
                } else {
                    l.value_offset_at(0)
                };
                (Some(w), l.values().slice(start, l.len() * w))
            } else if let Some(l) = any.downcast_ref::<ListArray>() {
                let o = l.value_offsets();
                (
                    equal_lengths(o.iter().map(|&x| x as usize), &err)?,
                    l.values()
                        .slice(o[0] as usize, (o[l.len()] - o[0]) as usize),
                )
            } else if let Some(l) = any.downcast_ref::<LargeListArray>() {
                let o = l.value_offsets();
                (
                    equal_lengths(o.iter().map(|&x| x as usize), &err)?,
                    l.values()
                        .slice(o[0] as usize, (o[l.len()] - o[0]) as usize),
                )
            } else {
                (Some(1), part.clone())
            };
        if items.null_count() > 0 {
            return Err(err(format!("{} null items", items.null_count())));
        }
        let width = width.unwrap_or(out.width);
        if out.rows > 0 && width != out.width {
            return Err(err(format!(
                "rows have {width} values after rows of {}",
                out.width
            )));
        }
        numbers(&items, &mut out.values).map_err(|t| {
            err(format!(
                "holds {t}, expected numbers (float32, float64, integers or booleans)"
            ))
        })?;
        out.width = width;
        out.rows += part.len();
    }
    if out.rows > 0 && out.width == 0 {
        return Err(err("rows are empty lists".into()));
    }
    Ok(out)
}

/// The common length of list rows from their offsets (None for no rows), or why not.
fn equal_lengths(
    offsets: impl Iterator<Item = usize>,
    err: &impl Fn(String) -> DataError,
) -> Result<Option<usize>> {
    let offsets: Vec<usize> = offsets.collect();
    let mut width = None;
    for (row, w) in offsets.windows(2).map(|p| p[1] - p[0]).enumerate() {
        match width {
            None => width = Some(w),
            Some(first) if first != w => {
                return Err(err(format!(
                    "row {row} has {w} values, the first row {first}"
                )));
            }
            _ => {}
        }
    }
    Ok(width)
}

/// Appends a flat numeric array as f64 (exact for every type accepted); the type's name
/// where it is not one.
fn numbers(a: &ArrayRef, out: &mut Vec<f64>) -> std::result::Result<(), String> {
    let any = a.as_any();
    macro_rules! take {
        ($($t:ty),*) => {$(
            if let Some(v) = any.downcast_ref::<$t>() {
                out.extend(v.values().iter().map(|&x| x as f64));
                return Ok(());
            }
        )*};
    }
    take!(
        Float32Array,
        Float64Array,
        Int64Array,
        Int32Array,
        Int16Array,
        Int8Array,
        UInt8Array
    );
    if let Some(v) = any.downcast_ref::<BooleanArray>() {
        out.extend(v.values().iter().map(|b| b as u8 as f64));
        return Ok(());
    }
    Err(a.data_type().to_string())
}

/// Imports a NumPy `.npz` archive (`np.savez` or `np.savez_compressed`) with D4RL's array
/// names: 1-D arrays for scalars, `[N, width]` (or 1-D, width 1) for vectors.
pub fn import_npz(path: &Path, opts: &TableOptions) -> Result<Dataset> {
    crate::guard::guarded(path, || import_npz_unguarded(path, opts))
}

fn import_npz_unguarded(path: &Path, opts: &TableOptions) -> Result<Dataset> {
    let io_err = |source| DataError::Io {
        path: path.to_path_buf(),
        source,
    };
    let file = File::open(path).map_err(io_err)?;
    let mut archive = zip::ZipArchive::new(std::io::BufReader::new(file))
        .map_err(|e| field_err(path, "archive", format!("not an npz (zip) file: {e}")))?;
    let arrays = gather(path, |name| npz_array(path, &mut archive, name))?;
    let env = env_or_stem(opts.env.as_deref(), path);
    let source = format!(
        "npz:{}",
        path.file_name().unwrap_or_default().to_string_lossy()
    );
    dataset_from_d4rl(path, arrays, &env, source, opts.max_episode_steps)
}

/// One array of an npz archive, if it is there.
fn npz_array<R: std::io::Read + std::io::Seek>(
    path: &Path,
    archive: &mut zip::ZipArchive<R>,
    name: &str,
) -> Result<Option<Values>> {
    let err = |what: String| field_err(path, name, what);
    let entry = npyz::npz::file_name_from_array_name(name);
    let file = match archive.by_name(&entry) {
        Ok(f) => f,
        Err(zip::result::ZipError::FileNotFound) => return Ok(None),
        Err(e) => return Err(err(format!("unreadable: {e}"))),
    };
    let npy = npyz::NpyFile::new(std::io::BufReader::new(file))
        .map_err(|e| err(format!("not a .npy array: {e}")))?;
    let shape: Vec<usize> = npy.shape().iter().map(|&d| d as usize).collect();
    let (rows, width) = match shape.as_slice() {
        [n] => (*n, 1),
        [n, w] => (*n, *w),
        other => {
            return Err(err(format!(
                "has shape {other:?}, expected (N,) or (N, width)"
            )));
        }
    };
    crate::memory::check_declared(path, name, &shape, 8)?;
    if width > 1 && npy.order() == npyz::Order::Fortran {
        return Err(err("is in Fortran order; save it in C order".into()));
    }
    // A Python literal such as '<f8': the quotes, then the byte order, go.
    let descr = npy.dtype().descr().trim_matches('\'').to_string();
    let read = |e: std::io::Error| err(format!("unreadable ({descr}): {e}"));
    // Every accepted type converts to f64 exactly.
    macro_rules! as_f64 {
        ($t:ty) => {
            npy.into_vec::<$t>()
                .map_err(read)?
                .into_iter()
                .map(|x| x as f64)
                .collect()
        };
    }
    let values: Vec<f64> = match descr.trim_start_matches(['<', '>', '|', '=']) {
        "f4" => as_f64!(f32),
        "f8" => as_f64!(f64),
        "i8" => as_f64!(i64),
        "i4" => as_f64!(i32),
        "u1" => as_f64!(u8),
        "b1" => npy
            .into_vec::<bool>()
            .map_err(read)?
            .into_iter()
            .map(|b| b as u8 as f64)
            .collect(),
        _ => {
            return Err(err(format!(
                "has dtype {descr}, expected float32, float64, bool, int64, int32 or uint8"
            )));
        }
    };
    Ok(Some(Values {
        rows,
        width,
        values,
    }))
}
