//! `train [CONFIG] [--out RUN_DIR] [--overwrite] [--resume RUN_DIR] [--set key=value ...]`:
//! trains the config's model, then scores the network it started from (the untrained
//! initialisation, or `training.init`'s) and the best checkpoint on the test split and writes
//! `summary.json` in the run folder (its path is the last line printed). A run folder is never
//! written over unless `--overwrite` says so; `--resume` continues a run from its own config;
//! Ctrl-C saves the step reached.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use clap::Parser;
use superreg_train::interrupt;
use superreg_train::job::{TrainRequest, train_run};

#[derive(Parser)]
#[command(
    name = "train",
    about = "Train a registration model from a TOML config", version = superreg_cli::VERSION)]
struct Args {
    /// The config (e.g. configs/demo.toml); with --resume, left out: the run's own config.toml.
    #[arg(value_name = "CONFIG")]
    config_arg: Option<PathBuf>,
    /// The config, as a flag (the same as the positional CONFIG).
    #[arg(long = "config", value_name = "CONFIG", conflicts_with = "config_arg")]
    config_flag: Option<PathBuf>,
    /// Continue the run in this folder from its last.ckpt, with its config.toml unless a CONFIG
    /// is given (every setting that changes training must then match the run's).
    #[arg(long, value_name = "RUN_DIR", conflicts_with = "overwrite")]
    resume: Option<PathBuf>,
    /// Run folder of a new run (default: runs/<config name>). An existing run there is refused
    /// unless --overwrite is given.
    #[arg(long, value_name = "RUN_DIR")]
    out: Option<PathBuf>,
    /// Start over in a folder that holds a run, removing its checkpoints, metrics and summary.
    #[arg(long)]
    overwrite: bool,
    /// Override a config value, e.g. `--set training.epochs=3` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
}

fn main() -> ExitCode {
    superreg_cli::main(run)
}

fn run() -> Result<()> {
    let args = Args::parse();
    interrupt::install()?;
    let (path, _) = train_run(&TrainRequest {
        config: args.config_arg.or(args.config_flag),
        sets: args.sets,
        out: args.out,
        overwrite: args.overwrite,
        resume: args.resume,
    })?;
    println!("{}", path.display());
    Ok(())
}
