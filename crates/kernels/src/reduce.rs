//! Sums, means and maxima along one axis with a row's work spread over a cube of GPU threads.
//!
//! burn-cubecl 0.22.1 without autotune reduces with `RoutineStrategy::Unit`: one thread an
//! output element, looping over the whole reduced axis. That is one thread a channel over all
//! the points of a cloud for an instance norm's mean (up to ~40k of them on a 3DMatch
//! fragment), one thread over every superpoint for a loss's mean, and a thread a row of
//! superpoints for a softmax. The Cube routine of cubek gives each output element a cube of
//! threads, each summing a strided share of the axis into shared memory, then a tree
//! reduction: the axis is split over up to 256 threads. This is what the unfused GPU builds
//! run. With `fusion` (which brings `autotune`), burn's own reductions are fused and chosen by
//! measurement among the unit, plane and cube routines, so there the ops stay burn's.
//!
//! On burn-ndarray every op is burn's own (the host path is unchanged to the bit), and the
//! autodiff backward is burn's: the output gradient broadcast back over the axis (divided by
//! its length for a mean) and written out.

// burn-ndarray is deprecated upstream, but it is our fastest CPU backend (see backend.rs).
#![allow(deprecated)]

use burn::backend::autodiff::checkpoint::{base::Checkpointer, strategy::CheckpointStrategy};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind, unary};
use burn::backend::tensor::{FloatTensor, IntTensor};
use burn::backend::{
    Autodiff, AutodiffBackend, Backend, Dispatch, TensorMetadata, backend_extension, get_or_init_device_settings,
};
use burn::tensor::{IndexingUpdateOp, Int, Shape, Tensor};

#[backend_extension(
    NdArray: cfg(feature = "ndarray"),
    Cube: cfg(feature = "cube"),
    Autodiff,
)]
pub trait AxisReduceOps: Backend {
    /// Sum along `dim`, which is kept at length 1.
    fn axis_sum(x: FloatTensor<Self>, dim: usize) -> FloatTensor<Self> {
        Self::float_sum_dim(x, dim)
    }

    /// Mean along `dim`, which is kept at length 1.
    fn axis_mean(x: FloatTensor<Self>, dim: usize) -> FloatTensor<Self> {
        Self::float_mean_dim(x, dim)
    }

    /// Mean of every element, `[1]`.
    fn all_mean(x: FloatTensor<Self>) -> FloatTensor<Self> {
        Self::float_mean(x)
    }

    /// Maximum along `dim` (kept at length 1), with no gradient: the shift of a softmax or a
    /// log-sum-exp, which cancels out of their gradients.
    fn axis_max_detached(x: FloatTensor<Self>, dim: usize) -> FloatTensor<Self> {
        Self::float_max_dim(x, dim)
    }

    /// Maximum along `dim` and its position (both kept at length 1; the first of equal
    /// maxima); the gradient goes to the maximal element.
    fn axis_max_with_indices(x: FloatTensor<Self>, dim: usize) -> (FloatTensor<Self>, IntTensor<Self>) {
        let int = get_or_init_device_settings::<Self>(&x.device()).int_dtype;
        Self::float_max_dim_with_indices(x, dim, int)
    }
}

#[cfg(feature = "ndarray")]
impl AxisReduceOps for burn::backend::NdArray {}

/// Fused and autotuned: burn's reductions.
#[cfg(all(feature = "cube", feature = "fusion"))]
impl AxisReduceOps for burn::backend::Cube {}

#[cfg(all(feature = "cube", not(feature = "fusion")))]
impl AxisReduceOps for burn::backend::Cube {
    fn axis_sum(x: FloatTensor<Self>, dim: usize) -> FloatTensor<Self> {
        cube::reduce(x, dim, cube::Op::Sum)
    }

    fn axis_mean(x: FloatTensor<Self>, dim: usize) -> FloatTensor<Self> {
        cube::reduce(x, dim, cube::Op::Mean)
    }

    fn all_mean(x: FloatTensor<Self>) -> FloatTensor<Self> {
        cube::reduce(flatten::<Self>(x), 0, cube::Op::Mean)
    }

    fn axis_max_detached(x: FloatTensor<Self>, dim: usize) -> FloatTensor<Self> {
        cube::reduce(x, dim, cube::Op::Max)
    }

    fn axis_max_with_indices(x: FloatTensor<Self>, dim: usize) -> (FloatTensor<Self>, IntTensor<Self>) {
        let int = get_or_init_device_settings::<Self>(&x.device()).int_dtype;
        cube::max_with_indices(x, dim, int)
    }
}

