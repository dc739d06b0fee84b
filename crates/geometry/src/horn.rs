//! Horn's quaternion solution of the orthogonal Procrustes problem and its analytic
//! derivative: the host-side core of the differentiable Kabsch operation in `superreg-model`.
//!
//! For the cross-covariance `H = sum_i w_i a_i b_i^T` of centred points, the rotation that
//! maximises `tr(R H)` (so minimises `sum_i w_i |R a_i - b_i|^2`) is `R(q)` for `q` the top
//! eigenvector of Horn's symmetric 4x4 matrix `N(H)`. It is always a proper rotation, so no
//! reflection case arises, and it equals the SVD solution with the determinant correction.
//! The derivative follows from first-order eigenvector perturbation,
//! `dq = sum_{k>1} v_k (v_k^T dN q) / (lambda_1 - lambda_k)`, whose denominators are
//! `2 (sigma_2 + sigma_3)`-like sums of singular values: finite when singular values coincide
//! or one vanishes (planar inputs). Where the solution is truly not unique (collinear or empty
//! inputs) the gap is regularised so gradients stay finite.

use nalgebra::{Matrix3, Matrix4, SymmetricEigen, Vector4};

/// Horn's matrix `N(H)` (linear in `H`), with `S_ab = H[a][b]`.
pub fn horn_matrix(h: &Matrix3<f64>) -> Matrix4<f64> {
    let s = |a: usize, b: usize| h[(a, b)];
    let (sxx, sxy, sxz) = (s(0, 0), s(0, 1), s(0, 2));
    let (syx, syy, syz) = (s(1, 0), s(1, 1), s(1, 2));
    let (szx, szy, szz) = (s(2, 0), s(2, 1), s(2, 2));
    Matrix4::new(
        sxx + syy + szz,
        syz - szy,
        szx - sxz,
        sxy - syx,
        syz - szy,
        sxx - syy - szz,
        sxy + syx,
        szx + sxz,
        szx - sxz,
        sxy + syx,
        -sxx + syy - szz,
        syz + szy,
        sxy - syx,
        szx + sxz,
        syz + szy,
        -sxx - syy + szz,
    )
}

/// The rotation of a unit quaternion `(w, x, y, z)`.
pub fn quaternion_rotation(q: &Vector4<f64>) -> Matrix3<f64> {
    let (w, x, y, z) = (q[0], q[1], q[2], q[3]);
    Matrix3::new(
        w * w + x * x - y * y - z * z,
        2.0 * (x * y - w * z),
        2.0 * (x * z + w * y),
        2.0 * (x * y + w * z),
        w * w - x * x + y * y - z * z,
        2.0 * (y * z - w * x),
        2.0 * (x * z - w * y),
        2.0 * (y * z + w * x),
        w * w - x * x - y * y + z * z,
    )
}

/// `dL/dq` from `dL/dR` for `R = quaternion_rotation(q)`.
fn quaternion_grad(q: &Vector4<f64>, g: &Matrix3<f64>) -> Vector4<f64> {
    let (w, x, y, z) = (q[0], q[1], q[2], q[3]);
    // Rows: d R_ij / d(w, x, y, z), in row-major order of (i, j).
    let d: [[f64; 4]; 9] = [
        [w, x, -y, -z],
        [-z, y, x, -w],
        [y, z, w, x],
        [z, y, x, w],
        [w, -x, y, -z],
        [-x, -w, z, y],
        [-y, z, -w, x],
        [x, w, z, y],
        [w, -x, -y, z],
    ];
    let mut out = Vector4::zeros();
    for (k, row) in d.iter().enumerate() {
        let gij = g[(k / 3, k % 3)];
        for c in 0..4 {
            out[c] += 2.0 * gij * row[c];
        }
    }
    out
}

/// The eigen-decomposition of `N(H)` that both passes need, top eigenvalue first.
#[derive(Debug, Clone, PartialEq)]
pub struct HornSolution {
    pub eigenvalues: [f64; 4],
    /// Columns are the eigenvectors; column 0 is the quaternion of the rotation.
    pub eigenvectors: Matrix4<f64>,
    pub rotation: Matrix3<f64>,
}

