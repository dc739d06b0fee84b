//! `register SRC TGT --checkpoint CKPT`: the transform taking SRC onto TGT, from any supported
//! point cloud formats. Prints the 4x4 matrix, a confidence (and plainly when the result is
//! likely wrong), the figures behind it and the timings (`--json` for one JSON object); `--out`
//! writes the aligned source, `--colored-ply` both clouds coloured, `--picture` a PNG
//! rendering. `--set`, `--matcher`, `--filter`, `--precision` change the inference settings of
//! the checkpoint's config, not its model.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result, bail};
use clap::Parser;
use superreg_cli::{count, positive};
use superreg_geometry::io::atomic::{check_can_write, write_atomic};
use superreg_geometry::io::{Format, check_writable, read_cloud, write_cloud};
use superreg_geometry::transform::Rigid;
use superreg_kernels::precision::Precision;
use superreg_model::inference_device;
use superreg_pipeline::frame::ScaleRule;
use superreg_pipeline::pictures::{SOURCE_RGB, TARGET_RGB, colored_pair, pair_picture};
use superreg_pipeline::register::{RegisterOptions, register};
use superreg_train::checkpoint;
use superreg_train::config::flags::{FILTERS, MATCHERS, check_precision, flag_sets};
use superreg_train::config::{Config, Refine};

#[derive(Parser)]
#[command(
    name = "register",
    about = "Register two point clouds with a trained checkpoint", version = superreg_cli::VERSION)]
struct Args {
    /// The cloud to move (PLY, PCD, XYZ / CSV / TXT, KITTI .bin, NPY, .pth, OFF).
    #[arg(value_name = "SRC")]
    src: PathBuf,
    /// The cloud to move it onto (the same formats).
    #[arg(value_name = "TGT")]
    tgt: PathBuf,
    /// A checkpoint written by `train` (a run folder's best.ckpt or last.ckpt).
    #[arg(long, value_name = "CKPT")]
    checkpoint: PathBuf,
    /// Format of both files when their extensions do not tell (ply, pcd, xyz, bin, npy, pth, off).
    #[arg(long)]
    format: Option<Format>,
    /// Resample both clouds on this voxel grid first, in input units (with an automatic-grid
    /// checkpoint: the size of one grid cell instead of the one taken from the clouds).
    #[arg(long, value_name = "SIZE", value_parser = positive, allow_hyphen_values = true)]
    voxel: Option<f64>,
    /// Refine the estimate: `icp` (point-to-plane, within --icp-threshold, then within a quarter
    /// of it on finer samples) or `none`; left out, the checkpoint config's `register.refine`.
    #[arg(long)]
    refine: Option<Refine>,
    /// ICP's first-stage correspondence distance, in input units (default: two grid cells).
    #[arg(long, value_name = "DISTANCE", value_parser = positive, allow_hyphen_values = true)]
    icp_threshold: Option<f64>,
    /// ICP's iterations at most, for each of its two stages.
    #[arg(long, value_name = "N", default_value_t = superreg_pipeline::refine::ICP_ITERATIONS, value_parser = count)]
    icp_iterations: usize,
    /// A first guess of the transform, source into target: a text file of a 4x4 matrix (16
    /// numbers, row by row). The source is moved by it first; the result includes it.
    #[arg(long, value_name = "FILE")]
    init: Option<PathBuf>,
    /// Refuse clouds with more superpoints than this (memory grows with their square).
    #[arg(long, value_name = "N", default_value = "5000", value_parser = count)]
    max_superpoints: usize,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
    /// Write the source, moved onto the target, in the format the extension names (.ply,
    /// .pcd, .xyz / .txt / .csv), with the input's attributes.
    #[arg(long, value_name = "FILE")]
    out: Option<PathBuf>,
    /// Write both clouds, aligned and coloured (source blue, target yellow), as one PLY file
    /// (its colours are read by every 3D viewer).
    #[arg(long, value_name = "FILE.ply")]
    colored_ply: Option<PathBuf>,
    /// Render a PNG: left, the clouds as given; right, after registration, with the kept
    /// correspondences' source superpoints coloured by weight.
    #[arg(long, value_name = "FILE.png")]
    picture: Option<PathBuf>,
    /// How the pair is mapped to the checkpoint's scale: `checkpoint` (its own rule: grid cells
    /// from the clouds for an automatic-grid checkpoint, the training spacing for an
    /// object-scale one, as given for a metric one), `none` (as given), `extent` (the joint
    /// centroid and largest distance), `spacing` (the training spacing).
    #[arg(long, default_value = "checkpoint")]
    scale: ScaleChoice,
    /// Correspondence matcher (the config's `matcher.kind`); Sinkhorn only for a checkpoint
    /// trained with it.
    #[arg(long, value_parser = MATCHERS)]
    matcher: Option<String>,
    /// Outlier filter before the pose (the config's `matcher.filter`).
    #[arg(long, value_parser = FILTERS)]
    filter: Option<String>,
    /// Arithmetic of the matmuls: f32 (default), bf16 (with f32 accumulation; on the CPU where
    /// it has AVX-512 BF16, fast with AMX) or f16 (GPU backends).
    #[arg(long)]
    precision: Option<Precision>,
    /// Override an inference setting of the checkpoint's config, e.g.
    /// `--set matcher.top_k_fraction=0.3` (repeatable; the model and preprocessing stay the
    /// checkpoint's).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
}

