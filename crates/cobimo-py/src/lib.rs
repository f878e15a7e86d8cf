//! # cobimo-py
//!
//! The `cobimo._cobimo` extension module behind the `cobimo` Python package
//! (`python/cobimo/__init__.py` wraps it with NumPy): runs, the store, tables and
//! policies. Every call that works for long (a run, reading a table, a batch of actions)
//! releases the interpreter (`Python::detach`) while Rust works; errors come back as
//! `RuntimeError` with cobimo's one-line message.
//!
//! Arrays cross as little-endian float32 bytes with their shape; the Python side views them
//! with `numpy.frombuffer`, without a copy per element.

use std::path::PathBuf;
use std::sync::Mutex;

use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;
use pyo3::types::PyBytes;

use cobimo_cql::OfflineLearner;
use cobimo_pipeline::policy_files::locate_policy;
use cobimo_store::Store;

/// An error as Python's `RuntimeError`, its causes on one line as the CLI prints them.
fn py_err(e: anyhow::Error) -> PyErr {
    let text: Vec<String> = e.chain().map(|c| c.to_string()).collect();
    PyRuntimeError::new_err(text.join(": "))
}

fn f32_bytes(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// Runs a whole experiment: `config` a TOML file, `sets` its `--set key=value` overrides;
/// returns the run summary as JSON. `on_line`, if given, is called with each of the
/// learner's metrics lines (JSON text) as it is written; an exception it raises stops the
/// run with its message.
#[pyfunction]
#[pyo3(signature = (config, sets, store, on_line=None))]
fn run(
    py: Python<'_>,
    config: PathBuf,
    sets: Vec<String>,
    store: PathBuf,
    on_line: Option<Py<PyAny>>,
) -> PyResult<String> {
    py.detach(|| -> anyhow::Result<String> {
        let cfg = cobimo_pipeline::config::load_config(&config, &sets, None)?;
        let store = Store::open(&store)?;
        let mut call = |line: &serde_json::Value| -> Result<(), String> {
            let Some(f) = &on_line else { return Ok(()) };
            Python::attach(|py| f.call1(py, (line.to_string(),)).map(drop))
                .map_err(|e| e.to_string())
        };
        let finished = cobimo_pipeline::run::run_with_lines(&store, &cfg, Some(&mut call))?;
        Ok(serde_json::to_string(&finished.summary)?)
    })
    .map_err(py_err)
}

/// Every artifact's manifest in the store, as a JSON list (each with its folder as `dir`).
#[pyfunction]
fn store_ls(py: Python<'_>, store: PathBuf) -> PyResult<String> {
    py.detach(|| -> anyhow::Result<String> {
        let store = Store::open(&store)?;
        let mut out = Vec::new();
        for m in store.list()? {
            let dir = store.get(&m.key)?.map(|a| a.dir);
            let mut v = serde_json::to_value(&m)?;
            v["dir"] = serde_json::json!(dir);
            out.push(v);
        }
        Ok(serde_json::to_string(&out)?)
    })
    .map_err(py_err)
}

/// One artifact's manifest by key or unique prefix, with its folder as `dir`, as JSON.
#[pyfunction]
fn store_get(py: Python<'_>, store: PathBuf, key: String) -> PyResult<String> {
    py.detach(|| -> anyhow::Result<String> {
        let store = Store::open(&store)?;
        let key = cobimo_pipeline::artifacts::resolve(&store, &key)?;
        let a = store
            .get(&key)?
            .ok_or_else(|| anyhow::anyhow!("no artifact {key}"))?;
        let mut v = serde_json::to_value(&a.manifest)?;
        v["dir"] = serde_json::json!(a.dir);
        Ok(serde_json::to_string(&v)?)
    })
    .map_err(py_err)
}

/// A dataset or buffer's columns: (metadata JSON, [(name, width, bytes or None, ints or
/// None)]); floats as f32 bytes, flags and integers as Python ints.
type Columns = Vec<(String, usize, Option<Vec<u8>>, Option<Vec<i64>>)>;

/// [`Columns`] with the float bytes as Python `bytes`.
type PyColumns = Vec<(String, usize, Option<Py<PyBytes>>, Option<Vec<i64>>)>;

/// Reads a cobimo Parquet table (a file, or a dataset or buffer key in `store`).
#[pyfunction]
#[pyo3(signature = (source, store))]
fn read_table(py: Python<'_>, source: String, store: PathBuf) -> PyResult<(String, PyColumns)> {
    let (meta, columns) = py
        .detach(|| -> anyhow::Result<(String, Columns)> {
            let path = cobimo_pipeline::artifacts::table_path(&store, &source)?;
            let ds = cobimo_data::read_parquet(&path)?;
            let (od, ad) = (ds.obs_dim(), ds.act_dim());
            let flags = |v: &[bool]| v.iter().map(|&b| b as i64).collect::<Vec<_>>();
            let mut cols: Columns = vec![
                (
                    "observations".into(),
                    od,
                    Some(f32_bytes(&ds.observations)),
                    None,
                ),
                ("actions".into(), ad, Some(f32_bytes(&ds.actions)), None),
                ("rewards".into(), 0, Some(f32_bytes(&ds.rewards)), None),
                (
                    "next_observations".into(),
                    od,
                    Some(f32_bytes(&ds.next_observations)),
                    None,
                ),
                ("terminals".into(), 0, None, Some(flags(&ds.terminals))),
                ("timeouts".into(), 0, None, Some(flags(&ds.timeouts))),
            ];
            for (name, v) in [("episode", &ds.episode), ("step", &ds.step)] {
                if let Some(v) = v {
                    cols.push((name.into(), 0, None, Some(v.clone())));
                }
            }
            for (name, col) in &ds.extra {
                match col {
                    cobimo_data::Column::F32 { dim, values } => {
                        cols.push((name.clone(), *dim, Some(f32_bytes(values)), None))
                    }
                    cobimo_data::Column::I64(v) => {
                        cols.push((name.clone(), 0, None, Some(v.clone())))
                    }
                    cobimo_data::Column::Utf8(_) => {}
                }
            }
            let meta = serde_json::json!({
                "env": ds.meta.env,
                "kind": ds.meta.kind.as_str(),
                "obs_dim": od,
                "act_dim": ad,
                "rows": ds.len(),
                "source": ds.meta.source,
                "ref_min_score": ds.meta.ref_min_score,
                "ref_max_score": ds.meta.ref_max_score,
                "path": path,
            });
            Ok((meta.to_string(), cols))
        })
        .map_err(py_err)?;
    let columns = columns
        .into_iter()
        .map(|(n, w, b, i)| (n, w, b.map(|b| PyBytes::new(py, &b).unbind()), i))
        .collect();
    Ok((meta, columns))
}

/// A trained policy, loaded once, acting on batches of observations.
#[pyclass(name = "PolicyCore")]
struct PolicyCore {
    learner: Mutex<Box<dyn OfflineLearner>>,
    #[pyo3(get)]
    obs_dim: usize,
    #[pyo3(get)]
    act_dim: usize,
    #[pyo3(get)]
    algo: String,
    #[pyo3(get)]
    env: Option<String>,
    #[pyo3(get)]
    dir: PathBuf,
}

#[pymethods]
impl PolicyCore {
    /// Loads a policy folder or a policy key (or prefix) in `store`.
    #[new]
    fn new(py: Python<'_>, policy: String, store: PathBuf) -> PyResult<PolicyCore> {
        py.detach(|| -> anyhow::Result<PolicyCore> {
            let folder = locate_policy(&store, &policy)?;
            let learner = cobimo_cql::load(&folder.dir, &candle_core::Device::Cpu)?;
            let (obs_dim, act_dim) = learner.dims();
            Ok(PolicyCore {
                algo: learner.algo().as_str().to_string(),
                learner: Mutex::new(learner),
                obs_dim,
                act_dim,
                env: folder.env,
                dir: folder.dir,
            })
        })
        .map_err(py_err)
    }

    /// Actions for row-major float32 observations (bytes of `[N, obs_dim]`), as float32
    /// bytes of `[N, act_dim]`; deterministic unless `stochastic`.
    fn act_bytes(&self, py: Python<'_>, obs: Vec<u8>, stochastic: bool) -> PyResult<Py<PyBytes>> {
        let actions = py
            .detach(|| -> anyhow::Result<Vec<f32>> {
                let obs: Vec<f32> = obs
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect();
                let mut learner = self.learner.lock().expect("no call panicked");
                Ok(learner.act(&obs, !stochastic)?)
            })
            .map_err(py_err)?;
        Ok(PyBytes::new(py, &f32_bytes(&actions)).unbind())
    }
}

/// The simulator state of `env` after a reset with `seed` (what episode `i` of `cobimo
/// eval --seed S` starts from, with seed S + i), for replaying it in another simulator.
#[pyfunction]
fn reset_state(env: String, seed: u64) -> PyResult<Vec<f64>> {
    let mut e = cobimo_env::make(&env).map_err(|e| py_err(e.into()))?;
    e.reset(Some(seed));
    Ok(e.state())
}

#[pymodule]
fn _cobimo(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(run, m)?)?;
    m.add_function(wrap_pyfunction!(store_ls, m)?)?;
    m.add_function(wrap_pyfunction!(store_get, m)?)?;
    m.add_function(wrap_pyfunction!(read_table, m)?)?;
    m.add_function(wrap_pyfunction!(reset_state, m)?)?;
    m.add_class::<PolicyCore>()?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
