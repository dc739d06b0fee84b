//! The maximum and its position along the rows or the columns of one pair's block of the
//! correlation `C [B, M, N]`, on the host, with a hand-written backward (the gradient of each
//! maximum goes to the entry it came from); and at inference the same maxima of the global
//! softmax straight from the scores, without forming `C` (`softmax_block_max`). Composed from a slice of the block and burn's
//! `max_dim_with_indices`, the same step took ~3.3 ms of a 1,445-superpoint 3DMatch pair on
//! burn-ndarray (a third of the head); a scan of the block in place takes a tenth of that.
//! The positions are host values already, so the op hands them back beside its output.

// burn-ndarray is deprecated upstream, but it is our fastest CPU backend (see backend.rs).
#![allow(deprecated)]

use std::sync::{Arc, Mutex};

use burn::backend::autodiff::checkpoint::{base::Checkpointer, strategy::CheckpointStrategy};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind, unary};
use burn::backend::{Autodiff, Backend, Dispatch, TensorMetadata, backend_extension, tensor::FloatTensor};
use burn::tensor::Tensor;
use rayon::prelude::*;

use crate::host::{values, write};

/// Which block and along what; `positions` receives the argmax of each output.
#[derive(Debug)]
pub struct BlockMax {
    pub pair: usize,
    /// Valid rows and columns of the block (`C[pair, ..rows, ..cols]`).
    pub rows: usize,
    pub cols: usize,
    /// `true`: one maximum per row (over its columns); `false`: one per column.
    pub per_row: bool,
    pub positions: Mutex<Vec<u32>>,
}

#[backend_extension(
    NdArray: cfg(feature = "ndarray"),
    Autodiff,
)]
pub trait BlockMaxOps: Backend {
    /// `c [B, M, N]` -> the maxima `[rows]` (per row) or `[cols]` (per column).
    fn block_max(c: FloatTensor<Self>, spec: Arc<BlockMax>) -> FloatTensor<Self> {
        forward::<Self>(c, &spec)
    }
}

#[cfg(feature = "ndarray")]
impl BlockMaxOps for burn::backend::NdArray {}

#[backend_extension(NdArray: cfg(feature = "ndarray"))]
pub trait SoftmaxMaxOps: Backend {
    /// Scores `s [B, M, N]` -> the largest entry of the row softmax of the block per row or
    /// per column, without forming the softmax (inference; no gradient).
    fn softmax_block_max(s: FloatTensor<Self>, spec: Arc<BlockMax>) -> FloatTensor<Self> {
        softmax_forward::<Self>(s, &spec)
    }

    /// The same maxima of the scores `x [B, M, D] y [B, N, D]^T` (`x` scaled), from the
    /// features: the product is reduced block by block as the GEMM makes it.
    fn softmax_product_max(
        x: FloatTensor<Self>,
        y: FloatTensor<Self>,
        spec: Arc<BlockMax>,
        arith: crate::gemm::Arith,
    ) -> FloatTensor<Self> {
        let (xs, ys) = (x.shape(), y.shape());
        let (m, n, d) = (xs[1], ys[1], xs[2]);
        let (xv, yv) = (values::<Self>(&x), values::<Self>(&y));
        let (p, rows, cols) = (spec.pair, spec.rows, spec.cols);
        let (xp, yp) = (&xv[p * m * d..(p * m + rows) * d], &yv[p * n * d..(p * n + cols) * d]);
        let (weights, positions) = product_max(xp, yp, (rows, cols, d), spec.per_row, arith);
        *spec.positions.lock().expect("positions lock") = positions;
        let len = weights.len();
        write::<Self>(weights, &[len], &x)
    }
}

#[cfg(feature = "ndarray")]
impl SoftmaxMaxOps for burn::backend::NdArray {}

/// `simd::row_stats` on AVX-512 where the CPU has it (its exponential is twice as wide).
fn row_stats(row: &[f32]) -> (f32, f32) {
    #[cfg(target_arch = "x86_64")]
    if crate::attention::avx512::available() {
        // SAFETY: the CPU has AVX-512F.
        return unsafe { crate::attention::avx512::row_stats(row) };
    }
    crate::simd::row_stats(row)
}

