//! What `inspect` reports about a point cloud file: format, size, extent, density, and the
//! voxel size that brings it to a config's density.

use std::path::Path;

use serde::Serialize;
use superreg_geometry::io::{self, Format};
use superreg_geometry::neighbors::median_spacing;
use superreg_geometry::scale::auto_voxel;
use superreg_geometry::voxel::voxel_subsample;
use superreg_pipeline::density::density_hint;

/// Spacing is measured on at most this many evenly strided points.
const SPACING_SAMPLES: usize = 50_000;

#[derive(Debug, Clone, Serialize)]
pub struct Inspection {
    pub path: String,
    pub format: String,
    pub points: usize,
    pub non_finite: usize,
    pub has_normals: bool,
    pub has_intensity: bool,
    pub has_colors: bool,
    /// Size of the bounding box of the finite points (zeros when there are none).
    pub extent: [f64; 3],
    pub centroid: Option<[f64; 3]>,
    /// Median distance to the nearest other point.
    pub spacing: Option<f64>,
    /// Voxel size to resample at for the chosen config (`None` when no config was given, the
    /// cloud is not denser than it, or its grid is automatic).
    pub suggested_voxel: Option<f64>,
    /// With a config whose grid is `"auto"`: the grid this cloud alone would get (input units).
    pub auto_grid: Option<f64>,
    pub hint: Option<String>,
}

/// The density a config asks for: a fixed grid (model units = the file's units), the
/// automatic grid with its voxels a cloud, or an object-scale config, whose clouds `register`
/// rescales to the training spacing (its grid is in units of the unit sphere, not the file's).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Density {
    Grid(f64),
    Auto(usize),
    Object,
}

impl Density {
    pub fn of(cfg: &superreg_train::config::Config) -> Density {
        match cfg.preprocessing.auto_points() {
            Some(n) => Density::Auto(n),
            None if cfg.object_scale() => Density::Object,
            None => Density::Grid(cfg.preprocessing.grid()),
        }
    }
}

pub fn inspect(path: &Path, format: Option<Format>, density: Option<Density>) -> anyhow::Result<Inspection> {
    let format = io::resolve_format(path, format)?;
    let cloud = io::read_cloud(path, Some(format))?;
    let finite = cloud.finite_only();
    let spacing = median_spacing(&finite.points, SPACING_SAMPLES);
    let mut auto_grid = None;
    let (suggested_voxel, hint) = match (spacing, density) {
        (Some(s), Some(Density::Grid(dl))) => {
            let kept = voxel_subsample(&finite.points, dl as f32).len() as f64 / finite.len() as f64;
            let (v, h) = density_hint(s, kept, dl, 1.0);
            (v, Some(h))
        }
        (Some(_), Some(Density::Auto(n))) => {
            auto_grid = auto_voxel(&finite.points, n);
            let h = auto_grid
                .map(|g| format!("the config's automatic grid: {g:.5} (about {n} voxels); no resampling needed"));
            (None, h)
        }
        (Some(_), Some(Density::Object)) => (
            None,
            Some(
                "an object-scale config: `register` rescales each cloud to the checkpoint's training spacing; no resampling needed"
                    .to_string(),
            ),
        ),
        _ => (None, None),
    };
    Ok(Inspection {
        path: path.display().to_string(),
        format: format.name().to_string(),
        points: cloud.len(),
        non_finite: cloud.non_finite(),
        has_normals: cloud.normals.is_some(),
        has_intensity: cloud.intensity.is_some(),
        has_colors: cloud.colors.is_some(),
        extent: cloud.bounds().map_or([0.0; 3], |b| b.extent()),
        centroid: cloud.centroid(),
        spacing,
        suggested_voxel,
        auto_grid,
        hint,
    })
}

/// The files `inspect` looks at for its arguments: a file as given, a folder by every cloud
/// file and checkpoint under it (recursively, sorted; other files are left out).
pub fn expand(paths: &[std::path::PathBuf]) -> Result<Vec<std::path::PathBuf>, String> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut under = Vec::new();
            let repeats = superreg_data::scans::files_under(p, &mut under)?;
            if repeats > 0 {
                eprintln!(
                    "note: {}: {repeats} folders or files reached again through links, listed once",
                    p.display()
                );
            }
            let before = out.len();
            out.extend(
                under
                    .into_iter()
                    .filter(|f| Format::from_path(f).is_some() || is_checkpoint(f)),
            );
            if out.len() == before {
                return Err(format!(
                    "{}: a folder with no point cloud file or checkpoint in it",
                    p.display()
                ));
            }
        } else {
            out.push(p.clone());
        }
    }
    Ok(out)
}

/// A `.ckpt` file (or any file that starts with the checkpoint magic).
pub fn is_checkpoint(path: &Path) -> bool {
    path.extension().is_some_and(|e| e.eq_ignore_ascii_case("ckpt"))
}

