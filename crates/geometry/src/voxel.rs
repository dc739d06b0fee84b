//! Voxel-grid subsampling: every occupied `floor(p / dl)` voxel becomes the barycentre of its
//! points. Output is ordered by voxel coordinate (x, then y, then z), so it does not depend on
//! the order of the input points.

use rayon::prelude::*;

use crate::cloud::{PointCloud, is_finite};

/// For each output voxel, the input indices it averages (a CSR layout).
#[derive(Debug, Clone, PartialEq)]
pub struct VoxelGroups {
    /// Input indices, grouped by voxel.
    pub members: Vec<u32>,
    /// `offsets[v]..offsets[v + 1]` indexes `members` for voxel `v`.
    pub offsets: Vec<u32>,
}

impl VoxelGroups {
    pub fn len(&self) -> usize {
        self.offsets.len().saturating_sub(1)
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn group(&self, v: usize) -> &[u32] {
        &self.members[self.offsets[v] as usize..self.offsets[v + 1] as usize]
    }
}

fn voxel_key(p: &[f32; 3], inv: f64) -> [i64; 3] {
    p.map(|v| (v as f64 * inv).floor() as i64)
}

/// Groups the finite points by voxel; non-finite points are dropped.
///
/// # Panics
/// Never for finite inputs; `dl` must be positive and finite (checked by callers that read it
/// from a config, see [`check_voxel_size`]).
pub fn voxel_groups(points: &[[f32; 3]], dl: f32) -> VoxelGroups {
    let inv = 1.0 / dl as f64;
    let keyed: Vec<([i64; 3], u32)> = points
        .par_iter()
        .enumerate()
        .filter(|(_, p)| is_finite(p))
        .map(|(i, p)| (voxel_key(p, inv), i as u32))
        .collect();
    let (lo, hi) = keyed.iter().fold(([i64::MAX; 3], [i64::MIN; 3]), |(lo, hi), (k, _)| {
        (
            std::array::from_fn(|a| lo[a].min(k[a])),
            std::array::from_fn(|a| hi[a].max(k[a])),
        )
    });
    // Sorting by (key, index) keeps the summation order inside a voxel fixed. When every
    // axis spans fewer than 2^21 voxels the key packs into one u64 with the same order,
    // which sorts several times faster.
    if (0..3).all(|a| hi[a].saturating_sub(lo[a]) < 1 << 21) {
        let mut packed: Vec<(u64, u32)> = keyed
            .iter()
            .map(|(k, i)| {
                let o = |a: usize| (k[a] - lo[a]) as u64;
                ((o(0) << 42) | (o(1) << 21) | o(2), *i)
            })
            .collect();
        packed.par_sort_unstable();
        group_sorted(&packed)
    } else {
        let mut keyed = keyed;
        keyed.par_sort_unstable();
        group_sorted(&keyed)
    }
}

/// Runs of equal keys in a sorted `(key, index)` list become the groups.
fn group_sorted<K: PartialEq>(sorted: &[(K, u32)]) -> VoxelGroups {
    let mut offsets = Vec::with_capacity(sorted.len() / 4 + 2);
    offsets.push(0u32);
    for i in 1..sorted.len() {
        if sorted[i].0 != sorted[i - 1].0 {
            offsets.push(i as u32);
        }
    }
    if !sorted.is_empty() {
        offsets.push(sorted.len() as u32);
    }
    VoxelGroups {
        members: sorted.iter().map(|(_, i)| *i).collect(),
        offsets,
    }
}

/// A voxel size is usable when it is positive and finite.
/// The grid of pyramid level `level` when level 0's is `first`: doubled at each level (KPConv's
/// rule, and the one place it is written: the pyramid, the backbone's kernel radii and the
/// config's defaults all call this).
pub fn level_grid(first: f64, level: usize) -> f64 {
    first * 2f64.powi(level as i32)
}

pub fn check_voxel_size(dl: f32) -> Result<(), String> {
    if dl.is_finite() && dl > 0.0 {
        Ok(())
    } else {
        Err(format!("voxel size must be a positive number, got {dl}"))
    }
}

/// Barycentres of the occupied voxels.
pub fn voxel_subsample(points: &[[f32; 3]], dl: f32) -> Vec<[f32; 3]> {
    let groups = voxel_groups(points, dl);
    mean_per_group(points, &groups)
}

/// Mean of `values` over each group, accumulated in f64.
pub fn mean_per_group(values: &[[f32; 3]], groups: &VoxelGroups) -> Vec<[f32; 3]> {
    (0..groups.len())
        .into_par_iter()
        .map(|v| {
            let g = groups.group(v);
            let mut s = [0.0f64; 3];
            for &i in g {
                let p = values[i as usize];
                for k in 0..3 {
                    s[k] += p[k] as f64;
                }
            }
            s.map(|x| (x / g.len() as f64) as f32)
        })
        .collect()
}

/// Voxel subsampling of a whole cloud: normals are averaged and renormalised, intensity and
/// colours averaged (colours rounded to the nearest 8-bit value).
pub fn voxel_subsample_cloud(cloud: &PointCloud, dl: f32) -> PointCloud {
    let groups = voxel_groups(&cloud.points, dl);
    let normals = cloud.normals.as_ref().map(|n| {
        mean_per_group(n, &groups)
            .into_iter()
            .map(|v| {
                let len = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                if len > 0.0 { v.map(|x| x / len) } else { v }
            })
            .collect()
    });
    let intensity = cloud.intensity.as_ref().map(|vals| {
        (0..groups.len())
            .map(|v| {
                let g = groups.group(v);
                let s: f64 = g.iter().map(|&i| vals[i as usize] as f64).sum();
                (s / g.len() as f64) as f32
            })
            .collect()
    });
    let colors = cloud.colors.as_ref().map(|c| {
        let wide: Vec<[f32; 3]> = c.iter().map(|v| v.map(f32::from)).collect();
        mean_per_group(&wide, &groups)
            .into_iter()
            .map(|m| m.map(|x| x.round().clamp(0.0, 255.0) as u8))
            .collect()
    });
    PointCloud {
        points: mean_per_group(&cloud.points, &groups),
        normals,
        intensity,
        colors,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn barycentres_by_voxel() {
        let pts = vec![
            [0.1, 0.1, 0.1],
            [0.3, 0.3, 0.3],
            [1.5, 0.2, 0.2],
            [-0.2, 0.0, 0.0],
            [f32::NAN, 0.0, 0.0],
        ];
        let out = voxel_subsample(&pts, 1.0);
        // Voxels (-1,0,0), (0,0,0), (1,0,0) in that order.
        assert_eq!(out.len(), 3);
        assert_eq!(out[0], [-0.2, 0.0, 0.0]);
        assert!((out[1][0] - 0.2).abs() < 1e-7);
        assert_eq!(out[2], [1.5, 0.2, 0.2]);
    }

    #[test]
    fn order_independent_of_input_order() {
        let pts: Vec<[f32; 3]> = (0..500)
            .map(|i| {
                let f = i as f32;
                [(f * 0.37).sin() * 3.0, (f * 0.11).cos() * 2.0, (f * 0.07).sin()]
            })
            .collect();
        let mut rev = pts.clone();
        rev.reverse();
        let a = voxel_subsample(&pts, 0.25);
        let b = voxel_subsample(&rev, 0.25);
        assert_eq!(a.len(), b.len());
        for (p, q) in a.iter().zip(&b) {
            for k in 0..3 {
                assert!((p[k] - q[k]).abs() < 1e-6);
            }
        }
        // Every output voxel holds one barycentre, so no two outputs share a voxel.
        let keys: std::collections::HashSet<_> = a.iter().map(|p| voxel_key(p, 4.0)).collect();
        assert_eq!(keys.len(), a.len());
    }

    #[test]
    fn packed_and_wide_keys_agree() {
        // Spanning more than 2^21 voxels takes the wide-key path; the order is the same.
        let pts = [[0.1, 0.0, 0.0], [3.0e5, 0.0, 0.0], [0.25, 0.0, 0.0], [-1.0, 5.0, 0.0]];
        let wide = voxel_subsample(&pts, 0.1);
        let narrow = voxel_subsample(&[pts[0], pts[2], pts[3]], 0.1);
        assert_eq!(wide.len(), 4);
        assert_eq!(&wide[..3], &narrow[..]);
        assert_eq!(wide[0], [-1.0, 5.0, 0.0]);
        assert_eq!(wide[3], [3.0e5, 0.0, 0.0]);
    }

    #[test]
    fn cloud_attributes_follow() {
        let c = PointCloud {
            points: vec![[0.1, 0.0, 0.0], [0.2, 0.0, 0.0]],
            normals: Some(vec![[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
            intensity: Some(vec![1.0, 3.0]),
            colors: Some(vec![[10, 0, 255], [21, 0, 255]]),
        };
        let v = voxel_subsample_cloud(&c, 1.0);
        assert_eq!(v.colors, Some(vec![[16, 0, 255]]));
        assert_eq!(v.len(), 1);
        let n = v.normals.unwrap()[0];
        assert!((n[0] - std::f32::consts::FRAC_1_SQRT_2).abs() < 1e-6);
        assert_eq!(v.intensity.unwrap()[0], 2.0);
        assert!(check_voxel_size(0.0).is_err());
    }
}
