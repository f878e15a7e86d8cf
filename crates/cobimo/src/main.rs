//! `cobimo`: the command line of the pipeline (`cobimo-pipeline` does the work; each
//! module here parses its flags, calls the library and prints).
//!
//! - `cobimo run CONFIG.toml` — the whole pipeline, ending in a named run folder
//!   (cmd_run.rs); `cobimo runs ls` lists the folders (cmd_runs.rs)
//! - `cobimo data import | collect | train-behaviour | synth | info` — datasets and online
//!   SAC behaviour policies (cmd_data/)
//! - `cobimo train dynamics | cvae` — the learned components, into the store (cmd_train.rs)
//! - `cobimo rollout` — the four components and a model buffer (cmd_rollout.rs)
//! - `cobimo learn`, `cobimo eval` — the offline learner and its evaluation (cmd_learn.rs)
//! - `cobimo policy export --onnx` — a policy out of cobimo (cmd_policy.rs)
//! - `cobimo fidelity` — model rollouts replayed in the simulator (cmd_fidelity.rs)
//! - `cobimo sweep`, `cobimo report` — grids of runs on one store, and their tables and
//!   plots (cmd_sweep.rs, cmd_report.rs; `cargo xtask sweep | report`)
//! - `cobimo plot` — a learner metric of named runs or of a sweep as a chart (cmd_plot.rs)
//! - `cobimo store ls | show | verify | gc` — the artifact store (cmd_store.rs)
//! - `cobimo bench` — throughput of each stage (cmd_bench.rs; `cargo xtask bench`)
//!
//! args.rs holds the flags several commands share; output.rs what they print (human text,
//! or one JSON document with the global `--json`). Every failure is one line on stderr
//! (`error: …` with its causes) and a non-zero exit.

mod args;
mod cmd_bench;
mod cmd_data;
mod cmd_fidelity;
mod cmd_learn;
mod cmd_plot;
mod cmd_policy;
mod cmd_report;
mod cmd_rollout;
mod cmd_run;
mod cmd_runs;
mod cmd_store;
mod cmd_sweep;
mod cmd_train;
mod output;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// candle allocates a fresh buffer for every op; glibc serves large ones with mmap and
/// returns them at once, so page faults take a large share of a training step. mimalloc
/// keeps freed memory for reuse.
#[global_allocator]
static ALLOC: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// `mi_option_purge_delay` in mimalloc.h (v2 and v3; the Rust bindings do not name it).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Never hand freed pages back to the OS: candle frees and re-allocates the same sizes every
/// step, and purging them halves the ensemble's steps per second (`cargo xtask bench`).
fn keep_freed_memory() {
    // SAFETY: sets a process-wide allocator option; valid at any time per mimalloc's docs.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
}

#[derive(Parser)]
#[command(
    name = "cobimo",
    version,
    about = "Model-based offline RL with conservative bidirectional rollouts (COBiMO)"
)]
struct Cli {
    /// Log level or tracing filter (error, warn, info, debug, trace, or e.g. `cobimo_store=debug`).
    #[arg(long, global = true, default_value = "info")]
    log_level: String,
    /// Root of the artifact store.
    #[arg(long, global = true, env = "COBIMO_STORE", default_value = "artifacts")]
    store: PathBuf,
    /// Machine-readable output on stdout: one JSON object, or JSON lines for a list (shapes
    /// in the manual's commands chapter); human text without it.
    #[arg(long, global = true)]
    json: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run a whole experiment: data, components, buffer, policy, evaluation.
    Run(cmd_run::RunCmd),
    /// The named run folders that `run` leaves.
    #[command(subcommand)]
    Runs(cmd_runs::RunsCmd),
    /// Import and inspect datasets.
    #[command(subcommand)]
    Data(cmd_data::DataCmd),
    /// Train a dynamics ensemble or a CVAE rollout policy into the store.
    #[command(subcommand)]
    Train(cmd_train::TrainCmd),
    /// Conservative bidirectional rollouts into a model buffer (trains what it needs).
    Rollout(cmd_rollout::RolloutCmd),
    /// Train an offline learner on D ∪ B.
    Learn(cmd_learn::LearnCmd),
    /// Evaluate a policy in its environment.
    Eval(cmd_learn::EvalCmd),
    /// Take a trained policy out of cobimo (ONNX).
    #[command(subcommand)]
    Policy(cmd_policy::PolicyCmd),
    /// Measure the throughput of each stage on synthetic data.
    Bench(cmd_bench::BenchCmd),
    /// Replay model rollouts in the simulator: error per step for each rollout kind.
    Fidelity(cmd_fidelity::FidelityCmd),
    /// Run a grid of experiments (seeds, variants, k1/k2, learners, datasets) on one store.
    Sweep(cmd_sweep::SweepCmd),
    /// Tables (the paper's layout) and plots of a sweep's results.
    Report(cmd_report::ReportCmd),
    /// A learner metric over the steps of named runs or of a sweep, as SVG or PNG.
    Plot(cmd_plot::PlotCmd),
    /// Inspect, verify and clean the artifact store.
    #[command(subcommand)]
    Store(cmd_store::StoreCmd),
}

