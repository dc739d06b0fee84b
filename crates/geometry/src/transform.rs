//! Rigid transforms (rotation + translation) in f64 on nalgebra.

use nalgebra::{Matrix3, Matrix4, Rotation3, UnitQuaternion, Vector3};

/// A rigid transform `x -> R x + t`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rigid {
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
}

impl Default for Rigid {
    fn default() -> Self {
        Self::identity()
    }
}

impl Rigid {
    pub fn identity() -> Self {
        Self {
            rotation: Matrix3::identity(),
            translation: Vector3::zeros(),
        }
    }

    pub fn new(rotation: Matrix3<f64>, translation: Vector3<f64>) -> Self {
        Self { rotation, translation }
    }

    pub fn from_translation(t: [f64; 3]) -> Self {
        Self::new(Matrix3::identity(), Vector3::from(t))
    }

    /// Rotation by `angle` radians about `axis` (need not be unit length).
    pub fn from_axis_angle(axis: [f64; 3], angle: f64) -> Self {
        let axis = nalgebra::Unit::new_normalize(Vector3::from(axis));
        Self::new(*Rotation3::from_axis_angle(&axis, angle).matrix(), Vector3::zeros())
    }

    /// Extrinsic x, then y, then z rotations (radians): `R = Rz(c) Ry(b) Rx(a)`.
    pub fn from_euler_xyz(a: f64, b: f64, c: f64) -> Self {
        let r = Rotation3::from_axis_angle(&Vector3::z_axis(), c)
            * Rotation3::from_axis_angle(&Vector3::y_axis(), b)
            * Rotation3::from_axis_angle(&Vector3::x_axis(), a);
        Self::new(*r.matrix(), Vector3::zeros())
    }

    /// `R = Rx(a) Ry(b) Rz(c)` (radians): the order of RPMNet's `RandomTransformSE3_euler`,
    /// which the ModelNet protocol draws its rotations in.
    pub fn from_rx_ry_rz(a: f64, b: f64, c: f64) -> Self {
        let r = Rotation3::from_axis_angle(&Vector3::x_axis(), a)
            * Rotation3::from_axis_angle(&Vector3::y_axis(), b)
            * Rotation3::from_axis_angle(&Vector3::z_axis(), c);
        Self::new(*r.matrix(), Vector3::zeros())
    }

    /// Reads the upper 3x4 block of a homogeneous matrix.
    pub fn from_matrix4(m: &Matrix4<f64>) -> Self {
        Self::new(
            m.fixed_view::<3, 3>(0, 0).into_owned(),
            m.fixed_view::<3, 1>(0, 3).into_owned(),
        )
    }

    /// Row-major 4x4 homogeneous matrix.
    pub fn from_rows4(rows: &[[f64; 4]; 4]) -> Self {
        Self::from_matrix4(&Matrix4::from_fn(|r, c| rows[r][c]))
    }

