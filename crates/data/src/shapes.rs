//! Procedural CAD-like shapes for the embedded demo dataset: unions of boxes, cylinders,
//! spheres, cones and tori of random proportions and poses. Each primitive is a triangle mesh
//! plus an inside test, so surface samples hidden inside another primitive are dropped and
//! the union looks like one solid, as a CAD model's surface does.

use std::f64::consts::TAU;

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use superreg_geometry::PointCloud;
use superreg_geometry::mesh::Mesh;
use superreg_geometry::mesh::sample_surface;
use superreg_geometry::transform::Rigid;

/// Segments around each curved primitive: fine enough that facets are far below the voxel
/// sizes the models see.
const SEGMENTS: usize = 32;

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Primitive {
    /// Half extents.
    Box([f64; 3]),
    /// Radius, half height (axis z).
    Cylinder(f64, f64),
    Sphere(f64),
    /// Base radius, height (base at z = 0, apex at z = height).
    Cone(f64, f64),
    /// Major and minor radius (in the xy plane).
    Torus(f64, f64),
}

/// A primitive placed in the shape's frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Part {
    pub primitive: Primitive,
    /// Primitive frame into shape frame.
    pub pose: Rigid,
}

impl Primitive {
    /// Strictly inside (a small margin keeps a primitive's own surface outside).
    fn contains(&self, p: [f64; 3]) -> bool {
        let e = 1e-6;
        let [x, y, z] = p;
        match *self {
            Primitive::Box(h) => (0..3).all(|k| p[k].abs() < h[k] - e),
            Primitive::Cylinder(r, h) => x * x + y * y < (r - e).powi(2) && z.abs() < h - e,
            Primitive::Sphere(r) => x * x + y * y + z * z < (r - e).powi(2),
            Primitive::Cone(r, h) => z > e && z < h - e && (x * x + y * y).sqrt() < r * (1.0 - z / h) - e,
            Primitive::Torus(big, small) => {
                let q = (x * x + y * y).sqrt() - big;
                q * q + z * z < (small - e).powi(2)
            }
        }
    }

    fn mesh(&self) -> Mesh {
        let mut m = MeshBuilder::default();
        match *self {
            Primitive::Box([a, b, c]) => {
                let v = |i: usize| {
                    [
                        if i & 1 == 0 { -a } else { a },
                        if i & 2 == 0 { -b } else { b },
                        if i & 4 == 0 { -c } else { c },
                    ]
                };
                for quad in [
                    [0, 2, 3, 1],
                    [4, 5, 7, 6],
                    [0, 1, 5, 4],
                    [2, 6, 7, 3],
                    [0, 4, 6, 2],
                    [1, 3, 7, 5],
                ] {
                    m.quad(quad.map(v));
                }
            }
            Primitive::Cylinder(r, h) => m.revolve(&[[0.0, -h], [r, -h], [r, h], [0.0, h]]),
            Primitive::Cone(r, h) => m.revolve(&[[0.0, 0.0], [r, 0.0], [0.0, h]]),
            Primitive::Sphere(r) => {
                let profile: Vec<[f64; 2]> = (0..=SEGMENTS / 2)
                    .map(|i| {
                        let a = -TAU / 4.0 + TAU / 2.0 * i as f64 / (SEGMENTS / 2) as f64;
                        [r * a.cos(), r * a.sin()]
                    })
                    .collect();
                m.revolve(&profile);
            }
            Primitive::Torus(big, small) => {
                let profile: Vec<[f64; 2]> = (0..=SEGMENTS)
                    .map(|i| {
                        let a = TAU * i as f64 / SEGMENTS as f64;
                        [big + small * a.cos(), small * a.sin()]
                    })
                    .collect();
                m.revolve(&profile);
            }
        }
        m.0
    }
}

#[derive(Default)]
struct MeshBuilder(Mesh);

impl MeshBuilder {
    fn vertex(&mut self, p: [f64; 3]) -> u32 {
        self.0.vertices.push(p.map(|v| v as f32));
        (self.0.vertices.len() - 1) as u32
    }

    fn quad(&mut self, q: [[f64; 3]; 4]) {
        let i = q.map(|p| self.vertex(p));
        self.0.triangles.push([i[0], i[1], i[2]]);
        self.0.triangles.push([i[0], i[2], i[3]]);
    }

