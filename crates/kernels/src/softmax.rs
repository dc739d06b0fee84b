//! Softmax with a fused backward pass. Burn composes softmax from max, sub, exp, sum and div,
//! so autodiff records five operations with broadcasting reductions; on a `[4, 1000, 1000]`
//! correlation that backward costs ~6x the forward. This extension records one operation
//! whose gradient is `y * (g - sum(g * y))`. On burn-ndarray, whose broadcasting kernels take
//! a slow per-element path, both directions run as row loops on the host (rayon) when the
//! softmax is over the last dimension.

// burn-ndarray is deprecated upstream, but it is our fastest CPU backend (see backend.rs).
#![allow(deprecated)]

use burn::backend::autodiff::checkpoint::{base::Checkpointer, strategy::CheckpointStrategy};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind, unary};
use std::sync::Arc;

use burn::backend::{Autodiff, Backend, Dispatch, TensorMetadata, backend_extension, tensor::FloatTensor};
use burn::tensor::{Shape, Tensor, TensorData};

#[backend_extension(
    NdArray: cfg(feature = "ndarray"),
    Cube: cfg(feature = "cube"),
    Autodiff,
)]
pub trait FusedSoftmaxOps: Backend {
    /// Softmax along `dim`.
    fn fused_softmax(tensor: FloatTensor<Self>, dim: usize) -> FloatTensor<Self> {
        Self::softmax(tensor, dim)
    }

    /// Softmax over the last dimension of `[B, ..., M]` where batch `b` has only
    /// `lengths[b]` valid keys: the others get probability 0 (attention key padding).
    fn fused_masked_softmax(tensor: FloatTensor<Self>, lengths: Arc<Vec<usize>>) -> FloatTensor<Self> {
        composed_masked::<Self>(tensor, &lengths, composed_forward::<Self>)
    }

    /// The input gradient `y * (g - sum_dim(g * y))` from the output `y` and its gradient `g`.
    fn fused_softmax_backward(y: FloatTensor<Self>, g: FloatTensor<Self>, dim: usize) -> FloatTensor<Self> {
        composed_backward::<Self>(y, g, dim)
    }
}

/// `0` for valid keys, `-1e9` for padded ones: `[B, M]` values for a `[B, 1, ..., 1, M]`
/// tensor, expanded (not copied) to the scores' shape on the device.
fn padding_bias(b: usize, m: usize, lengths: &[usize]) -> Vec<f32> {
    lengths
        .iter()
        .take(b)
        .flat_map(|&len| (0..m).map(move |j| if j < len { 0.0 } else { -1e9 }))
        .collect()
}

/// The masked softmax from a `softmax` of the backend: the padded keys' scores shifted by
/// `-1e9`.
fn composed_masked<B: Backend>(
    tensor: FloatTensor<B>,
    lengths: &[usize],
    softmax: fn(FloatTensor<B>, usize) -> FloatTensor<B>,
) -> FloatTensor<B> {
    let shape = tensor.shape();
    let dims = shape.as_slice();
    let (b, m) = (dims[0], dims[dims.len() - 1]);
    let last = shape.num_dims() - 1;
    if lengths.iter().take(b).all(|&l| l >= m) {
        return softmax(tensor, last);
    }
    let mut small = vec![1; dims.len()];
    small[0] = b;
    small[last] = m;
    let bias = B::float_from_data(
        TensorData::new(padding_bias(b, m, lengths), Shape::from(small)).convert_dtype(tensor.dtype()),
        &tensor.device(),
    );
    softmax(B::float_add(tensor, B::float_expand(bias, shape.clone())), last)
}

fn composed_forward<B: Backend>(t: FloatTensor<B>, dim: usize) -> FloatTensor<B> {
    B::softmax(t, dim)
}

fn composed_backward<B: Backend>(y: FloatTensor<B>, g: FloatTensor<B>, dim: usize) -> FloatTensor<B> {
    let gy = B::float_mul(g.clone(), y.clone());
    let s = B::float_sum_dim(gy, dim);
    B::float_mul(y, B::float_sub(g, s))
}

/// Softmax and its backward with the reductions of [`AxisReduceOps`] (a cube of threads a
/// row on the unfused Cube backends, rather than one thread a row of superpoints).
#[cfg(feature = "cube")]
mod by_axis {
    use burn::backend::tensor::FloatTensor;

    use crate::reduce::AxisReduceOps;

    pub fn forward<B: AxisReduceOps>(t: FloatTensor<B>, dim: usize) -> FloatTensor<B> {
        let shifted = B::float_sub(t.clone(), B::axis_max_detached(t, dim));
        let e = B::float_exp(shifted);
        B::float_div(e.clone(), B::axis_sum(e, dim))
    }

    pub fn backward<B: AxisReduceOps>(y: FloatTensor<B>, g: FloatTensor<B>, dim: usize) -> FloatTensor<B> {
        let s = B::axis_sum(B::float_mul(g.clone(), y.clone()), dim);
        B::float_mul(y, B::float_sub(g, s))
    }
}

