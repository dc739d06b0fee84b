//! Multi-head scaled dot-product attention over projected `[B, len, D]` tensors as one fused
//! operation with a hand-written backward. On burn-ndarray it runs on the host: one task per
//! (pair, head, block of 64 query rows) computes the block's scores, the softmax over the
//! valid keys only and its rows of the output while the scores are in cache, reading the
//! queries in place (no head split or transpose copies) and each head's keys and values packed
//! once: on AVX-512 or AVX2 register tiles, AMX for bf16, `gemm` on other CPUs. Composed from reshapes, swaps,
//! batched matmuls and a softmax, the same step cost ~3x more there. Other backends compose it
//! from their own operations.

// burn-ndarray is deprecated upstream, but it is our fastest CPU backend (see backend.rs).
#![allow(deprecated)]

use std::sync::Arc;

use burn::backend::autodiff::checkpoint::{base::Checkpointer, strategy::CheckpointStrategy};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::{Autodiff, Backend, Dispatch, backend_extension, tensor::FloatTensor};
use burn::tensor::Tensor;

use crate::softmax::FusedSoftmaxOps;

mod amx;
mod avx2;
pub(crate) mod avx512;
mod packed;
use crate::precision::Precision;

/// Head count and the valid keys of each pair.
#[derive(Debug, Clone)]
pub struct AttentionShape {
    pub heads: usize,
    pub key_lengths: Vec<usize>,
    /// Of the two matmuls on the composed path (the host kernel computes in f32).
    pub precision: Precision,
}

#[backend_extension(
    NdArray: cfg(feature = "ndarray"),
    Cube: cfg(feature = "cube"),
    Autodiff,
)]
pub trait AttentionOps: Backend {
    /// `softmax(q k^T / sqrt(dh)) v` per head; `q [B, N, D]`, `k, v [B, M, D]` -> `[B, N, D]`.
    fn fused_attention(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        shape: Arc<AttentionShape>,
    ) -> FloatTensor<Self>;
}

/// The attention from the backend's own operations (and the fused masked softmax), for the
/// backends without the host kernel. On an autodiff backend it is one recorded operation that
/// keeps only `q`, `k` and `v`: its backward recomputes the probabilities (one more `q k^T`
/// product and softmax per layer) rather than keeping a `[B, H, N, M]` map of every layer
/// from the forward to the backward pass, in f32 and again in half precision.
mod device {
    use std::sync::Arc;

    use burn::backend::{Backend, TensorMetadata, tensor::FloatTensor};
    use burn::tensor::{FloatDType, Shape};

    use super::AttentionShape;
    use crate::softmax::FusedSoftmaxOps;

    /// `[B, len, D]` -> `[B, H, len, dh]` (a view).
    fn split<B: Backend>(x: FloatTensor<B>, heads: usize) -> FloatTensor<B> {
        let s = x.shape();
        let (b, len, d) = (s[0], s[1], s[2]);
        B::float_swap_dims(B::float_reshape(x, Shape::new([b, len, heads, d / heads])), 1, 2)
    }

    /// `[B, H, len, dh]` -> `[B, len, D]`.
    fn merge<B: Backend>(x: FloatTensor<B>) -> FloatTensor<B> {
        let s = x.shape();
        let (b, h, len, dh) = (s[0], s[1], s[2], s[3]);
        B::float_reshape(B::float_swap_dims(x, 1, 2), Shape::new([b, len, h * dh]))
    }

    /// A product in the configured precision, back in f32 for the softmax and the output.
    fn matmul<B: Backend>(a: FloatTensor<B>, b: FloatTensor<B>, s: &AttentionShape) -> FloatTensor<B> {
        match s.precision.half() {
            None => B::float_matmul(a, b),
            Some(h) => B::float_cast(
                B::float_matmul(B::float_cast(a, h), B::float_cast(b, h)),
                FloatDType::F32,
            ),
        }
    }

    fn transpose<B: Backend>(x: FloatTensor<B>) -> FloatTensor<B> {
        B::float_swap_dims(x, 2, 3)
    }

    /// The scaled head queries `[B, H, N, dh]`, head keys and the probabilities `[B, H, N, M]`.
    fn probabilities<B: Backend + FusedSoftmaxOps>(
        q: FloatTensor<B>,
        k: FloatTensor<B>,
        s: &AttentionShape,
    ) -> [FloatTensor<B>; 3] {
        let dh = q.shape()[2] / s.heads;
        let qh = B::float_mul_scalar(split::<B>(q, s.heads), (1.0 / (dh as f64).sqrt()).into());
        let kh = split::<B>(k, s.heads);
        let scores = matmul::<B>(qh.clone(), transpose::<B>(kh.clone()), s);
        let p = B::fused_masked_softmax(scores, Arc::new(s.key_lengths.clone()));
        [qh, kh, p]
    }

