//! Burn modules of the superpoint-matching registration network. The compute backend is
//! chosen in one place, [`backend`], by cargo feature.

pub mod backend;
pub mod kabsch;

pub use backend::{BACKEND, inference_device, training_device};
pub use kabsch::weighted_kabsch;
