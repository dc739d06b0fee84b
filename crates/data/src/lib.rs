//! Datasets of superreg: pair lists, ground truth, augmentations, the embedded demo shapes and
//! the KPConv preprocessing pyramid. Reads files through `superreg-geometry`.

pub mod augment;
pub mod demo;
pub mod pyramid;
pub mod sample;
pub mod shapes;
pub mod threedmatch;

pub use sample::{PairDataset, PairSample, mix_seed};