/// `x` as one axis.
#[cfg(all(feature = "cube", not(feature = "fusion")))]
fn flatten<B: Backend>(x: FloatTensor<B>) -> FloatTensor<B> {
    let n = x.shape().num_elements();
    B::float_reshape(x, Shape::new([n]))
}

/// The launch of cubek's Cube routine through burn-cubecl.
#[cfg(all(feature = "cube", not(feature = "fusion")))]
mod cube {
    use std::sync::Once;

    use burn::tensor::IntDType;
    use burn_cubecl::kernel::reduce::{KernelReduceStrategy, reduce_dim, reduce_dim_with_indices};
    use burn_cubecl::tensor::CubeTensor;
    use cubek::reduce::ReduceStrategy;
    use cubek::reduce::components::instructions::ReduceOperationConfig;
    use cubek::reduce::launch::{RoutineStrategy, VectorizationStrategy};
    use cubek::reduce::routines::{BlueprintStrategy, cube::CubeStrategy};

    pub enum Op {
        Sum,
        Mean,
        Max,
    }

    /// A cube per output element; the accumulators in shared memory rather than in planes,
    /// which every device has (so the lavapipe tests run the kernel a GPU runs).
    fn strategy() -> KernelReduceStrategy {
        KernelReduceStrategy::Specific(ReduceStrategy {
            routine: RoutineStrategy::Cube(BlueprintStrategy::Inferred(CubeStrategy { use_planes: false })),
            vectorization: VectorizationStrategy {
                parallel_output_vectorization: false,
            },
            autotune_level: Default::default(),
        })
    }

    fn warn_once(e: &dyn std::fmt::Display) {
        static WARNED: Once = Once::new();
        WARNED.call_once(|| {
            tracing::warn!(
                "the device cannot run a cube-wide reduction ({e}); reducing with one thread an output element instead (slower on long axes)"
            )
        });
    }

    /// The maxima and their positions in one launch.
    pub fn max_with_indices(x: CubeTensor, dim: usize, int: IntDType) -> (CubeTensor, CubeTensor) {
        let op = ReduceOperationConfig::Max;
        reduce_dim_with_indices(x.clone(), int.into(), dim, strategy(), op).unwrap_or_else(|e| {
            warn_once(&e);
            reduce_dim_with_indices(x, int.into(), dim, KernelReduceStrategy::Unspecified, op)
                .unwrap_or_else(|e| panic!("a maximum along axis {dim} failed on the device: {e}"))
        })
    }

    pub fn reduce(x: CubeTensor, dim: usize, op: Op) -> CubeTensor {
        let op = match op {
            Op::Sum => ReduceOperationConfig::Sum,
            Op::Mean => ReduceOperationConfig::Mean,
            Op::Max => ReduceOperationConfig::Max,
        };
        match reduce_dim(x.clone(), None, dim, strategy(), op) {
            Ok(y) => y,
            Err(e) => {
                warn_once(&e);
                reduce_dim(x, None, dim, KernelReduceStrategy::Unspecified, op)
                    .unwrap_or_else(|e| panic!("a reduction along axis {dim} failed on the device: {e}"))
            }
        }
    }
}

/// The backward of a sum or mean: the gradient broadcast over the reduced axis, written out
/// in full as burn's own backward does (`ones * (1 / n) * grad`: the same values, and a
/// contiguous gradient for the ops before, which burn-ndarray runs slowly on broadcast views).
#[derive(Debug)]
struct AxisBackward;

impl<B: Backend> Backward<B, 1> for AxisBackward {
    /// The input's shape, and the divisor of a mean (1 for a sum).
    type State = (Shape, usize);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let (shape, count) = ops.state;
        unary::<B, _>(ops.parents, ops.node, grads, |grad| {
            // An all-mean's `[1]` gets the input's rank first; an axis reduction's output
            // already has it, with the axis at length 1.
            let grad = match grad.shape().num_dims() == shape.num_dims() {
                true => grad,
                false => B::float_reshape(grad, Shape::from(vec![1; shape.num_dims()])),
            };
            let ones = B::float_ones(shape, &grad.device(), grad.dtype().into());
            let scale = match count {
                1 => ones,
                n => B::float_mul_scalar(ones, (1.0 / n as f64).into()),
            };
            B::float_mul(scale, grad)
        });
    }
}

