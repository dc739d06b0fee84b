//! Datasets of superreg: the embedded demo shapes, ModelNet40, 3DMatch, KITTI and the user's own
//! scans (pair lists,
//! ground truth, protocols), composable augmentations and the KPConv preprocessing pyramid.
//! Reads files through `superreg-geometry`.

pub mod augment;
pub mod demo;
pub mod kitti;
pub mod modelnet;
pub mod pyramid;
pub mod sample;
pub mod scans;
pub mod shapes;
pub mod standin;
pub mod threedmatch;

pub use sample::{PairDataset, PairSample, Split, mix_seed};
