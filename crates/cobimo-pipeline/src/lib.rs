//! The cobimo pipeline as a library: everything `cobimo run`, `sweep`, `report` and
//! `fidelity` do, for any front end (the `cobimo` command is one).
//!
//! Crate map, in the order a run goes through it:
//!
//! - [`config`] — the run config (`RunConfig`) read from TOML with `--set` overrides
//!   ([`overrides`]).
//! - [`artifacts`] — schema versions, file names, datasets put into the store by content,
//!   key prefixes resolved.
//! - [`dataset_info`] — what `cobimo data info` reports of a dataset.
//! - [`recipe`], [`behaviour`] — D4RL's dataset kinds as store recipes, and the online SAC
//!   behaviour runs they collect from.
//! - [`components`] — forward and backward dynamics ensembles and CVAEs of a dataset.
//! - [`buffer`] — the model buffer from the four components (Algorithm 4).
//! - [`model_based`] — the baselines MOPO, MOBILE and COMBO (`method`) on the same forward
//!   ensemble, rolling the learner's policy out during training.
//! - [`policy`] — the offline learner on D ∪ B and its evaluation; [`policy_files`] —
//!   policy folders found by key or path, and exported as ONNX.
//! - [`run`] — the stages of a run, its plan, and the whole run with its `RunSummary`;
//!   [`runs`] — the named folder a run fills as it trains and completes when it ends
//!   (config, summary, metrics as CSV and as a TensorBoard event file, [`tensorboard`]).
//! - [`sweep`] — grids of runs: expansion, the local runner, Slurm, the results table.
//! - [`report`] — a sweep's tables, statistics ([`stats`]) and SVG plots ([`charts`]).
//! - [`fidelity`] — model rollouts replayed in the simulator (the paper's Theorem 4.3,
//!   measured); [`action_fit`] — how near the CVAEs' draws sit to D's actions at D's
//!   states.
//! - [`bench`](mod@bench) — the throughput of each stage, tagged with the machine it ran on.
//! - [`reference`](mod@reference) — the configuration reference of the manual, from the config types.

pub mod action_fit;
pub mod artifacts;
pub mod behaviour;
pub mod bench;
pub mod buffer;
pub mod charts;
pub mod components;
pub mod config;
pub mod dataset_info;
pub mod fidelity;
pub mod model_based;
pub mod overrides;
pub mod policy;
pub mod policy_files;
pub mod recipe;
pub mod reference;
pub mod report;
pub mod run;
pub mod runs;
pub mod stats;
pub mod sweep;
pub mod tensorboard;