#[derive(Clone, Copy, PartialEq, clap::ValueEnum)]
enum ScaleChoice {
    Checkpoint,
    None,
    Extent,
    Spacing,
}

/// A 4x4 rigid transform from a text file: 16 numbers, row by row, the last row 0 0 0 1
/// (`#` starts a comment), or the JSON `register --json` prints (its `transform`).
fn read_init(path: &Path) -> Result<Rigid> {
    let text = std::fs::read_to_string(path).with_context(|| format!("--init {}: cannot read", path.display()))?;
    let v: Vec<f64> = if text.trim_start().starts_with('{') {
        let json: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("--init {}: starts like JSON but is not valid JSON", path.display()))?;
        json.get("transform")
            .and_then(|t| t.as_array())
            .map(|rows| {
                rows.iter()
                    .flat_map(|r| r.as_array().cloned().unwrap_or_default())
                    .map(|x| x.as_f64().unwrap_or(f64::NAN))
                    .collect()
            })
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "--init {}: a JSON file needs a `transform` of 4 rows (as `register --json` writes)",
                    path.display()
                )
            })?
    } else {
        text.lines()
            .flat_map(|l| {
                l.split('#')
                    .next()
                    .unwrap_or("")
                    .split(|c: char| c.is_whitespace() || c == ',')
            })
            .filter(|t| !t.is_empty())
            .map(|t| {
                t.parse::<f64>()
                    .map_err(|_| anyhow::anyhow!("--init {}: `{t}` is not a number", path.display()))
            })
            .collect::<Result<_>>()?
    };
    if v.len() != 16 || v.iter().any(|x| !x.is_finite()) {
        bail!(
            "--init {}: expected a 4x4 matrix (16 finite numbers, row by row), found {} numbers",
            path.display(),
            v.len()
        );
    }
    let rows: [[f64; 4]; 4] = std::array::from_fn(|i| std::array::from_fn(|k| v[4 * i + k]));
    let r = nalgebra::Matrix3::from_fn(|i, k| rows[i][k]);
    let off = (r.transpose() * r - nalgebra::Matrix3::identity()).abs().max();
    if off > 1e-3 || (r.determinant() - 1.0).abs() > 1e-3 || rows[3] != [0.0, 0.0, 0.0, 1.0] {
        bail!(
            "--init {}: not a rigid transform (the 3x3 block must be a rotation, the last row 0 0 0 1)",
            path.display()
        );
    }
    Ok(Rigid::from_rows4(&rows))
}

/// The cloud's finite points, with a warning naming the file when some were not.
fn finite(cloud: superreg_geometry::PointCloud, path: &Path) -> superreg_geometry::PointCloud {
    let bad = cloud.non_finite();
    if bad > 0 {
        tracing::warn!(
            "{}: {bad} of {} points have a NaN or infinite coordinate and are left out",
            path.display(),
            cloud.len()
        );
    }
    cloud.finite_only()
}

/// Refuses an output whose name promises what is not written, before any work is done.
fn check_extension(path: &Path, flag: &str, allowed: &[&str]) -> Result<()> {
    let ext = path.extension().map(|e| e.to_string_lossy().to_lowercase());
    if !ext.as_deref().is_some_and(|e| allowed.contains(&e)) {
        bail!(
            "{flag} {}: writes {}; name the file with that extension",
            path.display(),
            allowed.iter().map(|e| format!(".{e}")).collect::<Vec<_>>().join(" / ")
        );
    }
    Ok(())
}

fn main() -> ExitCode {
    superreg_cli::main(run)
}

