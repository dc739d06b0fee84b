//! `[preprocessing]`: the KPConv pyramid's grid (fixed, or `"auto"` from each pair's own
//! clouds), radii and neighbour caps.

use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};

use super::positive;

/// The grid of level 0: a size in the data's units, or taken from each pair's own clouds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FirstGrid {
    Fixed(f64),
    /// `"auto"`: each pair is centred cloud by cloud and measured in grid cells, the grid being
    /// what `superreg_geometry::scale` derives from the clouds (`auto_points` voxels a cloud).
    /// Every length of the config is then in grid cells.
    Auto,
}

impl Serialize for FirstGrid {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        match self {
            FirstGrid::Fixed(v) => s.serialize_f64(*v),
            FirstGrid::Auto => s.serialize_str("auto"),
        }
    }
}

impl<'de> Deserialize<'de> for FirstGrid {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct V;
        impl serde::de::Visitor<'_> for V {
            type Value = FirstGrid;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a grid size (a positive number) or \"auto\"")
            }
            fn visit_f64<E: serde::de::Error>(self, v: f64) -> std::result::Result<FirstGrid, E> {
                Ok(FirstGrid::Fixed(v))
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> std::result::Result<FirstGrid, E> {
                Ok(FirstGrid::Fixed(v as f64))
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> std::result::Result<FirstGrid, E> {
                Ok(FirstGrid::Fixed(v as f64))
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> std::result::Result<FirstGrid, E> {
                match v {
                    "auto" => Ok(FirstGrid::Auto),
                    _ => Err(E::invalid_value(serde::de::Unexpected::Str(v), &self)),
                }
            }
        }
        d.deserialize_any(V)
    }
}

/// Voxels per cloud of the automatic grid, when the config leaves it out.
pub const DEFAULT_AUTO_POINTS: usize = 2048;

/// The KPConv preprocessing pyramid (method-notes §1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PreprocessingConfig {
    /// Grid size of level 0 (metres or model units), or `"auto"`; level `l` uses `dl * 2^l`.
    pub first_subsampling_dl: FirstGrid,
    /// With `first_subsampling_dl = "auto"`: the grid at which each cloud keeps about this
    /// many voxels (default 2048).
    pub auto_points: Option<usize>,
    /// Voxelize the input at `first_subsampling_dl` (false when the data is already at that
    /// density or, as for ModelNet, level 0 is the raw sampled points; true with `"auto"`).
    pub voxelize_input: bool,
    /// Levels of the pyramid; the last one holds the superpoints.
    pub num_levels: usize,
    /// Neighbour radius in multiples of the level's grid size.
    pub conv_radius: f64,
    /// Kernel influence extent in multiples of the level's grid size.
    pub kp_extent: f64,
    /// Cap on neighbours per point, one per level.
    pub neighborhood_limits: Vec<usize>,
}

impl PreprocessingConfig {
    /// The level-0 grid in model units (1 with `"auto"`: lengths are then in grid cells).
    pub fn grid(&self) -> f64 {
        match self.first_subsampling_dl {
            FirstGrid::Fixed(v) => v,
            FirstGrid::Auto => 1.0,
        }
    }

    /// The automatic grid's voxels per cloud, `None` for a fixed grid.
    pub fn auto_points(&self) -> Option<usize> {
        (self.first_subsampling_dl == FirstGrid::Auto).then(|| self.auto_points.unwrap_or(DEFAULT_AUTO_POINTS))
    }

    /// The grid size of level `level` in model units.
    pub fn grid_at(&self, level: usize) -> f64 {
        superreg_geometry::voxel::level_grid(self.grid(), level)
    }

    /// The checks of `[preprocessing]`; the error names the key.
    pub fn validate(&self) -> Result<()> {
        positive(self.grid(), "preprocessing.first_subsampling_dl")?;
        match (self.first_subsampling_dl, self.auto_points) {
            (FirstGrid::Auto, _) if !self.voxelize_input => {
                bail!(
                    "preprocessing.voxelize_input: must be true with first_subsampling_dl = \"auto\" (each pair is voxelized in its own frame)"
                )
            }
            (FirstGrid::Auto, Some(n)) if n < 16 => bail!("preprocessing.auto_points: must be at least 16, got {n}"),
            (FirstGrid::Fixed(_), Some(_)) => {
                bail!("preprocessing.auto_points: only with first_subsampling_dl = \"auto\"")
            }
            _ => {}
        }
        positive(self.conv_radius, "preprocessing.conv_radius")?;
        positive(self.kp_extent, "preprocessing.kp_extent")?;
        if self.num_levels == 0 {
            bail!("preprocessing.num_levels: must be at least 1");
        }
        if self.neighborhood_limits.len() < self.num_levels {
            bail!(
                "preprocessing.neighborhood_limits: {} limits for {} levels",
                self.neighborhood_limits.len(),
                self.num_levels
            );
        }
        if self.neighborhood_limits.contains(&0) {
            bail!("preprocessing.neighborhood_limits: every limit must be at least 1");
        }
        Ok(())
    }
}