/// What a checkpoint holds: where its run stood, what it was trained on, its best validation,
/// its config.
#[derive(Debug, Clone, Serialize)]
pub struct CheckpointInspection {
    pub path: String,
    pub format: &'static str,
    pub header: superreg_train::checkpoint::Header,
    /// The last validation line of the run's `metrics.jsonl` beside it, if there is one.
    pub last_validation: Option<serde_json::Value>,
    pub has_optimizer: bool,
}

pub fn inspect_checkpoint(path: &Path) -> anyhow::Result<CheckpointInspection> {
    let (header, _, has_optimizer) = superreg_train::checkpoint::read_header(path)?;
    let metrics = path.with_file_name("metrics.jsonl");
    let last_validation = std::fs::read_to_string(&metrics).ok().and_then(|t| {
        t.lines()
            .rev()
            .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
            .find(|v| v.get("val").is_some())
    });
    Ok(CheckpointInspection {
        path: path.display().to_string(),
        format: "checkpoint",
        header,
        last_validation,
        has_optimizer,
    })
}

pub fn render_checkpoint(c: &CheckpointInspection) -> String {
    let h = &c.header;
    let p = &h.position;
    let mut s = format!(
        "{}
",
        c.path
    );
    s += &format!(
        "  checkpoint  format {}, superreg {} ({}), backend {}
",
        h.format_version, h.package_version, h.commit, h.backend
    );
    s += &format!(
        "  dataset     {}
",
        h.dataset
    );
    s += &format!(
        "  position    step {}, epoch {} (+{} batches), {:.0} s of training{}
",
        p.step,
        p.epoch,
        p.batch_in_epoch,
        p.seconds,
        if c.has_optimizer {
            ", resumable"
        } else {
            ", inference only"
        }
    );
    match (p.best_success, p.best_epoch) {
        (Some(b), Some(e)) => {
            let network = p.best_network_success.map_or(String::new(), |n| {
                format!(" (the network's own {:.1} %: the weight of its vote)", 100.0 * n)
            });
            s += &format!(
                "  best        validation success {:.1} % at epoch {e}{network}
",
                100.0 * b
            )
        }
        _ => {
            s += "  best        not validated yet
"
        }
    }
    s += &match &h.calibration {
        Some(cal) => format!(
            "  confidence  its own fit on {}: weights {:.2} (agreement), {:.2} (surface share), {:.2} (residual in cells), bias {:.2}; likely wrong below {:.3}\n",
            cal.fit_on, cal.weights[0], cal.weights[1], cal.weights[2], cal.bias, cal.likely_wrong_below
        ),
        None => "  confidence  the global fit (no fit of its own)\n".to_string(),
    };
    if let Some(v) = c.last_validation.as_ref().and_then(|l| l.get("val")) {
        let f = |k: &str| v.get(k).and_then(|x| x.as_f64()).unwrap_or(f64::NAN);
        s += &format!(
            "  last val    success {:.1} %, RRE {:.2} deg, RTE {:.4} (metrics.jsonl)
",
            100.0 * f("success_rate"),
            f("rre_mean"),
            f("rte_mean")
        );
    }
    if let Some(t) = &h.trained_on {
        s += &format!(
            "  trained on  {} level-0 points a cloud, spacing {:.4} model units{}{}
",
            t.scale.points,
            t.scale.spacing,
            t.scale
                .unit
                .map_or(String::new(), |u| format!(", {u:.4} input units a cell")),
            if t.cube_search {
                ", the cube's rotations searched"
            } else {
                ""
            }
        );
    }
    s += "  config\n";
    for line in h.config.lines().filter(|l| !l.trim().is_empty()) {
        s += &format!("    {line}\n");
    }
    s
}

/// The human-readable block printed per file.
pub fn render(r: &Inspection) -> String {
    let v3 = |v: [f64; 3]| format!("{:.4} {:.4} {:.4}", v[0], v[1], v[2]);
    let mut s = format!("{}\n", r.path);
    s += &format!("  format      {}\n", r.format);
    s += &format!("  points      {} ({} non-finite)\n", r.points, r.non_finite);
    let attrs: Vec<&str> = [
        (r.has_normals, "normals"),
        (r.has_intensity, "intensity"),
        (r.has_colors, "colours"),
    ]
    .iter()
    .filter(|(h, _)| *h)
    .map(|(_, n)| *n)
    .collect();
    s += &format!(
        "  attributes  {}\n",
        if attrs.is_empty() {
            "none".to_string()
        } else {
            attrs.join(", ")
        }
    );
    s += &format!("  extent      {}\n", v3(r.extent));
    if let Some(c) = r.centroid {
        s += &format!("  centroid    {}\n", v3(c));
    }
    match r.spacing {
        Some(sp) => s += &format!("  spacing     {sp:.5} (median nearest-neighbour distance)\n"),
        None => s += "  spacing     n/a (fewer than two finite points)\n",
    }
    if let Some(h) = &r.hint {
        s += &format!("  hint        {h}\n");
    }
    s
}
