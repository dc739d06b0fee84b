//! Weighted Kabsch-Umeyama as a differentiable, batched burn operation.
//!
//! Centroids, the cross-covariance and the translation are plain tensor operations; the 3x3
//! rotation step is a backend extension solved on the host in f64 (Horn's quaternion form, see
//! `superreg_geometry::horn`) with a hand-written analytic backward pass registered with
//! burn's autodiff. The host step reads 9 numbers per pair, so it costs the same on every
//! backend.

// burn-ndarray is deprecated upstream, but it is our fastest CPU backend (see backend.rs).
#![allow(deprecated)]

use burn::backend::autodiff::checkpoint::{base::Checkpointer, strategy::CheckpointStrategy};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind, unary};
use burn::backend::{Autodiff, Backend, Dispatch, TensorMetadata, backend_extension, tensor::FloatTensor};
use burn::tensor::{Shape, Tensor, TensorData};
use nalgebra::Matrix3;
use superreg_geometry::horn::{HornSolution, horn_backward, horn_rotation};

use superreg_kernels::host::read_f64;

/// The rotation step of weighted Kabsch: `[B, 3, 3]` cross-covariances in, rotations out.
#[backend_extension(
    NdArray: cfg(feature = "ndarray"),
    Cube: cfg(feature = "cube"),
    Autodiff,
)]
pub trait KabschOps: Backend {
    /// Rotation maximising `tr(R H)` for each `H` of the batch.
    fn kabsch_rotation(covariance: FloatTensor<Self>) -> FloatTensor<Self> {
        host_rotation::<Self>(covariance).0
    }
}

#[cfg(feature = "ndarray")]
impl KabschOps for burn::backend::NdArray {}

#[cfg(feature = "cube")]
impl KabschOps for burn::backend::Cube {}

fn matrices(values: &[f64]) -> Vec<Matrix3<f64>> {
    values.chunks_exact(9).map(Matrix3::from_row_slice).collect()
}

fn to_device<B: Backend>(ms: &[Matrix3<f64>], like: &FloatTensor<B>) -> FloatTensor<B> {
    let flat: Vec<f64> = ms.iter().flat_map(|m| m.transpose().as_slice().to_vec()).collect();
    let data = TensorData::new(flat, Shape::new([ms.len(), 3, 3])).convert_dtype(like.dtype());
    B::float_from_data(data, &like.device())
}

/// Forward pass on the host: rotations and the solutions the backward pass reuses.
fn host_rotation<B: Backend>(covariance: FloatTensor<B>) -> (FloatTensor<B>, Vec<HornSolution>) {
    let like = covariance.clone();
    let sols: Vec<HornSolution> = matrices(&read_f64::<B>(covariance)).iter().map(horn_rotation).collect();
    let rot: Vec<Matrix3<f64>> = sols.iter().map(|s| s.rotation).collect();
    (to_device::<B>(&rot, &like), sols)
}

#[derive(Debug)]
struct RotationBackward;

impl<B: Backend + KabschOps> Backward<B, 1> for RotationBackward {
    type State = Vec<HornSolution>;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let sols = ops.state;
        unary::<B, _>(ops.parents, ops.node, grads, |grad| {
            let like = grad.clone();
            let g: Vec<Matrix3<f64>> = matrices(&read_f64::<B>(grad))
                .iter()
                .zip(&sols)
                .map(|(g, s)| horn_backward(s, g))
                .collect();
            to_device::<B>(&g, &like)
        });
    }
}

impl<B: Backend + KabschOps, C: CheckpointStrategy> KabschOps for Autodiff<B, C> {
    fn kabsch_rotation(covariance: FloatTensor<Self>) -> FloatTensor<Self> {
        let guard = covariance.node();
        let (rot, sols) = host_rotation::<B>(covariance.into_primitive());
        match RotationBackward.prepare::<C>([guard]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish(sols, rot),
            OpsKind::UnTracked(prep) => prep.finish(rot),
        }
    }
}

/// The rotation step on tensors: `[B, 3, 3]` cross-covariances `H = sum_i w_i a_i b_i^T`.
pub fn kabsch_rotation(covariance: Tensor<3>) -> Tensor<3> {
    Tensor::from_dispatch(<Dispatch as KabschOps>::kabsch_rotation(covariance.into_dispatch()))
}

/// Weighted Kabsch-Umeyama for a batch: `src`, `tgt` `[B, K, 3]`, `weights` `[B, K]`
/// (non-negative; zero marks padding) give `(rotation [B, 3, 3], translation [B, 3])`
/// minimising `sum_i w_i |R src_i + t - tgt_i|^2`.
///
/// Weights are normalised by their sum, clamped below at 1e-6 as in the reference, so
/// all-zero weights give the identity. Gradients reach the points and the weights.
pub fn weighted_kabsch(src: Tensor<3>, tgt: Tensor<3>, weights: Tensor<2>) -> (Tensor<3>, Tensor<2>) {
    let total = weights.clone().sum_dim(1).clamp_min(1e-6); // [B, 1]
    let w = (weights / total).unsqueeze_dim::<3>(2); // [B, K, 1]
    let src_c = (src.clone() * w.clone()).sum_dim(1); // [B, 1, 3]
    let tgt_c = (tgt.clone() * w.clone()).sum_dim(1);
    let a = src - src_c.clone();
    let b = (tgt - tgt_c.clone()) * w;
    let h = a.swap_dims(1, 2).matmul(b); // [B, 3, 3]
    let r = kabsch_rotation(h);
    // t = c_b - R c_a, with centroids as row vectors: c_b - c_a R^T.
    let t = tgt_c - src_c.matmul(r.clone().swap_dims(1, 2));
    (r, t.squeeze_dim::<2>(1))
}