fn tracked<B: Backend, C: CheckpointStrategy>(
    x: FloatTensor<Autodiff<B, C>>,
    count: usize,
    forward: impl FnOnce(FloatTensor<B>) -> FloatTensor<B>,
) -> FloatTensor<Autodiff<B, C>> {
    let guard = x.node();
    let shape = x.shape();
    let out = forward(x.into_primitive());
    match AxisBackward.prepare::<C>([guard]).compute_bound().stateful() {
        OpsKind::Tracked(prep) => prep.finish((shape, count), out),
        OpsKind::UnTracked(prep) => prep.finish(out),
    }
}

impl<B: Backend + AxisReduceOps, C: CheckpointStrategy> AxisReduceOps for Autodiff<B, C> {
    fn axis_sum(x: FloatTensor<Self>, dim: usize) -> FloatTensor<Self> {
        tracked::<B, C>(x, 1, |x| B::axis_sum(x, dim))
    }

    fn axis_mean(x: FloatTensor<Self>, dim: usize) -> FloatTensor<Self> {
        let n = x.shape()[dim];
        tracked::<B, C>(x, n, |x| B::axis_mean(x, dim))
    }

    fn all_mean(x: FloatTensor<Self>) -> FloatTensor<Self> {
        let n = x.shape().num_elements();
        tracked::<B, C>(x, n, |x| B::all_mean(x))
    }

    fn axis_max_detached(x: FloatTensor<Self>, dim: usize) -> FloatTensor<Self> {
        <Self as AutodiffBackend>::from_inner(B::axis_max_detached(x.into_primitive(), dim))
    }

    fn axis_max_with_indices(x: FloatTensor<Self>, dim: usize) -> (FloatTensor<Self>, IntTensor<Self>) {
        let guard = x.node();
        let shape = x.shape();
        let (max, index) = B::axis_max_with_indices(x.into_primitive(), dim);
        let max = match MaxBackward.prepare::<C>([guard]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish((index.clone(), shape, dim), max),
            OpsKind::UnTracked(prep) => prep.finish(max),
        };
        (max, index)
    }
}

/// The backward of a maximum: the gradient added at the maximum's position, zeros elsewhere.
#[derive(Debug)]
struct MaxBackward;

impl<B: Backend> Backward<B, 1> for MaxBackward {
    /// The positions, the input's shape and the axis.
    type State = (IntTensor<B>, Shape, usize);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let (index, shape, dim) = ops.state;
        unary::<B, _>(ops.parents, ops.node, grads, |grad| {
            let zeros = B::float_zeros(shape, &grad.device(), grad.dtype().into());
            B::float_scatter(dim, zeros, index, grad, IndexingUpdateOp::Add)
        });
    }
}

/// Sum of `x` along `dim`, kept at length 1.
pub fn sum_dim<const D: usize>(x: Tensor<D>, dim: usize) -> Tensor<D> {
    Tensor::from_dispatch(<Dispatch as AxisReduceOps>::axis_sum(x.into_dispatch(), dim))
}

/// Mean of `x` along `dim`, kept at length 1.
pub fn mean_dim<const D: usize>(x: Tensor<D>, dim: usize) -> Tensor<D> {
    Tensor::from_dispatch(<Dispatch as AxisReduceOps>::axis_mean(x.into_dispatch(), dim))
}

/// Mean of every element of `x`, `[1]`.
pub fn mean<const D: usize>(x: Tensor<D>) -> Tensor<1> {
    Tensor::from_dispatch(<Dispatch as AxisReduceOps>::all_mean(x.into_dispatch()))
}

/// Maximum of `x` along `dim`, kept at length 1, detached from the graph.
pub fn max_dim_detached<const D: usize>(x: Tensor<D>, dim: usize) -> Tensor<D> {
    Tensor::from_dispatch(<Dispatch as AxisReduceOps>::axis_max_detached(x.into_dispatch(), dim))
}

/// Maximum of `x` along `dim` and its position, both kept at length 1.
pub fn max_dim_with_indices<const D: usize>(x: Tensor<D>, dim: usize) -> (Tensor<D>, Tensor<D, Int>) {
    let (max, index) = <Dispatch as AxisReduceOps>::axis_max_with_indices(x.into_dispatch(), dim);
    (Tensor::from_dispatch(max), Tensor::from_dispatch(index))
}

