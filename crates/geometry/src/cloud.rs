//! The point cloud type shared by every layer.

use crate::transform::Rigid;

/// Positions (f32, metres or model units) with optional per-point normals, intensity and
/// colours. Every attribute present has one entry per point.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PointCloud {
    pub points: Vec<[f32; 3]>,
    pub normals: Option<Vec<[f32; 3]>>,
    pub intensity: Option<Vec<f32>>,
    /// 8-bit RGB, as scanners and PLY / PCD files carry it; kept so outputs keep the input's look.
    pub colors: Option<Vec<[u8; 3]>>,
}

/// Axis-aligned bounds of the finite points of a cloud.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bounds {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

impl Bounds {
    /// Bounds of the finite points of `points`; `None` when there are none.
    pub fn of(points: &[[f32; 3]]) -> Option<Bounds> {
        let mut min = [f64::INFINITY; 3];
        let mut max = [f64::NEG_INFINITY; 3];
        let mut any = false;
        for p in points.iter().filter(|p| is_finite(p)) {
            any = true;
            for k in 0..3 {
                min[k] = min[k].min(p[k] as f64);
                max[k] = max[k].max(p[k] as f64);
            }
        }
        any.then_some(Bounds { min, max })
    }

    /// The middle of the box.
    pub fn centre(&self) -> [f64; 3] {
        std::array::from_fn(|k| 0.5 * (self.min[k] + self.max[k]))
    }

    pub fn extent(&self) -> [f64; 3] {
        [
            self.max[0] - self.min[0],
            self.max[1] - self.min[1],
            self.max[2] - self.min[2],
        ]
    }
    pub fn diagonal(&self) -> f64 {
        let e = self.extent();
        (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt()
    }
}

pub fn is_finite(p: &[f32; 3]) -> bool {
    p.iter().all(|v| v.is_finite())
}

impl PointCloud {
    pub fn from_points(points: Vec<[f32; 3]>) -> Self {
        Self {
            points,
            ..Self::default()
        }
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Number of points with a NaN or infinite coordinate.
    pub fn non_finite(&self) -> usize {
        self.points.iter().filter(|p| !is_finite(p)).count()
    }

    /// Bounds of the finite points; `None` when there are none.
    pub fn bounds(&self) -> Option<Bounds> {
        Bounds::of(&self.points)
    }

    /// Mean of the finite points (accumulated in f64).
    pub fn centroid(&self) -> Option<[f64; 3]> {
        let mut sum = [0.0f64; 3];
        let mut n = 0usize;
        for p in self.points.iter().filter(|p| is_finite(p)) {
            for k in 0..3 {
                sum[k] += p[k] as f64;
            }
            n += 1;
        }
        (n > 0).then(|| sum.map(|s| s / n as f64))
    }

    /// The cloud restricted to the given indices (attributes follow).
    pub fn select(&self, indices: &[usize]) -> PointCloud {
        PointCloud {
            points: indices.iter().map(|&i| self.points[i]).collect(),
            normals: self.normals.as_ref().map(|n| indices.iter().map(|&i| n[i]).collect()),
            intensity: self.intensity.as_ref().map(|v| indices.iter().map(|&i| v[i]).collect()),
            colors: self.colors.as_ref().map(|c| indices.iter().map(|&i| c[i]).collect()),
        }
    }

    /// Drops points with non-finite coordinates, keeping attributes aligned.
    pub fn finite_only(&self) -> PointCloud {
        let keep: Vec<usize> = (0..self.len()).filter(|&i| is_finite(&self.points[i])).collect();
        if keep.len() == self.len() {
            self.clone()
        } else {
            self.select(&keep)
        }
    }

    /// Applies a rigid transform to positions (and rotates normals).
    pub fn transformed(&self, pose: &Rigid) -> PointCloud {
        PointCloud {
            points: self.points.iter().map(|p| pose.apply_f32(p)).collect(),
            normals: self
                .normals
                .as_ref()
                .map(|n| n.iter().map(|v| pose.rotate_f32(v)).collect()),
            intensity: self.intensity.clone(),
            colors: self.colors.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounds_centroid_ignore_non_finite() {
        let c = PointCloud::from_points(vec![[0.0, 0.0, 0.0], [2.0, 4.0, 6.0], [f32::NAN, 0.0, 0.0]]);
        assert_eq!(c.non_finite(), 1);
        let b = c.bounds().unwrap();
        assert_eq!(b.extent(), [2.0, 4.0, 6.0]);
        assert_eq!(c.centroid().unwrap(), [1.0, 2.0, 3.0]);
        assert_eq!(c.finite_only().len(), 2);
        assert!(PointCloud::default().bounds().is_none());
    }

    #[test]
    fn attributes_follow_select_finite_and_transform() {
        let c = PointCloud {
            points: vec![[0.0, 0.0, 0.0], [f32::NAN, 0.0, 0.0], [1.0, 2.0, 3.0]],
            normals: Some(vec![[1.0, 0.0, 0.0]; 3]),
            intensity: Some(vec![0.5, 1.0, 2.0]),
            colors: Some(vec![[1, 2, 3], [4, 5, 6], [7, 8, 9]]),
        };
        let f = c.finite_only();
        assert_eq!(f.colors, Some(vec![[1, 2, 3], [7, 8, 9]]));
        assert_eq!(f.intensity, Some(vec![0.5, 2.0]));
        assert_eq!(c.select(&[2]).colors, Some(vec![[7, 8, 9]]));
        let moved = f.transformed(&Rigid::identity());
        assert_eq!(moved.colors, f.colors);
        assert_eq!(moved.normals.map(|n| n.len()), Some(2));
    }
}
