//! The training losses (method-notes §2): the L1 transformation loss on source superpoints,
//! InfoNCE on the enhanced features with a symmetric bilinear `W = triu(U) + triu(U)^T`, and
//! the overlap BCE on logits against soft superpoint labels.
//!
//! The transformation loss is summed over the pairs of a batch and the others averaged, as the
//! reference does, so the paper's weights (1, 0.1, 1) keep their balance.

use burn::tensor::{Bool, Device, Tensor, TensorData};
use superreg_geometry::neighbors::KdIndex;
use superreg_geometry::transform::Rigid;
use superreg_kernels::gather::{RowGather, gather_rows};
use superreg_kernels::reduce;

use crate::info_nce::InfoNce;
use crate::output::{ModelOutput, Superpoints};

/// How the transformation loss reduces `|T_gt x_i - T_pred x_i|` over a pair's points.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TransformL1 {
    /// The paper: the L1 norm (summed over x, y, z), averaged over the points.
    #[default]
    Paper,
    /// The released code: averaged over the points and the coordinates (a third of `Paper`).
    Release,
}

/// Which similarity InfoNCE trains.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FeatureLogits {
    /// The paper: `f_x^T W f_y` with its own learned `W` ([`InfoNce`]). The matcher scores
    /// `f_x . f_y` instead, so its weights learn only from the transformation loss through
    /// the correspondences the filter keeps.
    #[default]
    Bilinear,
    /// The matcher's own scores (`f_x . f_y` times the matcher's scale): InfoNCE is then the
    /// cross-entropy of the global softmax's row at the true partner, so the weight that ranks
    /// a correspondence for the top-k filter is itself trained to single out the inliers.
    Matcher,
}

/// The losses' weights and InfoNCE radii: the `[loss]` section of a config as it is. Keys left
/// out take the paper's values (weights 1 / 0.1 / 1); radii left out are 2 and 4 superpoint
/// grid cells ([`LossConfig::radii`], the ModelNet and 3DMatch values).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LossConfig {
    /// `paper` (the L1 norm over x, y, z, averaged over points) or `release` (averaged over
    /// the coordinates too: a third of the paper's weight).
    pub transform_l1: TransformL1,
    pub transform_weight: f64,
    pub feature_weight: f64,
    pub overlap_weight: f64,
    /// InfoNCE positive radius: an anchor counts when its nearest target superpoint under the
    /// ground-truth pose is closer than this.
    pub positive_radius: Option<f64>,
    /// Other targets within this radius of the anchor are neither positive nor negative.
    pub negative_radius: Option<f64>,
    /// The similarity InfoNCE trains: `bilinear` (the paper's) or `matcher`.
    pub feature_logits: FeatureLogits,
    /// `source_to_target` (the paper's) or `both`.
    pub feature_directions: FeatureDirections,
}

impl Default for LossConfig {
    fn default() -> Self {
        Self {
            transform_l1: TransformL1::Paper,
            transform_weight: 1.0,
            feature_weight: 0.1,
            overlap_weight: 1.0,
            positive_radius: None,
            negative_radius: None,
            feature_logits: FeatureLogits::Bilinear,
            feature_directions: FeatureDirections::SourceToTarget,
        }
    }
}

/// InfoNCE's radii on a given superpoint grid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Radii {
    pub positive: f64,
    pub negative: f64,
}

impl LossConfig {
    /// The radii on a superpoint grid of `cell`: the configured ones, or 2 cells and twice
    /// the positive radius.
    pub fn radii(&self, cell: f64) -> Radii {
        let positive = self.positive_radius.unwrap_or(2.0 * cell);
        Radii {
            positive,
            negative: self.negative_radius.unwrap_or(2.0 * positive),
        }
    }

    /// Non-negative weights, positive radii; the error names the key (`loss.<key>`).
    pub fn validate(&self) -> Result<(), String> {
        for (v, k) in [
            (self.transform_weight, "transform_weight"),
            (self.feature_weight, "feature_weight"),
            (self.overlap_weight, "overlap_weight"),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("loss.{k}: must be a non-negative number, got {v}"));
            }
        }
        for (r, k) in [
            (self.positive_radius, "positive_radius"),
            (self.negative_radius, "negative_radius"),
        ] {
            if let Some(r) = r.filter(|r| !(r.is_finite() && *r > 0.0)) {
                return Err(format!("loss.{k}: must be a positive number, got {r}"));
            }
        }
        Ok(())
    }
}

/// Ground truth of a batch.
#[derive(Debug, Clone)]
pub struct Targets {
    /// Source into target, one per pair.
    pub poses: Vec<Rigid>,
    /// Soft overlap labels of the source and target superpoints, per pair.
    pub src_overlap: Vec<Vec<f32>>,
    pub tgt_overlap: Vec<Vec<f32>>,
}

