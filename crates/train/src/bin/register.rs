//! `register SRC TGT --checkpoint CKPT`: the transform taking SRC onto TGT, from any supported
//! point cloud formats. Prints the 4x4 matrix, the kept correspondences, their mean weight,
//! the predicted overlap and the timings (`--json` for one JSON object); `--out` writes the
//! aligned source as PLY, `--colored-ply` both clouds coloured, `--picture` a PNG rendering;
//! `--precision bf16` runs the matmuls in bf16.

use std::path::PathBuf;

use anyhow::{Result, bail};
use clap::Parser;
use superreg_geometry::io::atomic::write_atomic;
use superreg_geometry::io::{Format, ply, read_cloud};
use superreg_geometry::transform::Rigid;
use superreg_model::precision::Precision;
use superreg_model::{BACKEND, inference_device};
use superreg_train::checkpoint;
use superreg_train::pictures::{SOURCE_RGB, TARGET_RGB, colored_ply, pair_picture};
use superreg_train::register::{Refine, RegisterOptions, ScaleRule, register};

#[derive(Parser)]
#[command(about = "Register two point clouds with a trained checkpoint")]
struct Args {
    src: PathBuf,
    tgt: PathBuf,
    #[arg(long)]
    checkpoint: PathBuf,
    /// Format of both files when their extensions do not tell (ply, pcd, xyz, bin, npy, pth, off).
    #[arg(long)]
    format: Option<Format>,
    /// Resample both clouds on this voxel grid first (the checkpoint's training density is its
    /// config's first_subsampling_dl).
    #[arg(long)]
    voxel: Option<f64>,
    /// Refine the estimate: `icp` (point-to-plane, at two grid cells, then at a third of the
    /// grid within half a cell) or `none`; left out, the checkpoint config's `register.refine`.
    #[arg(long)]
    refine: Option<Refine>,
    /// Refuse clouds with more superpoints than this (memory grows with their square).
    #[arg(long, default_value_t = 5000)]
    max_superpoints: usize,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
    /// Write the source, moved onto the target, as a PLY file.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Write both clouds, aligned and coloured (source blue, target yellow), as one PLY file.
    #[arg(long)]
    colored_ply: Option<PathBuf>,
    /// Render a PNG: left, the clouds as given; right, after registration, with the kept
    /// correspondences' source superpoints coloured by weight (dark purple low, yellow the strongest).
    #[arg(long)]
    picture: Option<PathBuf>,
    /// How the pair is mapped to the checkpoint's scale: `checkpoint` (its own rule: grid cells
    /// from the clouds for an automatic-grid checkpoint, the training spacing for an
    /// object-scale one, as given for a metric one), `none` (as given), `extent` (the joint
    /// centroid and largest distance), `spacing` (the training spacing).
    #[arg(long, default_value = "checkpoint")]
    scale: ScaleChoice,
    /// Arithmetic of the matmuls: f32 (default), bf16 (with f32 accumulation; on the CPU where
    /// it has AVX-512 BF16, fast with AMX) or f16 (GPU backends).
    #[arg(long)]
    precision: Option<Precision>,
}

#[derive(Clone, Copy, PartialEq, clap::ValueEnum)]
enum ScaleChoice {
    Checkpoint,
    None,
    Extent,
    Spacing,
}

fn main() -> Result<()> {
    superreg_train::keep_freed_memory();
    superreg_train::logging::init();
    let args = Args::parse();
    let device = inference_device();
    let mut ck = checkpoint::load(&args.checkpoint, &device)?;
    if let Some(p) = args.precision {
        if !p.supported_on(&device) {
            bail!(
                "--precision {}: this build's `{BACKEND}` backend has no such arithmetic on this machine; use f32 (on the CPU, bf16 needs AVX-512 BF16; f16 runs on GPU backends)",
                p.name()
            );
        }
        ck.model = ck.model.with_precision(p);
        ck.config.model.precision = p;
    }
    let src = read_cloud(&args.src, args.format)?.finite_only();
    let tgt = read_cloud(&args.tgt, args.format)?.finite_only();
    let trained_on = ck.header.trained_on;
    let own = ScaleRule::for_checkpoint(&ck.config, trained_on.as_ref().map(|t| &t.scale));
    let scale = match (args.scale, own) {
        (ScaleChoice::Checkpoint, rule) => rule,
        (_, ScaleRule::Auto { .. }) => bail!(
            "--scale: this checkpoint measures clouds in grid cells taken from the clouds (first_subsampling_dl = \"auto\"); only `checkpoint` applies (--voxel sets the cell size)"
        ),
        (ScaleChoice::None, _) => ScaleRule::AsGiven,
        (ScaleChoice::Extent, _) => ScaleRule::Extent,
        (ScaleChoice::Spacing, _) => match trained_on.map(|t| t.scale) {
            Some(d) => ScaleRule::Spacing {
                spacing: d.spacing,
                points: d.points,
            },
            None => bail!(
                "--scale spacing: {} records no training spacing (written before it was recorded)",
                args.checkpoint.display()
            ),
        },
    };
    if scale != ScaleRule::AsGiven {
        tracing::info!(
            "the pair is mapped to the checkpoint's scale by the `{}` rule",
            scale.name()
        );
    }
    let opts = RegisterOptions {
        voxel: args.voxel,
        refine_icp: args.refine.unwrap_or(ck.config.register.refine) == Refine::Icp,
        max_superpoints: args.max_superpoints,
        scale,
        cube_search: trained_on.is_some_and(|t| t.cube_search),
    };
    let r = register(&ck.config, &ck.model, &device, &src.points, &tgt.points, &opts)?;
    for w in &r.warnings {
        tracing::warn!("{w}");
    }
    let pose = Rigid::from_rows4(&r.transform);
    let aligned = src.transformed(&pose);
    if let Some(path) = &args.out {
        ply::write(path, &aligned)?;
    }
    if let Some(path) = &args.colored_ply {
        let bytes = colored_ply(&[(&aligned.points, SOURCE_RGB), (&tgt.points, TARGET_RGB)]);
        write_atomic(path, &bytes)?;
    }
    if let Some(path) = &args.picture {
        let marks: Vec<([f32; 3], f32)> = r.kept_points.iter().map(|(p, w)| (pose.apply_f32(p), *w)).collect();
        let png = pair_picture(&src.points, &aligned.points, &tgt.points, &marks)
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        write_atomic(path, &png)?;
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
        return Ok(());
    }
    println!("transform (source into target):");
    for row in &r.transform {
        println!("  {:>12.6} {:>12.6} {:>12.6} {:>12.6}", row[0], row[1], row[2], row[3]);
    }
    println!(
        "superpoints {} / {}, correspondences kept {}, mean weight {:.4}, predicted overlap {:.1} % / {:.1} %",
        r.superpoints[0],
        r.superpoints[1],
        r.correspondences,
        r.mean_weight,
        100.0 * r.predicted_overlap[0],
        100.0 * r.predicted_overlap[1]
    );
    if let Some(f) = r.icp_fitness {
        println!("ICP fitness {f:.3}");
    }
    let t = &r.times;
    println!(
        "time (s): preprocessing {:.3}, backbone {:.3}, transformer {:.3}, matching {:.3}, solve {:.3}, refine {:.3}",
        t.preprocess, t.backbone, t.transformer, t.matching, t.solve, t.refine
    );
    for path in [&args.out, &args.colored_ply, &args.picture].into_iter().flatten() {
        println!("{}", path.display());
    }
    Ok(())
}
