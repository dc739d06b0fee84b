//! `inspect FILE...`: format, size, extent, centroid, density and a resampling hint.

use std::path::PathBuf;

use anyhow::Result;
use clap::Parser;
use superreg_geometry::io::Format;
use superreg_train::config::Config;
use superreg_train::inspect::{Density, inspect, render};

#[derive(Parser)]
#[command(about = "Report a point cloud file's format, size, extent and density")]
struct Args {
    /// Point cloud files (ply, pcd, xyz/csv/txt, bin, npy, pth, off).
    #[arg(required = true)]
    files: Vec<PathBuf>,
    /// Override the format implied by the extension.
    #[arg(long)]
    format: Option<Format>,
    /// A config whose density (`preprocessing.first_subsampling_dl`, or its automatic grid)
    /// the hint aims at.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Print a JSON array, one object per file.
    #[arg(long)]
    json: bool,
}

fn main() -> Result<()> {
    superreg_train::keep_freed_memory();
    superreg_train::logging::init();
    let args = Args::parse();
    let density = match &args.config {
        Some(p) => Some(Density::of(&Config::load(p)?)),
        None => None,
    };
    let mut reports = Vec::new();
    for f in &args.files {
        let r = inspect(f, args.format, density)?;
        if !args.json {
            print!("{}", render(&r));
        }
        reports.push(r);
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&reports)?);
    }
    Ok(())
}
