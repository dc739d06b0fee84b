//! `train CONFIG [--resume RUN_DIR] [--out RUN_DIR] [--set key=value ...]`: trains the
//! config's model, then scores the untrained initialisation and the best checkpoint on the
//! test split and writes `summary.json` in the run folder (its path is the last line printed).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Parser;
use serde_json::json;
use superreg_model::inference_device;
use superreg_train::checkpoint;
use superreg_train::config::Config;
use superreg_train::trainer::{RunPaths, train, validate};

#[derive(Parser)]
#[command(about = "Train a registration model from a TOML config")]
struct Args {
    /// The config (e.g. configs/demo.toml).
    config: PathBuf,
    /// Continue the run in this folder from its `last.ckpt`.
    #[arg(long)]
    resume: Option<PathBuf>,
    /// Run folder (default: the resumed folder, else runs/<config name>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Override a config value, e.g. `--set training.epochs=3` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
}

fn main() -> Result<()> {
    superreg_train::keep_freed_memory();
    superreg_train::logging::init();
    let args = Args::parse();
    let start = Instant::now();
    let cfg = Config::load_with(&args.config, &args.sets)?;
    let stem = args
        .config
        .file_stem()
        .map_or("run".into(), |s| s.to_string_lossy().into_owned());
    let run_dir = args
        .out
        .clone()
        .or_else(|| args.resume.clone())
        .unwrap_or_else(|| PathBuf::from("runs").join(stem));
    let resume = args.resume.as_ref().map(|d| RunPaths { dir: d.clone() }.last());
    train(&cfg, &run_dir, resume.as_deref())?;
    let paths = RunPaths { dir: run_dir.clone() };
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
    let summary = json!({
        "untrained": untrained,
        "trained": trained,
        "seconds": start.elapsed().as_secs_f64(),
        "run_dir": run_dir.display().to_string(),
        "best_epoch": best.header.position.best_epoch,
        "steps": best.header.position.step,
    });
    let path = run_dir.join("summary.json");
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
