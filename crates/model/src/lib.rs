//! Burn modules of the superpoint-matching registration network, composed from the kernels of
//! `superreg-kernels` (which also chooses the compute backend, by cargo feature); this crate
//! holds no ISA-specific code.

pub mod backbone;
pub mod filter;
pub mod head;
pub mod info_nce;
pub mod kabsch;
pub mod kpconv;
pub mod loss;
pub mod matching;
pub mod model;
pub mod output;
pub mod transformer;

pub use head::{HeadConfig, HeadOutput, RegistrationHead};
pub use kabsch::weighted_kabsch;
pub use model::{Batch, ModelConfig, RegistrationModel};
pub use output::ModelOutput;
pub use superreg_kernels::{BACKEND, inference_device, training_device};
