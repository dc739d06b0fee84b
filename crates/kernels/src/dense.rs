//! Dense products `x W (+ b)` (the linear layers and KPConv's kernel matmul) and the batched
//! `x y^T` (the matching's correlation) on the host GEMM kernels (`gemm`), each one operation
//! with a hand-written backward (`dx = dy W^T`, `dW = x^T dy`, `db = sum(dy)`; `dx = dc y`,
//! `dy = dc^T x`), strided products of the same kernels in f32.
//! Only on burn-ndarray and where the CPU has AVX-512 or AVX2 + FMA ([`Arith::available`]); elsewhere the
//! layers keep the backend's own matmul (see `precision`).

// burn-ndarray is deprecated upstream, but it is our fastest CPU backend (see backend.rs).
#![allow(deprecated)]

use burn::backend::autodiff::checkpoint::{base::Checkpointer, strategy::CheckpointStrategy};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::{Autodiff, Backend, Dispatch, TensorMetadata, backend_extension, tensor::FloatTensor};
use burn::tensor::Tensor;

use crate::gemm::{Arith, Epilogue, Left, Strided, matmul, matmul_new};
use crate::host::{values, write};

#[backend_extension(
    NdArray: cfg(feature = "ndarray"),
    Autodiff,
)]
pub trait DenseOps: Backend {
    /// `x [.., K] w [K, N] + bias [N]` -> `[.., N]` in `arith`.
    fn dense(x: FloatTensor<Self>, w: FloatTensor<Self>, bias: FloatTensor<Self>, arith: Arith) -> FloatTensor<Self> {
        forward::<Self>(x, w, Some(bias), arith)
    }

    /// `x [.., K] w [K, N]` -> `[.., N]` in `arith`.
    fn dense_no_bias(x: FloatTensor<Self>, w: FloatTensor<Self>, arith: Arith) -> FloatTensor<Self> {
        forward::<Self>(x, w, None, arith)
    }

    /// `x [B, M, K] y [B, N, K]^T` -> `[B, M, N]` in `arith` (the matching's correlation).
    fn batched_abt(x: FloatTensor<Self>, y: FloatTensor<Self>, arith: Arith) -> FloatTensor<Self> {
        abt_forward::<Self>(x, y, arith)
    }
}

/// The linear layers' epilogues at inference (burn-ndarray, no gradient): ReLU after the bias
/// (the feed-forward's first layer) or the residual sum after it (the layers a residual
/// follows), applied as the tiles are stored instead of as a pass of their own.
#[backend_extension(NdArray: cfg(feature = "ndarray"))]
pub trait FusedDenseOps: Backend {
    /// `relu(x w + bias)`.
    fn dense_relu(
        x: FloatTensor<Self>,
        w: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        arith: Arith,
    ) -> FloatTensor<Self> {
        fused::<Self>(x, w, Some(bias), None, true, arith)
    }

    /// `x w + bias + add`.
    fn dense_add(
        x: FloatTensor<Self>,
        w: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        add: FloatTensor<Self>,
        arith: Arith,
    ) -> FloatTensor<Self> {
        fused::<Self>(x, w, Some(bias), Some(add), false, arith)
    }
}

#[cfg(feature = "ndarray")]
impl FusedDenseOps for burn::backend::NdArray {}

/// `relu(x w + bias)` (`add: None`) or `x w + bias + add` on the host kernels, no gradient
/// (the caller checks as for [`dense`]).
pub fn dense_fused<const D: usize>(
    x: Tensor<D>,
    w: Tensor<2>,
    bias: Tensor<1>,
    add: Option<Tensor<D>>,
    arith: Arith,
) -> Tensor<D> {
    let (x, w, bias) = (x.into_dispatch(), w.into_dispatch(), bias.into_dispatch());
    Tensor::from_dispatch(match add {
        Some(add) => <Dispatch as FusedDenseOps>::dense_add(x, w, bias, add.into_dispatch(), arith),
        None => <Dispatch as FusedDenseOps>::dense_relu(x, w, bias, arith),
    })
}

fn abt_forward<B: Backend>(x: FloatTensor<B>, y: FloatTensor<B>, arith: Arith) -> FloatTensor<B> {
    let (xs, ys) = (x.shape(), y.shape());
    let (b, m, k, n) = (xs[0], xs[1], xs[2], ys[1]);
    let (xv, yv) = (values::<B>(&x), values::<B>(&y));
    let mut out = Vec::with_capacity(b * m * n);
    for bi in 0..b {
        let a = Strided::row_major(&xv[bi * m * k..], k);
        let yt = Strided::row_major(&yv[bi * n * k..], k).t();
        out.extend(matmul_new(arith, (m, n, k), Left::Strided(a), yt, Epilogue::default()));
    }
    write::<B>(out, &[b, m, n], &x)
}

