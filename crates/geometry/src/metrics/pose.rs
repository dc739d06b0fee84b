//! Rotation and translation errors between an estimated and a ground-truth pose.

use crate::transform::Rigid;

/// Relative rotation error in degrees: the angle of `M = R_gt^T R_est`, which the reference
/// writes `arccos(clamp((tr(M) - 1) / 2, -1, 1))`.
///
/// It is computed as `atan2(|vee(M - M^T)| / 2, (tr(M) - 1) / 2)`, equal for rotations but
/// exact near zero, where arccos loses half the digits: a pose compared with itself from an
/// 8-digit `gt.log` gives 0 rather than ~0.01 degrees.
pub fn rotation_error_deg(est: &Rigid, gt: &Rigid) -> f64 {
    let m = gt.rotation.transpose() * est.rotation;
    let cos = (m.trace() - 1.0) / 2.0;
    let v = [m[(2, 1)] - m[(1, 2)], m[(0, 2)] - m[(2, 0)], m[(1, 0)] - m[(0, 1)]];
    let sin = 0.5 * (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    sin.atan2(cos).to_degrees()
}

/// Plain translation error `||t_est - t_gt||` (3DMatch, ModelNet).
pub fn translation_error(est: &Rigid, gt: &Rigid) -> f64 {
    (est.translation - gt.translation).norm()
}

/// Translation of the residual `T_est T_gt^-1`, i.e. `||t_est - R_est R_gt^T t_gt||`: the
/// comparison made in the estimated frame by the reference code's `se3_compare` (KITTI and
/// validation). It differs from [`translation_error`] when the rotation is off and the
/// baseline is long.
pub fn residual_translation_error(est: &Rigid, gt: &Rigid) -> f64 {
    (est.translation - est.rotation * gt.rotation.transpose() * gt.translation).norm()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_errors() {
        let gt = Rigid::from_translation([10.0, 0.0, 0.0]);
        // 2 degrees about z, translation equal to the ground truth.
        let est = Rigid {
            translation: gt.translation,
            ..Rigid::from_axis_angle([0.0, 0.0, 1.0], 2f64.to_radians())
        };
        assert!((rotation_error_deg(&est, &gt) - 2.0).abs() < 1e-9);
        assert_eq!(translation_error(&est, &gt), 0.0);
        // ||t - R t|| = 2 * 10 * sin(1 degree).
        let want = 20.0 * 1f64.to_radians().sin();
        assert!((residual_translation_error(&est, &gt) - want).abs() < 1e-9);
        assert!(
            (rotation_error_deg(&Rigid::from_axis_angle([1.0, 0.0, 0.0], 3.2), &Rigid::identity())
                - (2.0 * std::f64::consts::PI - 3.2).to_degrees())
            .abs()
                < 1e-9
        );
    }

    #[test]
    fn equals_the_arccos_definition_for_rotations() {
        for k in 0..200 {
            let f = k as f64;
            let a = Rigid::from_euler_xyz(f * 0.37, f * -0.21, f * 0.13);
            let b = Rigid::from_euler_xyz(f * 0.05, 1.0 - f * 0.02, f * 0.3);
            let c = (((b.rotation.transpose() * a.rotation).trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
            let reference = c.acos().to_degrees();
            // Where arccos is well conditioned the two agree to round-off.
            if reference > 1.0 && reference < 179.0 {
                assert!((rotation_error_deg(&a, &b) - reference).abs() < 1e-9, "{k}");
            }
        }
        let r = Rigid::from_rows4(&[
            [0.99692656, 0.0668735757, -0.0406664421, 0.0],
            [-0.0661289946, 0.997617877, 0.0194008687, 0.0],
            [0.041867551, -0.0166517807, 0.998977765, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ]);
        assert_eq!(rotation_error_deg(&r, &r), 0.0);
    }
}
