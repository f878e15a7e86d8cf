//! A sweep's results grouped as the report lays them out: rows (dataset and setting) by
//! columns (variants, in the paper's order), and the learning curves of each cell, which
//! `cobimo plot SWEEP.toml` draws on their own.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use cobimo_store::{Key, Store};
use serde_json::Value;

use crate::charts::band_chart;
use crate::config::load_config;
use crate::runs::METRICS_FILE;
use crate::stats::{self, mean_std};
use crate::sweep::{RunResult, RunStatus, load_sweep, read_results, read_sweep, sweep_dir};

/// The variants in the paper's column order, with the paper's names.
pub(super) const VARIANTS: [(&str, &str); 8] = [
    ("cobimo", "COBiMO"),
    ("bimo", "BiMO (no selection)"),
    ("backward-only", "backward-only (COBiMO-fwd)"),
    ("forward-only", "forward-only (COBiMO-bwd)"),
    ("mopo", "MOPO"),
    ("mobile", "MOBILE"),
    ("combo", "COMBO"),
    ("none", "learner on D alone"),
];

pub(super) fn text(v: &Value) -> String {
    v.as_str().map_or(v.to_string(), String::from)
}

/// A column axis's suffix for a value, if it names one.
type Suffix = fn(&str) -> Option<String>;

/// The axes that make their own column beside the variant, and the column's suffix for a
/// value (none for a value that is the config's own: the models' rewards, every row
/// cloned or acted on, the actor on the critics' batch, BCQ's latent clip). The study's
/// scripts name runs the same way (`label_of` in experiments/study/diagnostics.py; a test
/// in tests/cli_sweep.rs checks the two agree).
const COLUMN_AXES: [(&str, Suffix); 10] = [
    ("rollout.source", |x| {
        (x != "rollouts").then(|| format!("{x} rows"))
    }),
    ("rollout.rewards", |x| {
        (x != "model").then(|| format!("{x} rewards"))
    }),
    ("rollout.successors", |x| {
        (x != "model").then(|| format!("{x} successors"))
    }),
    ("rollout.forward_dynamics", |x| {
        (x != "model").then(|| format!("{x} forward dynamics"))
    }),
    ("learner.real_ratio", |x| Some(format!("real {x}"))),
    ("learner.td3bc.clone_rows", |x| {
        (x != "all").then(|| format!("clone {x}"))
    }),
    ("learner.td3bc.actor_rows", |x| {
        (x != "all").then(|| format!("actor {x}"))
    }),
    ("learner.td3bc.actor_batch", |x| {
        (x != "shared").then(|| format!("actor batch {x}"))
    }),
    ("cvae.latent_clip", |x| {
        (x != "0.5").then(|| format!("latent clip {x}"))
    }),
    ("cvae.iterations", |x| Some(format!("CVAE {x} steps"))),
];

/// The variant of a run: a model-based `method` axis, else its `variant` axis, else the base
/// config's; each of [`COLUMN_AXES`] adds to it ("forward-only, data rows",
/// "forward-only, behaviour rows", "cobimo,
/// simulator rewards", "cobimo, simulator rewards, simulator successors", "cobimo,
/// simulator rewards, simulator forward dynamics", "cobimo, real 0.5", "cobimo, clone
/// data", "cobimo, actor data", "cobimo, actor batch data", "cobimo, latent clip 10.0",
/// "cobimo, CVAE 50000 steps").
fn variant_of(r: &RunResult, base_variant: &str) -> String {
    if let Some(m) = r.axes.get("method").map(text).filter(|m| m != "cobimo") {
        return m;
    }
    let mut v = r
        .axes
        .get("variant")
        .or_else(|| r.axes.get("rollout.variant"))
        .map(text)
        .unwrap_or_else(|| base_variant.to_string());
    for (axis, suffix) in COLUMN_AXES {
        let given = r.axes.get(axis).map(text);
        if let Some(s) = given
            .filter(|x| !matches!(x.as_str(), "-" | "null"))
            .and_then(|x| suffix(&x))
        {
            v = format!("{v}, {s}");
        }
    }
    v
}

/// The row a run belongs to: dataset, then every other axis but seed, variant, k1 and k2.
fn row_of(r: &RunResult, base_dataset: &str) -> String {
    let mut parts = Vec::new();
    // A dataset file is named by its stem (hopper-medium-v2), a recipe field by its value.
    let data: Vec<String> = r
        .axes
        .iter()
        .filter(|(k, _)| k.starts_with("data."))
        .map(|(k, v)| match k.as_str() {
            "data.path" => Path::new(&text(v))
                .file_stem()
                .map_or(text(v), |s| s.to_string_lossy().to_string()),
            _ => text(v),
        })
        .collect();
    parts.push(if data.is_empty() {
        base_dataset.to_string()
    } else {
        data.join(" ")
    });
    for (k, v) in &r.axes {
        if !(k.starts_with("data.")
            || matches!(
                k.as_str(),
                "seed" | "variant" | "method" | "rollout.variant" | "rollout.k1" | "rollout.k2"
            )
            || COLUMN_AXES.iter().any(|(axis, _)| axis == k))
        {
            parts.push(format!("{}={}", k.trim_start_matches("learner."), text(v)));
        }
    }
    parts.join(", ")
}