/// `dx = dc y`, `dy = dc^T x` per batch, in f32.
fn abt_backward<B: Backend>(grad: FloatTensor<B>, x: FloatTensor<B>, y: FloatTensor<B>) -> [FloatTensor<B>; 2] {
    let (xs, ys) = (x.shape(), y.shape());
    let (b, m, k, n) = (xs[0], xs[1], xs[2], ys[1]);
    let (gv, xv, yv) = (values::<B>(&grad), values::<B>(&x), values::<B>(&y));
    let (mut dx, mut dy) = (vec![0.0f32; b * m * k], vec![0.0f32; b * n * k]);
    for bi in 0..b {
        let g = Strided::row_major(&gv[bi * m * n..], n);
        let (xb, yb) = (
            Strided::row_major(&xv[bi * m * k..], k),
            Strided::row_major(&yv[bi * n * k..], k),
        );
        let ep = Epilogue::default();
        matmul(Arith::F32, (m, k, n), g, yb, &mut dx[bi * m * k..(bi + 1) * m * k], ep);
        matmul(
            Arith::F32,
            (n, k, m),
            g.t(),
            xb,
            &mut dy[bi * n * k..(bi + 1) * n * k],
            ep,
        );
    }
    [write::<B>(dx, &[b, m, k], &x), write::<B>(dy, &[b, n, k], &y)]
}

#[derive(Debug)]
struct AbtBackward;

impl<B: Backend> Backward<B, 2> for AbtBackward {
    type State = (FloatTensor<B>, FloatTensor<B>);

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let grad = grads.consume::<B>(&ops.node);
        let (x, y) = ops.state;
        let [dx, dy] = abt_backward::<B>(grad, x, y);
        let [px, py] = ops.parents;
        for (parent, g) in [(px, dx), (py, dy)] {
            if let Some(node) = parent {
                grads.register::<B>(node.id, g);
            }
        }
    }
}

#[cfg(feature = "ndarray")]
impl DenseOps for burn::backend::NdArray {}

fn forward<B: Backend>(
    x: FloatTensor<B>,
    w: FloatTensor<B>,
    bias: Option<FloatTensor<B>>,
    arith: Arith,
) -> FloatTensor<B> {
    fused::<B>(x, w, bias, None, false, arith)
}

/// [`forward`] with the epilogue's sum (`add`, of the output's shape) and ReLU.
fn fused<B: Backend>(
    x: FloatTensor<B>,
    w: FloatTensor<B>,
    bias: Option<FloatTensor<B>>,
    add: Option<FloatTensor<B>>,
    relu: bool,
    arith: Arith,
) -> FloatTensor<B> {
    let (xs, ws) = (x.shape(), w.shape());
    let (k, n) = (ws[0], ws[1]);
    let m = xs.num_elements() / k.max(1);
    let (xv, wv, bv) = (values::<B>(&x), values::<B>(&w), bias.as_ref().map(values::<B>));
    let av = add.as_ref().map(values::<B>);
    assert!(
        av.as_ref().is_none_or(|a| a.len() == m * n),
        "dense_add: the sum must have the output's shape"
    );
    let ep = Epilogue {
        bias: bv.as_deref(),
        add: av.as_deref(),
        relu,
    };
    let (a, b) = (Strided::row_major(&xv, k), Strided::row_major(&wv, n));
    let out = matmul_new(arith, (m, n, k), Left::Strided(a), b, ep);
    let mut dims = xs.to_vec();
    *dims.last_mut().expect("x has a feature axis") = n;
    write::<B>(out, &dims, &x)
}

