//! ModelNet metrics of RPMNet's evaluation, means over all test pairs (no success filter):
//! isotropic rotation/translation errors (mean and RMSE), anisotropic Euler-xyz errors and the
//! Chamfer distance with squared distances against the clean shape.

use super::pose::{rotation_error_deg, translation_error};
use crate::neighbors::KdIndex;
use crate::transform::Rigid;

/// Extrinsic x-y-z Euler angles in degrees of `R = Rz(c) Ry(b) Rx(a)` (scipy's `'xyz'`).
pub fn euler_xyz_deg(r: &Rigid) -> [f64; 3] {
    let m = &r.rotation;
    let b = (-m[(2, 0)]).clamp(-1.0, 1.0).asin();
    let (a, c) = if m[(2, 0)].abs() < 1.0 - 1e-12 {
        (m[(2, 1)].atan2(m[(2, 2)]), m[(1, 0)].atan2(m[(0, 0)]))
    } else {
        // Gimbal lock: put all of the remaining rotation on the first angle (c = 0).
        ((-m[(1, 2)]).atan2(m[(1, 1)]), 0.0)
    };
    [a.to_degrees(), b.to_degrees(), c.to_degrees()]
}

/// Errors of one pair.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModelNetPair {
    pub err_r_deg: f64,
    pub err_t: f64,
    /// Mean over the three axes of the squared / absolute Euler-angle differences (degrees).
    pub r_mse: f64,
    pub r_mae: f64,
    /// Mean over the three axes of the squared / absolute translation differences.
    pub t_mse: f64,
    pub t_mae: f64,
    pub chamfer: Option<f64>,
}

pub fn modelnet_pair(est: &Rigid, gt: &Rigid) -> ModelNetPair {
    let (ea, eb) = (euler_xyz_deg(est), euler_xyz_deg(gt));
    let dr: Vec<f64> = (0..3).map(|k| eb[k] - ea[k]).collect();
    let dt: Vec<f64> = (0..3).map(|k| gt.translation[k] - est.translation[k]).collect();
    ModelNetPair {
        err_r_deg: rotation_error_deg(est, gt),
        err_t: translation_error(est, gt),
        r_mse: dr.iter().map(|d| d * d).sum::<f64>() / 3.0,
        r_mae: dr.iter().map(|d| d.abs()).sum::<f64>() / 3.0,
        t_mse: dt.iter().map(|d| d * d).sum::<f64>() / 3.0,
        t_mae: dt.iter().map(|d| d.abs()).sum::<f64>() / 3.0,
        chamfer: None,
    }
}

fn mean_sq_nearest(from: &[[f32; 3]], to: &[[f32; 3]]) -> f64 {
    let index = KdIndex::new(to);
    let hits = index.nearest(from);
    let mut sum = 0.0;
    for (p, h) in from.iter().zip(hits) {
        let Some((j, _)) = h else { return f64::INFINITY };
        let q = to[j as usize];
        sum += (0..3).map(|k| (p[k] as f64 - q[k] as f64).powi(2)).sum::<f64>();
    }
    sum / from.len().max(1) as f64
}

/// `mean_i min_j |T_est s_i - raw_j|^2 + mean_j min_i |r_j - T_est T_gt^-1 raw_i|^2` with
/// `src` the source cloud, `reference` the target cloud and `raw` the clean shape in the
/// target frame.
pub fn chamfer_distance(src: &[[f32; 3]], reference: &[[f32; 3]], raw: &[[f32; 3]], est: &Rigid, gt: &Rigid) -> f64 {
    let src_moved: Vec<[f32; 3]> = src.iter().map(|p| est.apply_f32(p)).collect();
    let to_src = est.compose(&gt.inverse());
    let raw_in_src: Vec<[f32; 3]> = raw.iter().map(|p| to_src.apply_f32(p)).collect();
    mean_sq_nearest(&src_moved, raw) + mean_sq_nearest(reference, &raw_in_src)
}