    /// Surface of revolution of a `(radius, z)` profile about the z axis.
    fn revolve(&mut self, profile: &[[f64; 2]]) {
        for s in 0..SEGMENTS {
            let (a0, a1) = (TAU * s as f64 / SEGMENTS as f64, TAU * (s + 1) as f64 / SEGMENTS as f64);
            for w in profile.windows(2) {
                let at = |p: [f64; 2], a: f64| [p[0] * a.cos(), p[0] * a.sin(), p[1]];
                self.quad([at(w[0], a0), at(w[0], a1), at(w[1], a1), at(w[1], a0)]);
            }
        }
    }
}

/// A union of primitives.
#[derive(Debug, Clone, PartialEq)]
pub struct Shape {
    pub parts: Vec<Part>,
}

impl Shape {
    /// A random shape of 2 to 4 parts, deterministic in `seed`. Parts overlap their
    /// predecessor so the union is connected.
    pub fn random(seed: u64) -> Shape {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let count = rng.random_range(2..=4);
        let mut parts: Vec<Part> = Vec::with_capacity(count);
        for k in 0..count {
            let mut s = |lo: f64, hi: f64| rng.random_range(lo..hi);
            let primitive = match (s(0.0, 5.0)) as usize {
                0 => Primitive::Box([s(0.1, 0.6), s(0.1, 0.6), s(0.05, 0.5)]),
                1 => Primitive::Cylinder(s(0.08, 0.4), s(0.1, 0.6)),
                2 => Primitive::Sphere(s(0.15, 0.45)),
                3 => Primitive::Cone(s(0.15, 0.45), s(0.3, 0.9)),
                _ => {
                    let big = s(0.2, 0.5);
                    Primitive::Torus(big, big * s(0.15, 0.45))
                }
            };
            let rotation = Rigid::from_euler_xyz(s(0.0, TAU), s(0.0, TAU), s(0.0, TAU));
            let offset = if k == 0 {
                [0.0; 3]
            } else {
                let anchor = parts[s(0.0, k as f64) as usize].pose.translation;
                [
                    anchor[0] + s(-0.35, 0.35),
                    anchor[1] + s(-0.35, 0.35),
                    anchor[2] + s(-0.35, 0.35),
                ]
            };
            parts.push(Part {
                primitive,
                pose: Rigid::from_translation(offset).compose(&rotation),
            });
        }
        Shape { parts }
    }

    /// `n` surface points with normals, uniform by area over the visible surface of the union,
    /// centred and scaled into the unit sphere (as the ModelNet release is). Each part is
    /// sampled in proportion to its area and tested against the other parts only (a faceted
    /// surface lies slightly inside its own analytic solid).
    pub fn sample(&self, n: usize, seed: u64) -> Result<PointCloud, String> {
        let meshes: Vec<Mesh> = self
            .parts
            .iter()
            .map(|part| {
                let mut m = part.primitive.mesh();
                for v in &mut m.vertices {
                    *v = part.pose.apply_f32(v);
                }
                m
            })
            .collect();
        let areas: Vec<f64> = meshes.iter().map(area).collect();
        let total: f64 = areas.iter().sum();
        let inverses: Vec<Rigid> = self.parts.iter().map(|p| p.pose.inverse()).collect();
        let hidden = |k: usize, p: &[f32; 3]| {
            (0..self.parts.len()).filter(|&o| o != k).any(|o| {
                self.parts[o]
                    .primitive
                    .contains(inverses[o].apply_f32(p).map(f64::from))
            })
        };
        let mut kept = Vec::new();
        for oversample in [4, 16, 64] {
            kept.clear();
            for (k, m) in meshes.iter().enumerate() {
                let count = ((oversample * n) as f64 * areas[k] / total).ceil() as usize;
                let c = sample_surface(m, count, seed.wrapping_add(k as u64)).map_err(|e| e.to_string())?;
                let normals = c.normals.expect("sampled with normals");
                kept.extend(c.points.into_iter().zip(normals).filter(|(p, _)| !hidden(k, p)));
            }
            if kept.len() >= n {
                break;
            }
        }
        if kept.len() < n {
            return Err(format!("the shape's visible surface is too small to sample {n} points"));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        kept.shuffle(&mut rng);
        kept.truncate(n);
        let (mut points, normals): (Vec<_>, Vec<_>) = kept.into_iter().unzip();
        normalise_unit_sphere(&mut points);
        Ok(PointCloud {
            points,
            normals: Some(normals),
            intensity: None,
            colors: None,
        })
    }
}

fn area(m: &Mesh) -> f64 {
    m.triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| m.vertices[i as usize].map(f64::from));
            let (u, v) = (
                [b[0] - a[0], b[1] - a[1], b[2] - a[2]],
                [c[0] - a[0], c[1] - a[1], c[2] - a[2]],
            );
            let x = [
                u[1] * v[2] - u[2] * v[1],
                u[2] * v[0] - u[0] * v[2],
                u[0] * v[1] - u[1] * v[0],
            ];
            0.5 * (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt()
        })
        .sum()
}

