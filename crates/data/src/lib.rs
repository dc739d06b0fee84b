//! Datasets of superreg: pair lists, ground truth and (with later layers) augmentations and
//! the KPConv preprocessing pyramid. Reads files through `superreg-geometry`.

pub mod threedmatch;
