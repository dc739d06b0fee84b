//! Row gathers of the device path's neighbourhoods (KPConv's aggregation, the max pool) with
//! a backward that is parallel over the rows it writes.
//!
//! burn-autodiff's backward of `select` is `select_assign(.., Add)`, which burn-cubecl 0.22.1
//! runs with one thread per *channel*, each looping over every gathered row
//! (`kernel/index/select_assign.rs`): at level 0 of a 3DMatch batch of 2, ~32 threads making
//! ~3.2 M dependent updates each. The neighbour lists are known when a batch is built, and so
//! is their inverse: for each source row, the slots that read it ([`inverse_stages`], on the
//! host, once per batch). The gradient of a source row is then the sum of the incoming
//! gradient's rows at those slots: gathers by the inverse lists and sums over them, parallel
//! over the output's elements, deterministic (a fixed summation order), with no atomics.
//!
//! A list padded to the longest one would cost `supports x longest` rows, and a point that
//! many queries read (a cloud's edge, a dense cluster's rim) makes that many times the
//! gathered rows. So the lists are summed in stages of [`CHUNK`]: each stage sums groups of
//! at most `CHUNK` rows of the one before (padded with a zero row), until one row per source
//! row remains; a list of `d` slots takes `ceil(log_CHUNK d)` stages.

// burn-ndarray is deprecated upstream, but it is our fastest CPU backend (see backend.rs).
#![allow(deprecated)]

use std::sync::Arc;

use burn::backend::autodiff::checkpoint::{base::Checkpointer, strategy::CheckpointStrategy};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind, unary};
use burn::backend::{
    Autodiff, Backend, Dispatch, TensorMetadata, backend_extension,
    tensor::{FloatTensor, IntTensor},
};
use burn::tensor::{Device, Int, Shape, Slice, Tensor};

use crate::host::index_tensor;

/// Rows one stage of the inverse sums at most.
pub const CHUNK: usize = 16;

/// One stage of the backward's sums: `rows` outputs, each the sum of `width` rows of the
/// stage before it (the gathered gradient first), listed in `rows * width` indices.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Stage {
    pub rows: usize,
    pub width: usize,
}

/// The inverse of `index` (values in `0..=supports`; `supports`, an empty slot, is nobody's)
/// as stages of sums: the concatenated index tables and the stages. The last stage has
/// `supports` rows, row `s` summing (through the stages before it) exactly the gathered rows
/// `r` with `index[r] == s`, in increasing `r`. A table's padding points past the rows of
/// the stage before (a zero row).
pub fn inverse_stages(index: &[u32], supports: usize) -> (Vec<u32>, Vec<Stage>) {
    // Each source row's list, as rows of the stage before (first: the gathered rows), in
    // compressed rows: row `j`'s items are `items[offsets[j]..offsets[j + 1]]`.
    let mut offsets = vec![0usize; supports + 1];
    for &j in index {
        if (j as usize) < supports {
            offsets[j as usize + 1] += 1;
        }
    }
    for j in 0..supports {
        offsets[j + 1] += offsets[j];
    }
    let mut items = vec![0u32; offsets[supports]];
    let mut fill = offsets.clone();
    for (r, &j) in index.iter().enumerate() {
        let j = j as usize;
        if j < supports {
            items[fill[j]] = u32::try_from(r).expect("fewer than 2^32 gathered rows");
            fill[j] += 1;
        }
    }
    let (mut tables, mut stages) = (Vec::new(), Vec::new());
    let mut before = index.len();
    loop {
        let pad = u32::try_from(before).expect("fewer than 2^32 rows");
        let longest = offsets.windows(2).map(|w| w[1] - w[0]).max().unwrap_or(0);
        if longest <= CHUNK {
            let width = longest.max(1);
            for w in offsets.windows(2) {
                tables.extend_from_slice(&items[w[0]..w[1]]);
                tables.extend(std::iter::repeat_n(pad, width - (w[1] - w[0])));
            }
            stages.push(Stage { rows: supports, width });
            return (tables, stages);
        }
        // Groups of CHUNK items: one row of the next stage each.
        let (mut next_offsets, mut chunks) = (vec![0usize; supports + 1], 0usize);
        for (j, w) in offsets.windows(2).enumerate() {
            for c in items[w[0]..w[1]].chunks(CHUNK) {
                tables.extend_from_slice(c);
                tables.extend(std::iter::repeat_n(pad, CHUNK - c.len()));
                chunks += 1;
            }
            next_offsets[j + 1] = chunks;
        }
        stages.push(Stage {
            rows: chunks,
            width: CHUNK,
        });
        before = chunks;
        // Stage k + 1 lists each row's chunks, which are numbered in row order.
        items = (0..u32::try_from(chunks).expect("fewer than 2^32 rows")).collect();
        offsets = next_offsets;
    }
}