/// Row loops over the last dimension, on burn-ndarray's arrays directly.
#[cfg(feature = "ndarray")]
mod rows {
    use burn::backend::{NdArray, TensorMetadata, tensor::FloatTensor};
    use burn::tensor::DType;
    use rayon::prelude::*;

    use crate::host::{read, write};
    use crate::simd::{softmax_backward_row, softmax_row};

    /// Values and row length when `dim` is the last dimension of an f32 tensor.
    fn last(t: &FloatTensor<NdArray>, dim: usize) -> Option<(Vec<f32>, usize)> {
        let shape = t.shape();
        if dim + 1 != shape.num_dims() || t.dtype() != DType::F32 {
            return None;
        }
        Some((read::<NdArray>(t.clone()), shape[dim].max(1)))
    }

    pub fn forward(t: &FloatTensor<NdArray>, dim: usize) -> Option<FloatTensor<NdArray>> {
        let (mut v, n) = last(t, dim)?;
        v.par_chunks_mut(n).for_each(softmax_row);
        Some(write::<NdArray>(v, t.shape().as_slice(), t))
    }

    pub fn masked_forward(t: &FloatTensor<NdArray>, lengths: &[usize]) -> Option<FloatTensor<NdArray>> {
        let shape = t.shape();
        let (mut v, n) = last(t, shape.num_dims() - 1)?;
        let rows_per_batch = (shape.num_elements() / (shape[0] * n)).max(1);
        v.par_chunks_mut(n).enumerate().for_each(|(r, row)| {
            let (valid, padded) = row.split_at_mut(lengths[r / rows_per_batch].min(n));
            softmax_row(valid);
            padded.iter_mut().for_each(|x| *x = 0.0);
        });
        Some(write::<NdArray>(v, shape.as_slice(), t))
    }

    pub fn backward(y: &FloatTensor<NdArray>, g: &FloatTensor<NdArray>, dim: usize) -> Option<FloatTensor<NdArray>> {
        let (yv, n) = last(y, dim)?;
        let mut gv = read::<NdArray>(g.clone());
        gv.par_chunks_mut(n)
            .zip(yv.par_chunks(n))
            .for_each(|(gr, yr)| softmax_backward_row(gr, yr));
        Some(write::<NdArray>(gv, y.shape().as_slice(), y))
    }
}

#[cfg(feature = "ndarray")]
impl FusedSoftmaxOps for burn::backend::NdArray {
    fn fused_softmax(tensor: FloatTensor<Self>, dim: usize) -> FloatTensor<Self> {
        rows::forward(&tensor, dim).unwrap_or_else(|| composed_forward::<Self>(tensor, dim))
    }

    fn fused_masked_softmax(tensor: FloatTensor<Self>, lengths: Arc<Vec<usize>>) -> FloatTensor<Self> {
        rows::masked_forward(&tensor, &lengths)
            .unwrap_or_else(|| composed_masked::<Self>(tensor, &lengths, composed_forward::<Self>))
    }

    fn fused_softmax_backward(y: FloatTensor<Self>, g: FloatTensor<Self>, dim: usize) -> FloatTensor<Self> {
        rows::backward(&y, &g, dim).unwrap_or_else(|| composed_backward::<Self>(y, g, dim))
    }
}

#[cfg(feature = "cube")]
impl FusedSoftmaxOps for burn::backend::Cube {
    fn fused_softmax(tensor: FloatTensor<Self>, dim: usize) -> FloatTensor<Self> {
        by_axis::forward::<Self>(tensor, dim)
    }

    fn fused_masked_softmax(tensor: FloatTensor<Self>, lengths: Arc<Vec<usize>>) -> FloatTensor<Self> {
        composed_masked::<Self>(tensor, &lengths, by_axis::forward::<Self>)
    }

    fn fused_softmax_backward(y: FloatTensor<Self>, g: FloatTensor<Self>, dim: usize) -> FloatTensor<Self> {
        by_axis::backward::<Self>(y, g, dim)
    }
}

#[derive(Debug)]
struct SoftmaxBackward;

impl<B: Backend + FusedSoftmaxOps> Backward<B, 1> for SoftmaxBackward {
    /// The forward output and the dimension.
    type State = (FloatTensor<B>, usize);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let (y, dim) = ops.state;
        unary::<B, _>(ops.parents, ops.node, grads, |g| B::fused_softmax_backward(y, g, dim));
    }
}

impl<B: Backend + FusedSoftmaxOps, C: CheckpointStrategy> FusedSoftmaxOps for Autodiff<B, C> {
    fn fused_softmax(tensor: FloatTensor<Self>, dim: usize) -> FloatTensor<Self> {
        let guard = tensor.node();
        let y = B::fused_softmax(tensor.into_primitive(), dim);
        match SoftmaxBackward.prepare::<C>([guard]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish((y.clone(), dim), y),
            OpsKind::UnTracked(prep) => prep.finish(y),
        }
    }