/// Output into a closed pipe (`cobimo … | head`) ends the process quietly, as it does for
/// other Unix tools; Rust ignores SIGPIPE, so `println!` would panic instead.
fn quiet_on_closed_pipe() {
    #[cfg(unix)]
    // SAFETY: restores the default disposition of one signal, before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

fn main() -> ExitCode {
    keep_freed_memory();
    quiet_on_closed_pipe();
    let cli = Cli::parse();
    // A panic is a bug; still, say it in one line rather than with a backtrace.
    std::panic::set_hook(Box::new(|info| {
        // A decoder's panic on a damaged file becomes that file's error instead.
        if !cobimo_data::panic_is_guarded() {
            eprintln!("error: internal error (a bug in cobimo): {info}");
        }
    }));
    let filter = tracing_subscriber::EnvFilter::try_new(&cli.log_level)
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(
            std::io::IsTerminal::is_terminal(&std::io::stderr())
                && std::env::var_os("NO_COLOR").is_none(),
        )
        .with_target(false)
        .init();
    // A typo in the level would silently leave the detected one: refuse it instead.
    if let Err(e) = cobimo_nn::simd::Level::requested() {
        eprintln!("error: {e}");
        return ExitCode::FAILURE;
    }
    let result = match cli.command {
        Command::Data(cmd) => cmd.run(&cli.store, cli.json),
        Command::Train(cmd) => cmd.run(&cli.store, cli.json),
        Command::Store(cmd) => cmd.run(&cli.store, cli.json),
        Command::Bench(cmd) => cmd.run(cli.json),
        Command::Rollout(cmd) => cmd.run(&cli.store, cli.json),
        Command::Run(cmd) => cmd.run(&cli.store, cli.json),
        Command::Runs(cmd) => cmd.run(&cli.store, cli.json),
        Command::Learn(cmd) => cmd.run(&cli.store, cli.json),
        Command::Eval(cmd) => cmd.run(&cli.store, cli.json),
        Command::Policy(cmd) => cmd.run(&cli.store),
        Command::Fidelity(cmd) => cmd.run(&cli.store),
        Command::Sweep(cmd) => cmd.run(&cli.store, cli.json),
        Command::Report(cmd) => cmd.run(&cli.store),
        Command::Plot(cmd) => cmd.run(&cli.store),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", one_line(&e));
            ExitCode::FAILURE
        }
    }
}

/// The error and its causes on one line, leaving out a cause whose text the line already
/// holds (our error types print their source inside their own message).
fn one_line(e: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if line.contains(&text) {
            continue;
        }
        if !line.is_empty() {
            line.push_str(": ");
        }
        line.push_str(&text);
    }
    line.replace('\n', " ")
}

#[cfg(test)]
mod tests {
    //! Every flag has help, every command shows examples, and every example that the help
    //! texts, the README and the manual give parses and reads its config and overrides as
    //! the command would (nothing runs: they name files that need not exist here).

    use super::*;
    use clap::CommandFactory;