/// Per row: `max_j C = 1 / sum_j exp(s_ij - max_j s_ij)` at `argmax_j s_ij`. Per column:
/// `argmax_i log C_ij = s_ij - max_i - ln Z_i`, one subtraction per entry after the row
/// statistics.
fn softmax_forward<B: Backend>(scores: FloatTensor<B>, s: &BlockMax) -> FloatTensor<B> {
    let shape = scores.shape();
    let (m, n) = (shape[1], shape[2]);
    let sv = values::<B>(&scores);
    let block = &sv[s.pair * m * n..(s.pair + 1) * m * n];
    let rows: Vec<&[f32]> = block.chunks(n.max(1)).take(s.rows).map(|r| &r[..s.cols]).collect();
    let stats: Vec<(f32, f32)> = rows.par_iter().map(|r| row_stats(r)).collect();
    let best: Vec<(f32, u32)> = if s.per_row {
        rows.par_iter()
            .zip(&stats)
            .map(|(row, &(mx, z))| {
                let j = row.iter().position(|&v| v == mx).unwrap_or(0);
                (1.0 / z, j as u32)
            })
            .collect()
    } else {
        let mut best = vec![(f32::NEG_INFINITY, 0u32); s.cols];
        for (i, (row, &(mx, z))) in rows.iter().zip(&stats).enumerate() {
            let shift = mx + z.ln();
            for (b, &v) in best.iter_mut().zip(row.iter()) {
                if v - shift > b.0 {
                    *b = (v - shift, i as u32);
                }
            }
        }
        best.into_iter().map(|(l, i)| (l.exp(), i)).collect()
    };
    *s.positions.lock().expect("positions lock") = best.iter().map(|b| b.1).collect();
    let len = best.len();
    write::<B>(best.into_iter().map(|b| b.0).collect(), &[len], &scores)
}

/// [`softmax_forward`] of the product `x [m, d] y [n, d]^T` (one pair's scores) without the
/// scores ever stored: the product's blocks of rows are reduced as they come out of the GEMM
/// (in cache) instead of written as an `[m, n]` array and read back. Per row the row
/// statistics and the first maximum; per column each block's best `s_ij - max_i - ln Z_i`
/// (lowest row on ties, as the row-ordered scan) merged across blocks. Returns the maxima of
/// the softmax and their positions.
fn product_max(
    x: &[f32],
    y: &[f32],
    (m, n, d): (usize, usize, usize),
    per_row: bool,
    arith: crate::gemm::Arith,
) -> (Vec<f32>, Vec<u32>) {
    use crate::gemm::{Epilogue, Strided, matmul_consume};
    let out_len = if per_row { m } else { n };
    let found = Mutex::new(vec![(f32::NEG_INFINITY, 0u32); out_len]);
    if m == 0 || n == 0 {
        return (vec![0.0; 0], Vec::new());
    }
    let consume = |r0: usize, rows: &[f32]| {
        let stats: Vec<(f32, f32)> = rows.chunks_exact(n).map(row_stats).collect();
        if per_row {
            let best: Vec<(f32, u32)> = rows
                .chunks_exact(n)
                .zip(&stats)
                .map(|(row, &(mx, z))| (1.0 / z, row.iter().position(|&v| v == mx).unwrap_or(0) as u32))
                .collect();
            let mut f = found.lock().expect("maxima lock");
            f[r0..r0 + best.len()].copy_from_slice(&best);
        } else {
            let mut best = vec![(f32::NEG_INFINITY, 0u32); n];
            for (i, (row, &(mx, z))) in rows.chunks_exact(n).zip(&stats).enumerate() {
                let shift = mx + z.ln();
                for (b, &v) in best.iter_mut().zip(row) {
                    if v - shift > b.0 {
                        *b = (v - shift, (r0 + i) as u32);
                    }
                }
            }
            let mut f = found.lock().expect("maxima lock");
            for (g, b) in f.iter_mut().zip(best) {
                if b.0 > g.0 || (b.0 == g.0 && b.1 < g.1) {
                    *g = b;
                }
            }
        }
    };
    let (a, b) = (Strided::row_major(x, d), Strided::row_major(y, d).t());
    matmul_consume(arith, (m, n, d), a, b, Epilogue::default(), &consume);
    let found = found.into_inner().expect("maxima lock");
    let positions = found.iter().map(|b| b.1).collect();
    let weights = found
        .into_iter()
        .map(|(v, _)| if per_row { v } else { v.exp() })
        .collect();
    (weights, positions)
}

