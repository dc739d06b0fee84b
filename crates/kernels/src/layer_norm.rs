//! LayerNorm over the last dimension in one pass per row, on the host at inference, with the
//! sum that follows it fused in (the position encoding added before each attention). burn's
//! composition (`ModuleOps::layer_norm`'s default, which burn-ndarray keeps) is seven ops,
//! each a pass over the features with a temporary of their size; the transformer runs 38 of
//! them on a 3DMatch pair. Training keeps burn's, which has the gradient.

// burn-ndarray is deprecated upstream, but it is our fastest CPU backend (see backend.rs).
#![allow(deprecated)]

use burn::backend::{Backend, Dispatch, TensorMetadata, backend_extension, tensor::FloatTensor};
use burn::nn::LayerNorm;
use burn::tensor::Tensor;
use rayon::prelude::*;

use crate::host::{values, write};
use crate::simd::lane_sum;

/// The epsilon of every LayerNorm of the model (burn's and PyTorch's default). burn keeps a
/// built layer's epsilon private, so the layers are built with this one and the host op reads
/// it from here.
pub const EPSILON: f64 = 1e-5;

#[backend_extension(NdArray: cfg(feature = "ndarray"))]
pub trait LayerNormOps: Backend {
    /// `(x - mean) / sqrt(var + EPSILON) * gamma + beta` over the last dimension.
    fn layer_norm(x: FloatTensor<Self>, gamma: FloatTensor<Self>, beta: FloatTensor<Self>) -> FloatTensor<Self> {
        forward::<Self>(x, gamma, beta, None)
    }

    /// The same plus `add` (of `x`'s shape).
    fn layer_norm_add(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        add: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        forward::<Self>(x, gamma, beta, Some(add))
    }
}

#[cfg(feature = "ndarray")]
impl LayerNormOps for burn::backend::NdArray {}

fn forward<B: Backend>(
    x: FloatTensor<B>,
    gamma: FloatTensor<B>,
    beta: FloatTensor<B>,
    add: Option<FloatTensor<B>>,
) -> FloatTensor<B> {
    let shape = x.shape();
    let (xv, g, b) = (values::<B>(&x), values::<B>(&gamma), values::<B>(&beta));
    let addv = add.as_ref().map(|a| values::<B>(a));
    assert!(
        addv.as_ref().is_none_or(|a| a.len() == xv.len()),
        "layer_norm_add: the sum must have the input's shape"
    );
    let d = g.len().max(1);
    let mut out = vec![0.0f32; xv.len()];
    out.par_chunks_mut(d).enumerate().for_each(|(r, o)| {
        let row = &xv[r * d..(r + 1) * d];
        // Two passes over the row (in L1): the mean, then the centred squares, as burn does;
        // 16-lane sums (a plain fold was most of the op's time).
        let mean = lane_sum(|i| row[i], d) / d as f32;
        let var = lane_sum(|i| (row[i] - mean) * (row[i] - mean), d) / d as f32;
        let inv = 1.0 / (var + EPSILON as f32).sqrt();
        for (j, (o, &v)) in o.iter_mut().zip(row).enumerate() {
            *o = (v - mean) * inv * g[j] + b[j];
        }
        if let Some(a) = &addv {
            o.iter_mut().zip(&a[r * d..(r + 1) * d]).for_each(|(o, &a)| *o += a);
        }
    });
    write::<B>(out, shape.as_slice(), &x)
}

/// `layer(x) (+ add)`: on the host op where it applies (burn-ndarray, no gradient, a layer
/// with a bias), else burn's layer and a sum.
pub fn layer_norm<const D: usize>(layer: &LayerNorm, x: Tensor<D>, add: Option<Tensor<D>>) -> Tensor<D> {
    let device = x.device();
    let host = !device.is_autodiff() && crate::backend::uses_host_kernels(&device);
    match (&layer.beta, host) {
        (Some(beta), true) => {
            let (x, g, b) = (
                x.into_dispatch(),
                layer.gamma.val().into_dispatch(),
                beta.val().into_dispatch(),
            );
            Tensor::from_dispatch(match add {
                Some(a) => <Dispatch as LayerNormOps>::layer_norm_add(x, g, b, a.into_dispatch()),
                None => <Dispatch as LayerNormOps>::layer_norm(x, g, b),
            })
        }
        _ => match add {
            Some(a) => layer.forward(x) + a,
            None => layer.forward(x),
        },
    }
}

#[cfg(test)]
mod tests {
    use burn::nn::LayerNormConfig;
    use burn::tensor::{Distribution, Tensor};

    use super::*;

    /// Against an f64 LayerNorm of the same values, with and without the sum, on rows whose
    /// mean is far from zero (where a one-pass variance would lose digits).
    #[test]
    fn matches_f64_with_and_without_the_sum() {
        let device = crate::backend::inference_device();
        if !crate::backend::uses_host_kernels(&device) {
            eprintln!("not burn-ndarray: the host op does not apply; skipped");
            return;
        }
        let (rows, d) = (37, 48);
        let mut layer = LayerNormConfig::new(d).with_epsilon(EPSILON).init(&device);
        let gamma = Tensor::<1>::random([d], Distribution::Normal(1.0, 0.3), &device);
        let beta = Tensor::<1>::random([d], Distribution::Normal(0.0, 0.3), &device);
        layer.gamma = burn::module::Param::from_tensor(gamma.clone());
        layer.beta = Some(burn::module::Param::from_tensor(beta.clone()));
        let x = Tensor::<3>::random([1, rows, d], Distribution::Normal(0.0, 1.0), &device).add_scalar(40.0);
        let add = Tensor::<3>::random([1, rows, d], Distribution::Normal(0.0, 1.0), &device);
        let (xv, av) = (crate::host::floats(x.clone()), crate::host::floats(add.clone()));
        let (g, b) = (crate::host::floats(gamma), crate::host::floats(beta));
        let want = |with_add: bool| -> Vec<f64> {
            let mut out = Vec::new();
            for r in 0..rows {
                let row: Vec<f64> = xv[r * d..(r + 1) * d].iter().map(|&v| v as f64).collect();
                let mean = row.iter().sum::<f64>() / d as f64;
                let var = row.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / d as f64;
                for j in 0..d {
                    let a = if with_add { av[r * d + j] as f64 } else { 0.0 };
                    out.push((row[j] - mean) / (var + EPSILON).sqrt() * g[j] as f64 + b[j] as f64 + a);
                }
            }
            out
        };
        for with_add in [false, true] {
            let got = crate::host::floats(layer_norm(&layer, x.clone(), with_add.then(|| add.clone())));
            let err = got
                .iter()
                .zip(want(with_add))
                .map(|(a, b)| (*a as f64 - b).abs())
                .fold(0.0, f64::max);
            assert!(err < 2e-4, "add {with_add}: off by {err}");
        }
    }
}
