//! The backbone's normalisation: instance norm over the points of each cloud (per channel,
//! biased variance, no affine), then optionally a sum and a LeakyReLU, in three passes over
//! the features on the host at inference. burn's composition is a slice, two means, a
//! square, a sum, a square root, a division and a concatenation per cloud, then the sum and
//! the activation: each a pass with a temporary of the features' size. On a 3DMatch pair the
//! backbone runs 22 of them on up to 38k x 128 features, and they took about a third of its
//! time. Training keeps burn's composition, which has the gradient.

// burn-ndarray is deprecated upstream, but it is our fastest CPU backend (see backend.rs).
#![allow(deprecated)]

use std::sync::Arc;

use burn::backend::{Backend, Dispatch, TensorMetadata, backend_extension, tensor::FloatTensor};
use burn::tensor::Tensor;
use burn::tensor::activation::leaky_relu;
use rayon::prelude::*;

use crate::host::{values, write};

/// The variance's epsilon.
pub const EPSILON: f64 = 1e-5;

/// What follows the normalisation, and the clouds it runs over.
#[derive(Debug, Clone, PartialEq)]
pub struct NormSpec {
    /// Rows of each cloud, in order; they sum to the rows of the input.
    pub lengths: Vec<usize>,
    /// LeakyReLU's negative slope, or no activation.
    pub slope: Option<f32>,
}

#[backend_extension(NdArray: cfg(feature = "ndarray"))]
pub trait InstanceNormOps: Backend {
    /// `act(norm(x))` for `x [rows, C]`.
    fn instance_norm(x: FloatTensor<Self>, spec: Arc<NormSpec>) -> FloatTensor<Self> {
        forward::<Self>(x, None, &spec)
    }

    /// `act(norm(x) + add)`, `add` of `x`'s shape.
    fn instance_norm_add(x: FloatTensor<Self>, add: FloatTensor<Self>, spec: Arc<NormSpec>) -> FloatTensor<Self> {
        forward::<Self>(x, Some(add), &spec)
    }
}

#[cfg(feature = "ndarray")]
impl InstanceNormOps for burn::backend::NdArray {}

/// Rows per task of the statistics passes: enough to amortise a task, few enough to spread
/// a 2,890-point level over the threads.
const ROWS_PER_TASK: usize = 512;

/// Per-channel sums of `f(row)` over `rows`, in f64, by blocks of rows in parallel.
fn column_sums(x: &[f32], c: usize, rows: std::ops::Range<usize>, f: impl Fn(&mut [f64], &[f32]) + Sync) -> Vec<f64> {
    let part = &x[rows.start * c..rows.end * c];
    part.par_chunks(ROWS_PER_TASK * c)
        .map(|block| {
            let mut acc = vec![0.0f64; c];
            block.chunks_exact(c).for_each(|row| f(&mut acc, row));
            acc
        })
        .reduce(
            || vec![0.0f64; c],
            |mut a, b| {
                a.iter_mut().zip(&b).for_each(|(x, y)| *x += y);
                a
            },
        )
}

fn forward<B: Backend>(x: FloatTensor<B>, add: Option<FloatTensor<B>>, spec: &NormSpec) -> FloatTensor<B> {
    let shape = x.shape();
    let dims = shape.as_slice();
    assert_eq!(dims.len(), 2, "instance_norm: features must be [rows, channels]");
    let (n, c) = (dims[0], dims[1]);
    assert_eq!(
        spec.lengths.iter().sum::<usize>(),
        n,
        "instance_norm: the cloud lengths must sum to the rows"
    );
    let xv = values::<B>(&x);
    let addv = add.as_ref().map(|a| values::<B>(a));
    assert!(
        addv.as_ref().is_none_or(|a| a.len() == xv.len()),
        "instance_norm_add: the sum must have the input's shape"
    );
    // Per cloud: the mean, then the mean of the centred squares (two passes, as burn does, so
    // a mean far from zero costs no digits), folded into a scale and a shift per channel.
    let mut scale_shift = Vec::with_capacity(spec.lengths.len());
    let mut start = 0;
    for &len in &spec.lengths {
        let rows = start..start + len;
        let inv_len = 1.0 / len.max(1) as f64;
        let mean: Vec<f64> = column_sums(&xv, c, rows.clone(), |acc, row| {
            acc.iter_mut().zip(row).for_each(|(a, &v)| *a += v as f64)
        })
        .into_iter()
        .map(|s| s * inv_len)
        .collect();
        let mean32: Vec<f32> = mean.iter().map(|&m| m as f32).collect();
        let squares = column_sums(&xv, c, rows.clone(), |acc, row| {
            acc.iter_mut().zip(row).zip(&mean32).for_each(|((a, &v), &m)| {
                let d = (v - m) as f64;
                *a += d * d;
            })
        });
        let scale: Vec<f32> = squares
            .iter()
            .map(|&s| (1.0 / (s * inv_len + EPSILON).sqrt()) as f32)
            .collect();
        let shift: Vec<f32> = scale.iter().zip(&mean).map(|(&s, &m)| -(m as f32) * s).collect();
        scale_shift.push((rows, scale, shift));
        start += len;
    }
    let mut out = vec![0.0f32; xv.len()];
    for (rows, scale, shift) in &scale_shift {
        let span = rows.start * c..rows.end * c;
        out[span.clone()]
            .par_chunks_mut(ROWS_PER_TASK * c)
            .zip(xv[span.clone()].par_chunks(ROWS_PER_TASK * c))
            .enumerate()
            .for_each(|(b, (o, xs))| {
                let first = span.start + b * ROWS_PER_TASK * c;
                for (r, (o, xr)) in o.chunks_exact_mut(c).zip(xs.chunks_exact(c)).enumerate() {
                    o.iter_mut()
                        .zip(xr)
                        .zip(scale.iter().zip(shift))
                        .for_each(|((o, &v), (&s, &t))| *o = v * s + t);
                    if let Some(a) = &addv {
                        let at = first + r * c;
                        o.iter_mut().zip(&a[at..at + c]).for_each(|(o, &a)| *o += a);
                    }
                    if let Some(slope) = spec.slope {
                        o.iter_mut().for_each(|v| *v = if *v < 0.0 { *v * slope } else { *v });
                    }
                }
            });
    }
    write::<B>(out, dims, &x)
}

