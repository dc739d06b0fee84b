//! Rigid kernel point convolution (KPConv): linear influence `max(0, 1 - d / extent)` of each
//! of the kernel points on each neighbour, summed, then divided by the number of neighbours
//! whose features sum to a positive value (the reference's normalisation). Computed as the
//! fused aggregation of [`superreg_kernels::aggregate`] followed by one matmul with the weights.
//!
//! Positions carry no gradient. On burn-ndarray the influences `[Q, L, K]` are computed on
//! the host (rayon) from the pyramid's own arrays: there the 4-d broadcast of the same
//! computation took ~2.5 s for a 19k-point level, the host loop tens of milliseconds. At
//! inference (no autodiff) the whole convolution is one host op instead
//! (`ops::aggregate::kp_conv_sites`): influences per query inside the aggregation, the
//! aggregated rows consumed by the kernel product block by block. On the
//! Cube backends the same broadcast runs on the device from positions uploaded once per batch
//! ([`Neighbourhood::Device`]), so nothing is read back.

use burn::module::{Module, Param};
use std::sync::Arc;

use burn::tensor::{Device, Int, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use superreg_geometry::frames::{Frame, SIGN_TURNS};
use superreg_geometry::kernel_points::kernel_points;

use superreg_kernels::aggregate::{
    ConvGeometry, ConvSites, DeviceConv, device_aggregate, influence_row, kp_aggregate, kp_aggregate_sites,
    kp_conv_sites,
};
use superreg_kernels::gather::RowGather;
use superreg_kernels::precision::{Precision, dense_matmul};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KpConvConfig {
    pub in_channels: usize,
    pub out_channels: usize,
    pub num_kernel_points: usize,
    /// Kernel radius (absolute units): the kernel points are scaled by it.
    pub radius: f64,
    /// Influence extent (absolute units).
    pub extent: f64,
    /// Drives the kernel's random z-rotation and the weight initialisation.
    pub seed: u64,
}

#[derive(Module, Debug)]
pub struct KpConv {
    /// `[K, C_in, C_out]`.
    pub weights: Param<Tensor<3>>,
    /// `[K, 3]`, frozen; stored so checkpoints carry the exact kernel.
    pub kernel_points: Param<Tensor<2>>,
    pub extent: f64,
}

impl KpConvConfig {
    pub fn init(&self, device: &Device) -> KpConv {
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        let base = kernel_points(self.num_kernel_points, 0);
        let angle: f64 = rng.random_range(0.0..std::f64::consts::TAU);
        let (s, c) = angle.sin_cos();
        let kp: Vec<f32> = base
            .iter()
            .flat_map(|p| {
                let (x, y) = (c * p[0] - s * p[1], s * p[0] + c * p[1]);
                [x, y, p[2]].map(|v| (v * self.radius) as f32)
            })
            .collect();
        let k = self.num_kernel_points;
        // Kaiming-uniform bound for fan-in K * C_in.
        let bound = (6.0 / (k * self.in_channels) as f64).sqrt() / 3f64.sqrt();
        let w: Vec<f32> = (0..k * self.in_channels * self.out_channels)
            .map(|_| rng.random_range(-bound..bound) as f32)
            .collect();
        KpConv {
            weights: Param::from_tensor(Tensor::from_data(
                TensorData::new(w, [k, self.in_channels, self.out_channels]),
                device,
            )),
            kernel_points: Param::from_tensor(Tensor::from_data(TensorData::new(kp, [k, 3]), device))
                .set_require_grad(false),
            extent: self.extent,
        }
    }
}

/// Where one convolution gathers: the `[queries, limit]` neighbour indices of its query
/// points among its support points (index `supports` marks an empty slot).
#[derive(Debug, Clone)]
#[allow(clippy::large_enum_variant)] // one per convolution call, moved once: no box needed
pub enum Neighbourhood<'a> {
    /// On the host, for the fused host kernels.
    Host {
        query: &'a [[f32; 3]],
        support: &'a [[f32; 3]],
        neighbors: &'a [u32],
        limit: usize,
        /// Each query's local frame ([`superreg_geometry::frames`]), or the cloud's axes.
        frames: Option<&'a [Frame]>,
    },
    /// On the device, for the composed device path.
    Device {
        /// `[queries, 3]`.
        query: Tensor<2>,
        /// `[supports + 1, 3]`: the supports, then a shadow point beyond every kernel's reach.
        support: Tensor<2>,
        /// `[queries * limit]` indices into the supports, with their inverse lists.
        neighbors: RowGather,
        limit: usize,
        /// `[queries, 3, 3]`: each query's local frame, axes as rows, or the cloud's axes.
        frames: Option<Tensor<3>>,
    },
}

