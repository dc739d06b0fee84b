//! Mixed precision: the transformer's and the backbone's matmuls can run in f16 or bf16 on
//! backends with that arithmetic, their inputs cast down and the products cast back to f32
//! (the backend's matmul accumulates in f32 for half inputs). Parameters stay f32 (master
//! weights, so AdamW updates at full precision); LayerNorm and instance norm, the softmax
//! statistics, the matching, the Kabsch solve and the losses stay f32.
//!
//! On burn-ndarray the dense products go to the host GEMM kernels (`ops::dense`) where the
//! CPU has them: f32 on AVX-512 or AVX2 + FMA, bf16 (inputs rounded, f32 accumulation) on AMX where the CPU
//! has it and on AVX-512 BF16 otherwise (no faster than f32 there: it only rounds). The
//! attention's products run in bf16 on AMX (inference, heads of 32k columns) and in f32
//! otherwise. Elsewhere the products are the backend's matmul.

use burn::nn::Linear;
use burn::tensor::activation::relu;
use burn::tensor::{DType, Device, FloatDType, Tensor};
use serde::{Deserialize, Serialize};

use crate::dense::{batched_abt, dense, dense_fused};
use crate::gemm::Arith;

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

    /// Whether `device` has the arithmetic: f32 everywhere; a half type where the backend
    /// reports it (the Cube backends on hardware with it) and, on burn-ndarray, bf16 where the
    /// CPU has AVX-512 BF16 (the host kernels; f16 is not among them).
    pub fn supported_on(self, device: &Device) -> bool {
        match self.half() {
            None => true,
            Some(_) if crate::backend::uses_host_kernels(device) => host_arith(self).is_some(),
            Some(FloatDType::F16) => device.supports_dtype(DType::F16),
            Some(_) => device.supports_dtype(DType::BF16),
        }
    }
}

impl std::str::FromStr for Precision {
    type Err = String;

    /// By name: `f32`, `f16` or `bf16` (the command lines' `--precision`).
    fn from_str(s: &str) -> Result<Self, String> {
        [Precision::F32, Precision::F16, Precision::Bf16]
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| format!("unknown precision {s:?}: expected f32, f16 or bf16"))
    }
}

/// The host kernels' arithmetic for `p`, where this CPU runs it.
pub fn host_arith(p: Precision) -> Option<Arith> {
    let arith = match p {
        Precision::F32 => Arith::F32,
        Precision::Bf16 => Arith::Bf16,
        Precision::F16 => return None,
    };
    arith.available().then_some(arith)
}

/// The host kernels' arithmetic for a product on `device` in `p`, if they run it.
fn on_host(device: &Device, p: Precision) -> Option<Arith> {
    if crate::backend::uses_host_kernels(device) {
        host_arith(p)
    } else {
        None
    }
}

/// `a b` computed in `p` (a no-op cast for f32), returned in f32.
pub fn matmul<const D: usize>(a: Tensor<D>, b: Tensor<D>, p: Precision) -> Tensor<D> {
    match p.half() {
        None => a.matmul(b),
        Some(h) => a.cast(h).matmul(b.cast(h)).cast(FloatDType::F32),
    }
}

/// `x [.., K] w [K, N]` in `p`: the host kernels where they run, otherwise [`matmul`].
pub fn dense_matmul<const D: usize>(x: Tensor<D>, w: Tensor<2>, p: Precision) -> Tensor<D> {
    match on_host(&x.device(), p) {
        Some(arith) => dense(x, w, None, arith),
        None => matmul(x, w.unsqueeze::<D>(), p),
    }
}

/// `x [B, M, K] y [B, N, K]^T` in `p`: the host kernels where they run, otherwise the
/// backend's batched matmul.
pub fn matmul_abt(x: Tensor<3>, y: Tensor<3>, p: Precision) -> Tensor<3> {
    match on_host(&x.device(), p) {
        Some(arith) => batched_abt(x, y, arith),
        None => matmul(x, y.swap_dims(1, 2), p),
    }
}

/// `relu(layer(x))`, the ReLU in the product's epilogue where the host kernels run at
/// inference.
pub fn linear_relu<const D: usize>(layer: &Linear, x: Tensor<D>, p: Precision) -> Tensor<D> {
    match (fused_on_host(layer, &x, p), &layer.bias) {
        (Some(arith), Some(b)) => dense_fused(x, layer.weight.val(), b.val(), None, arith),
        _ => relu(linear(layer, x, p)),
    }
}

