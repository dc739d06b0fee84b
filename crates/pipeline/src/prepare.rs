//! The first stage of every registration, in training, `eval`, `register` and `bench` alike:
//! a pair put in its model frame and on its first grid (the one rule, [`first_grid`]), its
//! preprocessing pyramids (in parallel), and those stacked into a model batch, all sources
//! first, then all targets.

use anyhow::{Result, anyhow};
use burn::tensor::Device;
use rayon::prelude::*;
use superreg_data::pyramid::{Pyramid, PyramidConfig, build_pyramid, stack};
use superreg_geometry::scale::PairFrame;
use superreg_geometry::voxel::voxel_subsample;
use superreg_model::Batch;
use superreg_model::backbone::LevelInput;

/// The grid a trained model reads, as its config set it: the pyramid, and its level-0 cell in
/// model units (1 with the automatic grid; kept as the config's f64, where the pyramid holds
/// an f32).
#[derive(Debug, Clone, PartialEq)]
pub struct ModelGrid {
    pub pyramid: PyramidConfig,
    pub cell: f64,
}

impl ModelGrid {
    /// The cell of level `level` in model units.
    pub fn cell_at(&self, level: usize) -> f64 {
        superreg_geometry::voxel::level_grid(self.cell, level)
    }

    /// The coarsest level's cell, the superpoints' spacing.
    pub fn coarsest(&self) -> f64 {
        self.cell_at(self.pyramid.num_levels.saturating_sub(1))
    }
}

/// A source and a target cloud.
pub type CloudPair<'a> = (&'a [[f32; 3]], &'a [[f32; 3]]);

/// A pair on its first grid: the frame it was put in (`None`: as given) and both clouds.
pub type FirstGrid = (Option<PairFrame>, Vec<[f32; 3]>, Vec<[f32; 3]>);

/// The pair's first grid, the one rule for the loader and `bench`: with the automatic grid
/// (`auto_points`) each cloud is first put in the pair's own frame ([`PairFrame::auto`]), in
/// which a grid cell is one unit; then both are voxelized at `first_subsampling_dl` where
/// the config asks (`voxelize_input`). The pyramids above it are built with
/// [`beyond_first_grid`]. (`register` frames by its checkpoint's scale rule,
/// [`crate::frame::ScaleRule`], and voxelizes each turned source on the same grid.)
pub fn first_grid(cfg: &PyramidConfig, src: &[[f32; 3]], tgt: &[[f32; 3]]) -> Result<FirstGrid> {
    let frame = model_frame(cfg, src, tgt)?;
    let (src, tgt) = match &frame {
        Some(f) => (f.src(src), f.tgt(tgt)),
        None => (src.to_vec(), tgt.to_vec()),
    };
    Ok(if cfg.voxelize_input {
        let dl = cfg.first_subsampling_dl;
        (frame, voxel_subsample(&src, dl), voxel_subsample(&tgt, dl))
    } else {
        (frame, src, tgt)
    })
}

/// The frame a pair's model units are in: with the automatic grid (`auto_points`) the pair's
/// own ([`PairFrame::auto`]), else the clouds as given (`None`). Training's lengths and
/// `[evaluation]`'s thresholds are in these units, so every pipeline scores in them.
pub fn model_frame(cfg: &PyramidConfig, src: &[[f32; 3]], tgt: &[[f32; 3]]) -> Result<Option<PairFrame>> {
    cfg.auto_points
        .map(|n| PairFrame::auto(src, tgt, n).map_err(|e| anyhow!(e)))
        .transpose()
}

/// The pyramid settings above a first grid [`first_grid`] has made: no framing or
/// voxelization again.
pub fn beyond_first_grid(cfg: &PyramidConfig) -> PyramidConfig {
    PyramidConfig {
        voxelize_input: false,
        auto_points: None,
        ..cfg.clone()
    }
}

/// Pyramids of `clouds`, in parallel, in order; an error names the cloud as `what` and its
/// index.
pub fn cloud_pyramids(clouds: &[&[[f32; 3]]], cfg: &PyramidConfig, what: &str) -> Result<Vec<Pyramid>> {
    clouds
        .par_iter()
        .enumerate()
        .map(|(i, c)| build_pyramid(c, cfg).map_err(|e| anyhow!("{what} cloud {i}: {e}")))
        .collect()
}

/// Pyramids of the sources then the targets of `pairs`, in that order.
pub fn pyramids(pairs: &[CloudPair<'_>], cfg: &PyramidConfig) -> Result<Vec<Pyramid>> {
    let clouds: Vec<&[[f32; 3]]> = pairs.iter().map(|p| p.0).chain(pairs.iter().map(|p| p.1)).collect();
    clouds
        .par_iter()
        .enumerate()
        .map(|(i, c)| {
            let which = if i < pairs.len() { "source" } else { "target" };
            build_pyramid(c, cfg).map_err(|e| anyhow!("{which} cloud {}: {e}", i % pairs.len()))
        })
        .collect()
}

/// Stacks pyramids (sources then targets) into a batch on `device`.
pub fn batch(pyramids: &[Pyramid], device: &Device) -> Batch {
    Batch {
        levels: levels(pyramids, device),
        pairs: pyramids.len() / 2,
    }
}

/// Stacks pyramids of clouds (any number, unpaired) into the model's level inputs on `device`,
/// for [`superreg_model::RegistrationModel::features`].
pub fn levels(pyramids: &[Pyramid], device: &Device) -> Vec<LevelInput> {
    let refs: Vec<&Pyramid> = pyramids.iter().collect();
    let stacked = stack(&refs);
    stacked
        .iter()
        .enumerate()
        .map(|(l, s)| {
            let next = stacked.get(l + 1).map_or(0, |x| x.len());
            let pools = s.pools.as_deref().map(|p| (p, next));
            LevelInput::new(
                &s.points,
                &s.neighbors,
                s.neighbor_limit,
                pools,
                s.lengths.clone(),
                device,
            )
        })
        .collect()
}
