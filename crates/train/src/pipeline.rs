//! From point clouds to a model batch: preprocessing pyramids (in parallel) and stacking,
//! all sources first, then all targets.

use anyhow::{Result, anyhow};
use burn::tensor::Device;
use rayon::prelude::*;
use superreg_data::pyramid::{Pyramid, PyramidConfig, build_pyramid, stack};
use superreg_model::Batch;
use superreg_model::backbone::LevelInput;

/// A source and a target cloud.
pub type CloudPair<'a> = (&'a [[f32; 3]], &'a [[f32; 3]]);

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
    let refs: Vec<&Pyramid> = pyramids.iter().collect();
    let stacked = stack(&refs);
    let levels = stacked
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
        .collect();
    Batch {
        levels,
        pairs: pyramids.len() / 2,
    }
}
