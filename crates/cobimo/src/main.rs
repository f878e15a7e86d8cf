//! `cobimo`: one subcommand per stage of the pipeline.
//!
//! - `cobimo data import | collect | info` — datasets (cmd_data.rs)
//! - `cobimo store ls | show | verify | gc` — the artifact store (cmd_store.rs)
//!
//! Every failure is one line on stderr (`error: …` with its causes) and a non-zero exit.

mod cmd_data;
mod cmd_store;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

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
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Import and inspect datasets.
    #[command(subcommand)]
    Data(cmd_data::DataCmd),
    /// Inspect, verify and clean the artifact store.
    #[command(subcommand)]
    Store(cmd_store::StoreCmd),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // A panic is a bug; still, say it in one line rather than with a backtrace.
    std::panic::set_hook(Box::new(|info| {
        eprintln!("error: internal error (a bug in cobimo): {info}");
    }));
    let filter = tracing_subscriber::EnvFilter::try_new(&cli.log_level)
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .init();
    let result = match cli.command {
        Command::Data(cmd) => cmd.run(),
        Command::Store(cmd) => cmd.run(&cli.store),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