/// Means over all pairs, named as RPMNet names them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModelNetSummary {
    pub pairs: usize,
    pub err_r_deg_mean: f64,
    pub err_r_deg_rmse: f64,
    pub err_t_mean: f64,
    pub err_t_rmse: f64,
    pub r_rmse: f64,
    pub r_mae: f64,
    pub t_rmse: f64,
    pub t_mae: f64,
    pub chamfer_dist: Option<f64>,
}

pub fn modelnet_summary(pairs: &[ModelNetPair]) -> ModelNetSummary {
    let n = pairs.len().max(1) as f64;
    let avg = |f: &dyn Fn(&ModelNetPair) -> f64| pairs.iter().map(f).sum::<f64>() / n;
    let chamfer: Option<Vec<f64>> = pairs.iter().map(|p| p.chamfer).collect();
    ModelNetSummary {
        pairs: pairs.len(),
        err_r_deg_mean: avg(&|p| p.err_r_deg),
        err_r_deg_rmse: avg(&|p| p.err_r_deg * p.err_r_deg).sqrt(),
        err_t_mean: avg(&|p| p.err_t),
        err_t_rmse: avg(&|p| p.err_t * p.err_t).sqrt(),
        r_rmse: avg(&|p| p.r_mse).sqrt(),
        r_mae: avg(&|p| p.r_mae),
        t_rmse: avg(&|p| p.t_mse).sqrt(),
        t_mae: avg(&|p| p.t_mae),
        chamfer_dist: chamfer
            .filter(|c| !c.is_empty())
            .map(|c| c.iter().sum::<f64>() / c.len() as f64),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn euler_round_trip() {
        let r = Rigid::from_euler_xyz(0.3, -0.4, 1.2);
        let e = euler_xyz_deg(&r);
        assert!((e[0] - 0.3f64.to_degrees()).abs() < 1e-9);
        assert!((e[1] + 0.4f64.to_degrees()).abs() < 1e-9);
        assert!((e[2] - 1.2f64.to_degrees()).abs() < 1e-9);
    }

    #[test]
    fn hand_computed_pair_and_summary() {
        let gt = Rigid::from_euler_xyz(0.0, 0.0, 10f64.to_radians()).compose(&Rigid::from_translation([0.0; 3]));
        let mut est = Rigid::from_euler_xyz(3f64.to_radians(), 0.0, 10f64.to_radians());
        est.translation = nalgebra::Vector3::new(0.3, 0.0, -0.4);
        let p = modelnet_pair(&est, &gt);
        assert!((p.err_r_deg - 3.0).abs() < 1e-9);
        assert!((p.err_t - 0.5).abs() < 1e-12);
        assert!((p.r_mse - 3.0).abs() < 1e-9); // (3^2 + 0 + 0) / 3
        assert!((p.r_mae - 1.0).abs() < 1e-9);
        assert!((p.t_mse - (0.09 + 0.16) / 3.0).abs() < 1e-12);
        let exact = modelnet_pair(&gt, &gt);
        let s = modelnet_summary(&[p, exact]);
        assert!((s.err_r_deg_mean - 1.5).abs() < 1e-9);
        assert!((s.err_r_deg_rmse - (4.5f64).sqrt()).abs() < 1e-9);
        assert!((s.r_rmse - 1.5f64.sqrt()).abs() < 1e-9);
        assert!(s.chamfer_dist.is_none());
    }

    #[test]
    fn chamfer_is_squared_and_zero_when_exact() {
        let raw = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
        let gt = Rigid::from_translation([0.5, 0.0, 0.0]);
        let src: Vec<[f32; 3]> = raw.iter().map(|p| gt.inverse().apply_f32(p)).collect();
        assert!(chamfer_distance(&src, &raw, &raw, &gt, &gt).abs() < 1e-12);
        // Estimate off by 0.1 in y: each one-sided term is 0.01.
        let est = gt.compose(&Rigid::identity());
        let est = Rigid::from_translation([0.0, 0.1, 0.0]).compose(&est);
        assert!((chamfer_distance(&src, &raw, &raw, &est, &gt) - 0.02).abs() < 1e-6);
    }
}