/// A sweep's results as the report groups them: rows (dataset and setting) by columns
/// (variants, in the paper's order).
pub(super) struct Grouped {
    base_dataset: String,
    base_variant: String,
    /// The base config's k1 and k2, for runs whose axes leave them out.
    pub(super) base_k: (usize, usize),
    pub(super) dir: PathBuf,
    /// The results of the grid's own points.
    pub(super) results: Vec<RunResult>,
    /// How many results in the folder are of no point of the grid (a log copied from
    /// another grid, a point since removed): kept in the folder, left out of the report.
    pub(super) others: usize,
}

/// A sweep's base config with its fixed overrides (`[set]`) applied: what every run shares,
/// and so the row and column a run gets for what its axes leave out.
fn base_config(sweep_path: &Path) -> anyhow::Result<crate::config::RunConfig> {
    let (sweep, base) = read_sweep(sweep_path)?;
    load_config(&base, &crate::sweep::fixed_sets(&sweep), None)
}

impl Grouped {
    /// The sweep at `sweep_path` and its results in `results` (else `sweeps/<name>/` beside
    /// the store); an error when there are none yet.
    pub(super) fn read(
        store_root: &Path,
        sweep_path: &Path,
        results: Option<&Path>,
    ) -> anyhow::Result<Self> {
        let cfg = base_config(sweep_path)?;
        let base_dataset = match (&cfg.data.collect, &cfg.data.path) {
            (Some(c), _) => c.env.clone(),
            (None, Some(p)) => p
                .file_stem()
                .map(|s| s.to_string_lossy().to_string())
                .unwrap_or_default(),
            (None, None) => match &cfg.data.recipe {
                Some(r) => format!(
                    "{}-{}",
                    r.env,
                    serde_json::to_value(r.kind)?.as_str().unwrap_or("")
                ),
                None => "dataset".into(),
            },
        };
        let base_variant = if cfg.method.is_model_based() {
            cfg.method.as_str().to_string()
        } else if cfg.use_buffer {
            cfg.rollout.variant.as_str().to_string()
        } else {
            "none".into()
        };
        let dir = sweep_dir(sweep_path, store_root, results);
        let points: BTreeSet<String> = load_sweep(sweep_path)?
            .points
            .into_iter()
            .map(|p| p.run_id)
            .collect();
        let (results, others): (Vec<RunResult>, Vec<RunResult>) = read_results(&dir)?
            .into_iter()
            .partition(|r| points.contains(&r.run_id));
        if results.is_empty() {
            anyhow::bail!("{}: no results yet (run the sweep first)", dir.display());
        }
        Ok(Grouped {
            base_dataset,
            base_variant,
            base_k: (cfg.rollout.k1, cfg.rollout.k2),
            dir,
            results,
            others: others.len(),
        })
    }

    pub(super) fn ok(&self) -> Vec<&RunResult> {
        self.results
            .iter()
            .filter(|r| r.status == RunStatus::Ok)
            .collect()
    }

    pub(super) fn variant(&self, r: &RunResult) -> String {
        variant_of(r, &self.base_variant)
    }

    pub(super) fn row(&self, r: &RunResult) -> String {
        row_of(r, &self.base_dataset)
    }

    /// The rows, and the columns present: the paper's variants in its order, then any
    /// others (real-ratio columns) by name, before "none".
    pub(super) fn layout(&self) -> (BTreeSet<String>, Vec<(String, String)>) {
        let ok = self.ok();
        let rows = ok.iter().map(|r| self.row(r)).collect();
        let present: BTreeSet<String> = ok.iter().map(|r| self.variant(r)).collect();
        let mut columns: Vec<(String, String)> = VARIANTS
            .iter()
            .filter(|(v, _)| present.contains(*v))
            .map(|(v, n)| (v.to_string(), n.to_string()))
            .collect();
        for p in &present {
            if !VARIANTS.iter().any(|(v, _)| v == p) {
                let at = columns
                    .iter()
                    .position(|(v, _)| v == "none")
                    .unwrap_or(columns.len());
                columns.insert(at, (p.clone(), p.clone()));
            }
        }
        (rows, columns)
    }

