//! The reference weighted Kabsch-Umeyama solver in f64, with reflection handling. The tensor
//! version in `superreg-model` is tested against this one.

use nalgebra::{Matrix3, Vector3};

use crate::error::Error;
use crate::transform::Rigid;

/// The rigid transform minimising `sum_i w_i |R a_i + t - b_i|^2`.
///
/// Weights are normalised by their sum; they must be finite and non-negative with a positive
/// sum. A reflection in the SVD solution is replaced by the nearest rotation (the smallest
/// singular direction is flipped).
pub fn weighted_kabsch(a: &[[f64; 3]], b: &[[f64; 3]], w: &[f64]) -> Result<Rigid, Error> {
    if a.len() != b.len() || a.len() != w.len() {
        return Err(Error::Invalid(format!(
            "kabsch: {} source points, {} target points and {} weights must agree",
            a.len(),
            b.len(),
            w.len()
        )));
    }
    if let Some(bad) = w.iter().find(|x| !x.is_finite() || **x < 0.0) {
        return Err(Error::Invalid(format!(
            "kabsch: weights must be finite and non-negative, found {bad}"
        )));
    }
    let total: f64 = w.iter().sum();
    if total <= 0.0 {
        return Err(Error::Invalid("kabsch: the weights sum to zero".into()));
    }
    let v = |p: &[f64; 3]| Vector3::new(p[0], p[1], p[2]);
    let mut ca = Vector3::zeros();
    let mut cb = Vector3::zeros();
    for i in 0..a.len() {
        ca += v(&a[i]) * (w[i] / total);
        cb += v(&b[i]) * (w[i] / total);
    }
    let mut h = Matrix3::zeros();
    for i in 0..a.len() {
        h += (v(&a[i]) - ca) * (v(&b[i]) - cb).transpose() * (w[i] / total);
    }
    let r = rotation_from_covariance(&h);
    if !r.iter().all(|x| x.is_finite()) {
        return Err(Error::Invalid("kabsch: the SVD did not converge".into()));
    }
    Ok(Rigid::new(r, cb - r * ca))
}

/// `R = V diag(1, 1, det(V U^T)) U^T` for the cross-covariance `H = U S V^T`.
pub fn rotation_from_covariance(h: &Matrix3<f64>) -> Matrix3<f64> {
    let svd = h.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Matrix3::from_element(f64::NAN);
    };
    let v = v_t.transpose();
    let d = (v * u.transpose()).determinant().signum();
    v * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_a_known_transform_exactly() {
        let pose = Rigid::from_euler_xyz(0.4, -0.7, 2.0).compose(&Rigid::from_translation([0.5, -1.0, 2.0]));
        let a: Vec<[f64; 3]> = (0..30)
            .map(|i| {
                let f = i as f64;
                [(f * 1.3).sin(), (f * 0.7).cos(), (f * 0.31).sin() * 2.0]
            })
            .collect();
        let b: Vec<[f64; 3]> = a
            .iter()
            .map(|p| {
                let q = pose.apply(&Vector3::from(*p));
                [q.x, q.y, q.z]
            })
            .collect();
        let w: Vec<f64> = (0..30).map(|i| 0.1 + (i % 5) as f64).collect();
        let est = weighted_kabsch(&a, &b, &w).unwrap();
        assert!((est.to_matrix4() - pose.to_matrix4()).norm() < 1e-10);
    }

    #[test]
    fn reflection_is_corrected() {
        // A planar point set mirrored through z: the best proper rotation is returned.
        let a = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]];
        let b = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
        let r = weighted_kabsch(&a, &b, &[1.0; 4]).unwrap().rotation;
        assert!((r.determinant() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn bad_weights_are_errors() {
        let a = [[0.0; 3]; 3];
        assert!(weighted_kabsch(&a, &a, &[0.0; 3]).is_err());
        assert!(weighted_kabsch(&a, &a, &[1.0, -1.0, 1.0]).is_err());
        assert!(weighted_kabsch(&a, &a[..2], &[1.0; 3]).is_err());
    }
}