/// `act(instance_norm(x) (+ add))` over the clouds of `lengths`, with LeakyReLU of `slope`
/// when given: the host op where it applies (burn-ndarray, no gradient), else burn's
/// composition.
pub fn instance_norm(x: Tensor<2>, lengths: &[usize], add: Option<Tensor<2>>, slope: Option<f64>) -> Tensor<2> {
    let device = x.device();
    if !device.is_autodiff() && crate::backend::uses_host_kernels(&device) {
        let spec = Arc::new(NormSpec {
            lengths: lengths.to_vec(),
            slope: slope.map(|s| s as f32),
        });
        let x = x.into_dispatch();
        return Tensor::from_dispatch(match add {
            Some(a) => <Dispatch as InstanceNormOps>::instance_norm_add(x, a.into_dispatch(), spec),
            None => <Dispatch as InstanceNormOps>::instance_norm(x, spec),
        });
    }
    let y = composed(x, lengths);
    let y = match add {
        Some(a) => y + a,
        None => y,
    };
    match slope {
        Some(s) => leaky_relu(y, s),
        None => y,
    }
}

/// burn's composition, differentiable on every backend; the means over a cloud's points are
/// [`crate::reduce`]'s, spread over a cube of threads a channel on a GPU.
fn composed(x: Tensor<2>, lengths: &[usize]) -> Tensor<2> {
    let c = x.dims()[1];
    let mut parts = Vec::with_capacity(lengths.len());
    let mut start = 0;
    for &n in lengths {
        let seg = x.clone().slice([start..start + n, 0..c]);
        let mean = crate::reduce::mean_dim(seg.clone(), 0);
        let centred = seg - mean;
        let var = crate::reduce::mean_dim(centred.clone().powi_scalar(2), 0);
        parts.push(centred / var.add_scalar(EPSILON).sqrt());
        start += n;
    }
    Tensor::cat(parts, 0)
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Distribution, Tensor};

    use super::*;

    /// The host op and burn's composition against an f64 instance norm, on two clouds of odd
    /// lengths (one longer than a task, so the blocks' sums are combined) whose channels' means
    /// are far from zero, with and without the sum and the activation.
    #[test]
    fn matches_f64_on_both_paths() {
        let (lengths, c) = ([1_100usize, 37], 19);
        let n: usize = lengths.iter().sum();
        for device in [crate::backend::inference_device(), crate::backend::training_device()] {
            let x = Tensor::<2>::random([n, c], Distribution::Normal(0.0, 2.0), &device).add_scalar(30.0);
            let add = Tensor::<2>::random([n, c], Distribution::Normal(0.0, 1.0), &device);
            let (xv, av) = (crate::host::floats(x.clone()), crate::host::floats(add.clone()));
            for (with_add, slope) in [(false, None), (false, Some(0.1)), (true, Some(0.1)), (true, None)] {
                let mut want = vec![0.0f64; n * c];
                let mut start = 0;
                for &len in &lengths {
                    for ch in 0..c {
                        let col = |r: usize| xv[(start + r) * c + ch] as f64;
                        let mean = (0..len).map(col).sum::<f64>() / len as f64;
                        let var = (0..len).map(|r| (col(r) - mean).powi(2)).sum::<f64>() / len as f64;
                        for r in 0..len {
                            let i = (start + r) * c + ch;
                            let mut v = (col(r) - mean) / (var + EPSILON).sqrt();
                            if with_add {
                                v += av[i] as f64;
                            }
                            if let Some(s) = slope
                                && v < 0.0
                            {
                                v *= s;
                            }
                            want[i] = v;
                        }
                    }
                    start += len;
                }
                let got = crate::host::floats(instance_norm(x.clone(), &lengths, with_add.then(|| add.clone()), slope));
                let err = got
                    .iter()
                    .zip(&want)
                    .map(|(a, b)| (*a as f64 - b).abs())
                    .fold(0.0, f64::max);
                assert!(err < 2e-4, "add {with_add}, slope {slope:?}: off by {err}");
                assert!(got.iter().any(|&v| v < 0.0) && got.iter().any(|&v| v > 0.5));
            }
        }
    }
}