/// `log(sum(exp(x)))` along `dim`, kept at length 1, shifted by the detached maximum.
pub fn logsumexp<const D: usize>(x: Tensor<D>, dim: usize) -> Tensor<D> {
    let m = max_dim_detached(x.clone(), dim);
    sum_dim((x - m.clone()).exp(), dim).log() + m
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Distribution, Tensor};

    use super::*;
    use crate::host::floats;

    /// Equal to the bit on the host path (where the ops are burn's); within f32 rounding of
    /// another summation order on the Cube routine.
    fn same(a: &[f32], b: &[f32], what: &str) {
        if crate::backend::uses_host_kernels(&crate::backend::training_device()) {
            assert_eq!(a, b, "{what}");
        }
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() <= 2e-6 * y.abs().max(1.0), "{what}: {x} against {y}");
        }
    }

    /// Each op against burn's own, forward and gradient, on the test backend (burn-ndarray
    /// in the workspace's tests, the Cube routine with `--features wgpu`; `tests/reduce.rs`
    /// compares with f64 sums), along a long axis and a short one.
    #[test]
    fn equal_burns_reductions_and_their_gradients() {
        let device = crate::backend::training_device();
        let x = Tensor::<2>::random([3_001, 5], Distribution::Normal(0.5, 2.0), &device);
        let w0 = Tensor::<2>::random([1, 5], Distribution::Normal(0.0, 1.0), &device);
        let w1 = Tensor::<2>::random([3_001, 1], Distribution::Normal(0.0, 1.0), &device);
        type Pair = (fn(Tensor<2>) -> Tensor<2>, fn(Tensor<2>) -> Tensor<2>);
        let cases: [(&str, Pair, &Tensor<2>); 4] = [
            ("sum over rows", (|t| sum_dim(t, 0), |t| t.sum_dim(0)), &w0),
            ("mean over rows", (|t| mean_dim(t, 0), |t| t.mean_dim(0)), &w0),
            ("sum over columns", (|t| sum_dim(t, 1), |t| t.sum_dim(1)), &w1),
            ("mean over columns", (|t| mean_dim(t, 1), |t| t.mean_dim(1)), &w1),
        ];
        for (name, (ours, theirs), w) in cases {
            let (a, b) = (x.clone().require_grad(), x.clone().require_grad());
            let (ya, yb) = (ours(a.clone()), theirs(b.clone()));
            same(&floats::<2>(ya.clone()), &floats::<2>(yb.clone()), name);
            let (ga, gb) = ((ya * w.clone()).sum().backward(), (yb * w.clone()).sum().backward());
            let da: Vec<f32> = floats(a.grad(&ga).unwrap());
            same(&da, &floats::<2>(b.grad(&gb).unwrap()), &format!("{name}: gradient"));
        }
        let a = x.clone().require_grad();
        let m = mean(a.clone());
        same(&floats::<1>(m.clone()), &floats::<1>(x.clone().mean()), "mean of all");
        let g = (m * 3.0).backward();
        assert!(
            floats::<2>(a.grad(&g).unwrap())
                .iter()
                .all(|v| *v == 3.0f32 * (1.0 / 15_005.0) as f32)
        );
        for dim in [0, 1] {
            let (a, b) = (x.clone().require_grad(), x.clone().require_grad());
            let ((va, ia), (vb, ib)) = (
                max_dim_with_indices(a.clone(), dim),
                b.clone().max_dim_with_indices(dim),
            );
            same(
                &floats::<2>(va.clone()),
                &floats::<2>(vb.clone()),
                &format!("maxima along {dim}"),
            );
            assert_eq!(ia.into_data(), ib.into_data(), "their positions along {dim}");
            let w = if dim == 0 { w0.clone() } else { w1.clone() };
            let (ga, gb) = ((va * w.clone()).sum().backward(), (vb * w).sum().backward());
            let da: Vec<f32> = floats(a.grad(&ga).unwrap());
            same(
                &da,
                &floats::<2>(b.grad(&gb).unwrap()),
                &format!("gradient of the maxima along {dim}"),
            );
        }
        let top = max_dim_detached(x.clone().require_grad(), 0);
        same(
            &floats::<2>(top.clone()),
            &floats::<2>(x.clone().max_dim(0)),
            "detached maxima",
        );
        assert!(!top.is_require_grad(), "the maximum is detached");
        let lse: Vec<f32> = floats(logsumexp(x.clone(), 1));
        let want: Vec<f64> = floats::<2>(x)
            .chunks(5)
            .map(|r| r.iter().map(|v| (*v as f64).exp()).sum::<f64>().ln())
            .collect();
        for (a, b) in lse.iter().zip(&want) {
            assert!((*a as f64 - b).abs() < 1e-5 * b.abs().max(1.0), "{a} against {b}");
        }
    }
}
