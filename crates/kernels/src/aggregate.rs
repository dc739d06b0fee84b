//! The KPConv neighbourhood aggregation as one fused operation with a hand-written backward:
//! `A[q, k, c] = sum_l h[q, l, k] f[n(q, l), c] / count_q`, where `count_q` is the number of
//! neighbours whose features sum above zero (at least 1; the reference's normalisation,
//! treated as a constant as there). The convolution is then one `[Q, K C] x [K C, C_out]`
//! matmul. Composed from gather, batched matmul and broadcast division, the same step costs
//! ~10x more on burn-ndarray, most of it in the backward pass.
//!
//! Two paths, chosen by the device (`backend::uses_host_kernels`):
//! - burn-ndarray: influences and neighbour indices live on the host, so the operation runs
//!   there (rayon over queries) with a hand-written backward;
//! - the Cube backends (wgpu, CUDA): [`device_aggregate`] composes gather, batched matmul and a
//!   division from burn's own operations (GeoTransformer's form on CUDA), so the features
//!   never leave the device and autodiff records the backward.

// burn-ndarray is deprecated upstream, but it is our fastest CPU backend (see backend.rs).
#![allow(deprecated)]

use std::sync::Arc;

use burn::backend::autodiff::checkpoint::{base::Checkpointer, strategy::CheckpointStrategy};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind, unary};
use burn::backend::{Autodiff, Backend, Dispatch, backend_extension, tensor::FloatTensor};
use burn::tensor::Tensor;
use rayon::prelude::*;

use crate::gather::{RowGather, gather_rows};
use crate::host::{read, values, write};

mod avx512;
mod inference;
mod sites;

pub use inference::{kp_aggregate_sites, kp_conv_sites};
pub use sites::ConvSites;
use superreg_geometry::frames::{Frame, SIGN_TURNS, to_frame};

/// KPConv's linear influences `max(0, 1 - |s_j - q - k| / extent)` of the kernel points on
/// the neighbours `nb` of query point `q`, as `h [nb.len(), K]`; empty slots (an index past
/// `support`) get zero. With the query's local `frame` the offsets `s_j - q` are read in its
/// axes (the kernel turns with the neighbourhood), and each influence is the mean over the
/// frame's sign turns ([`SIGN_TURNS`]): the kernel made symmetric under them.
#[inline]
pub fn influence_row(
    q: &[f32; 3],
    support: &[[f32; 3]],
    nb: &[u32],
    (kernel, frame): (&[[f32; 3]], Option<&Frame>),
    extent: f32,
    h: &mut [f32],
) {
    let k = kernel.len();
    let influence = |rel: [f32; 3], kp: &[f32; 3]| {
        let d = ((rel[0] - kp[0]).powi(2) + (rel[1] - kp[1]).powi(2) + (rel[2] - kp[2]).powi(2)).sqrt();
        (1.0 - d / extent).max(0.0)
    };
    for (li, &j) in nb.iter().enumerate() {
        let row = &mut h[li * k..(li + 1) * k];
        let Some(s) = support.get(j as usize) else {
            row.fill(0.0);
            continue;
        };
        let rel = [s[0] - q[0], s[1] - q[1], s[2] - q[2]];
        match frame {
            None => {
                for (o, kp) in row.iter_mut().zip(kernel) {
                    *o = influence(rel, kp);
                }
            }
            Some(f) => {
                let local = to_frame(f, rel);
                let turns = SIGN_TURNS.map(|t| [0, 1, 2].map(|a| t[a] * local[a]));
                for (o, kp) in row.iter_mut().zip(kernel) {
                    *o = turns.iter().map(|t| influence(*t, kp)).sum::<f32>() * 0.25;
                }
            }
        }
    }
}

/// Whether each row of `f [rows, c]` sums above zero: the neighbours KPConv's normalisation
/// counts.
fn positive_rows(f: &[f32], c: usize) -> Vec<bool> {
    f.chunks_exact(c.max(1)).map(|r| r.iter().sum::<f32>() > 0.0).collect()
}

/// Neighbourhoods and kernel influences of one convolution, on the host.
#[derive(Debug, Clone)]
pub struct ConvGeometry {
    /// `[queries, limit]` indices into the supports; `supports` marks an empty slot.
    pub neighbors: Vec<u32>,
    /// `[queries, limit, kernel]`.
    pub influence: Vec<f32>,
    pub queries: usize,
    pub limit: usize,
    pub kernel: usize,
    pub supports: usize,
}

#[backend_extension(
    NdArray: cfg(feature = "ndarray"),
    Autodiff,
)]
pub trait AggregateOps: Backend {
    /// `features [supports, C]` -> `[queries, kernel * C]`.
    fn kp_aggregate(features: FloatTensor<Self>, geometry: Arc<ConvGeometry>) -> FloatTensor<Self> {
        host_forward::<Self>(features, &geometry).0
    }
}

#[cfg(feature = "ndarray")]
impl AggregateOps for burn::backend::NdArray {}

