//! `train [CONFIG] [--out RUN_DIR] [--overwrite] [--resume RUN_DIR] [--set key=value ...]`:
//! trains the config's model, then scores the untrained initialisation and the best
//! checkpoint on the test split and writes `summary.json` in the run folder (its path is the
//! last line printed). A run folder is never written over unless `--overwrite` says so;
//! `--resume` continues a run from its own config; Ctrl-C saves the step reached.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Parser;
use serde_json::json;
use superreg_model::inference_device;
use superreg_train::checkpoint;
use superreg_train::config::Config;
use superreg_train::interrupt::{self, Interrupted};
use superreg_train::run::{RunPaths, claim_new, resume_config};
use superreg_train::trainer::{train, validate};

#[derive(Parser)]
#[command(
    name = "train",
    about = "Train a registration model from a TOML config", version = superreg_train::cli::VERSION)]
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
    superreg_train::cli::main(run)
}

fn run() -> Result<()> {
    let args = Args::parse();
    let start = Instant::now();
    let config = args.config_arg.clone().or(args.config_flag.clone());
    let (cfg, run_dir, resume) = match &args.resume {
        Some(dir) => {
            if let Some(out) = &args.out
                && out != dir
            {
                bail!(
                    "--out {} with --resume {}: a resumed run continues in its own folder (copy the folder first to branch a run)",
                    out.display(),
                    dir.display()
                );
            }
            let cfg = resume_config(dir, config.as_deref(), &args.sets)?;
            (cfg, dir.clone(), Some(RunPaths::new(dir).last()))
        }
        None => {
            let Some(path) = &config else {
                bail!("no config: give one (e.g. `train configs/demo.toml`), or `--resume RUN_DIR` to continue a run");
            };
            let cfg = Config::load_with(path, &args.sets)?;
            let stem = path
                .file_stem()
                .map_or("run".into(), |s| s.to_string_lossy().into_owned());
            let run_dir = args.out.clone().unwrap_or_else(|| PathBuf::from("runs").join(stem));
            claim_new(&run_dir, args.overwrite)?;
            (cfg, run_dir, None)
        }
    };
    interrupt::install()?;
    let trainer = train(&cfg, &run_dir, resume.as_deref())?;
    let paths = RunPaths::new(&run_dir);
    let trained_seconds = trainer.seconds();
    let total_steps = trainer.position.step;
    drop(trainer);
    let scoring = Instant::now();
    let s = cfg.splits()?;
    let device = inference_device();
    let untrained = validate(
        &cfg,
        &cfg.model().init(&device),
        s.test.as_ref(),
        s.overlap_radius,
        "untrained",
    )?;
    let best = checkpoint::load(&paths.best(), &device)?;
    let trained = validate(&cfg, &best.model, s.test.as_ref(), s.overlap_radius, "test")?;
    if interrupt::requested() {
        return Err(Interrupted {
            run_dir: run_dir.clone(),
            step: total_steps,
            total_steps,
        })
        .context("training had finished; the test scoring was interrupted (a resume scores it)");
    }
    let summary = json!({
        "untrained": untrained,
        "trained": trained,
        // The whole run's time, over every session of it, and this session's final scoring.
        "seconds": trained_seconds + scoring.elapsed().as_secs_f64(),
        "session_seconds": start.elapsed().as_secs_f64(),
        "run_dir": run_dir.display().to_string(),
        "best_epoch": best.header.position.best_epoch,
        "steps": best.header.position.step,
    });
    let path = paths.summary();
    superreg_geometry::io::atomic::write_atomic(&path, serde_json::to_string_pretty(&summary)?.as_bytes())
        .with_context(|| format!("{}: cannot write", path.display()))?;
    tracing::info!(
        "test split ({} pairs): success {:.1} % (untrained {:.1} %), mean RRE {:.2} deg (untrained {:.2}), mean RTE {:.4} (untrained {:.4})",
        trained.pairs,
        100.0 * trained.success_rate,
        100.0 * untrained.success_rate,
        trained.rre_mean,
        untrained.rre_mean,
        trained.rte_mean,
        untrained.rte_mean
    );
    println!("{}", path.display());
    Ok(())
}