    /// Per row, one series per column: `metric` of the runs' learners over their steps,
    /// mean over seeds with a 95 % bootstrap band, labelled with the column's name and its
    /// run count.
    pub(super) fn curves(
        &self,
        store: &Store,
        metric: &str,
    ) -> anyhow::Result<Vec<(String, Vec<Band>)>> {
        let (rows, columns) = self.layout();
        let ok = self.ok();
        let mut out = Vec::new();
        for row in &rows {
            let mut series = Vec::new();
            for (v, name) in &columns {
                let mut by_step: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
                let mut runs = 0;
                for r in ok
                    .iter()
                    .filter(|r| self.variant(r) == *v && self.row(r) == *row)
                {
                    let points = curve(store, &self.dir, r, metric)?;
                    runs += usize::from(!points.is_empty());
                    for (step, s) in points {
                        by_step.entry(step).or_default().push(s);
                    }
                }
                if !by_step.is_empty() {
                    let pts = by_step
                        .into_iter()
                        .map(|(s, xs)| {
                            let m = mean_std(&xs).0;
                            let (lo, hi) = stats::mean_ci(&xs).unwrap_or((m, m));
                            (s as f64, m, lo, hi)
                        })
                        .collect();
                    series.push((format!("{name} (n = {runs})"), pts));
                }
            }
            if !series.is_empty() {
                out.push((row.clone(), series));
            }
        }
        Ok(out)
    }
}

/// One band series: its label and (x, mean, low, high) points.
pub(super) type Band = (String, Vec<(f64, f64, f64, f64)>);

/// A chart (SVG) of `metric` over the learners' steps for a sweep: one band (mean over
/// seeds, 95 % interval) per variant of each row; `cobimo plot SWEEP.toml`.
pub fn plot_sweep(
    store_root: &Path,
    sweep_path: &Path,
    results: Option<&Path>,
    metric: &str,
) -> anyhow::Result<String> {
    let g = Grouped::read(store_root, sweep_path, results)?;
    let store = Store::open(store_root)?;
    let curves = g.curves(&store, metric)?;
    let several = curves.len() > 1;
    let series: Vec<Band> = curves
        .into_iter()
        .flat_map(|(row, series)| {
            series.into_iter().map(move |(name, pts)| {
                let name = if several {
                    format!("{row}: {name}")
                } else {
                    name
                };
                (name, pts)
            })
        })
        .collect();
    if series.is_empty() {
        anyhow::bail!(
            "{}: no run's learner logged '{metric}'",
            sweep_path.display()
        );
    }
    band_chart(
        &format!(
            "{}: {metric} during training (mean, 95 % interval)",
            sweep_path.display()
        ),
        "step",
        metric,
        &series,
    )
}