    fn fused_masked_softmax(tensor: FloatTensor<Self>, lengths: Arc<Vec<usize>>) -> FloatTensor<Self> {
        let guard = tensor.node();
        let dim = tensor.shape().num_dims() - 1;
        let y = B::fused_masked_softmax(tensor.into_primitive(), lengths);
        match SoftmaxBackward.prepare::<C>([guard]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish((y.clone(), dim), y),
            OpsKind::UnTracked(prep) => prep.finish(y),
        }
    }
}

/// Softmax over the last dimension of `[B, ..., M]` with `lengths[b]` valid keys per batch
/// (padded keys get probability 0; their gradient is zero too).
pub fn masked_softmax<const D: usize>(tensor: Tensor<D>, lengths: Vec<usize>) -> Tensor<D> {
    Tensor::from_dispatch(<Dispatch as FusedSoftmaxOps>::fused_masked_softmax(
        tensor.into_dispatch(),
        Arc::new(lengths),
    ))
}

/// Softmax of `tensor` along `dim` (non-negative) with the fused backward.
pub fn softmax<const D: usize>(tensor: Tensor<D>, dim: usize) -> Tensor<D> {
    assert!(dim < D, "softmax: dim {dim} out of range for a {D}-d tensor");
    Tensor::from_dispatch(<Dispatch as FusedSoftmaxOps>::fused_softmax(
        tensor.into_dispatch(),
        dim,
    ))
}

#[cfg(test)]
mod tests {
    use burn::tensor::{DType, Distribution, Tensor};

    #[test]
    fn matches_burn_softmax_forward_and_backward() {
        let device = crate::backend::training_device();
        // f64 where the backend has it: under lavapipe, burn's own (composed) softmax backward
        // returns NaN in f64 on wgpu, so the reference comparison runs in f32 there.
        let dtype = if crate::BACKEND == "wgpu" {
            DType::F32
        } else {
            DType::F64
        };
        let x = Tensor::<3>::random([2, 5, 7], Distribution::Normal(0.0, 2.0), &device).cast(dtype);
        let w = Tensor::<3>::random([2, 5, 7], Distribution::Normal(0.0, 1.0), &device).cast(dtype);
        // dim 2 is the host path on ndarray (in f32), dim 1 the composed one.
        for (dim, dtype) in [(1, dtype), (2, dtype), (2, DType::F32)] {
            let x = x.clone().cast(dtype);
            let w = w.clone().cast(dtype);
            let a = x.clone().require_grad();
            let b = x.clone().require_grad();
            let ya = super::softmax(a.clone(), dim);
            let yb = burn::tensor::activation::softmax(b.clone(), dim);
            let diff = |p: Tensor<3>, q: Tensor<3>| crate::host::floats_f64(p.sub(q).abs().max())[0];
            // Loose enough for GPU backends that reduce in another order or lack f64.
            let fwd = diff(ya.clone(), yb.clone());
            let tol = if dtype == DType::F32 { 1e-5 } else { 1e-6 };
            assert!(fwd < tol, "forward differs by {fwd}");
            let ga = (ya * w.clone()).sum().backward();
            let gb = (yb * w.clone()).sum().backward();
            let bwd = diff(a.grad(&ga).unwrap(), b.grad(&gb).unwrap());
            assert!(bwd < tol, "backward differs by {bwd}");
        }
    }

    #[test]
    fn masked_softmax_ignores_padded_keys() {
        let device = crate::backend::training_device();
        let x = Tensor::<4>::random([2, 3, 4, 6], Distribution::Normal(0.0, 2.0), &device);
        let w = Tensor::<4>::random([2, 3, 4, 6], Distribution::Normal(0.0, 1.0), &device);
        let a = x.clone().require_grad();
        let y = super::masked_softmax(a.clone(), vec![6, 4]);
        let ga = (y.clone() * w.clone()).sum().backward();
        // Reference: the unpadded softmax of each batch's valid keys.
        let ref_in = x.clone().require_grad();
        let p0 = burn::tensor::activation::softmax(ref_in.clone().slice([0..1, 0..3, 0..4, 0..6]), 3);
        let p1 = burn::tensor::activation::softmax(ref_in.clone().slice([1..2, 0..3, 0..4, 0..4]), 3);
        let loss = (p0.clone() * w.clone().slice([0..1, 0..3, 0..4, 0..6])).sum()
            + (p1.clone() * w.clone().slice([1..2, 0..3, 0..4, 0..4])).sum();
        let gb = loss.backward();
        let host = crate::host::floats_f64::<4>;
        let close = |p: Vec<f64>, q: Vec<f64>| p.iter().zip(&q).all(|(a, b)| (a - b).abs() < 1e-5);
        assert!(close(host(y.clone().slice([0..1, 0..3, 0..4, 0..6])), host(p0)));
        assert!(close(host(y.clone().slice([1..2, 0..3, 0..4, 0..4])), host(p1)));
        assert!(host(y.slice([1..2, 0..3, 0..4, 4..6])).iter().all(|&v| v == 0.0));
        assert!(close(host(a.grad(&ga).unwrap()), host(ref_in.grad(&gb).unwrap())));
    }
}
