//! Softmax with a fused backward pass. Burn composes softmax from max, sub, exp, sum and div,
//! so autodiff records five operations with broadcasting reductions; on a `[4, 1000, 1000]`
//! correlation that backward costs ~6x the forward. This extension records one operation
//! whose gradient is `y * (g - sum(g * y))`.

// burn-ndarray is deprecated upstream, but it is our fastest CPU backend (see backend.rs).
#![allow(deprecated)]

use burn::backend::autodiff::checkpoint::{base::Checkpointer, strategy::CheckpointStrategy};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind, unary};
use burn::backend::{Autodiff, Backend, Dispatch, backend_extension, tensor::FloatTensor};
use burn::tensor::Tensor;

#[backend_extension(
    NdArray: cfg(feature = "ndarray"),
    Cube: cfg(feature = "wgpu"),
    Autodiff,
)]
pub trait FusedSoftmaxOps: Backend {
    /// Softmax along `dim`.
    fn fused_softmax(tensor: FloatTensor<Self>, dim: usize) -> FloatTensor<Self> {
        Self::softmax(tensor, dim)
    }
}

#[cfg(feature = "ndarray")]
impl FusedSoftmaxOps for burn::backend::NdArray {}

#[cfg(feature = "wgpu")]
impl FusedSoftmaxOps for burn::backend::Cube {}

#[derive(Debug)]
struct SoftmaxBackward;

impl<B: Backend> Backward<B, 1> for SoftmaxBackward {
    /// The forward output and the dimension.
    type State = (FloatTensor<B>, usize);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let (y, dim) = ops.state;
        unary::<B, _>(ops.parents, ops.node, grads, |g| {
            let gy = B::float_mul(g.clone(), y.clone());
            let s = B::float_sum_dim(gy, dim);
            B::float_mul(y, B::float_sub(g, s))
        });
    }
}

impl<B: Backend + FusedSoftmaxOps, C: CheckpointStrategy> FusedSoftmaxOps for Autodiff<B, C> {
    fn fused_softmax(tensor: FloatTensor<Self>, dim: usize) -> FloatTensor<Self> {
        let guard = tensor.node();
        let y = B::softmax(tensor.into_primitive(), dim);
        match SoftmaxBackward.prepare::<C>([guard]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish((y.clone(), dim), y),
            OpsKind::UnTracked(prep) => prep.finish(y),
        }
    }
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
        let device = crate::training_device();
        // f64 where the backend has it: under lavapipe, burn's own (composed) softmax backward
        // returns NaN in f64 on wgpu, so the reference comparison runs in f32 there.
        let dtype = if crate::BACKEND == "wgpu" {
            DType::F32
        } else {
            DType::F64
        };
        let x = Tensor::<3>::random([2, 5, 7], Distribution::Normal(0.0, 2.0), &device).cast(dtype);
        let w = Tensor::<3>::random([2, 5, 7], Distribution::Normal(0.0, 1.0), &device).cast(dtype);
        for dim in [1, 2] {
            let a = x.clone().require_grad();
            let b = x.clone().require_grad();
            let ya = super::softmax(a.clone(), dim);
            let yb = burn::tensor::activation::softmax(b.clone(), dim);
            let diff = |p: Tensor<3>, q: Tensor<3>| {
                p.sub(q)
                    .abs()
                    .max()
                    .into_data()
                    .convert::<f64>()
                    .try_into_vec::<f64>()
                    .unwrap()[0]
            };
            // Loose enough for GPU backends that reduce in another order or lack f64.
            let fwd = diff(ya.clone(), yb.clone());
            assert!(fwd < 1e-6, "forward differs by {fwd}");
            let ga = (ya * w.clone()).sum().backward();
            let gb = (yb * w.clone()).sum().backward();
            let bwd = diff(a.grad(&ga).unwrap(), b.grad(&gb).unwrap());
            assert!(bwd < 1e-6, "backward differs by {bwd}");
        }
    }
}
