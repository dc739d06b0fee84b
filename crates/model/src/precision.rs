//! Mixed precision: the transformer's and the backbone's matmuls can run in f16 or bf16 on
//! backends with that arithmetic, their inputs cast down and the products cast back to f32
//! (the backend's matmul accumulates in f32 for half inputs). Parameters stay f32 (master
//! weights, so AdamW updates at full precision); LayerNorm and instance norm, the softmax
//! statistics, the matching, the Kabsch solve and the losses stay f32.

use burn::nn::Linear;
use burn::tensor::{DType, Device, FloatDType, Tensor};
use serde::{Deserialize, Serialize};

/// Arithmetic precision of the matmuls.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Precision {
    #[default]
    F32,
    F16,
    Bf16,
}

impl Precision {
    /// The half type the matmuls compute in; `None` for f32.
    pub fn half(self) -> Option<FloatDType> {
        match self {
            Precision::F32 => None,
            Precision::F16 => Some(FloatDType::F16),
            Precision::Bf16 => Some(FloatDType::BF16),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::F16 => "f16",
            Precision::Bf16 => "bf16",
        }
    }

    /// Whether `device` has the arithmetic (f32 everywhere; a half type where the backend
    /// reports it: the Cube backends on hardware with it, not burn-ndarray's host kernels).
    pub fn supported_on(self, device: &Device) -> bool {
        match self.half() {
            None => true,
            Some(_) if crate::backend::uses_host_kernels(device) => false,
            Some(FloatDType::F16) => device.supports_dtype(DType::F16),
            Some(_) => device.supports_dtype(DType::BF16),
        }
    }
}

/// `a b` computed in `p` (a no-op cast for f32), returned in f32.
pub fn matmul<const D: usize>(a: Tensor<D>, b: Tensor<D>, p: Precision) -> Tensor<D> {
    match p.half() {
        None => a.matmul(b),
        Some(h) => a.cast(h).matmul(b.cast(h)).cast(FloatDType::F32),
    }
}

/// `layer(x)` with its matmul computed in `p`; the bias is added in f32.
pub fn linear<const D: usize>(layer: &Linear, x: Tensor<D>, p: Precision) -> Tensor<D> {
    if p.half().is_none() {
        return layer.forward(x);
    }
    let y = matmul(x, layer.weight.val().unsqueeze::<D>(), p);
    match &layer.bias {
        Some(b) => y + b.val().unsqueeze::<D>(),
        None => y,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    #[test]
    fn f32_is_the_layer_itself_and_halves_are_refused_on_the_host_kernels() {
        let device = crate::inference_device();
        let layer = crate::init::Seeder::new(3).linear(8, 5, true, &device);
        let x = Tensor::<3>::random([2, 4, 8], Distribution::Normal(0.0, 1.0), &device);
        let a = crate::host::floats(linear(&layer, x.clone(), Precision::F32));
        let b = crate::host::floats(layer.forward(x));
        assert_eq!(a, b);
        assert!(Precision::F32.supported_on(&device));
        if crate::backend::uses_host_kernels(&device) {
            assert!(!Precision::F16.supported_on(&device) && !Precision::Bf16.supported_on(&device));
        }
    }
}