    pub fn forward<B: Backend + FusedSoftmaxOps>(
        q: FloatTensor<B>,
        k: FloatTensor<B>,
        v: FloatTensor<B>,
        s: &AttentionShape,
    ) -> FloatTensor<B> {
        let [_, _, p] = probabilities::<B>(q, k, s);
        merge::<B>(matmul::<B>(p, split::<B>(v, s.heads), s))
    }

    /// Gradients of `q`, `k` and `v` from the output gradient, the probabilities recomputed:
    /// `dV = P^T dO`, `dP = dO V^T`, `dS = P (dP - rowsum(dP P))`, `dQ = dS K / sqrt(dh)`,
    /// `dK = dS^T Q / sqrt(dh)`, per head.
    pub fn backward<B: Backend + FusedSoftmaxOps>(
        grad: FloatTensor<B>,
        [q, k, v]: [FloatTensor<B>; 3],
        s: &AttentionShape,
    ) -> [FloatTensor<B>; 3] {
        let dh = q.shape()[2] / s.heads;
        let scale = 1.0 / (dh as f64).sqrt();
        let [qh, kh, p] = probabilities::<B>(q, k, s);
        let go = split::<B>(grad, s.heads);
        let dv = matmul::<B>(transpose::<B>(p.clone()), go.clone(), s);
        let dp = matmul::<B>(go, transpose::<B>(split::<B>(v, s.heads)), s);
        let last = p.shape().num_dims() - 1;
        let ds = B::fused_softmax_backward(p, dp, last);
        let dq = B::float_mul_scalar(matmul::<B>(ds.clone(), kh, s), scale.into());
        let dk = matmul::<B>(transpose::<B>(ds), qh, s);
        [merge::<B>(dq), merge::<B>(dk), merge::<B>(dv)]
    }
}

#[cfg(feature = "cube")]
impl AttentionOps for burn::backend::Cube {
    fn fused_attention(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        shape: Arc<AttentionShape>,
    ) -> FloatTensor<Self> {
        device::forward::<Self>(q, k, v, &shape)
    }
}

#[cfg(feature = "ndarray")]
impl AttentionOps for burn::backend::NdArray {
    fn fused_attention(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        shape: Arc<AttentionShape>,
    ) -> FloatTensor<Self> {
        host::forward::<Self>(q, k, v, &shape, false).0
    }
}

/// The host kernels (used on burn-ndarray, whose arrays they read in place).
mod host {
    use burn::backend::{Backend, TensorMetadata, tensor::FloatTensor};
    use gemm::{Parallelism, gemm};
    use rayon::prelude::*;

    use super::{AttentionShape, amx, avx2, avx512, packed};
    use crate::precision::Precision;