/// Forward on the host; also returns `1 / count_q` for the backward pass.
fn host_forward<B: Backend>(features: FloatTensor<B>, g: &ConvGeometry) -> (FloatTensor<B>, Vec<f32>) {
    let f = values::<B>(&features);
    let c = f.len() / g.supports.max(1);
    let positive = positive_rows(&f, c);
    let (k, l) = (g.kernel, g.limit);
    let mut out = vec![0.0f32; g.queries * k * c];
    let mut inv = vec![0.0f32; g.queries];
    out.par_chunks_mut(k * c)
        .zip(inv.par_iter_mut())
        .enumerate()
        .for_each(|(q, (row, inv_q))| {
            let mut count = 0usize;
            for li in 0..l {
                let j = g.neighbors[q * l + li] as usize;
                if j >= g.supports {
                    continue;
                }
                count += positive[j] as usize;
                let fj = &f[j * c..(j + 1) * c];
                let h = &g.influence[(q * l + li) * k..(q * l + li + 1) * k];
                for (ki, &w) in h.iter().enumerate() {
                    if w != 0.0 {
                        for (o, &v) in row[ki * c..(ki + 1) * c].iter_mut().zip(fj) {
                            *o += w * v;
                        }
                    }
                }
            }
            *inv_q = 1.0 / count.max(1) as f32;
            row.iter_mut().for_each(|v| *v *= *inv_q);
        });
    (write::<B>(out, &[g.queries, k * c], &features), inv)
}

/// `dF[n(q, l), c] += sum_k h[q, l, k] dA[q, k, c] / count_q`, accumulated per support by
/// walking each support's (query, slot) list so the threads never write the same row.
fn host_backward(grad: &[f32], g: &ConvGeometry, inv: &[f32]) -> Vec<f32> {
    let (k, l) = (g.kernel, g.limit);
    let c = grad.len() / (g.queries * k).max(1);
    let mut offsets = vec![0u32; g.supports + 1];
    for &j in &g.neighbors {
        if (j as usize) < g.supports {
            offsets[j as usize + 1] += 1;
        }
    }
    for i in 0..g.supports {
        offsets[i + 1] += offsets[i];
    }
    let mut slots = vec![0u32; offsets[g.supports] as usize];
    let mut fill = offsets.clone();
    for (s, &j) in g.neighbors.iter().enumerate() {
        if (j as usize) < g.supports {
            slots[fill[j as usize] as usize] = s as u32;
            fill[j as usize] += 1;
        }
    }
    let mut df = vec![0.0f32; g.supports * c];
    df.par_chunks_mut(c.max(1)).enumerate().for_each(|(j, row)| {
        for &s in &slots[offsets[j] as usize..offsets[j + 1] as usize] {
            let (q, s) = (s as usize / l, s as usize);
            let h = &g.influence[s * k..(s + 1) * k];
            let ga = &grad[q * k * c..(q + 1) * k * c];
            for (ki, &w) in h.iter().enumerate() {
                if w != 0.0 {
                    let w = w * inv[q];
                    for (o, &v) in row.iter_mut().zip(&ga[ki * c..(ki + 1) * c]) {
                        *o += w * v;
                    }
                }
            }
        }
    });
    df
}

#[derive(Debug)]
struct AggregateBackward;

impl<B: Backend> Backward<B, 1> for AggregateBackward {
    type State = (Arc<ConvGeometry>, Vec<f32>);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let (geometry, inv) = ops.state;
        unary::<B, _>(ops.parents, ops.node, grads, |grad| {
            let like = grad.clone();
            let df = host_backward(&read::<B>(grad), &geometry, &inv);
            let c = df.len() / geometry.supports.max(1);
            write::<B>(df, &[geometry.supports, c], &like)
        });
    }
}

impl<B: Backend + AggregateOps, C: CheckpointStrategy> AggregateOps for Autodiff<B, C> {
    fn kp_aggregate(features: FloatTensor<Self>, geometry: Arc<ConvGeometry>) -> FloatTensor<Self> {
        let guard = features.node();
        let (out, inv) = host_forward::<B>(features.into_primitive(), &geometry);
        match AggregateBackward.prepare::<C>([guard]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish((geometry, inv), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
    }
}

/// The aggregation on tensors: `features [supports, C]` -> `[queries, kernel * C]`.
pub fn kp_aggregate(features: Tensor<2>, geometry: Arc<ConvGeometry>) -> Tensor<2> {
    Tensor::from_dispatch(<Dispatch as AggregateOps>::kp_aggregate(
        features.into_dispatch(),
        geometry,
    ))
}

/// Appends a zero feature row for the shadow index (empty neighbour slots).
pub fn with_shadow_row(features: Tensor<2>) -> Tensor<2> {
    let [_, c] = features.dims();
    let device = features.device();
    Tensor::cat(vec![features, Tensor::zeros([1, c], &device)], 0)
}

/// Neighbourhoods and kernel influences of one convolution, on the device.
#[derive(Debug, Clone)]
pub struct DeviceConv {
    /// `[queries * limit]` indices into the supports (`supports` marks an empty slot), with
    /// their inverse for the backward pass.
    pub neighbors: RowGather,
    /// `[queries, limit, kernel]`, zero on empty slots.
    pub influence: Tensor<3>,
}

/// The aggregation from composed device operations: `features [supports, C]` ->
/// `[queries, kernel * C]`. The neighbour count is a constant of the step, as on the host.
/// The gathers are [`gather_rows`], whose backward is parallel over the supports.
pub fn device_aggregate(features: Tensor<2>, g: &DeviceConv) -> Tensor<2> {
    let [q, l, k] = g.influence.dims();
    let c = features.dims()[1];
    // An empty slot reads a zero row, which never counts.
    let positive = features.clone().detach().sum_dim(1).greater_elem(0.0).float();
    let count = gather_rows(positive, &g.neighbors)
        .reshape([q, l])
        .sum_dim(1)
        .clamp_min(1.0)
        .reshape([q, 1, 1]);
    let gathered = gather_rows(features, &g.neighbors).reshape([q, l, c]);
    (g.influence.clone().swap_dims(1, 2).matmul(gathered) / count).reshape([q, k * c])
}