#[derive(Debug, Clone)]
pub struct Losses {
    pub total: Tensor<1>,
    pub transform: Tensor<1>,
    pub feature: Tensor<1>,
    pub overlap_src: Tensor<1>,
    pub overlap_tgt: Tensor<1>,
}

fn pose_tensors(poses: &[Rigid], device: &Device) -> (Tensor<3>, Tensor<2>) {
    let r: Vec<f32> = poses
        .iter()
        .flat_map(|p| {
            p.rotation
                .transpose()
                .as_slice()
                .iter()
                .map(|&v| v as f32)
                .collect::<Vec<_>>()
        })
        .collect();
    let t: Vec<f32> = poses
        .iter()
        .flat_map(|p| p.translation.iter().map(|&v| v as f32).collect::<Vec<_>>())
        .collect();
    let b = poses.len();
    (
        Tensor::from_data(TensorData::new(r, [b, 3, 3]), device),
        Tensor::from_data(TensorData::new(t, [b, 3]), device),
    )
}

/// `sum_b mean_i |T_gt x_i - T_pred x_i|_1` over each pair's source superpoints (`Paper`), or
/// with the mean over the coordinates too (`Release`).
pub fn transform_loss(out: &ModelOutput, poses: &[Rigid], reduction: TransformL1) -> Tensor<1> {
    let per_point = match reduction {
        TransformL1::Paper => 3.0,
        TransformL1::Release => 1.0,
    };
    let device = out.src.points.device();
    let (rg, tg) = pose_tensors(poses, &device);
    let parts: Vec<Tensor<1>> = (0..poses.len())
        .map(|b| {
            let n = out.src.lengths[b];
            let x: Tensor<2> = out.src.points.clone().slice([b..b + 1, 0..n, 0..3]).squeeze_dim(0);
            let apply = |r: Tensor<3>, t: Tensor<2>| {
                let r: Tensor<2> = r.slice([b..b + 1, 0..3, 0..3]).squeeze_dim(0);
                x.clone().matmul(r.transpose()) + t.slice([b..b + 1, 0..3])
            };
            let pred = apply(out.head.rotation.clone(), out.head.translation.clone());
            let gt = apply(rg.clone(), tg.clone());
            reduce::mean((pred - gt).abs()) * per_point
        })
        .collect();
    Tensor::cat(parts, 0).sum()
}

/// Binary cross-entropy with logits against soft labels, over each pair's valid superpoints.
pub fn overlap_loss(sp: &Superpoints, labels: &[Vec<f32>]) -> Tensor<1> {
    let device = sp.overlap_logits.device();
    let parts: Vec<Tensor<1>> = (0..labels.len())
        .map(|b| {
            let n = sp.lengths[b];
            let z: Tensor<1> = sp.overlap_logits.clone().slice([b..b + 1, 0..n]).reshape([n]);
            let y = Tensor::<1>::from_data(TensorData::new(labels[b].clone(), [n]), &device);
            // max(z, 0) - z y + log(1 + exp(-|z|)): stable for any logit.
            z.clone().clamp_min(0.0) - z.clone() * y + z.abs().neg().exp().add_scalar(1.0).log()
        })
        .collect();
    reduce::mean(Tensor::cat(parts, 0))
}

/// The similarity [`feature_loss`] trains: the paper's learned bilinear form, or the matcher's
/// scores at its scale.
#[derive(Clone, Copy)]
pub enum Similarity<'a> {
    Bilinear(&'a InfoNce),
    Scaled(f64),
}

/// Which way InfoNCE's anchors look (`[loss] feature_directions`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FeatureDirections {
    /// The paper: source anchors, target candidates (the global softmax's rows).
    #[default]
    SourceToTarget,
    /// Both ways, the two averaged: the target anchors train the columns the dual softmax
    /// multiplies in at inference.
    Both,
}

