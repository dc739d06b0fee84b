//! `map DIR --checkpoint CKPT [--out OUT]`: one aligned cloud from a folder of scans. Every
//! candidate pair is registered as `register` does; the confident ones go into a pose graph
//! that prunes the wrong loop closures. Writes `poses.json`, `trajectory.log`, `map.ply`,
//! `map.png` and `edges.csv` into OUT (default: `DIR-map` beside DIR) and prints the edge table.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result, bail};
use clap::Parser;
use superreg_cli::{count, positive};
use superreg_model::inference_device;
use superreg_pipeline::map::outputs::{OutputOptions, check_output_folder, write_outputs};
use superreg_pipeline::map::{Candidates, EdgeStatus, MapOptions, MapResult, build_map, read_scans};
use superreg_pipeline::register::RegisterOptions;
use superreg_train::checkpoint;
use superreg_train::config::{Config, Refine};

#[derive(Parser)]
#[command(
    name = "map",
    about = "Map a folder of scans into one cloud with a trained checkpoint", version = superreg_cli::VERSION)]
struct Args {
    /// The folder of scans (every cloud file under it: PLY, PCD, XYZ / CSV / TXT, KITTI .bin,
    /// NPY, .pth, OFF, and 16-bit depth PNGs beside their `intrinsic.json` or
    /// `camera_intrinsic.json`).
    #[arg(value_name = "DIR")]
    dir: PathBuf,
    /// A checkpoint written by `train` (for your own scans: `train configs/scans.toml`).
    #[arg(long, value_name = "CKPT")]
    checkpoint: PathBuf,
    /// The output folder (default: DIR-map beside DIR); not inside DIR.
    #[arg(long, value_name = "OUT")]
    out: Option<PathBuf>,
    /// The scans are an ordered sequence (file order): neighbours are odometry edges, and past
    /// --all-pairs-up-to scans only pairs within --window of each other are registered.
    #[arg(long)]
    sequential: bool,
    /// With --sequential on a long folder: the furthest apart two registered scans are.
    #[arg(long, value_name = "N", default_value = "5", value_parser = count)]
    window: usize,
    /// Register every pair of scans up to this many; past it, a folder that is no --sequential
    /// one pairs each scan with its --partners best partners by the network's overlap score.
    #[arg(long, value_name = "N", default_value = "40", value_parser = count)]
    all_pairs_up_to: usize,
    /// Past --all-pairs-up-to (without --sequential): each scan's partners, the scans the
    /// network scores as overlapping it most.
    #[arg(long, value_name = "K", default_value = "5", value_parser = count)]
    partners: usize,
    /// A loop closure further than this from the map is pruned, in input units (default: 5 %
    /// of the scans' radius).
    #[arg(long, value_name = "DISTANCE", value_parser = positive, allow_hyphen_values = true)]
    prune_distance: Option<f64>,
    /// Resample the scans on this grid before registering, as `register --voxel`.
    #[arg(long, value_name = "SIZE", value_parser = positive, allow_hyphen_values = true)]
    voxel: Option<f64>,
    /// The merged cloud's voxel size (default: the first scan's median spacing).
    #[arg(long, value_name = "SIZE", value_parser = positive, allow_hyphen_values = true)]
    map_voxel: Option<f64>,
    /// Colour each scan's points in map.ply by its own colour.
    #[arg(long)]
    colors: bool,
    /// Refine each pair: `icp` or `none`; left out, the checkpoint config's `register.refine`.
    #[arg(long)]
    refine: Option<Refine>,
    /// Override an inference setting of the checkpoint's config (repeatable), as `register --set`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    /// Print the result (poses.json's content) as JSON instead of the table.
    #[arg(long)]
    json: bool,
}

/// OUT: the given one, or DIR-map beside DIR; refused inside DIR.
fn output_folder(args: &Args) -> Result<PathBuf> {
    if !args.dir.is_dir() {
        bail!("{}: not a folder of scans", args.dir.display());
    }
    let out = match &args.out {
        Some(o) => o.clone(),
        None => {
            let name = args
                .dir
                .file_name()
                .map_or("scans".into(), |n| n.to_string_lossy().to_string());
            args.dir.with_file_name(format!("{name}-map"))
        }
    };
    check_output_folder(&args.dir, &out).context("--out")?;
    Ok(out)
}