    pub fn to_matrix4(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&self.rotation);
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.translation);
        m
    }

    pub fn to_rows4(&self) -> [[f64; 4]; 4] {
        let m = self.to_matrix4();
        std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
    }

    /// The inverse assuming `rotation` is orthonormal.
    pub fn inverse(&self) -> Self {
        let rt = self.rotation.transpose();
        Self::new(rt, -(rt * self.translation))
    }

    /// `self * other`: first `other`, then `self`.
    pub fn compose(&self, other: &Rigid) -> Self {
        Self::new(
            self.rotation * other.rotation,
            self.rotation * other.translation + self.translation,
        )
    }

    pub fn apply(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * p + self.translation
    }

    pub fn apply_f32(&self, p: &[f32; 3]) -> [f32; 3] {
        let q = self.apply(&Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64));
        [q.x as f32, q.y as f32, q.z as f32]
    }

    pub fn rotate_f32(&self, v: &[f32; 3]) -> [f32; 3] {
        let q = self.rotation * Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64);
        [q.x as f32, q.y as f32, q.z as f32]
    }

    /// Rotation angle of `R` in radians, clamped against round-off.
    pub fn rotation_angle(&self) -> f64 {
        let c = ((self.rotation.trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
        c.acos()
    }

    /// Unit quaternion `(w, x, y, z)` of the rotation with `w >= 0` (nibabel's `mat2quat`
    /// convention, which the 3DMatch recall uses).
    pub fn quaternion_wxyz(&self) -> [f64; 4] {
        let rot = Rotation3::from_matrix(&self.rotation);
        let q = UnitQuaternion::from_rotation_matrix(&rot);
        let (w, x, y, z) = (q.w, q.i, q.j, q.k);
        if w < 0.0 { [-w, -x, -y, -z] } else { [w, x, y, z] }
    }

    pub fn is_finite(&self) -> bool {
        self.rotation.iter().all(|v| v.is_finite()) && self.translation.iter().all(|v| v.is_finite())
    }
}

/// The 24 rotations of the cube: the signed permutation matrices of determinant 1, identity
/// first. Any rotation is within 62.8 degrees of one of them, so a model that registers pairs
/// turned by up to that much registers pairs turned anyhow once the source is tried in all 24.
pub fn cube_rotations() -> Vec<Rigid> {
    const PERMUTATIONS: [[usize; 3]; 6] = [[0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]];
    let mut out = Vec::with_capacity(24);
    for p in PERMUTATIONS {
        for signs in 0..8u32 {
            let sign = |k: usize| if signs >> k & 1 == 1 { -1.0 } else { 1.0 };
            let m = Matrix3::from_fn(|r, c| if p[r] == c { sign(r) } else { 0.0 });
            if m.determinant() > 0.0 {
                out.push(Rigid::new(m, Vector3::zeros()));
            }
        }
    }
    out
}

/// `r` with its nearest cube rotation taken out, `r G^-1`: the rotation a model trained on
/// the cube's cell must still recover once the source has been turned by `G`.
pub fn reduce_to_cube(r: &Matrix3<f64>) -> Matrix3<f64> {
    cube_rotations()
        .into_iter()
        .map(|g| r * g.rotation.transpose())
        .max_by(|a, b| a.trace().total_cmp(&b.trace()))
        .expect("24 rotations")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 24 distinct proper rotations closed under composition, identity first; the reduced
    /// rotation of any rotation is within the cube's covering radius (62.8 degrees).
    #[test]
    fn cube_rotations_form_the_group_and_cover_so3() {
        let g = cube_rotations();
        assert_eq!(g.len(), 24);
        assert_eq!(g[0].rotation, Matrix3::identity());
        let find = |m: &Matrix3<f64>| g.iter().position(|h| (h.rotation - m).norm() < 1e-12);
        for a in &g {
            assert!((a.rotation.determinant() - 1.0).abs() < 1e-12);
            for b in &g {
                assert!(find(&(a.rotation * b.rotation)).is_some());
            }
        }
        for i in 0..24 {
            for j in i + 1..24 {
                assert!((g[i].rotation - g[j].rotation).norm() > 1.0);
            }
        }
        let mut worst: f64 = 0.0;
        for k in 0..2000 {
            let t = k as f64;
            let r = Rigid::from_euler_xyz(t * 0.731, t * 1.377, t * 2.113);
            let reduced = Rigid::new(reduce_to_cube(&r.rotation), Vector3::zeros());
            worst = worst.max(reduced.rotation_angle().to_degrees());
        }
        assert!(worst <= 62.8 + 1e-6 && worst > 50.0, "{worst}");
    }

    #[test]
    fn inverse_and_compose() {
        let a = Rigid::from_euler_xyz(0.3, -0.2, 1.1).compose(&Rigid::from_translation([1.0, 2.0, 3.0]));
        let id = a.compose(&a.inverse());
        assert!((id.to_matrix4() - Matrix4::identity()).norm() < 1e-12);
        let rows = a.to_rows4();
        assert_eq!(Rigid::from_rows4(&rows), a);
    }

    #[test]
    fn euler_xyz_is_extrinsic() {
        // A 90 degree x rotation followed (extrinsically) by 90 degrees about z maps e_y to e_z
        // first and leaves it there.
        let r = Rigid::from_euler_xyz(std::f64::consts::FRAC_PI_2, 0.0, std::f64::consts::FRAC_PI_2);
        let v = r.apply(&Vector3::new(0.0, 1.0, 0.0));
        assert!((v - Vector3::new(0.0, 0.0, 1.0)).norm() < 1e-12);
    }

    #[test]
    fn quaternion_has_non_negative_w() {
        let r = Rigid::from_axis_angle([0.0, 0.0, 1.0], 3.0);
        let q = r.quaternion_wxyz();
        assert!(q[0] >= 0.0);
        assert!((q[3] - (1.5f64).sin()).abs() < 1e-12);
        assert!((r.rotation_angle() - 3.0).abs() < 1e-12);
    }
}