/// Solves for the rotation of the cross-covariance `h`.
pub fn horn_rotation(h: &Matrix3<f64>) -> HornSolution {
    let eig = SymmetricEigen::new(horn_matrix(h));
    let mut order = [0usize, 1, 2, 3];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let eigenvalues = order.map(|i| eig.eigenvalues[i]);
    let eigenvectors = Matrix4::from_columns(&order.map(|i| eig.eigenvectors.column(i).into_owned()));
    let mut q: Vector4<f64> = eigenvectors.column(0).into_owned();
    let n = q.norm();
    if n > 0.0 && n.is_finite() {
        q /= n;
    } else {
        q = Vector4::new(1.0, 0.0, 0.0, 0.0);
    }
    HornSolution {
        eigenvalues,
        eigenvectors,
        rotation: quaternion_rotation(&q),
    }
}

/// `dL/dH` from `dL/dR` at a solution.
pub fn horn_backward(sol: &HornSolution, grad_r: &Matrix3<f64>) -> Matrix3<f64> {
    let q: Vector4<f64> = sol.eigenvectors.column(0).into_owned();
    let gq = quaternion_grad(&q, grad_r);
    // Regularised inverse gaps: exact for separated eigenvalues, bounded when they meet.
    let scale = sol.eigenvalues.iter().fold(0.0f64, |m, l| m.max(l.abs()));
    let eps2 = (1e-9 * scale).powi(2) + 1e-300;
    let mut dn = Matrix4::zeros();
    for k in 1..4 {
        let vk: Vector4<f64> = sol.eigenvectors.column(k).into_owned();
        let gap = sol.eigenvalues[0] - sol.eigenvalues[k];
        let c = gq.dot(&vk) * gap / (gap * gap + eps2);
        dn += vk * q.transpose() * c;
    }
    // N is linear in H: dL/dH_ab = <dL/dN, N(E_ab)>.
    Matrix3::from_fn(|a, b| {
        let mut e = Matrix3::zeros();
        e[(a, b)] = 1.0;
        dn.component_mul(&horn_matrix(&e)).sum()
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kabsch::rotation_from_covariance;

    fn lcg(seed: &mut u64) -> f64 {
        *seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((*seed >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
    }

    #[test]
    fn equals_the_svd_solution_including_reflections() {
        let mut s = 3;
        for _ in 0..200 {
            let h = Matrix3::from_fn(|_, _| lcg(&mut s));
            // Both maximise tr(R H) over proper rotations; det(H) < 0 cases need the
            // reflection correction on the SVD side.
            let horn = horn_rotation(&h).rotation;
            let svd = rotation_from_covariance(&h);
            assert!((horn - svd).abs().max() < 1e-9, "{h}\n{horn}\n{svd}");
            assert!((horn.determinant() - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn backward_matches_central_differences() {
        let mut s = 11;
        for trial in 0..50 {
            let mut h = Matrix3::from_fn(|_, _| lcg(&mut s));
            if trial % 5 == 0 {
                // Planar: rank 2.
                let svd = h.svd(true, true);
                let mut sv = svd.singular_values;
                sv[2] = 0.0;
                h = svd.u.unwrap() * Matrix3::from_diagonal(&sv) * svd.v_t.unwrap();
            }
            let g = Matrix3::from_fn(|_, _| lcg(&mut s));
            let sol = horn_rotation(&h);
            let analytic = horn_backward(&sol, &g);
            let f = |m: &Matrix3<f64>| horn_rotation(m).rotation.component_mul(&g).sum();
            // The eigen-solver is accurate to ~1e-11, so a smaller step only adds noise.
            let step = 1e-4;
            let numeric = Matrix3::from_fn(|a, b| {
                let mut p = h;
                let mut m = h;
                p[(a, b)] += step;
                m[(a, b)] -= step;
                (f(&p) - f(&m)) / (2.0 * step)
            });
            // Central differences err by ~step^2 / gap^3: scale the tolerance by the gap.
            let gap = sol.eigenvalues[0] - sol.eigenvalues[1];
            let tol = 1e-6 * (1.0 + numeric.abs().max()) * (1.0 + gap.powi(-3));
            assert!(
                (analytic - numeric).abs().max() < tol,
                "trial {trial}, gap {gap}\n{analytic}\n{numeric}"
            );
        }
    }

    #[test]
    fn degenerate_inputs_give_finite_results() {
        for h in [
            Matrix3::zeros(),
            Matrix3::new(1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
            Matrix3::identity() * 1e-30,
        ] {
            let sol = horn_rotation(&h);
            assert!((sol.rotation.determinant() - 1.0).abs() < 1e-9);
            let g = horn_backward(&sol, &Matrix3::from_element(1.0));
            assert!(g.iter().all(|v| v.is_finite()), "{h}: {g}");
        }
    }
}