/// `add + layer(x)` (a residual), the sum in the product's epilogue where the host kernels
/// run at inference.
pub fn linear_add<const D: usize>(layer: &Linear, x: Tensor<D>, add: Tensor<D>, p: Precision) -> Tensor<D> {
    match (fused_on_host(layer, &x, p), &layer.bias) {
        (Some(arith), Some(b)) => dense_fused(x, layer.weight.val(), b.val(), Some(add), arith),
        _ => add + linear(layer, x, p),
    }
}

/// The host arithmetic of the fused epilogues: no gradient (they have no backward).
fn fused_on_host<const D: usize>(layer: &Linear, x: &Tensor<D>, p: Precision) -> Option<Arith> {
    let device = x.device();
    (!device.is_autodiff() && layer.bias.is_some())
        .then(|| on_host(&device, p))
        .flatten()
}

/// `layer(x)` with its matmul computed in `p`; the bias is added in f32.
pub fn linear<const D: usize>(layer: &Linear, x: Tensor<D>, p: Precision) -> Tensor<D> {
    if let Some(arith) = on_host(&x.device(), p) {
        return dense(x, layer.weight.val(), layer.bias.as_ref().map(|b| b.val()), arith);
    }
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
    fn f32_is_the_layer_itself_and_the_host_kernels_have_bf16_only() {
        let device = crate::backend::inference_device();
        let layer = crate::init::Seeder::new(3).linear(8, 5, true, &device);
        let x = Tensor::<3>::random([2, 4, 8], Distribution::Normal(0.0, 1.0), &device);
        let a = crate::host::floats(linear(&layer, x.clone(), Precision::F32));
        let b = crate::host::floats(layer.forward(x.clone()));
        let err = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        assert!(err < 1e-5, "f32 linear differs from the layer by {err}");
        assert!(Precision::F32.supported_on(&device));
        if crate::backend::uses_host_kernels(&device) {
            assert!(!Precision::F16.supported_on(&device));
            assert_eq!(Precision::Bf16.supported_on(&device), Arith::Bf16.available());
            if Arith::Bf16.available() {
                // bf16 inputs (8 significant bits): within a few parts in 1e3 of f32.
                let h = crate::host::floats(linear(&layer, x, Precision::Bf16));
                let err = h.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
                let scale = b.iter().fold(0.0f32, |s, x| s.max(x.abs()));
                assert!(
                    err > 0.0 && err < 1e-2 * scale,
                    "bf16 linear off by {err} (scale {scale})"
                );
            }
        }
    }

    /// The fused epilogues at inference against burn's layer, ReLU and sum, on 61 rows (a
    /// 48-row task and a rest) in each arithmetic the CPU has (bf16 within its rounding).
    #[test]
    fn fused_epilogues_match_the_composition() {
        use burn::tensor::activation::relu;

        let device = crate::backend::inference_device();
        if !crate::backend::uses_host_kernels(&device) || !Arith::F32.available() {
            eprintln!("no host kernels here: skipped");
            return;
        }
        let layer = crate::init::Seeder::new(3).linear(40, 37, true, &device);
        let x = Tensor::<3>::random([1, 61, 40], Distribution::Normal(0.0, 1.0), &device);
        let add = Tensor::<3>::random([1, 61, 37], Distribution::Normal(0.0, 1.0), &device);
        let want_relu = crate::host::floats(relu(layer.forward(x.clone())));
        let want_add = crate::host::floats(add.clone() + layer.forward(x.clone()));
        for (p, tolerance) in [(Precision::F32, 1e-5), (Precision::Bf16, 5e-2)] {
            if host_arith(p).is_none() {
                continue;
            }
            let got_relu = crate::host::floats(linear_relu(&layer, x.clone(), p));
            let got_add = crate::host::floats(linear_add(&layer, x.clone(), add.clone(), p));
            let err = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max);
            assert!(err(&got_relu, &want_relu) < tolerance, "{p:?} relu");
            assert!(err(&got_add, &want_add) < tolerance, "{p:?} sum");
            assert!(got_relu.contains(&0.0) && got_relu.iter().all(|&v| v >= 0.0));
        }
    }
}
