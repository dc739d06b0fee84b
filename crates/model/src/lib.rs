//! Burn modules of the superpoint-matching registration network. The compute backend is
//! chosen in one place, [`backend`], by cargo feature.

pub mod backbone;
pub mod backend;
pub mod filter;
pub mod head;
pub mod host;
pub mod info_nce;
pub mod init;
pub mod kabsch;
pub mod kpconv;
pub mod loss;
pub mod matching;
pub mod model;
pub mod ops;
pub mod output;
pub mod precision;
pub mod transformer;

pub use backend::{BACKEND, inference_device, training_device};
pub use head::{HeadConfig, HeadOutput, RegistrationHead};
pub use kabsch::weighted_kabsch;
pub use model::{Batch, ModelConfig, RegistrationModel};
pub use output::ModelOutput;