/// `dx`, `dW` and `db` (when there is a bias) from `dy`, in f32.
fn backward<B: Backend>(
    grad: FloatTensor<B>,
    x: FloatTensor<B>,
    w: FloatTensor<B>,
    with_bias: bool,
) -> (FloatTensor<B>, FloatTensor<B>, Option<FloatTensor<B>>) {
    let (xs, ws) = (x.shape(), w.shape());
    let (k, n) = (ws[0], ws[1]);
    let m = xs.num_elements() / k.max(1);
    let (gv, xv, wv) = (values::<B>(&grad), values::<B>(&x), values::<B>(&w));
    let dy = Strided::row_major(&gv, n);
    let mut dx = vec![0.0f32; m * k];
    matmul(
        Arith::F32,
        (m, k, n),
        dy,
        Strided::row_major(&wv, n).t(),
        &mut dx,
        Epilogue::default(),
    );
    let mut dw = vec![0.0f32; k * n];
    matmul(
        Arith::F32,
        (k, n, m),
        Strided::row_major(&xv, k).t(),
        dy,
        &mut dw,
        Epilogue::default(),
    );
    let db = with_bias.then(|| {
        let mut db = vec![0.0f32; n];
        for row in gv.chunks_exact(n.max(1)) {
            db.iter_mut().zip(row).for_each(|(s, g)| *s += g);
        }
        write::<B>(db, &[n], &w)
    });
    (write::<B>(dx, &xs, &x), write::<B>(dw, &[k, n], &w), db)
}

#[derive(Debug)]
struct DenseBackward;

impl<B: Backend> Backward<B, 3> for DenseBackward {
    /// `x` and `w`.
    type State = (FloatTensor<B>, FloatTensor<B>);

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let grad = grads.consume::<B>(&ops.node);
        let (x, w) = ops.state;
        let (dx, dw, db) = backward::<B>(grad, x, w, true);
        let [px, pw, pb] = ops.parents;
        for (parent, g) in [(px, Some(dx)), (pw, Some(dw)), (pb, db)] {
            if let (Some(node), Some(g)) = (parent, g) {
                grads.register::<B>(node.id, g);
            }
        }
    }
}

#[derive(Debug)]
struct DenseNoBiasBackward;

impl<B: Backend> Backward<B, 2> for DenseNoBiasBackward {
    type State = (FloatTensor<B>, FloatTensor<B>);

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let grad = grads.consume::<B>(&ops.node);
        let (x, w) = ops.state;
        let (dx, dw, _) = backward::<B>(grad, x, w, false);
        let [px, pw] = ops.parents;
        for (parent, g) in [(px, dx), (pw, dw)] {
            if let Some(node) = parent {
                grads.register::<B>(node.id, g);
            }
        }
    }
}

