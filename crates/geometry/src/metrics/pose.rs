//! Rotation and translation errors between an estimated and a ground-truth pose.

use crate::transform::Rigid;

/// Relative rotation error in degrees: `arccos((tr(R_gt^T R_est) - 1) / 2)`, clamped.
pub fn rotation_error_deg(est: &Rigid, gt: &Rigid) -> f64 {
    let c = (((gt.rotation.transpose() * est.rotation).trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
    c.acos().to_degrees()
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
        assert!((rotation_error_deg(&Rigid::from_axis_angle([1.0, 0.0, 0.0], 3.2), &Rigid::identity()) - (2.0 * std::f64::consts::PI - 3.2).to_degrees()).abs() < 1e-9);
    }
}
