//! Point-to-point ICP, used to refine KITTI ground truth and as `register --refine icp`.

use crate::kabsch::weighted_kabsch;
use crate::neighbors::KdIndex;
use crate::transform::Rigid;

/// Stopping rules in the style of Open3D's `registration_icp`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IcpConfig {
    /// Correspondences farther apart than this are ignored.
    pub max_correspondence_distance: f64,
    pub max_iterations: usize,
    /// Stop when fitness and inlier RMSE both change by less than these.
    pub relative_fitness: f64,
    pub relative_rmse: f64,
}

impl Default for IcpConfig {
    fn default() -> Self {
        Self {
            max_correspondence_distance: 0.2,
            max_iterations: 200,
            relative_fitness: 1e-6,
            relative_rmse: 1e-6,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IcpResult {
    pub pose: Rigid,
    /// Fraction of source points with a correspondence.
    pub fitness: f64,
    pub inlier_rmse: f64,
    pub iterations: usize,
    pub converged: bool,
}

/// Aligns `src` to `tgt` starting from `init` (maps source into target).
pub fn icp_point_to_point(src: &[[f32; 3]], tgt: &[[f32; 3]], init: Rigid, cfg: &IcpConfig) -> IcpResult {
    let index = KdIndex::new(tgt);
    let max_d2 = cfg.max_correspondence_distance * cfg.max_correspondence_distance;
    let evaluate = |pose: &Rigid| {
        let moved: Vec<[f32; 3]> = src.iter().map(|p| pose.apply_f32(p)).collect();
        let hits = index.nearest(&moved);
        let mut a = Vec::new();
        let mut b = Vec::new();
        let mut sq = 0.0;
        for (p, hit) in moved.iter().zip(hits) {
            if let Some((j, d2)) = hit
                && (d2 as f64) <= max_d2
            {
                a.push(p.map(f64::from));
                b.push(tgt[j as usize].map(f64::from));
                sq += d2 as f64;
            }
        }
        let n = a.len();
        let fitness = if src.is_empty() {
            0.0
        } else {
            n as f64 / src.len() as f64
        };
        let rmse = if n > 0 { (sq / n as f64).sqrt() } else { 0.0 };
        (a, b, fitness, rmse)
    };
    let mut pose = init;
    let (mut a, mut b, mut fitness, mut rmse) = evaluate(&pose);
    let mut iterations = 0;
    let mut converged = false;
    while iterations < cfg.max_iterations && a.len() >= 3 {
        let Ok(step) = weighted_kabsch(&a, &b, &vec![1.0; a.len()]) else {
            break;
        };
        pose = step.compose(&pose);
        iterations += 1;
        let (na, nb, nf, nr) = evaluate(&pose);
        let done = (nf - fitness).abs() < cfg.relative_fitness && (nr - rmse).abs() < cfg.relative_rmse;
        (a, b, fitness, rmse) = (na, nb, nf, nr);
        if done {
            converged = true;
            break;
        }
    }
    IcpResult {
        pose,
        fitness,
        inlier_rmse: rmse,
        iterations,
        converged,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn converges_from_a_small_offset() {
        // Irregular samples of a smooth surface; the source is a subset of the target moved by
        // a small offset, as when refining a near-correct ground truth.
        let mut s = 12345u32;
        let mut rnd = || {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            s as f32 / u32::MAX as f32
        };
        let tgt: Vec<[f32; 3]> = (0..4000)
            .map(|_| {
                let (x, y) = (rnd() * 3.0, rnd() * 3.0);
                [x, y, (x * 1.7).sin() * 0.3 + (y * 1.3).cos() * 0.2]
            })
            .collect();
        let truth = Rigid::from_euler_xyz(0.01, -0.008, 0.015).compose(&Rigid::from_translation([0.02, -0.01, 0.01]));
        let src: Vec<[f32; 3]> = tgt[..800].iter().map(|p| truth.inverse().apply_f32(p)).collect();
        let cfg = IcpConfig {
            max_correspondence_distance: 0.5,
            ..Default::default()
        };
        let res = icp_point_to_point(&src, &tgt, Rigid::identity(), &cfg);
        assert!(res.converged);
        assert!(res.fitness > 0.99);
        assert!(res.inlier_rmse < 1e-4);
        assert!(
            (res.pose.to_matrix4() - truth.to_matrix4()).norm() < 1e-3,
            "{:?}",
            res.pose
        );
    }
}
