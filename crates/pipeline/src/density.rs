//! How a cloud's density compares with what a checkpoint reads, in words a user can act on:
//! the figures and the `--voxel` that fits, in the user's units. `register` warns with them;
//! `inspect` advises with them.

use superreg_geometry::neighbors::median_spacing;
use superreg_geometry::voxel::voxel_subsample;

/// The advice for a cloud of median spacing `spacing` of which a voxel grid at the config's
/// size `dl` keeps the fraction `kept` of the points, both in model units; the figures said
/// and the voxel size suggested are in input units, `unit` of them a model unit.
///
/// Spacing alone misleads: barycentres of neighbouring voxels can be much closer than `dl`
/// (3DMatch fragments voxelized at 2.5 cm have a median spacing of 1.2 cm), so density is
/// judged by what the config's own voxel grid would remove.
pub fn density_hint(spacing: f64, kept: f64, dl: f64, unit: f64) -> (Option<f64>, String) {
    let (spacing, dl) = (spacing * unit, dl * unit);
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

/// Warnings when a cloud's density (model units) is off the checkpoint's, with every figure
/// and the `--voxel` that fits in input units (`unit` of them a model unit). A checkpoint
/// trained on clouds as they come (`voxelize_input = false`: the demo's and ModelNet's fixed
/// point counts) is judged by its training spacing, one that voxelizes by its grid `dl`.
pub fn density_warnings(
    name: &str,
    points: &[[f32; 3]],
    dl: f64,
    training_spacing: Option<f64>,
    unit: f64,
) -> Vec<String> {
    let Some(spacing) = median_spacing(points, 50_000) else {
        return Vec::new();
    };
    if let Some(ts) = training_spacing.filter(|v| *v > 0.0) {
        let (sp, ts) = (spacing * unit, ts * unit);
        return if spacing * unit < 0.5 * ts {
            vec![format!(
                "{name}: denser than the checkpoint's training clouds (spacing {sp:.4} vs {ts:.4}); resample it (--voxel {ts:.4})"
            )]
        } else if sp > 2.0 * ts {
            vec![format!(
                "{name}: much sparser than the checkpoint's training clouds (spacing {sp:.4} vs {ts:.4}); expect a poor estimate"
            )]
        } else {
            Vec::new()
        };
    }
    let kept = voxel_subsample(points, dl as f32).len() as f64 / points.len().max(1) as f64;
    let (suggest, hint) = density_hint(spacing, kept, dl, unit);
    match suggest {
        Some(v) => vec![format!("{name}: {hint} (--voxel {v:.4})")],
        None if spacing > 2.0 * dl => vec![format!("{name}: {hint}")],
        None => Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn hints_by_density() {
        assert_eq!(super::density_hint(0.005, 0.3, 0.025, 1.0).0, Some(0.025));
        assert_eq!(super::density_hint(0.012, 0.95, 0.025, 1.0).0, None);
        assert!(super::density_hint(0.2, 1.0, 0.025, 1.0).1.contains("sparser"));
        // In input units: a model at 0.025 of a unit, the file in millimetres of a 400 mm part.
        let (v, h) = super::density_hint(0.005, 0.3, 0.025, 400.0);
        assert_eq!(v, Some(10.0));
        assert!(h.contains("a 10.0000 voxel grid"), "{h}");
    }
}
