//! ICP: point-to-point (refines KITTI ground truth), and point-to-plane with normals from the
//! target's neighbourhoods (`register --refine icp`: it slides along flat surfaces where
//! point-to-point is held back by the samples of two different grids, and at low overlap).

use nalgebra::{Matrix6, Rotation3, Vector3, Vector6};
use rayon::prelude::*;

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
        ((a, b), fitness, rmse)
    };
    iterate(init, cfg, evaluate, |(a, b): &(Vec<[f64; 3]>, Vec<[f64; 3]>)| {
        if a.len() < 3 {
            return None;
        }
        weighted_kabsch(a, b, &vec![1.0; a.len()]).ok()
    })
}

/// The loop both variants share: `evaluate` gives a pose's correspondences, fitness and inlier
/// RMSE, `step` the increment from those correspondences (`None` stops). Stops after
/// `max_iterations`, or converged when fitness and RMSE both change by less than the config's.
fn iterate<C>(
    init: Rigid,
    cfg: &IcpConfig,
    evaluate: impl Fn(&Rigid) -> (C, f64, f64),
    step: impl Fn(&C) -> Option<Rigid>,
) -> IcpResult {
    let mut pose = init;
    let (mut found, mut fitness, mut rmse) = evaluate(&pose);
    let mut iterations = 0;
    let mut converged = false;
    while iterations < cfg.max_iterations {
        let Some(increment) = step(&found) else {
            break;
        };
        pose = increment.compose(&pose);
        iterations += 1;
        let (nc, nf, nr) = evaluate(&pose);
        let done = (nf - fitness).abs() < cfg.relative_fitness && (nr - rmse).abs() < cfg.relative_rmse;
        (found, fitness, rmse) = (nc, nf, nr);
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

/// Unit normals of `points` from the principal axes of their `k` nearest neighbours (the
/// direction of least spread); `[0, 0, 0]` where the neighbourhood is degenerate.
pub fn estimate_normals(points: &[[f32; 3]], k: usize) -> Vec<[f32; 3]> {
    let index = KdIndex::new(points);
    points
        .par_iter()
        .map(|q| {
            let hits = index.knn_one(q, k.max(3));
            if hits.len() < 3 {
                return [0.0; 3];
            }
            let pts: Vec<Vector3<f64>> = hits
                .iter()
                .map(|&(j, _)| points[j as usize].map(f64::from).into())
                .collect();
            let c = pts.iter().sum::<Vector3<f64>>() / pts.len() as f64;
            let cov = pts
                .iter()
                .map(|p| (p - c) * (p - c).transpose())
                .sum::<nalgebra::Matrix3<f64>>();
            let e = cov.symmetric_eigen();
            let (i, _) =
                e.eigenvalues.iter().enumerate().fold(
                    (0, f64::INFINITY),
                    |best, (i, &v)| {
                        if v < best.1 { (i, v) } else { best }
                    },
                );
            let n = e.eigenvectors.column(i);
            if n.norm() > 0.0 && n.iter().all(|v| v.is_finite()) {
                [n[0] as f32, n[1] as f32, n[2] as f32]
            } else {
                [0.0; 3]
            }
        })
        .collect()
}

/// A moved source point, its target point and the target's normal there.
type PlanePair = (Vector3<f64>, Vector3<f64>, Vector3<f64>);

/// Point-to-plane ICP of `src` onto `tgt` with the target's unit normals, from `init`: each
/// iteration minimises `sum ((R p + t - q) . n_q)^2` over the pairs closer than the
/// correspondence distance, linearised in the rotation (Low 2004), the rotation then projected
/// back onto SO(3). Stops like [`icp_point_to_point`].
pub fn icp_point_to_plane(
    src: &[[f32; 3]],
    tgt: &[[f32; 3]],
    normals: &[[f32; 3]],
    init: Rigid,
    cfg: &IcpConfig,
) -> IcpResult {
    let index = KdIndex::new(tgt);
    let max_d2 = cfg.max_correspondence_distance * cfg.max_correspondence_distance;
    // The pairs under `pose`: (moved source point, target point, normal), fitness and RMSE.
    let evaluate = |pose: &Rigid| {
        let moved: Vec<[f32; 3]> = src.iter().map(|p| pose.apply_f32(p)).collect();
        let hits = index.nearest(&moved);
        let (mut pairs, mut matched, mut sq) = (Vec::new(), 0usize, 0.0);
        for (p, hit) in moved.iter().zip(hits) {
            if let Some((j, d2)) = hit
                && (d2 as f64) <= max_d2
            {
                let n: Vector3<f64> = normals[j as usize].map(f64::from).into();
                if n.norm_squared() > 0.5 {
                    pairs.push((
                        Vector3::from(p.map(f64::from)),
                        Vector3::from(tgt[j as usize].map(f64::from)),
                        n,
                    ));
                }
                matched += 1;
                sq += d2 as f64;
            }
        }
        let fitness = matched as f64 / src.len().max(1) as f64;
        let rmse = if matched > 0 { (sq / matched as f64).sqrt() } else { 0.0 };
        (pairs, fitness, rmse)
    };
    iterate(init, cfg, evaluate, |pairs: &Vec<PlanePair>| {
        if pairs.len() < 6 {
            return None;
        }
        let mut a = Matrix6::<f64>::zeros();
        let mut b = Vector6::<f64>::zeros();
        for (p, q, n) in pairs {
            let row = Vector6::new(
                p.y * n.z - p.z * n.y,
                p.z * n.x - p.x * n.z,
                p.x * n.y - p.y * n.x,
                n.x,
                n.y,
                n.z,
            );
            a += row * row.transpose();
            b += row * (q - p).dot(n);
        }
        let x = a.cholesky()?.solve(&b);
        let r = Rotation3::from_scaled_axis(Vector3::new(x[0], x[1], x[2]));
        Some(Rigid::new(*r.matrix(), Vector3::new(x[3], x[4], x[5])))
    })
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

    /// Point-to-plane ICP lands on the true pose of a smooth surface sampled twice on different
    /// points (where point-to-point stops short), and the normals are those of the surface.
    #[test]
    fn point_to_plane_slides_onto_the_surface() {
        let surface = |x: f32, y: f32| (x * 1.7).sin() * 0.3 + (y * 1.3).cos() * 0.2;
        let grid = |n: usize, off: f32| -> Vec<[f32; 3]> {
            (0..n * n)
                .map(|i| {
                    let (x, y) = (
                        (i % n) as f32 * 3.0 / n as f32 + off,
                        (i / n) as f32 * 3.0 / n as f32 + off,
                    );
                    [x, y, surface(x, y)]
                })
                .collect()
        };
        let tgt = grid(70, 0.0);
        let normals = estimate_normals(&tgt, 10);
        for (p, n) in tgt.iter().zip(&normals).step_by(97) {
            let (dx, dy) = (1.7 * 0.3 * (p[0] * 1.7).cos(), -1.3 * 0.2 * (p[1] * 1.3).sin());
            let want = Vector3::new(-dx as f64, -dy as f64, 1.0).normalize();
            let got = Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64);
            assert!(want.dot(&got).abs() > 0.99, "{want:?} vs {got:?}");
        }
        let truth = Rigid::from_euler_xyz(0.02, -0.015, 0.03).compose(&Rigid::from_translation([0.03, -0.02, 0.02]));
        // The source: other samples of the middle of the surface (half a grid step away).
        let src: Vec<[f32; 3]> = grid(40, 0.7)
            .iter()
            .filter(|p| p[0] < 2.3 && p[1] < 2.3)
            .map(|p| truth.inverse().apply_f32(p))
            .collect();
        let cfg = IcpConfig {
            max_correspondence_distance: 0.2,
            ..Default::default()
        };
        let res = icp_point_to_plane(&src, &tgt, &normals, Rigid::identity(), &cfg);
        let err = res.pose.inverse().compose(&truth);
        assert!(err.rotation_angle().to_degrees() < 0.05, "{:?}", err);
        assert!(err.translation.norm() < 2e-3, "{:?}", err.translation);
        assert!(res.fitness > 0.99);
    }
}
