//! KPConv's aggregation at inference on the host, with the kernel influences computed inside
//! it, query by query, instead of first written out as `[Q, L, K]` (91 MB at a 3DMatch pair's
//! first level, as much written as the aggregation itself reads). Nothing is kept for a
//! backward pass; training uses the op of the parent module. On AVX-512 a query's influences
//! are one vector per neighbour and its `[K, C]` output is accumulated in registers
//! ([`super::avx512`]); elsewhere the portable loop below, the test's reference.

// burn-ndarray is deprecated upstream, but it is our fastest CPU backend (see backend.rs).
#![allow(deprecated)]

use std::sync::Arc;

use burn::backend::{Backend, Dispatch, backend_extension, tensor::FloatTensor};
use burn::tensor::Tensor;
use rayon::prelude::*;

use super::sites::{Conv, ConvSites, Level};
use super::{influence_row, positive_rows};
use crate::gemm::{Arith, Epilogue, Left, Strided, matmul_new};
use crate::host::{values, write};

#[backend_extension(NdArray: cfg(feature = "ndarray"))]
pub trait SiteAggregateOps: Backend {
    /// `features [supports, C]` -> `[queries, kernel * C]`.
    fn kp_aggregate_sites(features: FloatTensor<Self>, sites: Arc<ConvSites>) -> FloatTensor<Self> {
        let f = values::<Self>(&features);
        let out = aggregate(&f, &sites, Level::best());
        let width = sites.kernel.len() * f.len() / sites.support.len().max(1);
        write::<Self>(out, &[sites.query.len(), width], &features)
    }

    /// The whole convolution: `features [supports, C]`, `weights [kernel * C, C_out]` ->
    /// `[queries, C_out]`, the aggregation made block by block as the product's left rows.
    fn kp_conv_sites(
        features: FloatTensor<Self>,
        weights: FloatTensor<Self>,
        sites: Arc<ConvSites>,
        arith: Arith,
    ) -> FloatTensor<Self> {
        let (f, w) = (values::<Self>(&features), values::<Self>(&weights));
        let width = sites.kernel.len() * f.len() / sites.support.len().max(1);
        let c_out = w.len() / width.max(1);
        let out = convolve(&f, &w, c_out, &sites, Level::best(), arith);
        write::<Self>(out, &[sites.query.len(), c_out], &features)
    }
}

#[cfg(feature = "ndarray")]
impl SiteAggregateOps for burn::backend::NdArray {}

/// The aggregation on tensors (burn-ndarray, no gradient): `features [supports, C]` ->
/// `[queries, kernel * C]`.
pub fn kp_aggregate_sites(features: Tensor<2>, sites: Arc<ConvSites>) -> Tensor<2> {
    Tensor::from_dispatch(<Dispatch as SiteAggregateOps>::kp_aggregate_sites(
        features.into_dispatch(),
        sites,
    ))
}

impl<'a> Conv<'a> {
    fn new(f: &'a [f32], sites: &'a ConvSites, level: Level) -> Self {
        let c = f.len() / sites.support.len().max(1);
        Conv {
            sites,
            f,
            c,
            positive: positive_rows(f, c),
            level: match level {
                // The AVX-512 query reads the offsets in the cloud's axes only.
                Level::Avx512 if sites.frames.is_some() && crate::gemm::avx2::available() => Level::Avx2,
                Level::Avx512 if !super::avx512::fits(sites.kernel.len()) || sites.frames.is_some() => Level::Portable,
                level => level,
            },
        }
    }

    /// Rows `r0..` of the aggregation into `block` (whole `[K * C]` rows, overwritten).
    fn fill(&self, r0: usize, block: &mut [f32]) {
        let (k, l) = (self.sites.kernel.len(), self.sites.limit);
        let mut scratch = vec![0.0f32; l * 16.max(k)];
        let mut slots = Vec::with_capacity(l);
        for (i, row) in block.chunks_exact_mut((k * self.c).max(1)).enumerate() {
            match self.level {
                // SAFETY: `fits` and `available` hold; `row` is one whole output row.
                Level::Avx512 => unsafe { super::avx512::query(self, r0 + i, row, &mut scratch, &mut slots) },
                #[cfg(target_arch = "x86_64")]
                // SAFETY: the CPU has AVX2 and FMA (`Level::best`, or the test's check).
                Level::Avx2 => unsafe { query_avx2(self, r0 + i, row, &mut scratch) },
                _ => portable_query(self, r0 + i, row, &mut scratch),
            }
        }
    }
}

