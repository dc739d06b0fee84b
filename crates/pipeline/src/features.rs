//! The features stage: one cloud made ready for the model once, for every pair it is in. In
//! model units, on the model's first grid, turned by each orientation the registration tries
//! (each turn voxelized after turning, as the loader voxelizes a turned view), within the
//! superpoint limits, and the backbone's superpoint features of every turn
//! ([`RegistrationModel::features`]: a cloud's features depend on that cloud alone). `register`
//! prepares its two clouds; `map` prepares each scan once and registers every pair it is in
//! from the same features.

use std::time::Instant;

use anyhow::{Result, bail};
use burn::tensor::Device;
use superreg_data::pyramid::Pyramid;
use superreg_geometry::transform::Rigid;
use superreg_geometry::voxel::voxel_subsample;
use superreg_model::RegistrationModel;
use superreg_model::model::CloudFeatures;

use crate::density::density_warnings;
use crate::frame::Cloud;
use crate::prepare::{ModelGrid, beyond_first_grid, cloud_pyramids, levels};

/// Superpoints a cloud needs: the three correspondences a pose rests on.
pub const MIN_SUPERPOINTS: usize = 3;

/// How one cloud is prepared.
#[derive(Debug, Clone, Copy)]
pub struct Preparation<'a> {
    /// The cloud's name in messages ("source", a scan's file).
    pub name: &'a str,
    /// The first grid in model units (`None`: the cloud as given).
    pub voxel: Option<f64>,
    /// The orientations to try, the identity first.
    pub turns: &'a [Rigid],
    /// Refuse a cloud with more superpoints than this.
    pub max_superpoints: usize,
    /// Input units a model unit (the figures of messages are in input units).
    pub unit: f64,
    /// Warn when the density is off the checkpoint's; with the checkpoint's training spacing
    /// (model units) where it is judged by that rather than by its grid.
    pub density: Option<Option<f64>>,
}

/// A cloud ready for the model.
#[derive(Debug, Clone)]
pub struct PreparedCloud {
    /// In model units, as given.
    pub points: Cloud,
    /// In model units, on the first grid (the first turn's, the identity's).
    pub on_grid: Cloud,
    pub turns: Vec<Rigid>,
    /// One cloud a turn, in the order of `turns`.
    pub features: CloudFeatures,
    /// Of the first turn.
    pub superpoints: usize,
    pub warnings: Vec<String>,
    /// Seconds spent: the grid and the pyramids, then the backbone.
    pub seconds: [f64; 2],
}

/// Prepares `points` (model units) as `how` says: each turn on the first grid, the pyramids,
/// the superpoint limits (a cloud beyond the cap is refused before the backbone runs), the
/// features of every turn.
pub fn prepare_cloud(
    grid: &ModelGrid,
    model: &RegistrationModel,
    device: &Device,
    points: Cloud,
    how: &Preparation<'_>,
) -> Result<PreparedCloud> {
    assert!(
        how.turns.first() == Some(&Rigid::identity()),
        "the identity is the first turn"
    );
    let clock = Instant::now();
    let on_grid = |q: Cloud| match how.voxel {
        Some(v) => voxel_subsample(&q, v as f32),
        None => q,
    };
    let turned: Vec<Cloud> = how
        .turns
        .iter()
        .map(|g| on_grid(points.iter().map(|x| g.apply_f32(x)).collect()))
        .collect();
    let mut warnings = Vec::new();
    if let Some(spacing) = how.density {
        warnings.extend(density_warnings(how.name, &turned[0], grid.cell, spacing, how.unit));
    }
    let clouds: Vec<&[[f32; 3]]> = turned.iter().map(|c| c.as_slice()).collect();
    let pyramids = cloud_pyramids(&clouds, &beyond_first_grid(&grid.pyramid), how.name)?;
    let superpoints = check_superpoints(grid, &pyramids[0], how, &mut warnings)?;
    let gridded = clock.elapsed().as_secs_f64();
    let clock = Instant::now();
    let features = model.features(&levels(&pyramids, device));
    superreg_kernels::host::sync(&features.feats);
    Ok(PreparedCloud {
        points,
        on_grid: turned.into_iter().next().unwrap_or_default(),
        turns: how.turns.to_vec(),
        features,
        superpoints,
        warnings,
        seconds: [gridded, clock.elapsed().as_secs_f64()],
    })
}

/// The superpoints of `pyramid` within the limits: refused beyond the cap or below
/// [`MIN_SUPERPOINTS`], warned below 8.
fn check_superpoints(
    grid: &ModelGrid,
    pyramid: &Pyramid,
    how: &Preparation<'_>,
    warnings: &mut Vec<String>,
) -> Result<usize> {
    let (name, n) = (how.name, pyramid.levels.last().map_or(0, |l| l.points.len()));
    let coarsest = grid.coarsest() * how.unit;
    if n > how.max_superpoints {
        bail!(
            "{name}: {n} superpoints exceed the cap of {} (the cloud is much larger than the checkpoint's scale): \
             crop it, or resample it with a larger --voxel, or raise --max-superpoints",
            how.max_superpoints
        );
    }
    if n < MIN_SUPERPOINTS {
        bail!(
            "{name}: {n} superpoints: too few to determine a pose (at least {MIN_SUPERPOINTS} a cloud); the cloud is tiny for this checkpoint's grid ({coarsest:.3}): give a denser cloud, or a finer --voxel"
        );
    }
    if n < 8 {
        warnings.push(format!(
            "{name}: only {n} superpoints: the cloud is small for this checkpoint's grid ({coarsest:.3}); expect a poor estimate"
        ));
    }
    Ok(n)
}