fn forward<B: Backend>(c: FloatTensor<B>, s: &BlockMax) -> FloatTensor<B> {
    let shape = c.shape();
    let (m, n) = (shape[1], shape[2]);
    let cv = values::<B>(&c);
    let block = &cv[s.pair * m * n..(s.pair + 1) * m * n];
    let best: Vec<(f32, u32)> = if s.per_row {
        block
            .par_chunks(n.max(1))
            .take(s.rows)
            .map(|row| {
                row[..s.cols]
                    .iter()
                    .enumerate()
                    .fold(
                        (f32::NEG_INFINITY, 0u32),
                        |(bv, bi), (j, &v)| {
                            if v > bv { (v, j as u32) } else { (bv, bi) }
                        },
                    )
            })
            .collect()
    } else {
        let mut best = vec![(f32::NEG_INFINITY, 0u32); s.cols];
        for (i, row) in block.chunks(n.max(1)).take(s.rows).enumerate() {
            for (b, &v) in best.iter_mut().zip(&row[..s.cols]) {
                if v > b.0 {
                    *b = (v, i as u32);
                }
            }
        }
        best
    };
    *s.positions.lock().expect("positions lock") = best.iter().map(|b| b.1).collect();
    let len = best.len();
    write::<B>(best.into_iter().map(|b| b.0).collect(), &[len], &c)
}

#[derive(Debug)]
struct BlockMaxBackward;

impl<B: Backend> Backward<B, 1> for BlockMaxBackward {
    /// The input shape, the block and the positions.
    type State = ([usize; 3], usize, bool, Vec<u32>);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let ([b, m, n], pair, per_row, positions) = ops.state;
        unary::<B, _>(ops.parents, ops.node, grads, |grad| {
            let g = values::<B>(&grad);
            let mut dc = vec![0.0f32; b * m * n];
            for (r, (&p, &gv)) in positions.iter().zip(g.iter()).enumerate() {
                let (i, j) = if per_row { (r, p as usize) } else { (p as usize, r) };
                dc[pair * m * n + i * n + j] += gv;
            }
            write::<B>(dc, &[b, m, n], &grad)
        });
    }
}

impl<B: Backend + BlockMaxOps, C: CheckpointStrategy> BlockMaxOps for Autodiff<B, C> {
    fn block_max(c: FloatTensor<Self>, spec: Arc<BlockMax>) -> FloatTensor<Self> {
        let guard = c.node();
        let shape = c.shape();
        let out = forward::<B>(c.into_primitive(), &spec);
        match BlockMaxBackward.prepare::<C>([guard]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let positions = spec.positions.lock().expect("positions lock").clone();
                prep.finish(
                    ([shape[0], shape[1], shape[2]], spec.pair, spec.per_row, positions),
                    out,
                )
            }
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
    }
}

/// The maxima of `C[pair, ..rows, ..cols]` per row (`per_row`) or per column, and their
/// positions (column, resp. row indices) on the host. Host kernels only (burn-ndarray).
pub fn block_max(c: &Tensor<3>, pair: usize, rows: usize, cols: usize, per_row: bool) -> (Tensor<1>, Vec<u32>) {
    with_positions(
        c,
        BlockMax::new(pair, rows, cols, per_row),
        <Dispatch as BlockMaxOps>::block_max,
    )
}

impl BlockMax {
    fn new(pair: usize, rows: usize, cols: usize, per_row: bool) -> Arc<Self> {
        Arc::new(BlockMax {
            pair,
            rows,
            cols,
            per_row,
            positions: Mutex::new(Vec::new()),
        })
    }
}

/// Runs one of the ops on `t` and takes the positions it left in its spec.
fn with_positions(
    t: &Tensor<3>,
    spec: Arc<BlockMax>,
    op: impl FnOnce(FloatTensor<Dispatch>, Arc<BlockMax>) -> FloatTensor<Dispatch>,
) -> (Tensor<1>, Vec<u32>) {
    let out = Tensor::from_dispatch(op(t.clone().into_dispatch(), spec.clone()));
    let positions = std::mem::take(&mut *spec.positions.lock().expect("positions lock"));
    (out, positions)
}

/// The largest entry of the row softmax of `scores[pair, ..rows, ..cols]` per row (`per_row`)
/// or per column and its position, without forming the softmax. burn-ndarray only, without
/// autodiff (the inference path of the global-softmax matcher).
pub fn softmax_block_max(
    scores: &Tensor<3>,
    pair: usize,
    rows: usize,
    cols: usize,
    per_row: bool,
) -> (Tensor<1>, Vec<u32>) {
    let op = <Dispatch as SoftmaxMaxOps>::softmax_block_max;
    with_positions(scores, BlockMax::new(pair, rows, cols, per_row), op)
}