    /// The kernels a forward pass runs on.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub enum Level {
        /// `gemm` and the vectorised softmax rows.
        Portable,
        /// f32 AVX-512 row blocks.
        Avx512,
        /// f32 AVX2 + FMA row blocks (CPUs without AVX-512).
        Avx2,
        /// bf16 products on AMX (inference in bf16 with heads a multiple of 32 wide).
        Amx,
    }

    impl Level {
        /// The fastest this CPU has for the shape: AMX for bf16 at inference, else AVX-512,
        /// else AVX2.
        pub fn best(s: &AttentionShape, dh: usize, keep_probs: bool) -> Level {
            if !keep_probs && s.precision == Precision::Bf16 && amx::available(dh) {
                Level::Amx
            } else if avx512::available() {
                Level::Avx512
            } else if avx2::available() {
                Level::Avx2
            } else {
                Level::Portable
            }
        }

        /// The key panels' width of the f32 row blocks (`None`: the portable path).
        fn panel(self) -> Option<usize> {
            match self {
                Level::Avx512 => Some(avx512::TILE),
                Level::Avx2 => Some(avx2::TILE),
                Level::Portable | Level::Amx => None,
            }
        }
    }
    use crate::host::{read, values, write};
    use crate::simd::{softmax_backward_row, softmax_row};

    /// A pointer the (pair, head) tasks share; each writes its own disjoint blocks.
    #[derive(Clone, Copy)]
    struct Shared(*mut f32);
    // SAFETY: the tasks write disjoint index sets (one head's column block of one pair).
    unsafe impl Send for Shared {}
    unsafe impl Sync for Shared {}

    impl Shared {
        /// The element `i` further on (a method, so closures capture the whole `Shared`).
        fn at(self, i: usize) -> *mut f32 {
            self.0.wrapping_add(i)
        }
    }

    /// `C[m x n] = scale * A[m x k] B[k x n]` (overwriting `C`), each matrix given by its
    /// first element and its row and column strides.
    #[allow(clippy::too_many_arguments)]
    unsafe fn matmul(
        (m, n, k): (usize, usize, usize),
        scale: f32,
        a: (*const f32, usize, usize),
        b: (*const f32, usize, usize),
        c: (*mut f32, usize, usize),
    ) {
        if m == 0 || n == 0 {
            return;
        }
        // SAFETY: the caller passes strides that stay inside its buffers.
        unsafe {
            gemm(
                m,
                n,
                k,
                c.0,
                c.2 as isize,
                c.1 as isize,
                false,
                a.0,
                a.2 as isize,
                a.1 as isize,
                b.0,
                b.2 as isize,
                b.1 as isize,
                0.0,
                scale,
                false,
                false,
                false,
                Parallelism::None,
            )
        }
    }

    /// Dimensions `(B, N, M, D)` of a query and a key tensor.
    fn dims<B: Backend>(q: &FloatTensor<B>, k: &FloatTensor<B>) -> (usize, usize, usize, usize) {
        let (qs, ks) = (q.shape(), k.shape());
        (qs[0], qs[1], ks[1], qs[2])
    }

    /// Query rows per task: a block's scores (`ROWS x M`) stay in cache between the scores
    /// matmul, the softmax and the output matmul.
    const ROWS: usize = 64;

    /// The attention output, and with `keep_probs` the probabilities `[B, H, N, M]` (zero on
    /// padded keys) that the backward pass needs. The blocks run on AVX-512 or AVX2 where the
    /// CPU has it, otherwise on `gemm` and the vectorised softmax rows.
    pub fn forward<B: Backend>(
        q: FloatTensor<B>,
        k: FloatTensor<B>,
        v: FloatTensor<B>,
        s: &AttentionShape,
        keep_probs: bool,
    ) -> (FloatTensor<B>, Option<Vec<f32>>) {
        let dh = q.shape()[2] / s.heads;
        forward_on::<B>(q, k, v, s, keep_probs, Level::best(s, dh, keep_probs))
    }

    /// [`forward`] on the kernels of `level`, which the CPU must have (AMX: without
    /// `keep_probs`, heads a multiple of 32 wide).
    pub fn forward_on<B: Backend>(
        q: FloatTensor<B>,
        k: FloatTensor<B>,
        v: FloatTensor<B>,
        s: &AttentionShape,
        keep_probs: bool,
        level: Level,
    ) -> (FloatTensor<B>, Option<Vec<f32>>) {
        let (b, n, m, d) = dims::<B>(&q, &k);
        let (h, dh) = (s.heads, d / s.heads);
        let panel = level.panel();
        let scale = 1.0 / (dh as f32).sqrt();
        let like = q.clone();
        let mut out = vec![0.0f32; b * n * d];
        if n * m == 0 {
            return (write::<B>(out, &[b, n, d], &like), keep_probs.then(Vec::new));
        }
        let (qv, kv, vv) = (values::<B>(&q), values::<B>(&k), values::<B>(&v));
        let out_ptr = Shared(out.as_mut_ptr());
        #[cfg(target_arch = "x86_64")]
        if level == Level::Amx {
            assert!(
                !keep_probs && amx::available(dh),
                "AMX attention: inference, heads of 32k"
            );
            let packed: Vec<amx::PackedHead> = (0..b * h)
                .into_par_iter()
                .map(|bh| {
                    let (bi, hi) = (bh / h, bh % h);
                    let (len, o) = (s.key_lengths[bi].min(m), bi * m * d + hi * dh);
                    amx::pack_head(&kv[o..], &vv[o..], d, dh, len)
                })
                .collect();
            let blocks = n.div_ceil(amx::ROWS);
            (0..b * h * blocks)
                .into_par_iter()
                .for_each_init(amx::Scratch::default, |scratch, t| {
                    let (bh, r0) = (t / blocks, t % blocks * amx::ROWS);
                    let (bi, hi) = (bh / h, bh % h);
                    let qo = (bi * n + r0) * d + hi * dh;
                    let rows = amx::ROWS.min(n - r0);
                    // SAFETY: AMX is granted for this width (asserted); this task alone
                    // writes rows `r0..r0 + rows` of pair `bi`'s head `hi` columns of `out`.
                    unsafe { amx::attend(&qv[qo..], d, rows, scale, &packed[bh], scratch, out_ptr.at(qo), d) };
                });
            return (write::<B>(out, &[b, n, d], &like), None);
        }
        // The f32 row blocks read each (pair, head)'s keys and values packed.
        let width = panel.unwrap_or(1);
        let (kt_len, vp_len) = (packed::packed_keys_len(m, dh, width), m * dh);
        let heads_packed = if panel.is_some() { b * h } else { 0 };
        let (mut kt, mut vp) = (vec![0.0f32; heads_packed * kt_len], vec![0.0f32; heads_packed * vp_len]);
        if panel.is_some() {
            kt.par_chunks_mut(kt_len)
                .zip(vp.par_chunks_mut(vp_len))
                .enumerate()
                .for_each(|(bh, (kt, vp))| {
                    let (bi, hi) = (bh / h, bh % h);
                    let (len, o) = (s.key_lengths[bi].min(m), bi * m * d + hi * dh);
                    packed::pack_keys(&kv[o..], d, dh, len, width, kt);
                    packed::pack_values(&vv[o..], d, dh, len, vp);
                });
        }
        // Rows `r0..r0 + p.len() / m` of head `hi` of pair `bi`, their scores in `p`.
        let block = |bi: usize, hi: usize, r0: usize, p: &mut [f32]| {
            let rows = p.len() / m.max(1);
            let len = s.key_lengths[bi].min(m);
            let (qo, ko) = ((bi * n + r0) * d + hi * dh, bi * m * d + hi * dh);
            #[cfg(target_arch = "x86_64")]
            if panel.is_some() {
                let head = packed::Head {
                    kt: kt[(bi * h + hi) * kt_len..].as_ptr(),
                    v: vp[(bi * h + hi) * vp_len..].as_ptr(),
                    dh,
                    len,
                };
                let block = packed::Rows {
                    q: qv[qo..].as_ptr(),
                    q_stride: d,
                    rows,
                    scale,
                    p,
                    p_stride: m,
                    keep: keep_probs,
                    out: out_ptr.at(qo),
                    out_stride: d,
                };
                // SAFETY: the CPU has the level's instructions (the caller's choice); the
                // blocks are in bounds as below, and this task alone writes its rows of `out`.
                unsafe {
                    match level {
                        Level::Avx512 => avx512::block(block, head),
                        _ => avx2::block(block, head),
                    }
                }
                return;
            }
            // SAFETY: blocks of `qv`, `kv`, `vv` and `p` in bounds; this task alone writes
            // these rows of pair `bi`'s columns `hi * dh..(hi + 1) * dh` of `out`.
            unsafe {
                let scores = (p.as_mut_ptr(), m, 1);
                matmul(
                    (rows, len, dh),
                    scale,
                    (qv[qo..].as_ptr(), d, 1),
                    (kv[ko..].as_ptr(), 1, d),
                    scores,
                );
                p.chunks_mut(m).for_each(|row| softmax_row(&mut row[..len]));
                let o = (out_ptr.at(qo), d, 1);
                matmul((rows, dh, len), 1.0, (p.as_ptr(), m, 1), (vv[ko..].as_ptr(), d, 1), o);
            }
        };
        let probs = if keep_probs {
            let mut probs = vec![0.0f32; b * h * n * m];
            probs.par_chunks_mut((n * m).max(1)).enumerate().for_each(|(bh, p)| {
                p.par_chunks_mut(ROWS * m.max(1))
                    .enumerate()
                    .for_each(|(i, p)| block(bh / h, bh % h, i * ROWS, p));
            });
            Some(probs)
        } else {
            let blocks = n.div_ceil(ROWS);
            (0..b * h * blocks)
                .into_par_iter()
                .for_each_init(Vec::new, |scratch: &mut Vec<f32>, t| {
                    let (bh, r0) = (t / blocks, t % blocks * ROWS);
                    scratch.resize(ROWS.min(n - r0) * m, 0.0);
                    block(bh / h, bh % h, r0, scratch);
                });
            None
        };
        (write::<B>(out, &[b, n, d], &like), probs)
    }

    /// Gradients of `q`, `k` and `v` from the output gradient and the saved probabilities.
    pub fn backward<B: Backend>(
        grad: FloatTensor<B>,
        (q, k, v): (FloatTensor<B>, FloatTensor<B>, FloatTensor<B>),
        probs: &[f32],
        s: &AttentionShape,
    ) -> [FloatTensor<B>; 3] {
        let (b, n, m, d) = dims::<B>(&q, &k);
        let (h, dh) = (s.heads, d / s.heads);
        let scale = 1.0 / (dh as f32).sqrt();
        let (like_q, like_k) = (q.clone(), k.clone());
        let (qv, kv, vv, gv) = (read::<B>(q), read::<B>(k), read::<B>(v), read::<B>(grad));
        let (mut dq, mut dk, mut dv) = (
            vec![0.0f32; b * n * d],
            vec![0.0f32; b * m * d],
            vec![0.0f32; b * m * d],
        );
        let ptrs = (
            Shared(dq.as_mut_ptr()),
            Shared(dk.as_mut_ptr()),
            Shared(dv.as_mut_ptr()),
        );
        // Without queries or keys every gradient is zero.
        let tasks = if n * m == 0 { 0 } else { b * h };
        (0..tasks).into_par_iter().for_each(|bh| {
            let (bi, hi) = (bh / h, bh % h);
            let len = s.key_lengths[bi].min(m);
            let (qo, ko) = (bi * n * d + hi * dh, bi * m * d + hi * dh);
            let p = &probs[bh * n * m..(bh + 1) * n * m];
            let mut ds = vec![0.0f32; n * len];
            // SAFETY: as in `forward`; this task alone writes pair `bi`'s head `hi` columns
            // of `dq`, `dk` and `dv`.
            unsafe {
                // dV = P^T dO; dP = dO V^T, then dS = the softmax backward of dP.
                let g = (gv[qo..].as_ptr(), d, 1);
                matmul((len, dh, n), 1.0, (p.as_ptr(), 1, m), g, (ptrs.2.at(ko), d, 1));
                matmul(
                    (n, len, dh),
                    1.0,
                    g,
                    (vv[ko..].as_ptr(), 1, d),
                    (ds.as_mut_ptr(), len, 1),
                );
                ds.chunks_mut(len.max(1))
                    .zip(p.chunks(m))
                    .for_each(|(row, y)| softmax_backward_row(row, &y[..len]));
                // dQ = scale dS K; dK = scale dS^T Q.
                let ds_ptr = ds.as_ptr();
                matmul(
                    (n, dh, len),
                    scale,
                    (ds_ptr, len, 1),
                    (kv[ko..].as_ptr(), d, 1),
                    (ptrs.0.at(qo), d, 1),
                );
                matmul(
                    (len, dh, n),
                    scale,
                    (ds_ptr, 1, len),
                    (qv[qo..].as_ptr(), d, 1),
                    (ptrs.1.at(ko), d, 1),
                );
            }
        });
        [
            write::<B>(dq, &[b, n, d], &like_q),
            write::<B>(dk, &[b, m, d], &like_k),
            write::<B>(dv, &[b, m, d], &like_k),
        ]
    }
}

