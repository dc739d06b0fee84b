//! The max-pool shortcut of strided blocks as one fused operation with a hand-written
//! backward: `out[q, c] = max_l f[n(q, l), c]`, where an empty slot (index = supports) is
//! KPConv's shadow row of zeros. Composed from a select of `Q x L` rows, a reshape and a
//! `max_dim`, the same step took about a fifth of a ModelNet-size forward on burn-ndarray.
//! On burn-ndarray the pooling indices live on the host and it runs there (rayon over
//! queries); the backward sends each output gradient to the row that won the max. On the
//! Cube backends [`device_max_pool`] composes the same gather and max on the device.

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

/// Pooling neighbourhoods of one strided block, on the host.
#[derive(Debug, Clone)]
pub struct PoolGeometry {
    /// `[queries, limit]` indices into the supports; `supports` marks an empty slot.
    pub neighbors: Vec<u32>,
    pub queries: usize,
    pub limit: usize,
    pub supports: usize,
}

/// Marks an output whose maximum came from the shadow row (no gradient flows back).
const SHADOW: u32 = u32::MAX;

#[backend_extension(
    NdArray: cfg(feature = "ndarray"),
    Autodiff,
)]
pub trait PoolOps: Backend {
    /// `features [supports, C]` -> `[queries, C]`.
    fn max_pool(features: FloatTensor<Self>, geometry: Arc<PoolGeometry>) -> FloatTensor<Self> {
        // Without autodiff no gradient is routed: skip the winners.
        let f = values::<Self>(&features);
        let (out, _) = pool::<false>(&f, &geometry);
        write::<Self>(out, &[geometry.queries, f.len() / geometry.supports.max(1)], &features)
    }
}

#[cfg(feature = "ndarray")]
impl PoolOps for burn::backend::NdArray {}

/// Forward on the host; also returns the winning support of each output value.
fn host_forward<B: Backend>(features: FloatTensor<B>, g: &PoolGeometry) -> (FloatTensor<B>, Vec<u32>) {
    let f = values::<B>(&features);
    let (out, arg) = pool::<true>(&f, g);
    (
        write::<B>(out, &[g.queries, f.len() / g.supports.max(1)], &features),
        arg,
    )
}

/// The maxima, and with `TRACK` the winning support of each (else an empty vector). Slots
/// are taken in order and a later one wins only when strictly greater, as `max_dim` does;
/// the comparisons are selects, so the channel loops vectorise.
fn pool<const TRACK: bool>(f: &[f32], g: &PoolGeometry) -> (Vec<f32>, Vec<u32>) {
    let c = f.len() / g.supports.max(1);
    let mut out = vec![0.0f32; g.queries * c];
    let mut arg = vec![SHADOW; if TRACK { g.queries * c } else { 0 }];
    let zeros = vec![0.0f32; c];
    let take = |q: usize, row: &mut [f32], mut arg_row: Option<&mut [u32]>| {
        let slots = &g.neighbors[q * g.limit..(q + 1) * g.limit];
        for (i, &j) in slots.iter().enumerate() {
            // The shadow row of zeros takes part in the max.
            let (fj, j) = match (j as usize) < g.supports {
                true => (&f[j as usize * c..(j as usize + 1) * c], j),
                false => (&zeros[..], SHADOW),
            };
            match (i, arg_row.as_deref_mut()) {
                (0, Some(a)) => {
                    row.copy_from_slice(fj);
                    a.fill(j);
                }
                (0, None) => row.copy_from_slice(fj),
                (_, Some(a)) => {
                    for ((o, a), &v) in row.iter_mut().zip(a.iter_mut()).zip(fj) {
                        let wins = v > *o;
                        *o = if wins { v } else { *o };
                        *a = if wins { j } else { *a };
                    }
                }
                (_, None) => {
                    for (o, &v) in row.iter_mut().zip(fj) {
                        *o = if v > *o { v } else { *o };
                    }
                }
            }
        }
    };
    if TRACK {
        out.par_chunks_mut(c.max(1))
            .zip(arg.par_chunks_mut(c.max(1)))
            .enumerate()
            .for_each(|(q, (row, a))| take(q, row, Some(a)));
    } else {
        out.par_chunks_mut(c.max(1))
            .enumerate()
            .for_each(|(q, row)| take(q, row, None));
    }
    (out, arg)
}

