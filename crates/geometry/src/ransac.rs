//! RANSAC over weighted correspondences (the paper's Table 4 ablation): hypotheses from three
//! random correspondences, scored by the summed weight of their inliers, refit on the inliers
//! of the best one. Deterministic for a seed; no gradient.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::kabsch::weighted_kabsch;
use crate::transform::Rigid;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RansacConfig {
    pub iterations: usize,
    /// A correspondence is an inlier when `|R s + t - t_i|` is below this.
    pub inlier_threshold: f64,
    pub seed: u64,
}

impl Default for RansacConfig {
    fn default() -> Self {
        Self {
            iterations: 1000,
            inlier_threshold: 0.1,
            seed: 0,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct RansacResult {
    pub pose: Rigid,
    pub inliers: Vec<bool>,
}

fn inliers(pose: &Rigid, src: &[[f64; 3]], tgt: &[[f64; 3]], thr2: f64) -> Vec<bool> {
    src.iter()
        .zip(tgt)
        .map(|(s, t)| {
            let m = pose.apply(&nalgebra::Vector3::from(*s));
            (m - nalgebra::Vector3::from(*t)).norm_squared() < thr2
        })
        .collect()
}

/// Robust weighted pose of `src -> tgt`; `None` when fewer than three correspondences carry
/// weight.
pub fn ransac(src: &[[f64; 3]], tgt: &[[f64; 3]], weights: &[f64], cfg: &RansacConfig) -> Option<RansacResult> {
    let n = src.len();
    if n < 3 || weights.iter().filter(|&&w| w > 0.0).count() < 3 {
        return None;
    }
    let thr2 = cfg.inlier_threshold * cfg.inlier_threshold;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut best: Option<(f64, Rigid)> = None;
    for _ in 0..cfg.iterations {
        let a = rng.random_range(0..n);
        let mut b = rng.random_range(0..n - 1);
        b += (b >= a) as usize;
        let mut c = rng.random_range(0..n - 2);
        for lo in [a.min(b), a.max(b)] {
            c += (c >= lo) as usize;
        }
        let idx = [a, b, c];
        let Ok(pose) = weighted_kabsch(&idx.map(|i| src[i]), &idx.map(|i| tgt[i]), &[1.0; 3]) else {
            continue;
        };
        let score: f64 = inliers(&pose, src, tgt, thr2)
            .iter()
            .zip(weights)
            .filter(|(i, _)| **i)
            .map(|(_, w)| w)
            .sum();
        if best.as_ref().is_none_or(|(s, _)| score > *s) {
            best = Some((score, pose));
        }
    }
    let (_, pose) = best?;
    let mask = inliers(&pose, src, tgt, thr2);
    let w: Vec<f64> = weights
        .iter()
        .zip(&mask)
        .map(|(w, m)| if *m { *w } else { 0.0 })
        .collect();
    let pose = weighted_kabsch(src, tgt, &w).unwrap_or(pose);
    Some(RansacResult {
        inliers: inliers(&pose, src, tgt, thr2),
        pose,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_the_pose_among_70_percent_outliers() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let truth = Rigid::from_euler_xyz(0.5, -0.3, 1.0).compose(&Rigid::from_translation([0.3, 0.1, -0.2]));
        let mut src = Vec::new();
        let mut tgt = Vec::new();
        for i in 0..100 {
            let s = [
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            ];
            let t: [f64; 3] = if i % 10 < 3 {
                truth.apply(&nalgebra::Vector3::from(s)).into()
            } else {
                [
                    rng.random_range(-2.0..2.0),
                    rng.random_range(-2.0..2.0),
                    rng.random_range(-2.0..2.0),
                ]
            };
            src.push(s);
            tgt.push(t);
        }
        let cfg = RansacConfig {
            iterations: 500,
            inlier_threshold: 0.05,
            seed: 1,
        };
        let r = ransac(&src, &tgt, &vec![1.0; 100], &cfg).unwrap();
        assert!((r.pose.to_matrix4() - truth.to_matrix4()).norm() < 1e-9);
        assert_eq!(r.inliers.iter().filter(|&&i| i).count(), 30);
        assert_eq!(ransac(&src, &tgt, &vec![1.0; 100], &cfg), Some(r));
        assert!(ransac(&src[..2], &tgt[..2], &[1.0; 2], &cfg).is_none());
    }
}