/// Centres on the centroid and scales the farthest point to radius 1.
fn normalise_unit_sphere(points: &mut [[f32; 3]]) {
    let n = points.len() as f64;
    let c: [f64; 3] = std::array::from_fn(|k| points.iter().map(|p| p[k] as f64).sum::<f64>() / n);
    let r = points
        .iter()
        .map(|p| (0..3).map(|k| (p[k] as f64 - c[k]).powi(2)).sum::<f64>().sqrt())
        .fold(0.0, f64::max)
        .max(1e-12);
    for p in points {
        *p = std::array::from_fn(|k| ((p[k] as f64 - c[k]) / r) as f32);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn primitives_are_closed_and_their_surface_is_not_inside() {
        let prims = [
            Primitive::Box([0.3, 0.2, 0.1]),
            Primitive::Cylinder(0.2, 0.3),
            Primitive::Sphere(0.3),
            Primitive::Cone(0.3, 0.5),
            Primitive::Torus(0.4, 0.1),
        ];
        for p in prims {
            let m = p.mesh();
            for v in &m.vertices {
                assert!(!p.contains(v.map(f64::from)), "{p:?} vertex {v:?} inside");
            }
            // A point just inside the surface of each is inside.
            let probe = match p {
                Primitive::Torus(big, _) => [big, 0.0, 0.0],
                Primitive::Cone(_, h) => [0.0, 0.0, h / 3.0],
                _ => [0.0; 3],
            };
            assert!(p.contains(probe), "{p:?}");
        }
    }

    #[test]
    fn shapes_are_deterministic_unit_sphere_unions_without_hidden_points() {
        let a = Shape::random(5);
        assert_eq!(a, Shape::random(5));
        assert_ne!(a, Shape::random(6));
        let c = a.sample(2048, 1).unwrap();
        assert_eq!(c, a.sample(2048, 1).unwrap());
        assert_eq!(c.points.len(), 2048);
        let r = c
            .points
            .iter()
            .map(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt())
            .fold(0.0, f32::max);
        assert!((r - 1.0).abs() < 1e-5, "{r}");
        for n in c.normals.as_ref().unwrap() {
            assert!(((n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt() - 1.0).abs() < 1e-4);
        }
        // Two overlapping spheres: no sample lies inside either sphere.
        let two = Shape {
            parts: vec![
                Part {
                    primitive: Primitive::Sphere(0.5),
                    pose: Rigid::identity(),
                },
                Part {
                    primitive: Primitive::Sphere(0.5),
                    pose: Rigid::from_translation([0.5, 0.0, 0.0]),
                },
            ],
        };
        let pts = two.sample(3000, 2).unwrap().points;
        // Undo the normalisation: the union spans x in [-0.5, 1.0], centroid at 0.25.
        let spread =
            pts.iter().map(|p| p[0]).fold(f32::MIN, f32::max) - pts.iter().map(|p| p[0]).fold(f32::MAX, f32::min);
        let scale = 1.5 / spread;
        for p in &pts {
            let q = [p[0] * scale + 0.25, p[1] * scale, p[2] * scale];
            let d0 = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt();
            let d1 = ((q[0] - 0.5).powi(2) + q[1] * q[1] + q[2] * q[2]).sqrt();
            assert!(d0 > 0.49 && d1 > 0.49, "{q:?} hidden ({d0}, {d1})");
        }
    }
}
