//! KITTI Velodyne scans: raw little-endian float32 records `x y z reflectance`.

use crate::cloud::PointCloud;
use crate::error::ParseError;

pub fn parse(bytes: &[u8]) -> Result<PointCloud, ParseError> {
    if bytes.is_empty() {
        return Err(ParseError::whole(
            "empty file: expected float32 x y z reflectance records",
        ));
    }
    if !bytes.len().is_multiple_of(16) {
        return Err(ParseError::whole(format!(
            "size {} bytes is not a multiple of 16 (float32 x y z reflectance records); truncated?",
            bytes.len()
        )));
    }
    let f = |c: &[u8], k: usize| f32::from_le_bytes(c[4 * k..4 * k + 4].try_into().expect("4 bytes"));
    let recs = bytes.chunks_exact(16);
    let points = recs.clone().map(|c| [f(c, 0), f(c, 1), f(c, 2)]).collect();
    let intensity = recs.map(|c| f(c, 3)).collect();
    Ok(PointCloud {
        points,
        normals: None,
        intensity: Some(intensity),
        colors: None,
    })
}

/// The inverse of [`parse`] (reflectance 0 when the cloud has no intensity).
pub fn to_bytes(cloud: &PointCloud) -> Vec<u8> {
    let mut out = Vec::with_capacity(cloud.len() * 16);
    for (i, p) in cloud.points.iter().enumerate() {
        let r = cloud.intensity.as_ref().map_or(0.0, |v| v[i]);
        for v in [p[0], p[1], p[2], r] {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

#[cfg(test)]
mod tests {
    #[test]
    fn round_trip_and_truncation() {
        let c = crate::PointCloud {
            points: vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]],
            normals: None,
            intensity: Some(vec![0.1, 0.2]),
            colors: None,
        };
        let b = super::to_bytes(&c);
        assert_eq!(super::parse(&b).unwrap(), c);
        assert!(super::parse(&b[..20]).unwrap_err().message.contains("multiple of 16"));
        assert!(super::parse(&[]).is_err());
    }
}
