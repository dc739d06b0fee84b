//! What `inspect` reports about a point cloud file: format, size, extent, density, and the
//! voxel size that brings it to a config's density.

use std::path::Path;

use serde::Serialize;
use superreg_geometry::io::{self, Format};
use superreg_geometry::neighbors::median_spacing;
use superreg_geometry::scale::auto_voxel;
use superreg_geometry::voxel::voxel_subsample;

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

/// The advice for a cloud of median spacing `spacing` of which a voxel grid at the config's
/// size `dl` keeps the fraction `kept` of the points.
///
/// Spacing alone misleads: barycentres of neighbouring voxels can be much closer than `dl`
/// (3DMatch fragments voxelized at 2.5 cm have a median spacing of 1.2 cm), so density is
/// judged by what the config's own voxel grid would remove.
pub fn density_hint(spacing: f64, kept: f64, dl: f64) -> (Option<f64>, String) {
    if kept < 0.7 {
        (
            Some(dl),
            format!(
                "denser than the config: a {dl:.4} voxel grid keeps {:.0}% of the points; resample with it",
                100.0 * kept
            ),
        )
    } else if spacing > 2.0 * dl {
        (
            None,
            format!(
                "much sparser than the config (spacing {spacing:.4} vs grid {dl:.4}): voxelizing cannot densify it; \
                 expect degraded registration, or use a config trained at this density"
            ),
        )
    } else {
        (
            None,
            format!(
                "at the config's density: a {dl:.4} voxel grid keeps {:.0}% of the points; no resampling needed",
                100.0 * kept
            ),
        )
    }
}

/// The density a config asks for: a fixed grid (model units = the file's units), or the
/// automatic grid with its voxels a cloud.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Density {
    Grid(f64),
    Auto(usize),
}

impl Density {
    pub fn of(cfg: &crate::config::Config) -> Density {
        match cfg.preprocessing.auto_points() {
            Some(n) => Density::Auto(n),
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
            let (v, h) = density_hint(s, kept, dl);
            (v, Some(h))
        }
        (Some(_), Some(Density::Auto(n))) => {
            auto_grid = auto_voxel(&finite.points, n);
            let h = auto_grid
                .map(|g| format!("the config's automatic grid: {g:.5} (about {n} voxels); no resampling needed"));
            (None, h)
        }
        _ => (None, None),
    };
    Ok(Inspection {
        path: path.display().to_string(),
        format: format.name().to_string(),
        points: cloud.len(),
        non_finite: cloud.non_finite(),
        has_normals: cloud.normals.is_some(),
        has_intensity: cloud.intensity.is_some(),
        extent: cloud.bounds().map_or([0.0; 3], |b| b.extent()),
        centroid: cloud.centroid(),
        spacing,
        suggested_voxel,
        auto_grid,
        hint,
    })
}

/// The human-readable block printed per file.
pub fn render(r: &Inspection) -> String {
    let v3 = |v: [f64; 3]| format!("{:.4} {:.4} {:.4}", v[0], v[1], v[2]);
    let mut s = format!("{}\n", r.path);
    s += &format!("  format      {}\n", r.format);
    s += &format!("  points      {} ({} non-finite)\n", r.points, r.non_finite);
    let attrs: Vec<&str> = [(r.has_normals, "normals"), (r.has_intensity, "intensity")]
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

#[cfg(test)]
mod tests {
    #[test]
    fn hints_by_density() {
        assert_eq!(super::density_hint(0.005, 0.3, 0.025).0, Some(0.025));
        assert_eq!(super::density_hint(0.012, 0.95, 0.025).0, None);
        assert!(super::density_hint(0.2, 1.0, 0.025).1.contains("sparser"));
    }
}