fn run() -> Result<()> {
    let args = Args::parse();
    if let Some(p) = &args.picture {
        check_extension(p, "--picture", &["png"])?;
        check_can_write(p).context("--picture")?;
    }
    if let Some(p) = &args.colored_ply {
        check_extension(p, "--colored-ply", &["ply"])?;
        check_can_write(p).context("--colored-ply")?;
    }
    if let Some(p) = &args.out {
        check_writable(p).context("--out")?;
    }
    let init = args.init.as_deref().map(read_init).transpose()?;
    let device = inference_device();
    check_precision(args.precision, &device)?;
    let mut ck = checkpoint::load(&args.checkpoint, &device)?;
    checkpoint::warn_without_calibration(&ck, &args.checkpoint);
    let mut sets = flag_sets(args.matcher.as_deref(), args.filter.as_deref(), args.precision);
    sets.extend(args.sets.iter().cloned());
    if !sets.is_empty() {
        let given = Config::parse_with(&ck.config.to_toml(), &sets).context("invalid --set value")?;
        ck.apply_settings(&given)?;
    }
    let src = finite(read_cloud(&args.src, args.format)?, &args.src);
    let tgt = finite(read_cloud(&args.tgt, args.format)?, &args.tgt);
    let trained_on = ck.header.trained_on;
    let own = ck.config.scale_rule(trained_on.as_ref().map(|t| &t.scale));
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
        refine: args.refine.unwrap_or(ck.config.register.refine),
        icp_threshold: args.icp_threshold,
        icp_iterations: args.icp_iterations,
        init,
        max_superpoints: args.max_superpoints,
        scale,
        ..ck.register_options()
    };
    let r = register(
        &ck.config.model_grid(),
        &ck.model,
        &device,
        &src.points,
        &tgt.points,
        &opts,
    )?;
    for w in &r.warnings {
        tracing::warn!("{w}");
    }
    let pose = Rigid::from_rows4(&r.transform);
    let aligned = src.transformed(&pose);
    let e = &r.evidence;
    // The result first: a file that cannot be written must not cost the user the transform.
    if args.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        print_text(&r);
    }
    let mut failed = Vec::new();
    let mut written = Vec::new();
    let mut write = |path: &Path, what: &dyn Fn() -> Result<()>| match what() {
        Ok(()) => written.push(path.display().to_string()),
        Err(e) => failed.push(format!("{e:#}")),
    };
    if let Some(path) = &args.out {
        write(path, &|| Ok(write_cloud(path, &aligned)?));
    }
    if let Some(path) = &args.colored_ply {
        write(path, &|| {
            Ok(write_cloud(
                path,
                &colored_pair(&[(&aligned.points, SOURCE_RGB), (&tgt.points, TARGET_RGB)]),
            )?)
        });
    }
    if let Some(path) = &args.picture {
        let figures = format!(
            "confidence {:.2}: {:.0} % of {} matches agree, {:.0} % of the source on the target",
            r.confidence,
            100.0 * e.agreement,
            r.correspondences,
            100.0 * e.inlier_ratio
        );
        let marks: Vec<([f32; 3], f32)> = r.kept_points.iter().map(|(p, w)| (pose.apply_f32(p), *w)).collect();
        write(path, &|| {
            let png = pair_picture(
                &src.points,
                &aligned.points,
                &tgt.points,
                &marks,
                &figures,
                r.likely_wrong,
            )
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
            Ok(write_atomic(path, &png)?)
        });
    }
    if !args.json {
        for path in &written {
            println!("{path}");
        }
    }
    if !failed.is_empty() {
        bail!("the result above was printed, but {}", failed.join("; "));
    }
    Ok(())
}

fn print_text(r: &superreg_pipeline::register::Registration) {
    let e = &r.evidence;
    println!("transform (source into target):");
    for row in &r.transform {
        println!("  {:>12.6} {:>12.6} {:>12.6} {:>12.6}", row[0], row[1], row[2], row[3]);
    }
    println!(
        "confidence {:.2}{}: {:.0} % of the {} strongest matches agree with it, {:.0} % of the source lies on the target within a grid cell (RMS {:.4})",
        r.confidence,
        if r.likely_wrong { " -- LIKELY WRONG" } else { "" },
        100.0 * e.agreement,
        r.correspondences,
        100.0 * e.inlier_ratio,
        e.residual
    );
    println!(
        "superpoints {} / {}, correspondences kept {} ({} within the RANSAC threshold), predicted overlap {:.1} % / {:.1} %",
        r.superpoints[0],
        r.superpoints[1],
        r.correspondences,
        e.agreeing,
        100.0 * r.predicted_overlap[0],
        100.0 * r.predicted_overlap[1]
    );
    if let Some(f) = r.icp_fitness {
        println!("ICP fitness {f:.3} (the share of the source within ICP's last correspondence distance)");
    }
    let t = &r.times;
    println!(
        "time (s): preprocessing {:.3}, backbone {:.3}, transformer {:.3}, matching {:.3}, solve {:.3}, refine {:.3}",
        t.preprocess, t.backbone, t.transformer, t.matching, t.solve, t.refine
    );
}
