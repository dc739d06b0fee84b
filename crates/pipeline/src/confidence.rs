//! How far a registration can be trusted, from the pair alone (no ground truth). The network's
//! own scores do not tell: the mean matching weight rises towards 1 on a degenerate pair (few
//! superpoints share the softmax), and ICP's fitness counts points within its search radius,
//! which on a room is 0.97 for a pair 122 deg off. What does tell is whether the estimate is
//! *consistent with the evidence the network gave*: the share of its strongest matches that the
//! estimate maps onto their partners (a wrong pose agrees with few of them), and the share of the
//! source that lands on the target surface within one grid cell, scale-relative. The figures are
//! in BENCHMARKS.md ("The confidence of each checkpoint"); the logistic model of this evidence, fit for each
//! checkpoint, is the `calibration` module's.

use serde::Serialize;
use superreg_geometry::neighbors::KdIndex;
use superreg_geometry::transform::Rigid;

/// The figures behind a confidence.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Evidence {
    /// Share of the kept correspondences (the strongest matches) that the estimate maps within
    /// `matcher.ransac_threshold` of their partner.
    pub agreement: f64,
    /// How many they are (RANSAC's inliers with the RANSAC filter).
    pub agreeing: usize,
    /// Share of every correspondence (one for each source superpoint) within the threshold.
    pub all_agreement: f64,
    /// Share of the source's level-0 points within one grid cell of a target point.
    pub inlier_ratio: f64,
    /// RMS distance of those points to the target, in input units.
    pub residual: f64,
    /// The grid cell these are measured at, in input units.
    pub cell: f64,
}

/// How many correspondences `(i, j)` between points `sp`, `tp` the pose maps within `threshold`.
pub fn agreeing(sp: &[[f32; 3]], tp: &[[f32; 3]], i: &[u32], j: &[u32], pose: &Rigid, threshold: f64) -> usize {
    i.iter()
        .zip(j)
        .filter(|&(&a, &b)| {
            let p = pose.apply_f32(&sp[a as usize]);
            let q = tp[b as usize];
            (0..3).map(|k| (p[k] - q[k]) as f64 * (p[k] - q[k]) as f64).sum::<f64>() < threshold * threshold
        })
        .count()
}

/// Share of `src` that `pose` puts within `threshold` of `tgt`, and the RMS distance of those;
/// with none of them, the distance is the threshold (no point fits better than that), never 0,
/// which would read as a perfect fit.
pub fn surface_fit(src: &[[f32; 3]], tgt: &[[f32; 3]], pose: &Rigid, threshold: f64) -> (f64, f64) {
    if src.is_empty() || tgt.is_empty() {
        return (0.0, threshold);
    }
    let index = KdIndex::new(tgt);
    let moved: Vec<[f32; 3]> = src.iter().map(|p| pose.apply_f32(p)).collect();
    let (mut n, mut sum) = (0usize, 0.0f64);
    for d2 in index.nearest(&moved).into_iter().flatten().map(|(_, d2)| d2 as f64) {
        if d2 < threshold * threshold {
            n += 1;
            sum += d2;
        }
    }
    let rms = if n > 0 { (sum / n as f64).sqrt() } else { threshold };
    (n as f64 / src.len() as f64, rms)
}

/// Area under the ROC curve of `scores` for telling `positives` apart (the probability that a
/// random positive scores above a random negative, ties counting half); `None` without both.
pub fn auroc(scores: &[f64], positives: &[bool]) -> Option<f64> {
    let mut v: Vec<(f64, bool)> = scores.iter().copied().zip(positives.iter().copied()).collect();
    v.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (np, nn) = (
        v.iter().filter(|x| x.1).count() as f64,
        v.iter().filter(|x| !x.1).count() as f64,
    );
    if np == 0.0 || nn == 0.0 {
        return None;
    }
    // Mann-Whitney U from mid-ranks.
    let mut rank_sum = 0.0;
    let mut i = 0;
    while i < v.len() {
        let mut j = i;
        while j < v.len() && v[j].0 == v[i].0 {
            j += 1;
        }
        let mid = (i + j + 1) as f64 / 2.0;
        rank_sum += v[i..j].iter().filter(|x| x.1).count() as f64 * mid;
        i = j;
    }
    Some((rank_sum - np * (np + 1.0) / 2.0) / (np * nn))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auroc_matches_a_pairwise_count() {
        let s = [0.1, 0.4, 0.35, 0.8, 0.4, 0.9, 0.05];
        let y = [false, true, false, true, false, true, true];
        let mut wins = 0.0;
        let mut pairs = 0.0;
        for i in 0..s.len() {
            for j in 0..s.len() {
                if y[i] && !y[j] {
                    pairs += 1.0;
                    wins += if s[i] > s[j] {
                        1.0
                    } else if s[i] == s[j] {
                        0.5
                    } else {
                        0.0
                    };
                }
            }
        }
        assert!((auroc(&s, &y).unwrap() - wins / pairs).abs() < 1e-12);
        assert_eq!(auroc(&[1.0, 2.0], &[true, true]), None);
    }

    #[test]
    fn a_wrong_pose_agrees_with_few_matches_and_fits_little_surface() {
        let src: Vec<[f32; 3]> = (0..400)
            .map(|i| {
                [
                    (i % 20) as f32 * 0.05,
                    (i / 20) as f32 * 0.05,
                    ((i % 7) as f32 * 0.3).sin() * 0.1,
                ]
            })
            .collect();
        let truth = Rigid::from_axis_angle([0.2, 0.3, 0.9], 0.7).compose(&Rigid::from_translation([0.3, -0.1, 0.2]));
        let tgt: Vec<[f32; 3]> = src.iter().map(|p| truth.apply_f32(p)).collect();
        let idx: Vec<u32> = (0..400).collect();
        assert_eq!(agreeing(&src, &tgt, &idx, &idx, &truth, 0.01), 400);
        let wrong = Rigid::from_axis_angle([0.0, 0.0, 1.0], 2.1).compose(&truth);
        assert!(agreeing(&src, &tgt, &idx, &idx, &wrong, 0.05) < 20);
        let (ratio, rms) = surface_fit(&src, &tgt, &truth, 0.02);
        assert!(ratio == 1.0 && rms < 1e-5, "{ratio} {rms}");
        assert!(surface_fit(&src, &tgt, &wrong, 0.02).0 < 0.3);
        // A pose that puts the source nowhere near the target has no evidence, and reads so
        // (it once read as a perfect residual of 0, and a confidence of 0.54).
        let away = Rigid::from_translation([10.0, 0.0, 0.0]).compose(&truth);
        let (ratio, rms) = surface_fit(&src, &tgt, &away, 0.02);
        assert!(ratio == 0.0 && rms == 0.02, "{ratio} {rms}");
    }
}