#[derive(Debug)]
struct AttentionBackward;

impl<B: Backend> Backward<B, 3> for AttentionBackward {
    /// `q`, `k`, `v`, the probabilities and the shape.
    type State = ([FloatTensor<B>; 3], Vec<f32>, Arc<AttentionShape>);

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let grad = grads.consume::<B>(&ops.node);
        let ([q, k, v], probs, shape) = ops.state;
        let out = host::backward::<B>(grad, (q, k, v), &probs, &shape);
        for (parent, g) in ops.parents.into_iter().zip(out) {
            if let Some(node) = parent {
                grads.register::<B>(node.id, g);
            }
        }
    }
}

/// The device path's backward: the probabilities recomputed from `q`, `k` and `v`.
#[derive(Debug)]
struct DeviceAttentionBackward;

impl<B: Backend + FusedSoftmaxOps> Backward<B, 3> for DeviceAttentionBackward {
    /// `q`, `k`, `v` and the shape: nothing of the scores' size.
    type State = ([FloatTensor<B>; 3], Arc<AttentionShape>);

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let grad = grads.consume::<B>(&ops.node);
        let (inputs, shape) = ops.state;
        let out = device::backward::<B>(grad, inputs, &shape);
        for (parent, g) in ops.parents.into_iter().zip(out) {
            if let Some(node) = parent {
                grads.register::<B>(node.id, g);
            }
        }
    }
}