#[derive(Debug)]
struct PoolBackward;

impl<B: Backend> Backward<B, 1> for PoolBackward {
    type State = (Arc<PoolGeometry>, Vec<u32>);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let (geometry, arg) = ops.state;
        unary::<B, _>(ops.parents, ops.node, grads, |grad| {
            let like = grad.clone();
            let g = read::<B>(grad);
            let c = g.len() / geometry.queries.max(1);
            let mut df = vec![0.0f32; geometry.supports * c];
            for (i, (&j, &v)) in arg.iter().zip(&g).enumerate() {
                if j != SHADOW {
                    df[j as usize * c + i % c] += v;
                }
            }
            write::<B>(df, &[geometry.supports, c], &like)
        });
    }
}

impl<B: Backend + PoolOps, C: CheckpointStrategy> PoolOps for Autodiff<B, C> {
    fn max_pool(features: FloatTensor<Self>, geometry: Arc<PoolGeometry>) -> FloatTensor<Self> {
        let guard = features.node();
        let (out, arg) = host_forward::<B>(features.into_primitive(), &geometry);
        match PoolBackward.prepare::<C>([guard]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish((geometry, arg), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
    }
}

/// Max over pooling neighbours: `features [supports, C]` -> `[queries, C]`.
pub fn max_pool(features: Tensor<2>, geometry: Arc<PoolGeometry>) -> Tensor<2> {
    Tensor::from_dispatch(<Dispatch as PoolOps>::max_pool(features.into_dispatch(), geometry))
}

/// The max pool from composed device operations: `features [supports, C]` and
/// `[queries * limit]` indices (`supports` = a row of zeros) -> `[queries, C]`; the gather is
/// [`gather_rows`], whose backward is parallel over the supports.
pub fn device_max_pool(features: Tensor<2>, neighbors: &RowGather, limit: usize) -> Tensor<2> {
    let c = features.dims()[1];
    let q = neighbors.index.dims()[0] / limit.max(1);
    gather_rows(features, neighbors)
        .reshape([q, limit, c])
        .max_dim(1)
        .reshape([q, c])
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Distribution, Tensor, TensorData};

    use super::*;

    #[test]
    fn host_kernel_matches_the_device_path_forward_and_backward() {
        let device = crate::backend::training_device();
        let (s, q, l, c) = (9usize, 5usize, 4usize, 6usize);
        // Every query has a different mix of real and empty (index s) slots, one has none real.
        let neighbors: Vec<u32> = (0..q * l)
            .map(|i| {
                if (i * 7) % 5 == 0 || i / l == 3 {
                    s as u32
                } else {
                    ((i * 5) % s) as u32
                }
            })
            .collect();
        let geometry = Arc::new(PoolGeometry {
            neighbors: neighbors.clone(),
            queries: q,
            limit: l,
            supports: s,
        });
        let geometry_copy = (*geometry).clone();
        let feats = Tensor::<2>::random([s, c], Distribution::Normal(0.0, 1.0), &device);
        let feats_copy = feats.clone();
        let w = Tensor::<2>::random([q, c], Distribution::Normal(0.0, 1.0), &device);
        let a = feats.clone().require_grad();
        let fused = max_pool(a.clone(), geometry);
        let ga = (fused.clone() * w.clone()).sum().backward();
        let b = feats.require_grad();
        let gather = crate::gather::RowGather::new(&neighbors, s, &device);
        let composed = device_max_pool(b.clone(), &gather, l);
        let gb = (composed.clone() * w).sum().backward();
        let host = crate::host::floats::<2>;
        assert_eq!(host(fused.clone()), host(composed));
        assert_eq!(host(a.grad(&ga).unwrap()), host(b.grad(&gb).unwrap()));
        // The inference path (no winners kept) gives the same maxima.
        let inference = crate::backend::inference_device();
        let feats = Tensor::<2>::from_data(TensorData::new(host(feats_copy), [s, c]), &inference);
        let untracked = max_pool(feats, Arc::new(geometry_copy));
        assert_eq!(host(untracked), host(fused));
    }
}