/// Where the shadow point sits: far enough that every influence on it is zero.
pub const SHADOW_COORDINATE: f32 = 1e6;

/// [`influences`] on the device: `[Q, L, K]` from query points `[Q, 3]`, padded supports
/// `[S + 1, 3]` (shadow last), neighbour indices `[Q * L]`, the kernel `[K, 3]` and the
/// queries' frames `[Q, 3, 3]` if any. (The shadow's offset read in a frame stays beyond reach.)
pub fn device_influences(
    (query, support): (Tensor<2>, Tensor<2>),
    neighbors: Tensor<1, Int>,
    limit: usize,
    (kernel, frames): (Tensor<2>, Option<Tensor<3>>),
    extent: f64,
) -> Tensor<3> {
    let q = query.dims()[0];
    let k = kernel.dims()[0];
    let rel = support.select(0, neighbors).reshape([q, limit, 3]) - query.reshape([q, 1, 3]);
    let h = |rel: Tensor<3>| {
        let diff = rel.reshape([q, limit, 1, 3]) - kernel.clone().reshape([1, 1, k, 3]);
        let d = diff.powi_scalar(2).sum_dim(3).sqrt().reshape([q, limit, k]);
        d.div_scalar(-extent).add_scalar(1.0).clamp_min(0.0)
    };
    let Some(f) = frames else { return h(rel) };
    // In the frames: the mean over their sign turns, as on the host.
    let local = rel.matmul(f.swap_dims(1, 2));
    let device = local.device();
    SIGN_TURNS
        .iter()
        .map(|t| h(local.clone() * Tensor::<1>::from_floats(*t, &device).reshape([1, 1, 3])))
        .reduce(|a, b| a + b)
        .expect("four turns")
        .mul_scalar(0.25)
}

/// [`influence_row`] of every query: `[Q, L, K]` values; shadow slots (index
/// `support.len()`) get zero.
pub fn influences(
    (query, support): (&[[f32; 3]], &[[f32; 3]]),
    neighbors: &[u32],
    limit: usize,
    (kernel, frames): (&[[f32; 3]], Option<&[Frame]>),
    extent: f32,
) -> Vec<f32> {
    let k = kernel.len();
    let mut out = vec![0.0f32; query.len() * limit * k];
    out.par_chunks_mut(limit * k)
        .zip(query.par_iter())
        .enumerate()
        .for_each(|(qi, (row, q))| {
            influence_row(
                q,
                support,
                &neighbors[qi * limit..(qi + 1) * limit],
                (kernel, frames.map(|f| &f[qi])),
                extent,
                row,
            )
        });
    out
}

impl KpConv {
    /// The kernel points on the host.
    pub fn host_kernel(&self) -> Vec<[f32; 3]> {
        let v = superreg_kernels::host::floats(self.kernel_points.val());
        v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
    }

