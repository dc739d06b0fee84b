//! Datasets of superreg: pair lists, ground truth, the KPConv preprocessing pyramid and (with
//! later layers) augmentations and batching. Reads files through `superreg-geometry`.

pub mod pyramid;
pub mod threedmatch;