/// One pair's InfoNCE, one way: `anchors [M, D]` whose positions under the ground truth are
/// `moved`, against `candidates [N, D]` at `positions`; `None` when no anchor has a candidate
/// within the positive radius.
fn info_nce_one_way(
    similarity: Similarity,
    w: Option<&Tensor<2>>,
    (anchors, moved): (Tensor<2>, &[[f32; 3]]),
    (candidates, positions): (Tensor<2>, &[[f32; 3]]),
    radii: Radii,
) -> Option<Tensor<1>> {
    let device = anchors.device();
    let (m, n) = (moved.len(), positions.len());
    let index = KdIndex::new(positions);
    let (rp2, rn) = ((radii.positive.powi(2)) as f32, radii.negative as f32);
    let mut rows = Vec::new();
    let mut positives = Vec::new();
    let mut excluded = vec![false; m * n];
    for (i, p) in moved.iter().enumerate() {
        let Some((j, d2)) = index.nearest_one(p) else { continue };
        if d2 >= rp2 {
            continue;
        }
        let row = rows.len();
        rows.push(i as u32);
        positives.push(j as i64);
        for (k, _) in index.radius_one(p, rn, n) {
            if k != j {
                excluded[row * n + k as usize] = true;
            }
        }
    }
    if rows.is_empty() {
        return None;
    }
    let a = rows.len();
    excluded.truncate(a * n);
    // A gather whose backward is parallel over the rows on every backend (burn-cubecl's
    // `select` backward is one thread a channel looping over the anchors).
    let fa = gather_rows(anchors, &RowGather::new(&rows, m, &device));
    let logits = match (w, similarity) {
        (Some(w), _) => fa.matmul(w.clone()).matmul(candidates.transpose()),
        (None, Similarity::Scaled(scale)) => (fa * scale).matmul(candidates.transpose()),
        (None, Similarity::Bilinear(_)) => unreachable!("the bilinear form is taken by the caller"),
    }; // [A, N]
    let pos_idx = Tensor::<1, burn::tensor::Int>::from_data(TensorData::new(positives, [a]), &device).reshape([a, 1]);
    let pos = logits.clone().gather(1, pos_idx);
    let mask = Tensor::<2, Bool>::from_bool(TensorData::new(excluded, [a, n]), &device);
    let logits = logits.mask_fill(mask, -1e9);
    Some(reduce::mean(reduce::logsumexp(logits, 1) - pos))
}

/// InfoNCE from source anchors to target superpoints under the ground-truth pose (and back,
/// with [`FeatureDirections::Both`]), averaged over anchors, then over the directions, then
/// over pairs (a direction or a pair without a valid anchor is skipped, with a warning).
pub fn feature_loss(
    similarity: Similarity,
    out: &ModelOutput,
    poses: &[Rigid],
    radii: Radii,
    directions: FeatureDirections,
) -> Tensor<1> {
    let device = out.src.feats.device();
    let d = out.src.feats.dims()[2];
    let w = match similarity {
        Similarity::Bilinear(nce) => Some(nce.w()),
        Similarity::Scaled(_) => None,
    };
    let mut parts = Vec::new();
    for (b, pose) in poses.iter().enumerate() {
        let (m, n) = (out.src.lengths[b], out.tgt.lengths[b]);
        let (src, tgt) = (out.src.host_points(b), out.tgt.host_points(b));
        let fs: Tensor<2> = out.src.feats.clone().slice([b..b + 1, 0..m, 0..d]).squeeze_dim(0);
        let ft: Tensor<2> = out.tgt.feats.clone().slice([b..b + 1, 0..n, 0..d]).squeeze_dim(0);
        let moved: Vec<[f32; 3]> = src.iter().map(|p| pose.apply_f32(p)).collect();
        let mut ways = vec![("source", (fs.clone(), moved, ft.clone(), tgt.clone()))];
        if directions == FeatureDirections::Both {
            let back = pose.inverse();
            let moved: Vec<[f32; 3]> = tgt.iter().map(|p| back.apply_f32(p)).collect();
            ways.push(("target", (ft, moved, fs, src)));
        }
        let mut terms = Vec::new();
        for (name, (fa, moved, fc, at)) in ways {
            match info_nce_one_way(similarity, w.as_ref(), (fa, &moved), (fc, &at), radii) {
                Some(t) => terms.push(t),
                None => tracing::warn!(
                    "InfoNCE: pair {b} has no {name} superpoint within the positive radius {} of one of the other cloud under the ground truth; that way adds no feature loss",
                    radii.positive
                ),
            }
        }
        if !terms.is_empty() {
            parts.push(Tensor::cat(terms, 0).mean());
        }
    }
    if parts.is_empty() {
        // Warned per pair above; the other losses still train the step.
        return Tensor::zeros([1], &device);
    }
    Tensor::cat(parts, 0).mean()
}

/// The weighted losses of a batch, InfoNCE at `radii` (see [`LossConfig::radii`]) on the
/// similarity `cfg.feature_logits` names (`matcher_scale`: the matcher's score scale).
pub fn losses(
    nce: &InfoNce,
    out: &ModelOutput,
    targets: &Targets,
    cfg: &LossConfig,
    radii: Radii,
    matcher_scale: f64,
) -> Losses {
    let transform = transform_loss(out, &targets.poses, cfg.transform_l1);
    let similarity = match cfg.feature_logits {
        FeatureLogits::Bilinear => Similarity::Bilinear(nce),
        FeatureLogits::Matcher => Similarity::Scaled(matcher_scale),
    };
    let feature = feature_loss(similarity, out, &targets.poses, radii, cfg.feature_directions);
    let overlap_src = overlap_loss(&out.src, &targets.src_overlap);
    let overlap_tgt = overlap_loss(&out.tgt, &targets.tgt_overlap);
    let total = transform.clone() * cfg.transform_weight
        + feature.clone() * cfg.feature_weight
        + (overlap_src.clone() + overlap_tgt.clone()) * cfg.overlap_weight;
    Losses {
        total,
        transform,
        feature,
        overlap_src,
        overlap_tgt,
    }
}