/// (step, `metric`) of a run's learner, from its policy's metrics in the store, else from
/// the run's folder in the sweep's results folder `dir` (where a sweep resumed from another
/// grid's log keeps the runs it did not make); the evaluation score falls back to the
/// return where an environment has no reference scores.
pub(super) fn curve(
    store: &Store,
    dir: &Path,
    r: &RunResult,
    metric: &str,
) -> anyhow::Result<Vec<(u64, f64)>> {
    let in_store = match r.keys.get("policy").and_then(|k| k.parse::<Key>().ok()) {
        Some(key) => store.get(&key)?.map(|a| a.path(METRICS_FILE)),
        None => None,
    };
    let path = in_store.unwrap_or_else(|| dir.join("runs").join(&r.run_id).join(METRICS_FILE));
    let text = std::fs::read_to_string(path).unwrap_or_default();
    Ok(text
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter_map(|v| {
            let s = match metric {
                "eval_score" => v[metric].as_f64().or(v["eval_return"].as_f64()),
                _ => v[metric].as_f64(),
            }?;
            Some((v["step"].as_u64()?, s))
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sweep::RunStatus;
    use serde_json::json;

    fn run(axes: Value) -> RunResult {
        RunResult {
            status: RunStatus::Ok,
            score: Some(1.0),
            ..RunResult::not_yet_run("r".into(), serde_json::from_value(axes).unwrap(), 0)
        }
    }

    /// A sweep that fixes its task in `[set]` and its axes leave out labels its rows by
    /// that task, not the base config's.
    #[test]
    fn the_sweeps_fixed_overrides_name_its_rows() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(
            dir.path().join("base.toml"),
            "[data.collect]\nenv = \"pointmaze-umaze\"\npolicy = \"controller\"\nnoise = 0.5\nsteps = 1000\n",
        )
        .unwrap();
        let sweep = dir.path().join("sweep.toml");
        std::fs::write(
            &sweep,
            "base = \"base.toml\"\n[set]\n\"data.collect.env\" = \"pointmaze-medium\"\n[axes]\nseed = [0, 1]\n",
        )
        .unwrap();
        let cfg = base_config(&sweep).unwrap();
        assert_eq!(cfg.data.collect.unwrap().env, "pointmaze-medium");
        let err = Grouped::read(dir.path(), &sweep, Some(dir.path()))
            .err()
            .unwrap();
        assert!(format!("{err:#}").contains("no results yet"), "{err:#}");
    }

    /// A run whose policy the store lacks draws its curve from its folder in the results;
    /// one whose policy it holds, from the store.
    #[test]
    fn a_curve_comes_from_the_store_else_from_the_runs_folder() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path().join("store")).unwrap();
        let mut r = run(json!({"seed": 0}));
        r.keys.insert("policy".into(), "ab".repeat(32));
        assert!(
            curve(&store, dir.path(), &r, "eval_score")
                .unwrap()
                .is_empty()
        );
        let folder = dir.path().join("runs").join(&r.run_id);
        std::fs::create_dir_all(&folder).unwrap();
        std::fs::write(
            folder.join(METRICS_FILE),
            "{\"step\": 10, \"eval_score\": 2.5}\n{\"step\": 20, \"loss\": 1.0}\n{\"step\": 30, \"eval_return\": 4.0}\n",
        )
        .unwrap();
        let points = curve(&store, dir.path(), &r, "eval_score").unwrap();
        assert_eq!(points, vec![(10, 2.5), (30, 4.0)]);

        // Once the store holds the run's policy, its metrics are read, not the folder's.
        let spec = cobimo_store::Spec::new("policy", 1, &json!({}), 0).unwrap();
        let policy = store
            .put(&spec, |d| {
                std::fs::write(d.join(METRICS_FILE), "{\"step\": 5, \"eval_score\": 9.0}\n")
                    .map(|_| json!({}))
            })
            .unwrap();
        r.keys.insert("policy".into(), policy.key().to_string());
        let points = curve(&store, dir.path(), &r, "eval_score").unwrap();
        assert_eq!(points, vec![(5, 9.0)]);
    }

    #[test]
    fn reward_sources_real_ratios_cloned_rows_and_latent_clips_make_columns_not_rows() {
        let env = "pointmaze-medium";
        let cases = [
            (json!({"variant": "cobimo"}), "cobimo"),
            (
                json!({"variant": "cobimo", "rollout.rewards": "simulator"}),
                "cobimo, simulator rewards",
            ),
            (
                json!({"variant": "cobimo", "rollout.rewards": "model"}),
                "cobimo",
            ),
            (
                json!({"variant": "none", "rollout.rewards": "-", "learner.real_ratio": "-"}),
                "none",
            ),
            (
                json!({"variant": "cobimo", "learner.real_ratio": 0.9}),
                "cobimo, real 0.9",
            ),
            (
                json!({"variant": "bimo", "rollout.rewards": "simulator", "learner.real_ratio": 0.5}),
                "bimo, simulator rewards, real 0.5",
            ),
            (
                json!({"variant": "cobimo", "learner.td3bc.clone_rows": "data"}),
                "cobimo, clone data",
            ),
            (
                json!({"variant": "cobimo", "learner.td3bc.clone_rows": "all"}),
                "cobimo",
            ),
            (
                json!({"variant": "cobimo", "learner.td3bc.actor_rows": "data"}),
                "cobimo, actor data",
            ),
            (
                json!({"variant": "cobimo", "rollout.rewards": "simulator", "rollout.successors": "simulator"}),
                "cobimo, simulator rewards, simulator successors",
            ),
            (
                json!({"variant": "cobimo", "rollout.successors": "model"}),
                "cobimo",
            ),
            (
                json!({"variant": "cobimo", "rollout.rewards": "simulator", "rollout.forward_dynamics": "simulator"}),
                "cobimo, simulator rewards, simulator forward dynamics",
            ),
            (
                json!({"variant": "cobimo", "rollout.forward_dynamics": "model"}),
                "cobimo",
            ),
            (
                json!({"variant": "cobimo", "learner.td3bc.actor_batch": "data"}),
                "cobimo, actor batch data",
            ),
            (
                json!({"variant": "cobimo", "learner.td3bc.actor_batch": "shared"}),
                "cobimo",
            ),
            (
                json!({"variant": "cobimo", "cvae.latent_clip": 10.0}),
                "cobimo, latent clip 10.0",
            ),
            (
                json!({"variant": "cobimo", "cvae.latent_clip": 0.5}),
                "cobimo",
            ),
            (
                json!({"variant": "forward-only", "rollout.source": "data"}),
                "forward-only, data rows",
            ),
            (
                json!({"variant": "cobimo", "rollout.source": "rollouts"}),
                "cobimo",
            ),
        ];
        for (axes, column) in cases {
            let mut axes = axes;
            axes["data.collect.env"] = json!(env);
            axes["seed"] = json!(3);
            let r = run(axes);
            assert_eq!(variant_of(&r, "cobimo"), column);
            assert_eq!(row_of(&r, "base"), env);
        }
    }
}