/// A gather of rows by `index` from a `[supports, C]` matrix, on the device with its inverse.
#[derive(Debug, Clone)]
pub struct RowGather {
    /// `[R]` rows to gather; `supports` marks an empty slot (a row of zeros).
    pub index: Tensor<1, Int>,
    /// The tables of [`inverse_stages`], concatenated.
    pub inverse: Tensor<1, Int>,
    pub stages: Arc<Vec<Stage>>,
}

impl RowGather {
    /// `index` (values in `0..=supports`) and its inverse, uploaded to `device`.
    pub fn new(index: &[u32], supports: usize, device: &Device) -> Self {
        let (inverse, stages) = inverse_stages(index, supports);
        RowGather {
            index: index_tensor(index, device),
            inverse: index_tensor(&inverse, device),
            stages: Arc::new(stages),
        }
    }
}

#[backend_extension(
    NdArray: cfg(feature = "ndarray"),
    Cube: cfg(feature = "cube"),
    Autodiff,
)]
pub trait GatherOps: Backend {
    /// `features [S, C]` -> `[R, C]`: row `index[r]`, or zeros where `index[r] == S`.
    /// `inverse` and `stages` are [`inverse_stages`] of `index`, for the backward pass.
    fn gather_rows(
        features: FloatTensor<Self>,
        index: IntTensor<Self>,
        inverse: IntTensor<Self>,
        stages: Arc<Vec<Stage>>,
    ) -> FloatTensor<Self> {
        let _ = (inverse, stages);
        forward::<Self>(features, index)
    }
}

#[cfg(feature = "ndarray")]
impl GatherOps for burn::backend::NdArray {}

#[cfg(feature = "cube")]
impl GatherOps for burn::backend::Cube {}

/// `x [n, C]` with a row of zeros appended.
fn with_zero_row<B: Backend>(x: FloatTensor<B>) -> FloatTensor<B> {
    let c = x.shape()[1];
    let zero = B::float_zeros(Shape::new([1, c]), &x.device(), x.dtype().into());
    B::float_cat(vec![x, zero], 0)
}

fn forward<B: Backend>(features: FloatTensor<B>, index: IntTensor<B>) -> FloatTensor<B> {
    B::float_select(with_zero_row::<B>(features), 0, index)
}

/// `dF [S, C]` from `dG [R, C]`: row `s` sums `dG` at the slots that read it, stage by stage.
fn backward<B: Backend>(grad: FloatTensor<B>, inverse: IntTensor<B>, stages: &[Stage]) -> FloatTensor<B> {
    let c = grad.shape()[1];
    let mut at = 0;
    stages.iter().fold(grad, |g, st| {
        let table = B::int_slice(inverse.clone(), &[Slice::from(at..at + st.rows * st.width)]);
        at += st.rows * st.width;
        let rows = B::float_select(with_zero_row::<B>(g), 0, table);
        let summed = B::float_sum_dim(B::float_reshape(rows, Shape::new([st.rows, st.width, c])), 1);
        B::float_reshape(summed, Shape::new([st.rows, c]))
    })
}

#[derive(Debug)]
struct GatherBackward;

