//! The registration head: enhanced superpoint features and positions of a batch of pairs in;
//! correlation, correspondences, the kept set and the SE(3) transform out. Everything stays
//! on the device but the 3x3 Kabsch blocks (and RANSAC, an inference option, which reads the
//! kept correspondences).

use burn::module::Module;
use burn::tensor::{Device, Int, Tensor, TensorData};

use superreg_geometry::ransac::ransac;
use superreg_kernels::host::floats_f64;

use crate::filter::{Filter, FilterConfig, host_weights, keep_top};
use crate::kabsch::weighted_kabsch;
use crate::matching::{
    Correspondences, MatchWeight, MatcherConfig, MatcherKind, SinkhornParams, correlation, correspondences,
    global_softmax_from_features,
};
use superreg_kernels::precision::Precision;

/// Matching and filtering: a config's `[matcher]` section, the matcher's keys then the
/// filters'. It serialises flat; the train crate reads the section into the two parts.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct HeadConfig {
    #[serde(flatten)]
    pub matcher: MatcherConfig,
    #[serde(flatten)]
    pub filters: FilterConfig,
}

impl HeadConfig {
    /// The checks of `[matcher]`; the error names the key.
    pub fn validate(&self) -> Result<(), String> {
        self.matcher.validate()?;
        self.filters.validate()
    }

    /// The head; RANSAC, when it filters, draws from `seed` (the same for every pair).
    pub fn init(&self, seed: u64, device: &Device) -> RegistrationHead {
        RegistrationHead {
            sinkhorn: (self.matcher.kind == MatcherKind::Sinkhorn).then(|| SinkhornParams::new(device)),
            config: *self,
            seed,
            precision: Precision::F32,
        }
    }
}

#[derive(Module, Debug)]
pub struct RegistrationHead {
    pub sinkhorn: Option<SinkhornParams>,
    #[module(skip)]
    pub config: HeadConfig,
    /// RANSAC's seed.
    #[module(skip)]
    pub seed: u64,
    /// Of the correlation's product.
    #[module(skip)]
    pub precision: Precision,
}

/// One pair's matches after filtering.
#[derive(Debug, Clone)]
pub struct PairMatches {
    /// All `min(M', N')` correspondences.
    pub all: Correspondences,
    /// The ones used for the pose.
    pub kept: Correspondences,
}

#[derive(Debug, Clone)]
pub struct HeadOutput {
    /// `C [B, M', N']`; `None` where the correspondences came from the scores without forming
    /// it (the global softmax at inference on burn-ndarray).
    pub correlation: Option<Tensor<3>>,
    pub pairs: Vec<PairMatches>,
    /// `[B, 3, 3]` and `[B, 3]`: source into target.
    pub rotation: Tensor<3>,
    pub translation: Tensor<2>,
    /// Seconds spent on correlation, correspondences and filtering (measured when the head
    /// runs with `sync`, which waits for the device); the rest of the head is the solve.
    pub matching_seconds: f64,
}

impl HeadOutput {
    /// The transforms as one flat tensor: the `B` rotations row-major, then the `B`
    /// translations (for reading them with other values in one transfer).
    pub fn pose_values(&self) -> Tensor<1> {
        let b = self.rotation.dims()[0];
        Tensor::cat(
            vec![
                self.rotation.clone().reshape([b * 9]),
                self.translation.clone().reshape([b * 3]),
            ],
            0,
        )
    }

    /// The transforms on the host (one counted read).
    pub fn host_poses(&self) -> Vec<superreg_geometry::transform::Rigid> {
        poses_from_values(&floats_f64(self.pose_values()))
    }
}

/// The poses of [`HeadOutput::pose_values`] read back.
pub fn poses_from_values(v: &[f64]) -> Vec<superreg_geometry::transform::Rigid> {
    let b = v.len() / 12;
    (0..b)
        .map(|i| {
            let m = nalgebra::Matrix3::from_row_slice(&v[9 * i..9 * i + 9]);
            let t = &v[9 * b + 3 * i..9 * b + 3 * i + 3];
            superreg_geometry::transform::Rigid::new(m, nalgebra::Vector3::new(t[0], t[1], t[2]))
        })
        .collect()
}

/// Rows `idx` of pair `b`'s points `[B, N, 3]` -> `[K, 3]`.
fn rows(points: &Tensor<3>, b: usize, idx: &Tensor<1, Int>) -> Tensor<2> {
    let [_, n, _] = points.dims();
    points
        .clone()
        .slice([b..b + 1, 0..n, 0..3])
        .squeeze_dim::<2>(0)
        .select(0, idx.clone())
}

fn host_rows(points: &Tensor<3>, b: usize, idx: &Tensor<1, Int>) -> Vec<[f64; 3]> {
    let v = floats_f64(rows(points, b, idx));
    v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
}

