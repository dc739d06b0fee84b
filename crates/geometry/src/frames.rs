//! Local reference frames: an orthonormal frame at each point that turns with the cloud, so a
//! convolution that reads its neighbours' offsets in the frame sees the same numbers however
//! the cloud is turned (the route to rotation-invariant features of SHOT and its successors).
//!
//! The frame of a point `q` is SHOT's: the eigenvectors of the covariance of its neighbours'
//! offsets `d_j = s_j - q`, each weighted by `r - |d_j|` (`r` the farthest neighbour), so the
//! nearer points count more; `x` the largest axis, `z` the smallest, each pointed to where
//! most offsets lie (ties broken by the sum of the projections), `y = z × x`. Where the axes
//! are ambiguous (a plane's in-plane axes, a line's cross-section) the neighbourhood is itself
//! near symmetric about them, so the offsets read in any of the candidate frames look alike.

use nalgebra::{Matrix3, SymmetricEigen, Vector3};

/// A frame's axes as rows, `[x, y, z]` row-major: `frame · d` is the offset `d` in the frame.
pub type Frame = [f32; 9];

/// The frame's axes are sure up to their signs (a near-symmetric neighbourhood splits the
/// votes): the four frames of the same axes, as signs of `x, y, z`, that keep it right-handed
/// (the turns by 180 deg about each axis). A convolution that averages over them does not hang
/// on the signs the votes chose.
pub const SIGN_TURNS: [[f32; 3]; 4] = [[1.0, 1.0, 1.0], [-1.0, -1.0, 1.0], [1.0, -1.0, -1.0], [-1.0, 1.0, -1.0]];

/// The frame of no turn, for a point with fewer than two distinct neighbours.
pub const IDENTITY: Frame = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];

/// The offset `d` in `frame`'s axes.
#[inline]
pub fn to_frame(frame: &Frame, d: [f32; 3]) -> [f32; 3] {
    [0, 1, 2].map(|r| frame[3 * r] * d[0] + frame[3 * r + 1] * d[1] + frame[3 * r + 2] * d[2])
}

/// The frame of every query from its neighbours among `support`: `neighbors` holds `limit`
/// indices a query (an index past `support` marks an empty slot).
pub fn local_frames(query: &[[f32; 3]], support: &[[f32; 3]], neighbors: &[u32], limit: usize) -> Vec<Frame> {
    use rayon::prelude::*;
    query
        .par_iter()
        .enumerate()
        .map(|(i, q)| {
            let offsets: Vec<Vector3<f64>> = neighbors[i * limit..(i + 1) * limit]
                .iter()
                .filter_map(|&j| support.get(j as usize))
                .map(|s| Vector3::new((s[0] - q[0]) as f64, (s[1] - q[1]) as f64, (s[2] - q[2]) as f64))
                .collect();
            frame(&offsets)
        })
        .collect()
}