impl<B: Backend> Backward<B, 1> for GatherBackward {
    /// The inverse's tables and stages.
    type State = (IntTensor<B>, Arc<Vec<Stage>>);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let (inverse, stages) = ops.state;
        unary::<B, _>(ops.parents, ops.node, grads, |grad| {
            backward::<B>(grad, inverse, &stages)
        });
    }
}

impl<B: Backend + GatherOps, C: CheckpointStrategy> GatherOps for Autodiff<B, C> {
    fn gather_rows(
        features: FloatTensor<Self>,
        index: IntTensor<Self>,
        inverse: IntTensor<Self>,
        stages: Arc<Vec<Stage>>,
    ) -> FloatTensor<Self> {
        let guard = features.node();
        let out = forward::<B>(features.into_primitive(), index);
        match GatherBackward.prepare::<C>([guard]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish((inverse, stages), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
    }
}

/// The rows of `features [S, C]` that `g` gathers, `[R, C]` (zeros for empty slots).
pub fn gather_rows(features: Tensor<2>, g: &RowGather) -> Tensor<2> {
    Tensor::from_dispatch(<Dispatch as GatherOps>::gather_rows(
        features.into_dispatch(),
        g.index.clone().into_dispatch(),
        g.inverse.clone().into_dispatch(),
        g.stages.clone(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Repeated indices, a source row nobody reads, and empty slots (index `S`): the shapes of
    /// `tests/gather.rs` too.
    const S: usize = 6;
    const INDEX: [u32; 11] = [2, 0, 6, 2, 5, 2, 0, 6, 1, 3, 2];

    #[test]
    fn one_stage_inverts_a_short_index() {
        let (tables, stages) = inverse_stages(&INDEX, S);
        assert_eq!(stages, [Stage { rows: S, width: 4 }]);
        let pad = INDEX.len() as u32;
        assert_eq!(&tables[0..4], &[1, 6, pad, pad]);
        assert_eq!(&tables[2 * 4..3 * 4], &[0, 3, 5, 10]);
        assert_eq!(&tables[4 * 4..5 * 4], &[pad; 4], "row 4 is read by nobody");
        assert_eq!(inverse_stages(&[3, 3], 2).0, vec![2, 2], "only empty slots");
    }

    /// A row read `CHUNK^2 + 5` times takes three stages; following the tables back from
    /// every final row finds exactly the slots that read it, each once.
    #[test]
    fn long_lists_take_stages_of_chunks() {
        let heavy = CHUNK * CHUNK + 5;
        let mut index: Vec<u32> = (0..heavy).map(|_| 1).collect();
        index.extend([0, 2, 3, 2, 1]);
        let (tables, stages) = inverse_stages(&index, 4);
        assert_eq!(stages.len(), 3, "{stages:?}");
        assert!(stages.iter().all(|s| s.width <= CHUNK));
        let mut offsets = vec![0];
        for s in &stages {
            offsets.push(offsets.last().unwrap() + s.rows * s.width);
        }
        assert_eq!(*offsets.last().unwrap(), tables.len());
        // The gathered rows under row `r` of stage `k` (a padding index is nothing).
        fn leaves(k: usize, r: usize, t: &[u32], st: &[Stage], off: &[usize], n: usize, out: &mut Vec<u32>) {
            let before = if k == 0 { n } else { st[k - 1].rows };
            for &i in &t[off[k] + r * st[k].width..off[k] + (r + 1) * st[k].width] {
                match (i as usize) < before {
                    false => {}
                    true if k == 0 => out.push(i),
                    true => leaves(k - 1, i as usize, t, st, off, n, out),
                }
            }
        }
        for row in 0..4u32 {
            let mut got = Vec::new();
            leaves(
                stages.len() - 1,
                row as usize,
                &tables,
                &stages,
                &offsets,
                index.len(),
                &mut got,
            );
            got.sort();
            let want: Vec<u32> = (0..index.len() as u32).filter(|&r| index[r as usize] == row).collect();
            assert_eq!(got, want, "row {row}");
        }
    }
}