impl<B: Backend + DenseOps, C: CheckpointStrategy> DenseOps for Autodiff<B, C> {
    fn dense(x: FloatTensor<Self>, w: FloatTensor<Self>, bias: FloatTensor<Self>, arith: Arith) -> FloatTensor<Self> {
        let guards = [x.node(), w.node(), bias.node()];
        let (xp, wp) = (x.into_primitive(), w.into_primitive());
        let out = forward::<B>(xp.clone(), wp.clone(), Some(bias.into_primitive()), arith);
        match DenseBackward.prepare::<C>(guards).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish((xp, wp), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
    }

    fn batched_abt(x: FloatTensor<Self>, y: FloatTensor<Self>, arith: Arith) -> FloatTensor<Self> {
        let guards = [x.node(), y.node()];
        let (xp, yp) = (x.into_primitive(), y.into_primitive());
        let out = abt_forward::<B>(xp.clone(), yp.clone(), arith);
        match AbtBackward.prepare::<C>(guards).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish((xp, yp), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
    }

    fn dense_no_bias(x: FloatTensor<Self>, w: FloatTensor<Self>, arith: Arith) -> FloatTensor<Self> {
        let guards = [x.node(), w.node()];
        let (xp, wp) = (x.into_primitive(), w.into_primitive());
        let out = forward::<B>(xp.clone(), wp.clone(), None, arith);
        match DenseNoBiasBackward.prepare::<C>(guards).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish((xp, wp), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
    }
}

/// `x [.., K] w [K, N] (+ bias [N])` on the host kernels in `arith` (the caller checks
/// [`Arith::available`] and that `x` lives on burn-ndarray).
pub fn dense<const D: usize>(x: Tensor<D>, w: Tensor<2>, bias: Option<Tensor<1>>, arith: Arith) -> Tensor<D> {
    let (x, w) = (x.into_dispatch(), w.into_dispatch());
    Tensor::from_dispatch(match bias {
        Some(bias) => <Dispatch as DenseOps>::dense(x, w, bias.into_dispatch(), arith),
        None => <Dispatch as DenseOps>::dense_no_bias(x, w, arith),
    })
}

/// `x [B, M, K] y [B, N, K]^T` on the host kernels in `arith` (the caller checks as for
/// [`dense`]).
pub fn batched_abt(x: Tensor<3>, y: Tensor<3>, arith: Arith) -> Tensor<3> {
    Tensor::from_dispatch(<Dispatch as DenseOps>::batched_abt(
        x.into_dispatch(),
        y.into_dispatch(),
        arith,
    ))
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Distribution, Tensor};

    use super::*;

    /// Forward and backward against burn's own matmul on the training device, with and
    /// without a bias, on a 3-D input with row tails.
    #[test]
    fn matches_the_backend_matmul_forward_and_backward() {
        if !crate::backend::uses_host_kernels(&crate::backend::training_device()) || !Arith::F32.available() {
            eprintln!("no host kernels here: skipped");
            return;
        }
        let device = crate::backend::training_device();
        let (b, rows, k, n) = (2, 29, 37, 45);
        let x = Tensor::<3>::random([b, rows, k], Distribution::Normal(0.0, 1.0), &device);
        let w = Tensor::<2>::random([k, n], Distribution::Normal(0.0, 1.0), &device);
        let bias = Tensor::<1>::random([n], Distribution::Normal(0.0, 1.0), &device);
        let probe = Tensor::<3>::random([b, rows, n], Distribution::Normal(0.0, 1.0), &device);
        let host = crate::host::floats::<3>;
        let diff = |a: Vec<f32>, b: Vec<f32>| a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        for with_bias in [true, false] {
            let ours_in = (
                x.clone().require_grad(),
                w.clone().require_grad(),
                bias.clone().require_grad(),
            );
            let ref_in = (
                x.clone().require_grad(),
                w.clone().require_grad(),
                bias.clone().require_grad(),
            );
            let ours = dense(
                ours_in.0.clone(),
                ours_in.1.clone(),
                with_bias.then(|| ours_in.2.clone()),
                Arith::F32,
            );
            let mut reference = ref_in.0.clone().matmul(ref_in.1.clone().unsqueeze::<3>());
            if with_bias {
                reference = reference + ref_in.2.clone().unsqueeze::<3>();
            }
            assert!(diff(host(ours.clone()), host(reference.clone())) < 1e-4);
            let go = (ours * probe.clone()).sum().backward();
            let gr = (reference * probe.clone()).sum().backward();
            let g = |t: &Tensor<3>, gr: &_| host(t.grad(gr).unwrap());
            assert!(diff(g(&ours_in.0, &go), g(&ref_in.0, &gr)) < 1e-4, "dx");
            let gw = |t: &Tensor<2>, gr: &_| crate::host::floats(t.grad(gr).unwrap());
            assert!(diff(gw(&ours_in.1, &go), gw(&ref_in.1, &gr)) < 1e-3, "dw");
            if with_bias {
                let gb = |t: &Tensor<1>, gr: &_| crate::host::floats(t.grad(gr).unwrap());
                assert!(diff(gb(&ours_in.2, &go), gb(&ref_in.2, &gr)) < 1e-3, "db");
            } else {
                assert!(ours_in.2.grad(&go).is_none());
            }
        }
    }

    #[test]
    fn batched_abt_matches_the_backend_forward_and_backward() {
        if !crate::backend::uses_host_kernels(&crate::backend::training_device()) || !Arith::F32.available() {
            eprintln!("no host kernels here: skipped");
            return;
        }
        let device = crate::backend::training_device();
        let (b, m, n, k) = (2, 23, 35, 19);
        let x = Tensor::<3>::random([b, m, k], Distribution::Normal(0.0, 1.0), &device);
        let y = Tensor::<3>::random([b, n, k], Distribution::Normal(0.0, 1.0), &device);
        let probe = Tensor::<3>::random([b, m, n], Distribution::Normal(0.0, 1.0), &device);
        let host = crate::host::floats::<3>;
        let diff = |a: Vec<f32>, b: Vec<f32>| a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        let (ox, oy) = (x.clone().require_grad(), y.clone().require_grad());
        let (rx, ry) = (x.require_grad(), y.require_grad());
        let ours = batched_abt(ox.clone(), oy.clone(), Arith::F32);
        let reference = rx.clone().matmul(ry.clone().swap_dims(1, 2));
        assert!(diff(host(ours.clone()), host(reference.clone())) < 1e-4);
        let go = (ours * probe.clone()).sum().backward();
        let gr = (reference * probe).sum().backward();
        assert!(
            diff(host(ox.grad(&go).unwrap()), host(rx.grad(&gr).unwrap())) < 1e-4,
            "dx"
        );
        assert!(
            diff(host(oy.grad(&go).unwrap()), host(ry.grad(&gr).unwrap())) < 1e-4,
            "dy"
        );
    }
}
