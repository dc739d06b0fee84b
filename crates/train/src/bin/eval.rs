//! `eval --protocol 3dmatch --benchmark DIR --estimates DIR [--json FILE]`: registration
//! recall, RRE and RTE of estimates in the benchmark's own `est.log` format.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Parser, ValueEnum};
use superreg_geometry::io::atomic::write_atomic;
use superreg_train::protocol_eval::{Report, evaluate_3dmatch, render};

#[derive(Clone, Copy, ValueEnum)]
enum Protocol {
    /// 3DMatch / 3DLoMatch: recall from gt.info (p <= 0.04), pairs with j - i > 1.
    #[value(name = "3dmatch", alias = "3dlomatch")]
    ThreeDMatch,
}

#[derive(Parser)]
#[command(about = "Evaluate registration estimates with a benchmark's protocol")]
struct Args {
    /// Evaluation protocol of the benchmark.
    #[arg(long, value_enum)]
    protocol: Protocol,
    /// Benchmark folder: one folder per scene with gt.log and gt.info.
    #[arg(long)]
    benchmark: PathBuf,
    /// Estimates folder: `<scene>/est.log` for each scene of the benchmark.
    #[arg(long)]
    estimates: PathBuf,
    /// Also write the results as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
}

fn main() -> Result<()> {
    superreg_train::logging::init();
    let args = Args::parse();
    let summary = match args.protocol {
        Protocol::ThreeDMatch => evaluate_3dmatch(&args.benchmark, &args.estimates)?,
    };
    let report = Report::from(&summary);
    print!("{}", render(&report));
    if let Some(path) = &args.json {
        write_atomic(path, serde_json::to_string_pretty(&report)?.as_bytes())?;
        tracing::info!("wrote {}", path.display());
    }
    Ok(())
}
