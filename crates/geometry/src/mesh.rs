//! Area-weighted random sampling of points with normals from a triangle mesh (how ModelNet
//! point clouds are made from the CAD meshes).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::cloud::PointCloud;
use crate::error::Error;

/// A triangle mesh (what `io::off` reads).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    pub vertices: Vec<[f32; 3]>,
    pub triangles: Vec<[u32; 3]>,
}

fn sub(a: [f32; 3], b: [f32; 3]) -> [f64; 3] {
    [(a[0] - b[0]) as f64, (a[1] - b[1]) as f64, (a[2] - b[2]) as f64]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// `n` points uniformly distributed over the surface, each with its face's unit normal.
/// Deterministic for a given `seed`.
pub fn sample_surface(mesh: &Mesh, n: usize, seed: u64) -> Result<PointCloud, Error> {
    let mut cumulative = Vec::with_capacity(mesh.triangles.len());
    let mut normals = Vec::with_capacity(mesh.triangles.len());
    let mut total = 0.0f64;
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| mesh.vertices[i as usize]);
        let nrm = cross(sub(b, a), sub(c, a));
        let len = (nrm[0] * nrm[0] + nrm[1] * nrm[1] + nrm[2] * nrm[2]).sqrt();
        if len.is_finite() {
            total += 0.5 * len;
        }
        cumulative.push(total);
        normals.push(if len > 0.0 {
            nrm.map(|v| (v / len) as f32)
        } else {
            [0.0; 3]
        });
    }
    if !(total > 0.0 && total.is_finite()) {
        return Err(Error::Invalid(
            "mesh has no triangle with a positive finite area to sample".into(),
        ));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut points = Vec::with_capacity(n);
    let mut out_normals = Vec::with_capacity(n);
    for _ in 0..n {
        let target = rng.random::<f64>() * total;
        let f = cumulative.partition_point(|&c| c <= target).min(cumulative.len() - 1);
        let [a, b, c] = mesh.triangles[f].map(|i| mesh.vertices[i as usize]);
        let (r1, r2): (f64, f64) = (rng.random(), rng.random());
        let s = r1.sqrt();
        let (wa, wb, wc) = (1.0 - s, s * (1.0 - r2), s * r2);
        points.push(std::array::from_fn(|k| {
            (wa * a[k] as f64 + wb * b[k] as f64 + wc * c[k] as f64) as f32
        }));
        out_normals.push(normals[f]);
    }
    Ok(PointCloud {
        points,
        normals: Some(out_normals),
        intensity: None,
        colors: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_lie_on_faces_by_area() {
        // Two unit-square-ish triangles in z = 0 (area 0.5) and one in x = 5 (area 1.5).
        let mesh = Mesh {
            vertices: vec![
                [0.0, 0.0, 0.0],
                [1.0, 0.0, 0.0],
                [0.0, 1.0, 0.0],
                [5.0, 0.0, 0.0],
                [5.0, 3.0, 0.0],
                [5.0, 0.0, 1.0],
            ],
            triangles: vec![[0, 1, 2], [3, 4, 5]],
        };
        let c = sample_surface(&mesh, 4000, 7).unwrap();
        let on_second = c.points.iter().filter(|p| p[0] == 5.0).count() as f64 / 4000.0;
        assert!((on_second - 0.75).abs() < 0.03, "{on_second}");
        for (p, n) in c.points.iter().zip(c.normals.as_ref().unwrap()) {
            if p[0] == 5.0 {
                assert_eq!(n.map(f32::abs), [1.0, 0.0, 0.0]);
            } else {
                assert!(p[2] == 0.0 && p[0] + p[1] <= 1.0 + 1e-6);
                assert_eq!(n, &[0.0, 0.0, 1.0]);
            }
        }
        assert_eq!(
            sample_surface(&mesh, 10, 7).unwrap(),
            sample_surface(&mesh, 10, 7).unwrap()
        );
        let flat = Mesh {
            vertices: vec![[0.0; 3]; 3],
            triangles: vec![[0, 1, 2]],
        };
        assert!(sample_surface(&flat, 1, 0).is_err());
    }
}