    /// The convolution of `features [supports, C_in]` (no shadow row) at the query points of
    /// `at` -> `[queries, C_out]`: influences, the aggregation, one matmul with the weights.
    /// The kernel matmul runs in `precision`.
    pub fn forward(&self, features: Tensor<2>, at: Neighbourhood<'_>, precision: Precision) -> Tensor<2> {
        let [k, c_in, c_out] = self.weights.dims();
        let aggregated = match at {
            Neighbourhood::Host {
                query,
                support,
                neighbors,
                limit,
                frames,
            } if !features.device().is_autodiff()
                && superreg_kernels::backend::uses_host_kernels(&features.device()) =>
            {
                // Inference: the influences are computed inside the aggregation.
                let sites = ConvSites {
                    query: query.to_vec(),
                    support: support.to_vec(),
                    neighbors: neighbors.to_vec(),
                    limit,
                    kernel: self.host_kernel(),
                    extent: self.extent as f32,
                    frames: frames.map(<[Frame]>::to_vec),
                };
                let weights = self.weights.val().reshape([k * c_in, c_out]);
                // With a host arithmetic for `precision` the product consumes the aggregation
                // block by block; else the aggregation is kept whole for the backend's matmul.
                return match superreg_kernels::precision::host_arith(precision) {
                    Some(arith) => kp_conv_sites(features, weights, Arc::new(sites), arith),
                    None => dense_matmul(kp_aggregate_sites(features, Arc::new(sites)), weights, precision),
                };
            }
            Neighbourhood::Host {
                query,
                support,
                neighbors,
                limit,
                frames,
            } => {
                let geometry = ConvGeometry {
                    influence: influences(
                        (query, support),
                        neighbors,
                        limit,
                        (&self.host_kernel(), frames),
                        self.extent as f32,
                    ),
                    neighbors: neighbors.to_vec(),
                    queries: query.len(),
                    limit,
                    kernel: k,
                    supports: support.len(),
                };
                kp_aggregate(features, Arc::new(geometry))
            }
            Neighbourhood::Device {
                query,
                support,
                neighbors,
                limit,
                frames,
            } => {
                let kernel = self.kernel_points.val().detach();
                let influence = device_influences(
                    (query, support),
                    neighbors.index.clone(),
                    limit,
                    (kernel, frames),
                    self.extent,
                );
                device_aggregate(features, &DeviceConv { neighbors, influence })
            }
        };
        dense_matmul(aggregated, self.weights.val().reshape([k * c_in, c_out]), precision)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    fn host(t: Tensor<2>) -> Vec<f64> {
        superreg_kernels::host::floats_f64(t)
    }

    /// `n` random neighbour indices into `supports` points, every `shadow_every`-th the shadow.
    fn random_neighbors(rng: &mut ChaCha8Rng, n: usize, supports: usize, shadow_every: usize) -> Vec<u32> {
        (0..n)
            .map(|i| {
                if i % shadow_every == shadow_every - 1 {
                    supports as u32
                } else {
                    rng.random_range(0..supports as u32)
                }
            })
            .collect()
    }

    /// `n` points uniform in the cube `[-half, half]^3`.
    fn random_points(rng: &mut ChaCha8Rng, n: usize, half: f32) -> Vec<[f32; 3]> {
        (0..n)
            .map(|_| [0; 3].map(|_: i32| rng.random_range(-half..half)))
            .collect()
    }

    /// 15 kernel points of radius 0.3, extent 0.25.
    fn test_conv(c_in: usize, c_out: usize, seed: u64, device: &Device) -> KpConv {
        KpConvConfig {
            in_channels: c_in,
            out_channels: c_out,
            num_kernel_points: 15,
            radius: 0.3,
            extent: 0.25,
            seed,
        }
        .init(device)
    }

    fn host_site<'a>(
        query: &'a [[f32; 3]],
        support: &'a [[f32; 3]],
        neighbors: &'a [u32],
        limit: usize,
        frames: Option<&'a [Frame]>,
    ) -> Neighbourhood<'a> {
        Neighbourhood::Host {
            query,
            support,
            neighbors,
            limit,
            frames,
        }
    }

    /// The same neighbourhood uploaded for the device path (shadow point appended).
    fn device_site(
        query: &[[f32; 3]],
        support: &[[f32; 3]],
        neighbors: &[u32],
        limit: usize,
        frames: Option<&[Frame]>,
        device: &Device,
    ) -> Neighbourhood<'static> {
        let rows = |p: &[[f32; 3]], shadow: bool| {
            let mut v: Vec<f32> = p.iter().flatten().copied().collect();
            if shadow {
                v.extend([SHADOW_COORDINATE; 3]);
            }
            let n = v.len() / 3;
            Tensor::<2>::from_data(TensorData::new(v, [n, 3]), device)
        };
        Neighbourhood::Device {
            query: rows(query, false),
            support: rows(support, true),
            neighbors: RowGather::new(neighbors, support.len(), device),
            limit,
            frames: frames.map(|f| {
                let v: Vec<f32> = f.iter().flatten().copied().collect();
                Tensor::<3>::from_data(TensorData::new(v, [f.len(), 3, 3]), device)
            }),
        }
    }

    /// Both paths of the convolution, forward and the gradients of the features and the
    /// weights, on the same inputs.
    #[test]
    fn host_kernels_and_device_path_agree_with_gradients() {
        let device = crate::training_device();
        let (s, q, l, c_in, c_out) = (40, 17, 9, 5, 7);
        let conv = test_conv(c_in, c_out, 9, &device);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let support = random_points(&mut rng, s, 0.4);
        let query = random_points(&mut rng, q, 0.4);
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let nb = random_neighbors(&mut rng, q * l, s, 4);
        let feats = Tensor::<2>::random([s, c_in], Distribution::Uniform(-0.5, 1.0), &device);
        let w = Tensor::<2>::random([q, c_out], Distribution::Normal(0.0, 1.0), &device);
        let run = |site: Neighbourhood<'_>| {
            let f = feats.clone().require_grad();
            let out = conv.forward(f.clone(), site, Precision::F32);
            let grads = (out.clone() * w.clone()).sum().backward();
            let gw: Tensor<3> = conv.weights.grad(&grads).unwrap();
            (
                host(out),
                host(f.grad(&grads).unwrap()),
                host(gw.reshape([15 * c_in, c_out])),
            )
        };
        let frames = superreg_geometry::frames::local_frames(&query, &support, &nb, l);
        let a = run(host_site(&query, &support, &nb, l, Some(&frames)));
        let b = run(device_site(&query, &support, &nb, l, Some(&frames), &device));
        let diff = |x: &[f64], y: &[f64]| x.iter().zip(y).map(|(p, q)| (p - q).abs()).fold(0.0, f64::max);
        assert!(a.0.iter().any(|&v| v != 0.0));
        for (what, x, y) in [
            ("output", &a.0, &b.0),
            ("feature gradient", &a.1, &b.1),
            ("weight gradient", &a.2, &b.2),
        ] {
            assert_eq!(x.len(), y.len());
            assert!(diff(x, y) < 1e-4, "{what} differs by {}", diff(x, y));
        }
    }

    #[test]
    fn matches_a_naive_loop() {
        let device = crate::inference_device();
        let (s, q, l, c_in, c_out) = (30, 12, 6, 4, 5);
        let conv = test_conv(c_in, c_out, 5, &device);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let support = random_points(&mut rng, s, 0.5);
        let query = random_points(&mut rng, q, 0.5);
        // Some features negative so the positive-sum count differs from the neighbour count.
        let feats = Tensor::<2>::random([s, c_in], Distribution::Uniform(-0.5, 1.0), &device);
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let nb = random_neighbors(&mut rng, q * l, s, 5);
        // The cloud's axes, then each query's local frame.
        let local = superreg_geometry::frames::local_frames(&query, &support, &nb, l);
        for frames in [None, Some(&local[..])] {
            let host_path = host(conv.forward(
                feats.clone(),
                host_site(&query, &support, &nb, l, frames),
                Precision::F32,
            ));
            let device_path = host(conv.forward(
                feats.clone(),
                device_site(&query, &support, &nb, l, frames, &device),
                Precision::F32,
            ));
            let sp: Vec<f64> = support.iter().flatten().map(|&v| v as f64).collect();
            let qp: Vec<f64> = query.iter().flatten().map(|&v| v as f64).collect();
            let f = host(feats.clone());
            let kp = host(conv.kernel_points.val());
            let w: Vec<f64> = superreg_kernels::host::floats_f64(conv.weights.val());
            for qi in 0..q {
                let mut acc = vec![0.0f64; c_out];
                let mut count = 0;
                for li in 0..l {
                    let j = nb[qi * l + li] as usize;
                    if j == s {
                        continue; // shadow: zero features, far away
                    }
                    if (0..c_in).map(|c| f[j * c_in + c]).sum::<f64>() > 0.0 {
                        count += 1;
                    }
                    let rel: Vec<f64> = (0..3).map(|a| sp[j * 3 + a] - qp[qi * 3 + a]).collect();
                    // In a frame: the mean over its four sign turns.
                    let turns: Vec<Vec<f64>> = match frames {
                        Some(f) => SIGN_TURNS
                            .iter()
                            .map(|t| {
                                (0..3)
                                    .map(|r| {
                                        t[r] as f64 * (0..3).map(|a| f[qi][3 * r + a] as f64 * rel[a]).sum::<f64>()
                                    })
                                    .collect()
                            })
                            .collect(),
                        None => vec![rel],
                    };
                    for ki in 0..15 {
                        let h = turns
                            .iter()
                            .map(|t| {
                                let d = (0..3).map(|a| (t[a] - kp[ki * 3 + a]).powi(2)).sum::<f64>().sqrt();
                                (1.0 - d / 0.25).max(0.0)
                            })
                            .sum::<f64>()
                            / turns.len() as f64;
                        for (o, slot) in acc.iter_mut().enumerate() {
                            for c in 0..c_in {
                                *slot += h * f[j * c_in + c] * w[(ki * c_in + c) * c_out + o];
                            }
                        }
                    }
                }
                for o in 0..c_out {
                    let want = acc[o] / count.max(1) as f64;
                    for (path, out) in [("host", &host_path), ("device", &device_path)] {
                        assert!(
                            (out[qi * c_out + o] - want).abs() < 1e-4,
                            "{path} path, query {qi} channel {o}: {} vs {want}",
                            out[qi * c_out + o]
                        );
                    }
                }
            }
        }
        // The kernel is the scaled disposition, centre first.
        assert!(host(conv.kernel_points.val())[..3].iter().all(|v| v.abs() < 1e-7));
    }

    #[test]
    fn fused_aggregation_gradient_matches_composed_ops() {
        use burn::tensor::Int;
        let device = crate::training_device();
        let (s, q, l, k, c) = (25, 10, 7, 15, 3);
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let nb = random_neighbors(&mut rng, q * l, s, 4);
        let influence: Vec<f32> = (0..q * l * k)
            .map(|_| rng.random_range(-0.2f32..1.0).max(0.0))
            .collect();
        let geom = Arc::new(ConvGeometry {
            neighbors: nb.clone(),
            influence: influence.clone(),
            queries: q,
            limit: l,
            kernel: k,
            supports: s,
        });
        let feats = Tensor::<2>::random([s, c], Distribution::Uniform(-0.5, 1.0), &device);
        let w = Tensor::<2>::random([q, k * c], Distribution::Normal(0.0, 1.0), &device);
        let a = feats.clone().require_grad();
        let fused = kp_aggregate(a.clone(), geom);
        let ga = (fused.clone() * w.clone()).sum().backward();
        // The same map from burn's own differentiable operations.
        let b = feats.clone().require_grad();
        let host_f = host(feats);
        let counts: Vec<f32> = (0..q)
            .map(|qi| {
                let n = (0..l)
                    .filter(|&li| {
                        let j = nb[qi * l + li] as usize;
                        j < s && (0..c).map(|ch| host_f[j * c + ch]).sum::<f64>() > 0.0
                    })
                    .count();
                n.max(1) as f32
            })
            .collect();
        let idx = Tensor::<1, Int>::from_data(
            TensorData::new(nb.iter().map(|&v| v as i64).collect::<Vec<_>>(), [q * l]),
            &device,
        );
        let nf = superreg_kernels::aggregate::with_shadow_row(b.clone())
            .select(0, idx)
            .reshape([q, l, c]);
        let h = Tensor::<3>::from_data(TensorData::new(influence, [q, l, k]), &device);
        let count = Tensor::<3>::from_data(TensorData::new(counts, [q, 1, 1]), &device);
        let composed = (h.swap_dims(1, 2).matmul(nf) / count).reshape([q, k * c]);
        let gb = (composed.clone() * w).sum().backward();
        let diff = |x: Vec<f64>, y: Vec<f64>| x.iter().zip(&y).map(|(p, q)| (p - q).abs()).fold(0.0, f64::max);
        assert!(diff(host(fused), host(composed)) < 1e-5);
        assert!(diff(host(a.grad(&ga).unwrap()), host(b.grad(&gb).unwrap())) < 1e-4);
    }
}
