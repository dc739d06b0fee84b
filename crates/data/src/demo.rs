//! The embedded demo dataset: procedural CAD-like shapes (see [`crate::shapes`]) put through the
//! ModelNet protocol, so `train configs/demo.toml` runs with no download. Every pair is a pure
//! function of (split, index, seed); the splits draw their shapes from disjoint seed streams.

use crate::augment::{Augment, Working, modelnet_protocol};
use crate::sample::{PairDataset, PairSample, mix_seed};
use crate::shapes::Shape;

/// Points sampled on each shape before cropping (the ModelNet release has 2,048).
pub const CLEAN_POINTS: usize = 2048;

pub use crate::sample::Split;

/// Each split draws its shapes from its own seed stream.
fn stream(split: Split) -> u64 {
    match split {
        Split::Train => 1,
        Split::Val => 2,
        Split::Test => 3,
    }
}

#[derive(Debug, Clone)]
pub struct DemoDataset {
    pub split: Split,
    pub shapes: usize,
    /// Seed of the shape streams (the config seed).
    pub seed: u64,
    pub steps: Vec<Augment>,
}

impl DemoDataset {
    pub fn new(split: Split, shapes: usize, seed: u64, p_keep: f64) -> DemoDataset {
        DemoDataset {
            split,
            shapes,
            seed,
            steps: modelnet_protocol(p_keep),
        }
    }

    /// The clean shape of `index` (the same in every epoch: augmentations vary, shapes do not).
    pub fn clean(&self, index: usize) -> Result<Vec<[f32; 3]>, String> {
        let shape_seed = mix_seed(&[self.seed, stream(self.split), index as u64]);
        Ok(Shape::random(shape_seed).sample(CLEAN_POINTS, shape_seed)?.points)
    }
}

impl PairDataset for DemoDataset {
    fn len(&self) -> usize {
        self.shapes
    }

    fn get(&self, index: usize, seed: u64) -> Result<PairSample, String> {
        if index >= self.shapes {
            return Err(format!(
                "demo pair {index} out of range (the split has {})",
                self.shapes
            ));
        }
        let clean = self.clean(index)?;
        let w = Working::from_clean(&clean).run(&self.steps, seed);
        Ok(w.into_sample(Some(clean)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splits_differ_and_pairs_are_reproducible() {
        let train = DemoDataset::new(Split::Train, 10, 0, 0.7);
        let test = DemoDataset::new(Split::Test, 10, 0, 0.7);
        assert_ne!(train.clean(0).unwrap(), test.clean(0).unwrap());
        let a = train.get(3, 77).unwrap();
        assert_eq!(a, train.get(3, 77).unwrap());
        assert_ne!(a.src, train.get(3, 78).unwrap().src);
        assert_eq!(a.src.len(), 717);
        assert!(a.src_overlap.as_ref().unwrap().iter().any(|&b| b));
        assert!(train.get(10, 0).unwrap_err().contains("out of range"));
    }
}
