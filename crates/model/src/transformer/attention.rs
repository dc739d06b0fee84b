//! Multi-head scaled dot-product attention (torch's `nn.MultiheadAttention` without dropout)
//! over the kernels crate's fused attention, which skips padded keys. The transformer's
//! self- and cross-attention are both this module; another kind of attention is a file like
//! this one with its own config.

use burn::module::Module;
use burn::nn::Linear;
use burn::tensor::{Device, Tensor};

use superreg_kernels::attention::attention;
use superreg_kernels::init::Seeder;
use superreg_kernels::precision::{Precision, linear, linear_add};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttentionConfig {
    pub d_model: usize,
    /// `d_model` splits into this many heads of `d_model / heads`.
    pub heads: usize,
}

impl AttentionConfig {
    /// Query, key, value and output projections, drawn in that order from `seeder`.
    pub fn init(&self, seeder: &mut Seeder, device: &Device) -> Attention {
        let d = self.d_model;
        Attention {
            query: seeder.linear(d, d, true, device),
            key: seeder.linear(d, d, true, device),
            value: seeder.linear(d, d, true, device),
            output: seeder.linear(d, d, true, device),
            heads: self.heads,
        }
    }
}

#[derive(Module, Debug)]
pub struct Attention {
    pub query: Linear,
    pub key: Linear,
    pub value: Linear,
    pub output: Linear,
    pub heads: usize,
}

impl Attention {
    /// `q [B, N, D]` attends to `kv [B, M, D]`, of which batch `b` has `key_lengths[b]` valid rows.
    /// `residual + attention(q, kv)`.
    pub fn forward(
        &self,
        q: Tensor<3>,
        kv: Tensor<3>,
        key_lengths: &[usize],
        residual: Tensor<3>,
        p: Precision,
    ) -> Tensor<3> {
        let (k, v) = (linear(&self.key, kv.clone(), p), linear(&self.value, kv, p));
        let context = attention(linear(&self.query, q, p), k, v, self.heads, key_lengths, p);
        linear_add(&self.output, context, residual, p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::TensorData;

    /// Against softmax attention written out in f64 on the host, with a padded key row
    /// that must not count.
    #[test]
    fn matches_attention_in_f64() {
        let device = crate::inference_device();
        let (d, heads, n, m) = (8, 2, 3, 4);
        let a = AttentionConfig { d_model: d, heads }.init(&mut Seeder::new(5), &device);
        let val = |i: usize, s: f64| ((i as f64 * 0.37 + s).sin() * 0.8) as f32;
        let q: Vec<f32> = (0..n * d).map(|i| val(i, 0.1)).collect();
        let kv: Vec<f32> = (0..m * d).map(|i| val(i, 1.3)).collect();
        let tensor =
            |v: &[f32], rows: usize| Tensor::<3>::from_data(TensorData::new(v.to_vec(), [1, rows, d]), &device);
        let valid = 3; // the fourth key row is padding
        let got = superreg_kernels::host::floats(a.forward(
            tensor(&q, n),
            tensor(&kv, m),
            &[valid],
            Tensor::zeros([1, n, d], &device),
            Precision::F32,
        ));
        let weights = |l: &Linear| {
            let w: Vec<f32> = superreg_kernels::host::floats(l.weight.val());
            let b: Vec<f32> = superreg_kernels::host::floats(l.bias.as_ref().unwrap().val());
            (w, b)
        };
        // burn's Linear is `x W + b` with `W [d_in, d_out]`.
        let project = |l: &Linear, x: &[f32], rows: usize| -> Vec<f64> {
            let (w, b) = weights(l);
            let mut out = vec![0.0; rows * d];
            for r in 0..rows {
                for o in 0..d {
                    out[r * d + o] =
                        b[o] as f64 + (0..d).map(|i| x[r * d + i] as f64 * w[i * d + o] as f64).sum::<f64>();
                }
            }
            out
        };
        let (qp, kp, vp) = (
            project(&a.query, &q, n),
            project(&a.key, &kv, m),
            project(&a.value, &kv, m),
        );
        let dh = d / heads;
        let mut context = vec![0.0f32; n * d];
        for h in 0..heads {
            for i in 0..n {
                let s: Vec<f64> = (0..valid)
                    .map(|j| {
                        (0..dh)
                            .map(|c| qp[i * d + h * dh + c] * kp[j * d + h * dh + c])
                            .sum::<f64>()
                            / (dh as f64).sqrt()
                    })
                    .collect();
                let top = s.iter().cloned().fold(f64::MIN, f64::max);
                let e: Vec<f64> = s.iter().map(|v| (v - top).exp()).collect();
                let z: f64 = e.iter().sum();
                for c in 0..dh {
                    context[i * d + h * dh + c] =
                        ((0..valid).map(|j| e[j] * vp[j * d + h * dh + c]).sum::<f64>() / z) as f32;
                }
            }
        }
        let want = project(&a.output, &context, n);
        for (g, w) in got.iter().zip(&want) {
            assert!((*g as f64 - w).abs() < 1e-4, "{g} against {w}");
        }
    }
}
