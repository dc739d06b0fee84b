//! `inspect PATH...`: for each point cloud file (a folder: every cloud file under it) the
//! format, size, attributes, extent, centroid, density and a resampling hint; for a checkpoint,
//! where its run stood, what it was trained on, its validation and its config. A file that
//! cannot be read is reported and the others still are; the exit status is then 1.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Result, bail};
use clap::Parser;
use serde_json::json;
use superreg_cli::inspect::{Density, expand, inspect, inspect_checkpoint, is_checkpoint, render, render_checkpoint};
use superreg_geometry::io::Format;
use superreg_train::config::Config;

#[derive(Parser)]
#[command(
    name = "inspect",
    about = "Report point cloud files' format, size, extent and density, and checkpoints' runs",
    version = superreg_cli::VERSION
)]
struct Args {
    /// Point cloud files (ply, pcd, xyz/csv/txt, bin, npy, pth, off), checkpoints (.ckpt), or
    /// folders of them (searched recursively).
    #[arg(required = true, value_name = "PATH")]
    paths: Vec<PathBuf>,
    /// Override the format implied by the extension.
    #[arg(long)]
    format: Option<Format>,
    /// A config whose density (`preprocessing.first_subsampling_dl`, or its automatic grid)
    /// the hint aims at.
    #[arg(long, value_name = "CONFIG")]
    config: Option<PathBuf>,
    /// Print a JSON array, one object per file (`{"path", "error"}` for one that failed).
    #[arg(long)]
    json: bool,
}

fn main() -> ExitCode {
    superreg_cli::main(run)
}

fn run() -> Result<()> {
    let args = Args::parse();
    let density = match &args.config {
        Some(p) => Some(Density::of(&Config::load(p)?)),
        None => None,
    };
    let files = expand(&args.paths).map_err(anyhow::Error::msg)?;
    let mut reports = Vec::new();
    let mut failed = 0;
    for f in &files {
        let result = if is_checkpoint(f) && args.format.is_none() {
            inspect_checkpoint(f).map(|c| (serde_json::to_value(&c).expect("serialisable"), render_checkpoint(&c)))
        } else {
            inspect(f, args.format, density).map(|r| (serde_json::to_value(&r).expect("serialisable"), render(&r)))
        };
        match result {
            Ok((value, text)) => {
                if !args.json {
                    print!("{text}");
                }
                reports.push(value);
            }
            Err(e) => {
                failed += 1;
                let message = superreg_cli::message(&e);
                eprintln!("error: {message}");
                reports.push(json!({"path": f.display().to_string(), "error": message}));
            }
        }
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&reports)?);
    }
    if failed > 0 {
        bail!("{failed} of {} files could not be read", files.len());
    }
    Ok(())
}