impl RegistrationHead {
    /// `fx [B, M, D]`, `fy [B, N, D]` features and `px [B, M, 3]`, `py [B, N, 3]` positions,
    /// padded; `[lengths_x, lengths_y]` give each pair's true sizes; `overlap`, each side's
    /// overlap probabilities `[B, M]`, `[B, N]`, weigh the matches where the config says so
    /// ([`MatchWeight`]). With `sync` the matching is waited for before it is timed
    /// (`matching_seconds`; a synchronisation with the device).
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        fx: Tensor<3>,
        fy: Tensor<3>,
        px: &Tensor<3>,
        py: &Tensor<3>,
        [lengths_x, lengths_y]: [&[usize]; 2],
        overlap: [&Tensor<2>; 2],
        sync: bool,
    ) -> HeadOutput {
        let cfg = &self.config;
        let training = fx.device().is_autodiff();
        let filter = if training {
            cfg.filters.train_filter
        } else {
            cfg.filters.filter
        };
        let matcher = cfg.matcher.in_use(training);
        let clock = std::time::Instant::now();
        let from_scores = matcher.kind == MatcherKind::GlobalSoftmax
            && !training
            && superreg_kernels::backend::uses_host_kernels(&fx.device());
        let (c, all) = if from_scores {
            let all = global_softmax_from_features(fx, fy, &matcher, self.precision, lengths_x, lengths_y);
            (None, all)
        } else {
            let c = correlation(
                fx,
                fy,
                lengths_x,
                lengths_y,
                &matcher,
                self.sinkhorn.as_ref(),
                self.precision,
            );
            let all = correspondences(&c, lengths_x, lengths_y);
            (Some(c), all)
        };
        let pairs: Vec<PairMatches> = all
            .into_iter()
            .enumerate()
            .map(|(b, a)| {
                // Training keeps the paper's weight (BENCHMARKS.md, "The network alone on the demo").
                let weight = if training {
                    MatchWeight::Correlation
                } else {
                    matcher.weight
                };
                let a = match weight {
                    MatchWeight::Correlation => a,
                    MatchWeight::CorrelationAndOverlap => {
                        let row = |o: &Tensor<2>, n: usize| o.clone().slice([b..b + 1, 0..n]).reshape([n]);
                        a.times_overlap(row(overlap[0], lengths_x[b]), row(overlap[1], lengths_y[b]))
                    }
                };
                let kept = match cfg.filters.kept(filter, a.len()) {
                    Some(count) => keep_top(&a, count),
                    None => a.clone(),
                };
                PairMatches { all: a, kept }
            })
            .collect();
        if sync && let Some(p) = pairs.last() {
            superreg_kernels::host::sync(&p.kept.weights);
        }
        let matching_seconds = clock.elapsed().as_secs_f64();
        let (rotation, translation) = match filter {
            Filter::Ransac => self.ransac_poses(&pairs, px, py, cfg.filters.ransac(self.seed)),
            Filter::TopK | Filter::None => Self::kabsch_poses(&pairs, px, py),
        };
        HeadOutput {
            correlation: c,
            pairs,
            rotation,
            translation,
            matching_seconds,
        }
    }

    /// Weighted Kabsch on the kept correspondences, padded to a common count with zero weights.
    fn kabsch_poses(pairs: &[PairMatches], px: &Tensor<3>, py: &Tensor<3>) -> (Tensor<3>, Tensor<2>) {
        let kmax = pairs.iter().map(|p| p.kept.len()).max().unwrap_or(0).max(1);
        let device = px.device();
        let pad2 = |t: Tensor<2>| {
            let k = t.dims()[0];
            if k == kmax {
                t
            } else {
                Tensor::cat(vec![t, Tensor::zeros([kmax - k, 3], &device)], 0)
            }
        };
        let (mut s, mut t, mut w) = (Vec::new(), Vec::new(), Vec::new());
        for (b, p) in pairs.iter().enumerate() {
            s.push(pad2(rows(px, b, &p.kept.src)));
            t.push(pad2(rows(py, b, &p.kept.tgt)));
            let k = p.kept.weights.dims()[0];
            let wb = p.kept.weights.clone();
            w.push(if k == kmax {
                wb
            } else {
                Tensor::cat(vec![wb, Tensor::zeros([kmax - k], &device)], 0)
            });
        }
        weighted_kabsch(Tensor::stack(s, 0), Tensor::stack(t, 0), Tensor::stack(w, 0))
    }

    /// RANSAC per pair on the host (no gradient); falls back to Kabsch when it cannot run.
    fn ransac_poses(
        &self,
        pairs: &[PairMatches],
        px: &Tensor<3>,
        py: &Tensor<3>,
        rc: superreg_geometry::ransac::RansacConfig,
    ) -> (Tensor<3>, Tensor<2>) {
        let device = px.device();
        let (mut rs, mut ts) = (Vec::new(), Vec::new());
        for (b, p) in pairs.iter().enumerate() {
            let src = host_rows(px, b, &p.kept.src);
            let tgt = host_rows(py, b, &p.kept.tgt);
            let w = host_weights(&p.kept.weights);
            // The same seed for every pair: a pair's estimate does not depend on its place in
            // a batch (eval batches pairs, register runs one).
            let pose = match ransac(&src, &tgt, &w, &rc) {
                Some(r) => r.pose,
                None => match superreg_geometry::kabsch::weighted_kabsch(&src, &tgt, &w) {
                    Ok(pose) => {
                        tracing::warn!(
                            "pair {b}: RANSAC found no consensus among {} correspondences; using weighted Kabsch",
                            w.len()
                        );
                        pose
                    }
                    Err(e) => {
                        tracing::warn!(
                            "pair {b}: neither RANSAC nor weighted Kabsch can solve {} correspondences ({e}); the pose is the identity",
                            w.len()
                        );
                        Default::default()
                    }
                },
            };
            rs.extend(pose.rotation.transpose().as_slice().iter().copied());
            ts.extend(pose.translation.iter().copied());
        }
        let b = pairs.len();
        let r = Tensor::<3>::from_data(TensorData::new(rs, [b, 3, 3]), &device);
        let t = Tensor::<2>::from_data(TensorData::new(ts, [b, 3]), &device);
        (r, t)
    }
}