fn print_table(map: &MapResult) {
    println!(
        "{:>4} {:>4}  {:<12} {:>10} {:>7} {:>9} {:>11}  pair",
        "from", "to", "status", "confidence", "line", "resid deg", "resid dist"
    );
    for e in &map.edges {
        let f = |v: Option<f64>, p: usize| v.map_or("-".to_string(), |v| format!("{v:.p$}"));
        let status = serde_json::to_value(e.status).expect("a unit enum");
        println!(
            "{:>4} {:>4}  {:<12} {:>10} {:>7} {:>9} {:>11}  {} -> {}{}",
            e.from,
            e.to,
            status.as_str().unwrap_or(""),
            f(e.confidence, 3),
            f(e.line, 3),
            f(e.residual_deg, 2),
            f(e.residual_translation, 4),
            map.scans[e.from].file,
            map.scans[e.to].file,
            if e.odometry { " (odometry)" } else { "" }
        );
    }
    let count = |s: EdgeStatus| map.edges.iter().filter(|e| e.status == s).count();
    println!(
        "{} scans, {} pairs: {} kept, {} pruned as disagreeing with the map, {} failed; {} group{} ({:.1} s)",
        map.scans.len(),
        map.edges.len(),
        count(EdgeStatus::Kept),
        count(EdgeStatus::Pruned),
        count(EdgeStatus::Failed),
        map.groups,
        if map.groups == 1 { "" } else { "s" },
        map.seconds
    );
}

fn main() -> ExitCode {
    superreg_cli::main(run)
}

fn run() -> Result<()> {
    let args = Args::parse();
    let out = output_folder(&args)?;
    let (scans, warnings) = read_scans(&args.dir)?;
    for w in &warnings {
        tracing::warn!("{w}");
    }
    let device = inference_device();
    let mut ck = checkpoint::load(&args.checkpoint, &device)?;
    checkpoint::warn_without_calibration(&ck, &args.checkpoint);
    if !args.sets.is_empty() {
        let given = Config::parse_with(&ck.config.to_toml(), &args.sets).context("invalid --set value")?;
        ck.apply_settings(&given)?;
    }
    let opts = MapOptions {
        register: RegisterOptions {
            voxel: args.voxel,
            refine: args.refine.unwrap_or(ck.config.register.refine),
            ..ck.register_options()
        },
        candidates: Candidates {
            sequential: args.sequential,
            all_pairs_up_to: args.all_pairs_up_to,
            window: args.window,
            partners: args.partners,
        },
        prune_distance: args.prune_distance,
    };
    let named: Vec<(&str, &[[f32; 3]])> = scans.iter().map(|(n, c)| (n.as_str(), &c.points[..])).collect();
    let map = build_map(&ck.config.model_grid(), &ck.model, &device, &named, &opts)?;
    for e in map.edges.iter().filter_map(|e| e.error.as_deref()) {
        tracing::warn!("{e}");
    }
    if !map.isolated.is_empty() {
        tracing::warn!(
            "{} scan(s) join no other by a kept registration, each mapped on its own: {}",
            map.isolated.len(),
            map.isolated.join(", ")
        );
    }
    if map.groups > 1 {
        tracing::warn!(
            "the folder falls apart into {} groups that no kept pair joins; each is mapped in its own frame (poses.json names each scan's group)",
            map.groups
        );
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&map)?);
    } else {
        print_table(&map);
    }
    let clouds: Vec<&superreg_geometry::PointCloud> = scans.iter().map(|(_, c)| c).collect();
    let written = write_outputs(
        &out,
        &map,
        &clouds,
        &OutputOptions {
            voxel: args.map_voxel,
            colors: args.colors,
        },
    )?;
    if !args.json {
        for p in written {
            println!("{}", p.display());
        }
    }
    Ok(())
}