/// The convolution [`SiteAggregateOps::kp_conv_sites`] on the host: `w [K * C, c_out]`.
pub(crate) fn convolve(f: &[f32], w: &[f32], c_out: usize, s: &ConvSites, level: Level, arith: Arith) -> Vec<f32> {
    let conv = Conv::new(f, s, level);
    let fill = |r0: usize, block: &mut [f32]| conv.fill(r0, block);
    let dims = (s.query.len(), c_out, s.kernel.len() * conv.c);
    matmul_new(
        arith,
        dims,
        Left::Rows(&fill),
        Strided::row_major(w, c_out),
        Epilogue::default(),
    )
}

/// The convolution on tensors (burn-ndarray, no gradient, `arith` available):
/// `features [supports, C]`, `weights [kernel * C, C_out]` -> `[queries, C_out]`.
pub fn kp_conv_sites(features: Tensor<2>, weights: Tensor<2>, sites: Arc<ConvSites>, arith: Arith) -> Tensor<2> {
    Tensor::from_dispatch(<Dispatch as SiteAggregateOps>::kp_conv_sites(
        features.into_dispatch(),
        weights.into_dispatch(),
        sites,
        arith,
    ))
}

impl Level {
    fn best() -> Level {
        if super::avx512::available() {
            Level::Avx512
        } else if crate::gemm::avx2::available() {
            Level::Avx2
        } else {
            Level::Portable
        }
    }
}

/// Queries per task: enough to amortise the task and its scratch buffer.
const QUERIES_PER_TASK: usize = 32;

/// `[queries, K * C]` from features `f [supports, C]`.
pub(crate) fn aggregate(f: &[f32], s: &ConvSites, level: Level) -> Vec<f32> {
    let conv = Conv::new(f, s, level);
    let width = s.kernel.len() * conv.c;
    let mut out = vec![0.0f32; s.query.len() * width];
    if width > 0 {
        out.par_chunks_mut(QUERIES_PER_TASK * width)
            .enumerate()
            .for_each(|(t, rows)| conv.fill(t * QUERIES_PER_TASK, rows));
    }
    out
}

/// One query: influences into `h [limit, K]`, then the weighted sums, then the division by
/// the count of positive neighbours; `row` is overwritten.
fn portable_query(conv: &Conv, q: usize, row: &mut [f32], h: &mut [f32]) {
    query_body(conv, q, row, h)
}

/// [`portable_query`] compiled for AVX2 + FMA: the same operations in the same order, 8
/// channels a vector instead of 4.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn query_avx2(conv: &Conv, q: usize, row: &mut [f32], h: &mut [f32]) {
    query_body(conv, q, row, h)
}

