//! The learned bilinear form of the InfoNCE feature loss, `W = triu(U) + triu(U)^T`. It is a
//! parameter of the model's record (it receives weight decay and is checkpointed with the
//! network) but only the loss reads it: its own module keeps the model and the loss apart.

use burn::module::{Module, Param};
use burn::tensor::{Device, Tensor};

use superreg_kernels::init::Seeder;

/// The bilinear form of InfoNCE, a model parameter (it receives weight decay).
#[derive(Module, Debug)]
pub struct InfoNce {
    pub u: Param<Tensor<2>>,
}

impl InfoNce {
    pub fn new(d: usize, seeder: &mut Seeder, device: &Device) -> Self {
        Self {
            u: Param::from_tensor(seeder.normal([d, d], 0.1, device)),
        }
    }

    /// `W = triu(U) + triu(U)^T` (the diagonal counts twice).
    pub fn w(&self) -> Tensor<2> {
        let t = self.u.val().triu(0);
        t.clone() + t.transpose()
    }
}
