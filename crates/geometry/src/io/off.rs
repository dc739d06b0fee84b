//! OFF meshes (ModelNet). Polygons are triangulated as fans. Tolerates the header glued to
//! the counts (`OFF490 518 0`), as some ModelNet files have it.
//!
//! Read as a point cloud, a mesh is a sample of its surface, not its vertices: a CAD model's
//! vertices crowd at its edges and corners and leave its faces empty, which is nothing like
//! what a scanner sees of the object.

use super::bytes::{count, number, utf8};
use crate::cloud::PointCloud;
use crate::error::ParseError;
use crate::mesh::{Mesh, sample_surface};

/// Points sampled, area-weighted, on the surface of a mesh read as a point cloud: dense enough
/// that the automatic grid, not the sample, sets the detail of any mesh.
pub const MESH_SAMPLES: usize = 100_000;
/// Seed of that sample when nothing else chooses one, so a file always reads the same.
pub const MESH_SEED: u64 = 0;

pub fn parse(bytes: &[u8]) -> Result<Mesh, ParseError> {
    let text = utf8(bytes)?;
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.split('#').next().unwrap_or("").trim()))
        .filter(|(_, l)| !l.is_empty());
    let (ln, first) = lines
        .next()
        .ok_or_else(|| ParseError::whole("empty file: expected an OFF header"))?;
    let rest = first
        .strip_prefix("OFF")
        .ok_or_else(|| ParseError::line(ln, "not an OFF file: the first line must start with `OFF`"))?
        .trim();
    let (cln, counts_line) = if rest.is_empty() {
        lines
            .next()
            .ok_or_else(|| ParseError::line(ln, "the file ends before the vertex/face counts"))?
    } else {
        (ln, rest)
    };
    let counts: Vec<&str> = counts_line.split_whitespace().collect();
    if counts.len() < 2 {
        return Err(ParseError::line(cln, "expected `vertices faces edges` counts"));
    }
    let nv = count(counts[0], cln, "vertex count")?;
    let nf = count(counts[1], cln, "face count")?;
    // Each vertex line holds at least 6 bytes ("0 0 0\n"); bound lying headers.
    if nv > text.len() / 6 + 1 || nf > text.len() / 6 + 1 {
        return Err(ParseError::line(
            cln,
            format!("{nv} vertices and {nf} faces cannot fit in {} bytes", text.len()),
        ));
    }
    let mut vertices = Vec::with_capacity(nv);
    for k in 0..nv {
        let (l, line) = lines.next().ok_or_else(|| {
            ParseError::line(
                text.lines().count(),
                format!("the file ends after {k} of {nv} vertices"),
            )
        })?;
        let t: Vec<&str> = line.split_whitespace().collect();
        if t.len() < 3 {
            return Err(ParseError::line(
                l,
                format!("a vertex needs 3 coordinates, found {}", t.len()),
            ));
        }
        vertices.push([
            number(t[0], l, "x")? as f32,
            number(t[1], l, "y")? as f32,
            number(t[2], l, "z")? as f32,
        ]);
    }
    let mut triangles = Vec::with_capacity(nf);
    for k in 0..nf {
        let (l, line) = lines
            .next()
            .ok_or_else(|| ParseError::line(text.lines().count(), format!("the file ends after {k} of {nf} faces")))?;
        let t: Vec<&str> = line.split_whitespace().collect();
        let n = count(t.first().copied().unwrap_or(""), l, "face size")?;
        if n < 3 || t.len() <= n {
            return Err(ParseError::line(
                l,
                format!("a face of {n} vertices needs {n} indices (at least 3)"),
            ));
        }
        let idx = (1..=n)
            .map(|i| {
                let v = count(t[i], l, "vertex index")?;
                if v >= nv {
                    return Err(ParseError::line(
                        l,
                        format!("vertex index {v} out of range (the mesh has {nv})"),
                    ));
                }
                Ok(v as u32)
            })
            .collect::<Result<Vec<u32>, _>>()?;
        for i in 1..n - 1 {
            triangles.push([idx[0], idx[i], idx[i + 1]]);
        }
    }
    Ok(Mesh { vertices, triangles })
}

/// The mesh as a point cloud: [`MESH_SAMPLES`] points on its surface, each with its face's unit
/// normal, drawn with `seed`. A mesh without faces (a point set stored as OFF) is its vertices.
pub fn to_cloud(mesh: &Mesh, seed: u64) -> Result<PointCloud, ParseError> {
    if mesh.triangles.is_empty() {
        return Ok(PointCloud::from_points(mesh.vertices.clone()));
    }
    sample_surface(mesh, MESH_SAMPLES, seed).map_err(|e| ParseError::whole(e.to_string()))
}

/// Parses an OFF file as a point cloud (see [`to_cloud`]), with [`MESH_SEED`].
pub fn parse_cloud(bytes: &[u8]) -> Result<PointCloud, ParseError> {
    to_cloud(&parse(bytes)?, MESH_SEED)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_mesh_reads_as_a_surface_sample_and_a_point_set_as_its_vertices() {
        let quad = b"OFF\n4 1 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n";
        let c = parse_cloud(quad).unwrap();
        assert_eq!(c.len(), MESH_SAMPLES);
        let normals = c.normals.as_ref().unwrap();
        assert_eq!(normals.len(), MESH_SAMPLES);
        assert!(
            normals
                .iter()
                .all(|n| n.iter().all(|v| v.is_finite()) && n[2].abs() == 1.0)
        );
        assert!(c.points.iter().all(|p| p[2] == 0.0 && (0.0..=1.0).contains(&p[0])));
        let spacing = crate::neighbors::median_spacing(&c.points, 1000).unwrap();
        assert!(spacing > 0.0 && spacing < 0.01, "{spacing}");
        assert_eq!(parse_cloud(quad).unwrap(), c);
        let points = parse_cloud(b"OFF\n2 0 0\n0 0 0\n1 2 3\n").unwrap();
        assert_eq!(points, PointCloud::from_points(vec![[0.0; 3], [1.0, 2.0, 3.0]]));
        let flat = parse_cloud(b"OFF\n3 1 0\n0 0 0\n1 0 0\n2 0 0\n3 0 1 2\n").unwrap_err();
        assert!(flat.message.contains("positive finite area"), "{flat}");
    }

    #[test]
    fn glued_header_and_quads() {
        let m = parse(b"OFF4 1 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n").unwrap();
        assert_eq!(m.vertices.len(), 4);
        assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3]]);
        let m2 = parse(b"OFF\n# c\n4 1 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n").unwrap();
        assert_eq!(m, m2);
    }

    #[test]
    fn bad_meshes() {
        assert!(
            parse(b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 5\n")
                .unwrap_err()
                .message
                .contains("out of range")
        );
        assert!(
            parse(b"OFF\n3 1 0\n0 0 0\n1 0 0\n")
                .unwrap_err()
                .message
                .contains("ends after 2 of 3")
        );
        assert!(parse(b"OFF\n99999999 1 0\n").is_err());
        assert!(parse(b"PLY\n").is_err());
        assert!(parse(b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n2 0 1\n").is_err());
    }

    /// A face size at the integer limit (`n + 1` wrapped and indexed past the line) is refused
    /// by its line.
    #[test]
    fn a_face_size_at_the_integer_limit_is_refused() {
        let e = parse(b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n18446744073709551615 0 1 2\n").unwrap_err();
        assert!(e.message.contains("needs 18446744073709551615 indices"), "{e}");
        assert!(e.to_string().contains("line 6"), "{e}");
    }
}