#[inline(always)]
fn query_body(conv: &Conv, q: usize, row: &mut [f32], h: &mut [f32]) {
    let (s, f, c) = (conv.sites, conv.f, conv.c);
    let nb = &s.neighbors[q * s.limit..(q + 1) * s.limit];
    row.fill(0.0);
    let k = s.kernel.len();
    let frame = s.frames.as_ref().map(|f| &f[q]);
    influence_row(
        &s.query[q],
        &s.support,
        nb,
        (&s.kernel, frame),
        s.extent,
        &mut h[..nb.len() * k],
    );
    let mut count = 0usize;
    for (li, &j) in nb.iter().enumerate() {
        let j = j as usize;
        if j >= s.support.len() {
            continue;
        }
        count += conv.positive[j] as usize;
        let fj = &f[j * c..(j + 1) * c];
        for (ki, &w) in h[li * k..(li + 1) * k].iter().enumerate() {
            if w != 0.0 {
                for (o, &v) in row[ki * c..(ki + 1) * c].iter_mut().zip(fj) {
                    *o += w * v;
                }
            }
        }
    }
    let inv = 1.0 / count.max(1) as f32;
    row.iter_mut().for_each(|v| *v *= inv);
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use superreg_geometry::kernel_points::kernel_points;

    use super::*;

    /// Each level the machine has against an f64 evaluation of the definition, in the cloud's
    /// axes and in local frames (where AVX-512 hands over to AVX2), on channel
    /// counts with vector tails (1, 7, 16, 33), queries whose neighbours include empty slots,
    /// supports beyond every kernel point's reach, and a query with no neighbour at all.
    #[test]
    fn every_level_matches_f64() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let (s, q, l) = (60usize, 45usize, 9usize);
        let point = |rng: &mut ChaCha8Rng| [0; 3].map(|_: i32| rng.random_range(-0.6f32..0.6));
        let support: Vec<[f32; 3]> = (0..s).map(|_| point(&mut rng)).collect();
        let query: Vec<[f32; 3]> = (0..q).map(|_| point(&mut rng)).collect();
        let neighbors: Vec<u32> = (0..q * l)
            .map(|i| match (i / l, i % 4) {
                (7, _) | (_, 3) => s as u32,
                _ => rng.random_range(0..s as u32),
            })
            .collect();
        let kernel: Vec<[f32; 3]> = kernel_points(15, 0)
            .iter()
            .map(|p| [p[0] as f32 * 0.3, p[1] as f32 * 0.3, p[2] as f32 * 0.3])
            .collect();
        let axes = ConvSites {
            query,
            support,
            neighbors,
            limit: l,
            kernel,
            extent: 0.25,
            frames: None,
        };
        // The cloud's axes, then each query's own turn (a random orthonormal frame).
        let framed = ConvSites {
            frames: Some((0..q).map(|_| random_frame(&mut rng)).collect()),
            ..axes.clone()
        };
        let mut levels = vec![Level::Portable];
        if crate::gemm::avx2::available() {
            levels.push(Level::Avx2);
        }
        if super::super::avx512::available() {
            levels.push(Level::Avx512);
        }
        for (sites, c) in [&axes, &framed]
            .into_iter()
            .flat_map(|x| [1usize, 7, 16, 33].map(|c| (x, c)))
        {
            let f: Vec<f32> = (0..s * c).map(|_| rng.random_range(-0.5f32..1.0)).collect();
            let want = reference(&f, c, sites);
            for &level in &levels {
                let got = aggregate(&f, sites, level);
                assert_eq!(got.len(), want.len());
                let err = got
                    .iter()
                    .zip(&want)
                    .map(|(a, b)| (*a as f64 - b).abs())
                    .fold(0.0, f64::max);
                assert!(err < 1e-5, "{level:?}, {c} channels: off by {err}");
                assert!(got.iter().any(|&v| v != 0.0));
                let empty = 7 * 15 * c..8 * 15 * c;
                assert!(
                    got[empty].iter().all(|&v| v == 0.0),
                    "{level:?}: the query without neighbours"
                );
            }
        }
    }

    /// The convolution with the aggregation made block by block inside the product against
    /// the aggregation then the product, in each arithmetic the CPU has, on 45 queries (a
    /// 32-row AMX block and a rest, a 48-row f32 task) and 33 channels.
    #[test]
    fn convolution_matches_aggregation_then_product() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (s, q, l, c, c_out) = (50usize, 45usize, 8usize, 33usize, 37usize);
        let point = |rng: &mut ChaCha8Rng| [0; 3].map(|_: i32| rng.random_range(-0.5f32..0.5));
        let sites = ConvSites {
            support: (0..s).map(|_| point(&mut rng)).collect(),
            query: (0..q).map(|_| point(&mut rng)).collect(),
            neighbors: (0..q * l)
                .map(|i| {
                    if i % 5 == 4 {
                        s as u32
                    } else {
                        rng.random_range(0..s as u32)
                    }
                })
                .collect(),
            limit: l,
            kernel: kernel_points(15, 0)
                .iter()
                .map(|p| [p[0] as f32 * 0.3, p[1] as f32 * 0.3, p[2] as f32 * 0.3])
                .collect(),
            extent: 0.25,
            frames: None,
        };
        let f: Vec<f32> = (0..s * c).map(|_| rng.random_range(-0.5f32..1.0)).collect();
        let w: Vec<f32> = (0..15 * c * c_out).map(|_| rng.random_range(-0.3f32..0.3)).collect();
        let mut levels = vec![Level::Portable];
        if crate::gemm::avx2::available() {
            levels.push(Level::Avx2);
        }
        if super::super::avx512::available() {
            levels.push(Level::Avx512);
        }
        for arith in [Arith::F32, Arith::Bf16].into_iter().filter(|a| a.available()) {
            for &level in &levels {
                let a = aggregate(&f, &sites, level);
                let mut want = vec![0.0f32; q * c_out];
                let (ab, bb) = (Strided::row_major(&a, 15 * c), Strided::row_major(&w, c_out));
                crate::gemm::matmul(arith, (q, c_out, 15 * c), ab, bb, &mut want, Epilogue::default());
                let got = convolve(&f, &w, c_out, &sites, level, arith);
                assert_eq!(got, want, "{arith:?} {level:?}");
                assert!(got.iter().any(|&v| v != 0.0));
            }
        }
    }

    /// An orthonormal, right-handed frame from the Gram-Schmidt of two random vectors.
    fn random_frame(rng: &mut ChaCha8Rng) -> superreg_geometry::frames::Frame {
        let mut v = || [0; 3].map(|_: i32| rng.random_range(-1.0f64..1.0));
        let unit = |a: [f64; 3]| {
            let n = a.iter().map(|x| x * x).sum::<f64>().sqrt();
            a.map(|x| x / n)
        };
        let x = unit(v());
        let w = v();
        let dot: f64 = (0..3).map(|i| x[i] * w[i]).sum();
        let y = unit([0, 1, 2].map(|i| w[i] - dot * x[i]));
        let z = [
            x[1] * y[2] - x[2] * y[1],
            x[2] * y[0] - x[0] * y[2],
            x[0] * y[1] - x[1] * y[0],
        ];
        let mut f = [0.0f32; 9];
        for (r, axis) in [x, y, z].iter().enumerate() {
            for a in 0..3 {
                f[3 * r + a] = axis[a] as f32;
            }
        }
        f
    }

    fn reference(f: &[f32], c: usize, s: &ConvSites) -> Vec<f64> {
        let k = s.kernel.len();
        let mut out = vec![0.0f64; s.query.len() * k * c];
        for (qi, q) in s.query.iter().enumerate() {
            let mut count = 0;
            for li in 0..s.limit {
                let j = s.neighbors[qi * s.limit + li] as usize;
                if j >= s.support.len() {
                    continue;
                }
                let fj: Vec<f64> = f[j * c..(j + 1) * c].iter().map(|&v| v as f64).collect();
                count += (fj.iter().sum::<f64>() > 0.0) as usize;
                let rel: Vec<f64> = (0..3).map(|a| s.support[j][a] as f64 - q[a] as f64).collect();
                // In the frame: the mean over its four sign turns.
                let turns: Vec<[f64; 3]> = match &s.frames {
                    Some(fr) => superreg_geometry::frames::SIGN_TURNS
                        .iter()
                        .map(|t| {
                            [0, 1, 2]
                                .map(|r| t[r] as f64 * (0..3).map(|a| fr[qi][3 * r + a] as f64 * rel[a]).sum::<f64>())
                        })
                        .collect(),
                    None => vec![[rel[0], rel[1], rel[2]]],
                };
                for (ki, kp) in s.kernel.iter().enumerate() {
                    let h = turns
                        .iter()
                        .map(|t| {
                            let d = (0..3).map(|a| (t[a] - kp[a] as f64).powi(2)).sum::<f64>().sqrt();
                            (1.0 - d / s.extent as f64).max(0.0)
                        })
                        .sum::<f64>()
                        / turns.len() as f64;
                    for ch in 0..c {
                        out[(qi * k + ki) * c + ch] += h * fj[ch];
                    }
                }
            }
            for v in &mut out[qi * k * c..(qi + 1) * k * c] {
                *v /= count.max(1) as f64;
            }
        }
        out
    }
}