/// SHOT's frame of one neighbourhood's offsets.
fn frame(offsets: &[Vector3<f64>]) -> Frame {
    let r = offsets.iter().map(|d| d.norm()).fold(0.0, f64::max);
    let mut cov = Matrix3::zeros();
    let mut total = 0.0;
    for d in offsets {
        let w = r - d.norm();
        cov += d * d.transpose() * w;
        total += w;
    }
    if total <= 0.0 || offsets.iter().filter(|d| d.norm() > 0.0).count() < 2 {
        return IDENTITY;
    }
    let eig = SymmetricEigen::new(cov / total);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let orient = |v: Vector3<f64>| {
        let (mut votes, mut sum) = (0i64, 0.0);
        for d in offsets {
            let p = d.dot(&v);
            votes += (p > 0.0) as i64 - (p < 0.0) as i64;
            sum += p;
        }
        if votes < 0 || (votes == 0 && sum < 0.0) { -v } else { v }
    };
    let x = orient(eig.eigenvectors.column(order[0]).into_owned());
    let z = orient(eig.eigenvectors.column(order[2]).into_owned());
    let y = z.cross(&x);
    let mut out = [0.0f32; 9];
    for (r, axis) in [x, y, z].iter().enumerate() {
        for c in 0..3 {
            out[3 * r + c] = axis[c] as f32;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn rotation(rng: &mut ChaCha8Rng) -> Matrix3<f64> {
        let axis = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        nalgebra::Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(axis), rng.random_range(0.5..3.0))
            .into_inner()
    }

    fn turn(r: &Matrix3<f64>, p: &[f32; 3]) -> [f32; 3] {
        let v = r * Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        [v[0] as f32, v[1] as f32, v[2] as f32]
    }

    /// Every point's neighbours: the `limit` nearest of the cloud (itself first).
    fn knn(points: &[[f32; 3]], limit: usize) -> Vec<u32> {
        let d2 = |a: &[f32; 3], b: &[f32; 3]| (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f32>();
        points
            .iter()
            .flat_map(|p| {
                let mut idx: Vec<u32> = (0..points.len() as u32).collect();
                idx.sort_by(|&a, &b| d2(p, &points[a as usize]).total_cmp(&d2(p, &points[b as usize])));
                idx.truncate(limit);
                idx
            })
            .collect()
    }

    /// `n` points uniform in the cube [-1, 1]^3.
    fn cube_cloud(rng: &mut ChaCha8Rng, n: usize) -> Vec<[f32; 3]> {
        (0..n)
            .map(|_| [0; 3].map(|_: i32| rng.random_range(-1.0..1.0)))
            .collect()
    }

    #[test]
    fn frames_are_orthonormal_and_right_handed() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let pts = cube_cloud(&mut rng, 60);
        for f in local_frames(&pts, &pts, &knn(&pts, 12), 12) {
            let m = Matrix3::from_row_slice(&f.map(|v| v as f64));
            assert!((m * m.transpose() - Matrix3::identity()).abs().max() < 1e-5);
            assert!((m.determinant() - 1.0).abs() < 1e-5);
        }
    }

    /// The offsets read in the frames do not change when the cloud is turned (and moved): the
    /// frames turn with it.
    #[test]
    fn offsets_in_the_frames_do_not_change_with_a_turn() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let pts = cube_cloud(&mut rng, 80);
        let r = rotation(&mut rng);
        let moved: Vec<[f32; 3]> = pts
            .iter()
            .map(|p| turn(&r, p))
            .map(|p| [p[0] + 5.0, p[1] - 2.0, p[2]])
            .collect();
        let limit = 16;
        let nb = knn(&pts, limit);
        let (a, b) = (
            local_frames(&pts, &pts, &nb, limit),
            local_frames(&moved, &moved, &nb, limit),
        );
        for i in 0..pts.len() {
            for &j in &nb[i * limit..(i + 1) * limit] {
                let j = j as usize;
                let da = to_frame(&a[i], [0, 1, 2].map(|k| pts[j][k] - pts[i][k]));
                let db = to_frame(&b[i], [0, 1, 2].map(|k| moved[j][k] - moved[i][k]));
                for k in 0..3 {
                    assert!(
                        (da[k] - db[k]).abs() < 1e-3,
                        "point {i}, neighbour {j}: {da:?} vs {db:?}"
                    );
                }
            }
        }
    }

    /// The closed form: on points of the plane z = 0 stretched along x, with more of them on
    /// the positive side, the frame is the identity.
    #[test]
    fn axes_follow_the_spread_and_the_majority() {
        let pts = [
            [0.0, 0.0, 0.0],
            [2.0, 0.1, 0.0],
            [1.5, -0.2, 0.05],
            [1.0, 0.3, 0.0],
            [-1.0, 0.0, 0.01],
            [0.5, -0.4, 0.02],
        ];
        let nb: Vec<u32> = (0..6).collect();
        let f = local_frames(&pts[..1], &pts, &nb, 6)[0];
        assert!(f[0] > 0.99 && f[8] > 0.99, "{f:?}");
    }

    #[test]
    fn too_few_neighbours_give_the_identity() {
        let pts = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]];
        assert_eq!(local_frames(&pts[..1], &pts, &[0, 1, 2], 3)[0], IDENTITY);
    }
}