/// [`softmax_block_max`] of the scores `x y^T` of pair `pair` (`x [B, M, D]` scaled, `y
/// [B, N, D]`), from the features in `arith` (burn-ndarray, no gradient): the scores are
/// never stored.
pub fn softmax_product_max(
    x: &Tensor<3>,
    y: &Tensor<3>,
    (pair, rows, cols): (usize, usize, usize),
    per_row: bool,
    arith: crate::gemm::Arith,
) -> (Tensor<1>, Vec<u32>) {
    let spec = BlockMax::new(pair, rows, cols, per_row);
    let out = <Dispatch as SoftmaxMaxOps>::softmax_product_max(
        x.clone().into_dispatch(),
        y.clone().into_dispatch(),
        spec.clone(),
        arith,
    );
    let positions = std::mem::take(&mut *spec.positions.lock().expect("positions lock"));
    (Tensor::from_dispatch(out), positions)
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Distribution, Tensor};

    use super::*;

    /// Against burn's slice + `max_dim_with_indices`, forward and backward, both directions,
    /// on the second pair of a padded batch.
    #[test]
    fn matches_max_dim_with_indices_forward_and_backward() {
        let device = crate::backend::training_device();
        if !crate::backend::uses_host_kernels(&device) {
            return;
        }
        let (b, m, n, rows, cols) = (2, 9, 13, 7, 11);
        let c = Tensor::<3>::random([b, m, n], Distribution::Normal(0.0, 1.0), &device);
        for per_row in [true, false] {
            let (ours_in, ref_in) = (c.clone().require_grad(), c.clone().require_grad());
            let (values, positions) = block_max(&ours_in, 1, rows, cols, per_row);
            let block: Tensor<2> = ref_in.clone().slice([1..2, 0..rows, 0..cols]).squeeze_dim(0);
            let (want, idx) = block.max_dim_with_indices(if per_row { 1 } else { 0 });
            let want = want.reshape([if per_row { rows } else { cols }]);
            assert_eq!(crate::host::floats(values.clone()), crate::host::floats(want.clone()));
            let idx: Vec<u32> = crate::host::indices(idx.flatten::<1>(0, 1));
            assert_eq!(positions, idx);
            let w = Tensor::<1>::random([positions.len()], Distribution::Normal(0.0, 1.0), &device);
            let go = (values * w.clone()).sum().backward();
            let gr = (want * w).sum().backward();
            assert_eq!(
                crate::host::floats(ours_in.grad(&go).unwrap()),
                crate::host::floats(ref_in.grad(&gr).unwrap())
            );
        }
    }

    /// Against the softmax formed and scanned: values within f32 rounding, same positions.
    #[test]
    fn softmax_maxima_match_the_formed_softmax() {
        let device = crate::backend::inference_device();
        if !crate::backend::uses_host_kernels(&device) {
            return;
        }
        let (b, m, n, rows, cols) = (2, 9, 13, 7, 11);
        let s = Tensor::<3>::random([b, m, n], Distribution::Normal(0.0, 3.0), &device);
        let block: Tensor<2> = s.clone().slice([1..2, 0..rows, 0..cols]).squeeze_dim(0);
        let c = crate::host::floats(burn::tensor::activation::softmax(block, 1));
        for per_row in [true, false] {
            let (values, positions) = softmax_block_max(&s, 1, rows, cols, per_row);
            let values = crate::host::floats(values);
            let outer = if per_row { rows } else { cols };
            assert_eq!(values.len(), outer);
            for r in 0..outer {
                let entry = |t: usize| if per_row { c[r * cols + t] } else { c[t * cols + r] };
                let inner = if per_row { cols } else { rows };
                let (best, at) = (0..inner)
                    .map(|t| (entry(t), t))
                    .fold((f32::MIN, 0), |a, b| if b.0 > a.0 { b } else { a });
                assert_eq!(positions[r] as usize, at, "per_row {per_row}, {r}");
                assert!(
                    (values[r] - best).abs() < 1e-6,
                    "per_row {per_row}, {r}: {} vs {best}",
                    values[r]
                );
            }
        }
    }
}
