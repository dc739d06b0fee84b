//! The transformer's position-wise feed-forward: `x + W2 relu(W1 h + b1) + b2` (burn-nn's
//! `PositionWiseFeedForward` without dropout, the residual fused into the second product).

use burn::module::Module;
use burn::nn::Linear;
use burn::tensor::{Device, Tensor};

use superreg_kernels::init::Seeder;
use superreg_kernels::precision::{Precision, linear_add, linear_relu};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeedForwardConfig {
    pub d_model: usize,
    /// The hidden width.
    pub d_ff: usize,
}

impl FeedForwardConfig {
    /// The inner then the outer projection, drawn in that order from `seeder`.
    pub fn init(&self, seeder: &mut Seeder, device: &Device) -> FeedForward {
        FeedForward {
            linear_inner: seeder.linear(self.d_model, self.d_ff, true, device),
            linear_outer: seeder.linear(self.d_ff, self.d_model, true, device),
        }
    }
}

#[derive(Module, Debug)]
pub struct FeedForward {
    pub linear_inner: Linear,
    pub linear_outer: Linear,
}

impl FeedForward {
    /// `residual + W2 relu(W1 h + b1) + b2` for `h [B, N, d_model]`.
    pub fn forward(&self, h: Tensor<3>, residual: Tensor<3>, p: Precision) -> Tensor<3> {
        linear_add(&self.linear_outer, linear_relu(&self.linear_inner, h, p), residual, p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::TensorData;

    /// Against the two products and the ReLU written out in f64.
    #[test]
    fn matches_the_formula_in_f64() {
        let device = crate::inference_device();
        let (d, f, n) = (4, 6, 3);
        let ff = FeedForwardConfig { d_model: d, d_ff: f }.init(&mut Seeder::new(3), &device);
        let x: Vec<f32> = (0..n * d).map(|i| ((i as f32) * 0.7).cos()).collect();
        let r: Vec<f32> = (0..n * d).map(|i| i as f32 * 0.01).collect();
        let t = |v: &[f32]| Tensor::<3>::from_data(TensorData::new(v.to_vec(), [1, n, d]), &device);
        let got = superreg_kernels::host::floats(ff.forward(t(&x), t(&r), Precision::F32));
        let host = |l: &Linear| -> (Vec<f32>, Vec<f32>) {
            (
                superreg_kernels::host::floats(l.weight.val()),
                superreg_kernels::host::floats(l.bias.as_ref().unwrap().val()),
            )
        };
        let ((w1, b1), (w2, b2)) = (host(&ff.linear_inner), host(&ff.linear_outer));
        for row in 0..n {
            let hidden: Vec<f64> = (0..f)
                .map(|o| {
                    (b1[o] as f64
                        + (0..d)
                            .map(|i| x[row * d + i] as f64 * w1[i * f + o] as f64)
                            .sum::<f64>())
                    .max(0.0)
                })
                .collect();
            for o in 0..d {
                let want = r[row * d + o] as f64
                    + b2[o] as f64
                    + (0..f).map(|i| hidden[i] * w2[i * d + o] as f64).sum::<f64>();
                let g = got[row * d + o] as f64;
                assert!((g - want).abs() < 1e-5, "row {row} channel {o}: {g} against {want}");
            }
        }
    }
}
