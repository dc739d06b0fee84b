//! Inlier ratio and feature matching recall of predicted correspondences (3DMatch protocol:
//! tau1 = 0.1 m, tau2 = 0.05, averaged per scene, then across scenes).

use crate::transform::Rigid;

/// Inlier distance of the 3DMatch protocol (metres).
pub const INLIER_DISTANCE: f64 = 0.1;
/// A pair's correspondences are a feature match when their inlier ratio exceeds this.
pub const FMR_THRESHOLD: f64 = 0.05;

/// Fraction of correspondences `(s, t)` with `||T_gt s - t|| < tau`.
pub fn inlier_ratio(src: &[[f32; 3]], tgt: &[[f32; 3]], gt: &Rigid, tau: f64) -> f64 {
    if src.is_empty() {
        return 0.0;
    }
    let inliers = src
        .iter()
        .zip(tgt)
        .filter(|(s, t)| {
            let m = gt.apply_f32(s);
            let d2: f64 = (0..3).map(|k| (m[k] as f64 - t[k] as f64).powi(2)).sum();
            d2.sqrt() < tau
        })
        .count();
    inliers as f64 / src.len() as f64
}

/// Mean inlier ratio and feature matching recall of one scene.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MatchStats {
    pub inlier_ratio: f64,
    pub feature_matching_recall: f64,
}

/// Per-scene statistics from the inlier ratios of its pairs.
pub fn scene_match_stats(ratios: &[f64], tau2: f64) -> MatchStats {
    if ratios.is_empty() {
        return MatchStats {
            inlier_ratio: 0.0,
            feature_matching_recall: 0.0,
        };
    }
    let n = ratios.len() as f64;
    MatchStats {
        inlier_ratio: ratios.iter().sum::<f64>() / n,
        feature_matching_recall: ratios.iter().filter(|&&r| r > tau2).count() as f64 / n,
    }
}

/// Across-scene mean of per-scene statistics.
pub fn mean_match_stats(scenes: &[MatchStats]) -> MatchStats {
    let n = scenes.len().max(1) as f64;
    MatchStats {
        inlier_ratio: scenes.iter().map(|s| s.inlier_ratio).sum::<f64>() / n,
        feature_matching_recall: scenes.iter().map(|s| s.feature_matching_recall).sum::<f64>() / n,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_ir_and_fmr() {
        let gt = Rigid::from_translation([1.0, 0.0, 0.0]);
        let src = [[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 2.0, 0.0], [0.0, 3.0, 0.0]];
        // Moved: (1,0,0) (1,1,0) (1,2,0) (1,3,0); errors 0.05, 0.099, 0.2, 1.0.
        let tgt = [[1.05, 0.0, 0.0], [1.0, 1.099, 0.0], [1.0, 2.2, 0.0], [0.0, 3.0, 0.0]];
        assert!((inlier_ratio(&src, &tgt, &gt, 0.1) - 0.5).abs() < 1e-12);
        let a = scene_match_stats(&[0.5, 0.04, 0.06], 0.05);
        assert!((a.inlier_ratio - 0.2).abs() < 1e-12);
        assert!((a.feature_matching_recall - 2.0 / 3.0).abs() < 1e-12);
        let b = scene_match_stats(&[0.0], 0.05);
        let m = mean_match_stats(&[a, b]);
        assert!((m.inlier_ratio - 0.1).abs() < 1e-12);
        assert!((m.feature_matching_recall - 1.0 / 3.0).abs() < 1e-12);
    }
}