    fn root() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
    }

    /// (path from the top, command) of every command without subcommands.
    fn leaves() -> Vec<(String, clap::Command)> {
        fn walk(cmd: &clap::Command, path: &str, out: &mut Vec<(String, clap::Command)>) {
            let subs: Vec<_> = cmd
                .get_subcommands()
                .filter(|c| c.get_name() != "help")
                .collect();
            if subs.is_empty() {
                out.push((path.trim().to_string(), cmd.clone()));
            }
            for c in subs {
                walk(c, &format!("{path} {}", c.get_name()), out);
            }
        }
        let mut out = Vec::new();
        let mut top = Cli::command();
        top.build();
        walk(&top, "", &mut out);
        out
    }

    #[test]
    fn every_flag_has_help_and_every_command_examples() {
        let mut missing = Vec::new();
        for (path, cmd) in leaves() {
            for arg in cmd.get_arguments().filter(|a| !a.is_hide_set()) {
                let id = arg.get_id().as_str();
                if matches!(id, "help" | "version") {
                    continue;
                }
                if arg.get_help().is_none() && arg.get_long_help().is_none() {
                    missing.push(format!("cobimo {path}: {id} has no help"));
                }
            }
            let after = cmd
                .get_after_help()
                .map(|h| h.to_string())
                .unwrap_or_default();
            if !after.contains(&format!("Examples:\n  cobimo {path}")) {
                missing.push(format!("cobimo {path}: no examples"));
            }
        }
        assert!(missing.is_empty(), "{}", missing.join("\n"));
    }

    /// Words of a command line, with '…' and "…" quoting.
    fn words(line: &str) -> Vec<String> {
        let (mut out, mut cur, mut quote) = (Vec::new(), String::new(), None);
        for c in line.chars() {
            match (quote, c) {
                (None, '\'' | '"') => quote = Some(c),
                (Some(q), c) if c == q => quote = None,
                (None, c) if c.is_whitespace() => {
                    if !cur.is_empty() {
                        out.push(std::mem::take(&mut cur));
                    }
                }
                (_, c) => cur.push(c),
            }
        }
        if !cur.is_empty() {
            out.push(cur);
        }
        out
    }

    /// (where, arguments after `cobimo`) of every example: the help texts' "Examples:"
    /// lines, and the command lines in the code blocks of the README and the manual
    /// (`cargo run --release --` and `cargo xtask sweep | report` run the same commands).
    fn examples() -> Vec<(String, Vec<String>)> {
        let mut out = Vec::new();
        for (path, cmd) in leaves() {
            let after = cmd
                .get_after_help()
                .map(|h| h.to_string())
                .unwrap_or_default();
            for line in after
                .lines()
                .filter_map(|l| l.trim().strip_prefix("cobimo "))
            {
                out.push((format!("cobimo {path} --help"), words(line)));
            }
        }
        let mut pages = vec![root().join("README.md")];
        let mut dirs = vec![root().join("docs")];
        while let Some(d) = dirs.pop() {
            for e in std::fs::read_dir(d).unwrap() {
                let p = e.unwrap().path();
                if p.is_dir() {
                    dirs.push(p);
                } else if p.extension().is_some_and(|x| x == "md") {
                    pages.push(p);
                }
            }
        }
        for page in pages {
            let text = std::fs::read_to_string(&page).unwrap();
            let mut fenced = false;
            for (i, line) in text.lines().enumerate() {
                if line.trim_start().starts_with("```") {
                    fenced = !fenced;
                    continue;
                }
                let line = line.split(" #").next().unwrap().trim();
                let args = ["cobimo ", "cargo run --release -- ", "cargo xtask "]
                    .iter()
                    .find_map(|p| line.strip_prefix(p));
                let Some(args) = args.filter(|_| fenced) else {
                    continue;
                };
                let args = words(args);
                if line.starts_with("cargo xtask ")
                    && !matches!(args.first().map(String::as_str), Some("sweep" | "report"))
                {
                    continue;
                }
                out.push((format!("{}:{}", page.display(), i + 1), args));
            }
        }
        out
    }

    #[test]
    fn every_example_parses_and_reads_its_config() {
        let examples = examples();
        assert!(examples.len() > 40, "{} examples", examples.len());
        let mut bad = Vec::new();
        for (at, args) in examples {
            // Files of the repository are read from its root, wherever the test runs.
            let args: Vec<String> = args
                .into_iter()
                .map(|a| {
                    let p = root().join(&a);
                    if a.ends_with(".toml") && p.is_file() {
                        p.to_string_lossy().to_string()
                    } else {
                        a
                    }
                })
                .collect();
            let line = args.join(" ");
            let cli = match Cli::try_parse_from(std::iter::once("cobimo".to_string()).chain(args)) {
                Ok(cli) => cli,
                Err(e) => {
                    bad.push(format!("{at}: cobimo {line}: {}", e.kind()));
                    continue;
                }
            };
            let checked = match &cli.command {
                Command::Run(c) => c.check(),
                Command::Fidelity(c) => c.check(),
                Command::Sweep(c) => c.check(),
                Command::Report(c) => c.check(),
                Command::Learn(c) => c.learner_config().map(drop),
                Command::Train(c) => c.check(),
                Command::Rollout(c) => c.check(),
                Command::Data(c) => c.check(),
                _ => Ok(()),
            };
            if let Err(e) = checked {
                bad.push(format!("{at}: cobimo {line}: {}", one_line(&e)));
            }
        }
        assert!(bad.is_empty(), "examples that fail:\n{}", bad.join("\n"));
    }
}