/// Whether `B` runs the host kernel (burn-ndarray) rather than the composed operations.
fn uses_host<B: Backend>() -> bool {
    #[cfg(feature = "ndarray")]
    if std::any::TypeId::of::<B>() == std::any::TypeId::of::<burn::backend::NdArray>() {
        return true;
    }
    false
}

impl<B: Backend + AttentionOps + FusedSoftmaxOps, C: CheckpointStrategy> AttentionOps for Autodiff<B, C> {
    fn fused_attention(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        shape: Arc<AttentionShape>,
    ) -> FloatTensor<Self> {
        let parents = [q.node(), k.node(), v.node()];
        let inputs = [q.into_primitive(), k.into_primitive(), v.into_primitive()];
        let [qp, kp, vp] = inputs.clone();
        if !uses_host::<B>() {
            return match DeviceAttentionBackward.prepare::<C>(parents).compute_bound().stateful() {
                OpsKind::Tracked(prep) => {
                    prep.finish((inputs, shape.clone()), device::forward::<B>(qp, kp, vp, &shape))
                }
                OpsKind::UnTracked(prep) => prep.finish(device::forward::<B>(qp, kp, vp, &shape)),
            };
        }
        match AttentionBackward.prepare::<C>(parents).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (out, probs) = host::forward::<B>(qp, kp, vp, &shape, true);
                prep.finish((inputs, probs.expect("kept"), shape), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(host::forward::<B>(qp, kp, vp, &shape, false).0),
        }
    }
}

/// Multi-head attention of projected `q [B, N, D]` over `k, v [B, M, D]`, where pair `b` has
/// `key_lengths[b]` valid keys.
pub fn attention(
    q: Tensor<3>,
    k: Tensor<3>,
    v: Tensor<3>,
    heads: usize,
    key_lengths: &[usize],
    precision: Precision,
) -> Tensor<3> {
    let shape = Arc::new(AttentionShape {
        heads,
        key_lengths: key_lengths.to_vec(),
        precision,
    });
    Tensor::from_dispatch(<Dispatch as AttentionOps>::fused_attention(
        q.into_dispatch(),
        k.into_dispatch(),
        v.into_dispatch(),
        shape,
    ))
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Distribution, Tensor};

    use crate::softmax::masked_softmax;

    /// The attention from reshapes, swaps, batched matmuls and the masked softmax.
    fn reference(q: Tensor<3>, k: Tensor<3>, v: Tensor<3>, heads: usize, lengths: &[usize]) -> Tensor<3> {
        let [b, n, d] = q.dims();
        let m = k.dims()[1];
        let dh = d / heads;
        let split = |x: Tensor<3>, len: usize| x.reshape([b, len, heads, dh]).swap_dims(1, 2);
        let qh = split(q, n).mul_scalar(1.0 / (dh as f64).sqrt());
        let w = masked_softmax(qh.matmul(split(k, m).swap_dims(2, 3)), lengths.to_vec());
        w.matmul(split(v, m)).swap_dims(1, 2).reshape([b, n, d])
    }

    #[test]
    fn matches_the_composed_attention_forward_and_backward() {
        let device = crate::backend::training_device();
        let (b, n, m, d, heads) = (2, 7, 9, 12, 3);
        let lengths = [9, 5];
        let rand = |rows: usize| Tensor::<3>::random([b, rows, d], Distribution::Normal(0.0, 1.0), &device);
        let (q, k, v, w) = (rand(n), rand(m), rand(m), rand(n));
        let fused_in = [q.clone(), k.clone(), v.clone()].map(|t| t.require_grad());
        let ref_in = [q, k, v].map(|t| t.require_grad());
        let [fq, fk, fv] = fused_in.clone();
        let [rq, rk, rv] = ref_in.clone();
        let fused = super::attention(fq, fk, fv, heads, &lengths, crate::precision::Precision::F32);
        let composed = reference(rq, rk, rv, heads, &lengths);
        let host = crate::host::floats::<3>;
        let diff = |a: Vec<f32>, b: Vec<f32>| a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        assert!(diff(host(fused.clone()), host(composed.clone())) < 1e-5);
        let gf = (fused * w.clone()).sum().backward();
        let gr = (composed * w).sum().backward();
        for (name, (a, r)) in ["q", "k", "v"].iter().zip(fused_in.iter().zip(&ref_in)) {
            let (ga, gb) = (a.grad(&gf).unwrap(), r.grad(&gr).unwrap());
            let scale = host(gb.clone()).iter().fold(0.0f32, |s, x| s.max(x.abs()));
            assert!(scale > 0.0, "{name}: no gradient");
            assert!(
                diff(host(ga), host(gb)) < 1e-5 * scale.max(1.0),
                "{name} gradient differs"
            );
        }
        // Padded keys of pair 1 (rows 5..9) get no gradient.
        let gk = host(fused_in[1].grad(&gf).unwrap());
        assert!(gk[(m + 5) * d..].iter().all(|&x| x == 0.0));
    }

    /// Every kernel level this CPU has against an f64 attention, on sizes with tails: 70 query
    /// rows (a 64-row block and a 6-row one: 12-row tiles and a 4-row rest on AVX-512, 6-row
    /// tiles and a 4-row rest on AVX2; 32-row AMX blocks), 45 keys of which 37 and 45 are valid (32- or
    /// 16-column tiles with clipped tails), heads of 40 columns (a 32 + 8 output tile; 16 + 16
    /// + 8 on AVX2), 16 and 32 (the width AMX takes).
    #[cfg(feature = "ndarray")]
    #[test]
    fn host_kernels_match_an_f64_attention() {
        #![allow(deprecated)]
        use burn::backend::{Backend, NdArray};
        use burn::tensor::TensorData;

        use super::host::Level;
        use crate::precision::Precision;

        let device = Default::default();
        let (b, n, m) = (2, 70, 45);
        let lengths = vec![37, 45];
        for (d, heads) in [(80, 2), (48, 3), (64, 2)] {
            let dh = d / heads;
            let values = |rows: usize, seed: usize| -> Vec<f32> {
                (0..b * rows * d)
                    .map(|i| (((i * 7919 + seed * 104_729) % 2003) as f32 / 1001.0 - 1.0) * 1.7)
                    .collect()
            };
            let (q, k, v) = (values(n, 1), values(m, 2), values(m, 3));
            let mut want = vec![0.0f64; b * n * d];
            let mut want_p = vec![0.0f64; b * heads * n * m];
            for bi in 0..b {
                for hi in 0..heads {
                    for i in 0..n {
                        let qi = |c: usize| q[(bi * n + i) * d + hi * dh + c] as f64;
                        let sc: Vec<f64> = (0..lengths[bi])
                            .map(|j| {
                                (0..dh)
                                    .map(|c| qi(c) * k[(bi * m + j) * d + hi * dh + c] as f64)
                                    .sum::<f64>()
                                    / (dh as f64).sqrt()
                            })
                            .collect();
                        let mx = sc.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                        let e: Vec<f64> = sc.iter().map(|x| (x - mx).exp()).collect();
                        let z: f64 = e.iter().sum();
                        for (j, e) in e.iter().enumerate() {
                            want_p[((bi * heads + hi) * n + i) * m + j] = e / z;
                            for c in 0..dh {
                                want[(bi * n + i) * d + hi * dh + c] +=
                                    e / z * v[(bi * m + j) * d + hi * dh + c] as f64;
                            }
                        }
                    }
                }
            }
            fn from_data<B: Backend>(data: TensorData, device: &B::Device) -> burn::backend::tensor::FloatTensor<B> {
                B::float_from_data(data, device)
            }
            let tensor =
                |x: &Vec<f32>, rows: usize| from_data::<NdArray>(TensorData::new(x.clone(), [b, rows, d]), &device);
            // bf16 on AMX rounds queries, keys, probabilities and values to 8 significant bits.
            let cases = [
                (Level::Portable, Precision::F32, false, 2e-6),
                (Level::Avx512, Precision::F32, super::avx512::available(), 2e-6),
                (Level::Avx2, Precision::F32, super::avx2::available(), 2e-6),
                (Level::Amx, Precision::Bf16, super::amx::available(dh), 2e-2),
            ];
            for (level, precision, _, tolerance) in cases.into_iter().filter(|c| c.0 == Level::Portable || c.2) {
                let shape = super::AttentionShape {
                    heads,
                    key_lengths: lengths.clone(),
                    precision,
                };
                for keep in [false, true].into_iter().filter(|&keep| !keep || level != Level::Amx) {
                    let (out, probs) = super::host::forward_on::<NdArray>(
                        tensor(&q, n),
                        tensor(&k, m),
                        tensor(&v, m),
                        &shape,
                        keep,
                        level,
                    );
                    let out = crate::host::read::<NdArray>(out);
                    let err = out
                        .iter()
                        .zip(&want)
                        .map(|(a, b)| (*a as f64 - b).abs())
                        .fold(0.0, f64::max);
                    assert!(err < tolerance, "d {d} {level:?} keep {keep}: output off by {err}");
                    if let Some(p) = probs {
                        let err = p
                            .iter()
                            .zip(&want_p)
                            .map(|(a, b)| (*a as f64 - b).abs())
                            .fold(0.0, f64::max);
                        assert!(err < 1e-6, "d {d} {level:?}: probabilities off by {err}");
                    }
                }
            }
        }
    }

    /// The device path's backward, which recomputes the probabilities (run here on
    /// burn-ndarray's own operations), against autodiff through the composed reference.
    #[cfg(feature = "ndarray")]
    #[test]
    fn device_backward_matches_the_composed_gradients() {
        #![allow(deprecated)]
        use burn::backend::{Backend, NdArray};
        use burn::tensor::TensorData;

        let reference_device = crate::backend::training_device();
        let (b, n, m, d, heads) = (2, 7, 9, 12, 3);
        let lengths = vec![9, 5];
        let values = |rows: usize, seed: usize| -> Vec<f32> {
            (0..b * rows * d)
                .map(|i| (((i * 7919 + seed * 104_729) % 2003) as f32 / 1001.0 - 1.0) * 1.3)
                .collect()
        };
        let (q, k, v, w) = (values(n, 1), values(m, 2), values(m, 3), values(n, 4));
        fn from_data<B: Backend>(data: TensorData) -> burn::backend::tensor::FloatTensor<B> {
            B::float_from_data(data, &Default::default())
        }
        let prim = |x: &Vec<f32>, rows: usize| from_data::<NdArray>(TensorData::new(x.clone(), [b, rows, d]));
        let shape = super::AttentionShape {
            heads,
            key_lengths: lengths.clone(),
            precision: crate::precision::Precision::F32,
        };
        let out = super::device::forward::<NdArray>(prim(&q, n), prim(&k, m), prim(&v, m), &shape);
        let grads = super::device::backward::<NdArray>(prim(&w, n), [prim(&q, n), prim(&k, m), prim(&v, m)], &shape);

        let tensor = |x: &Vec<f32>, rows: usize| {
            Tensor::<3>::from_data(TensorData::new(x.clone(), [b, rows, d]), &reference_device).require_grad()
        };
        let inputs = [tensor(&q, n), tensor(&k, m), tensor(&v, m)];
        let [rq, rk, rv] = inputs.clone();
        let composed = reference(rq, rk, rv, heads, &lengths);
        let host = crate::host::floats::<3>;
        let diff = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        let want = host(composed.clone());
        assert!(diff(&crate::host::read::<NdArray>(out), &want) < 1e-5);
        let weight = Tensor::<3>::from_data(TensorData::new(w, [b, n, d]), &reference_device);
        let gr = (composed * weight).sum().backward();
        for ((name, got), input) in ["q", "k", "v"].iter().zip(grads).zip(&inputs) {
            let want = host(input.grad(&gr).unwrap());
            let scale = want.iter().fold(0.0f32, |s, x| s.max(x.abs()));
            assert!(scale > 0.0, "{name}: no gradient");
            let got = crate::host::read::<NdArray>(got);
            assert!(diff(&got, &want) < 1e-5 * scale.max(1.0), "{name} gradient differs");
        }
    }

    #[test]
    fn inference_blocks_match_the_composed_attention() {
        // 150 queries: two full row blocks and a partial one, without the saved probabilities.
        let device = crate::backend::inference_device();
        let (b, n, m, d, heads) = (2, 150, 80, 16, 4);
        let lengths = [61, 80];
        let rand = |rows: usize| Tensor::<3>::random([b, rows, d], Distribution::Normal(0.0, 1.0), &device);
        let (q, k, v) = (rand(n), rand(m), rand(m));
        let fused = super::attention(
            q.clone(),
            k.clone(),
            v.clone(),
            heads,
            &lengths,
            crate::precision::Precision::F32,
        );
        let composed = reference(q, k, v, heads, &lengths);
        let diff = (fused - composed).abs().max().into_scalar::<f32>();
        assert!(diff < 1e-5, "differs by {diff}");
    }
}
