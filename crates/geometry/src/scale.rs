//! Scale taken from the data (`first_subsampling_dl = "auto"`): the grid a cloud is voxelized
//! at, and the frame a pair is registered in, are functions of the clouds themselves, so a part
//! in millimetres, a room in metres and a lidar sweep in metres all meet the network at the
//! same size in grid cells, whatever their units.
//!
//! The grid is the voxel size at which the cloud keeps about `target` occupied voxels, never
//! finer than [`SPACING_FLOOR`] times its median point spacing. Raw nearest-neighbour spacing
//! alone is the sensor's density, not the scene's scale: it varies tenfold inside one lidar
//! sweep (3 cm median on a KITTI scan, whose 0.3 m grid still keeps 20k voxels), so a grid of
//! k x spacing gives 2k voxels on a depth frame and 20k on a sweep. Counting occupied voxels
//! measures spacing at the scale the network works at, keeps the work per cloud bounded, and
//! does not move with a translation; the spacing floor keeps sparse clouds (a 717-point
//! ModelNet sample) at their own density instead of magnifying them.
//!
//! A pair shares one unit (the geometric mean of its clouds' grids: a rigid motion needs one
//! scale), and each cloud is centred on its own centroid, so the network never sees absolute
//! positions: `x -> (x - c) / unit`.

use nalgebra::Vector3;

use crate::cloud::{Bounds, is_finite};
use crate::neighbors::median_spacing;
use crate::transform::Rigid;

/// The grid is never finer than this many median point spacings.
pub const SPACING_FLOOR: f64 = 1.5;

/// Points the spacing floor is measured on at most (evenly strided).
const SPACING_SAMPLES: usize = 20_000;

/// Occupied cells of a grid of size `v` anchored at `origin`.
fn occupied(points: &[[f32; 3]], origin: [f64; 3], v: f64) -> usize {
    let inv = 1.0 / v;
    let mut keys: Vec<[i64; 3]> = points
        .iter()
        .map(|p| std::array::from_fn(|k| ((p[k] as f64 - origin[k]) * inv).floor() as i64))
        .collect();
    keys.sort_unstable();
    keys.dedup();
    keys.len()
}

/// The voxel size at which `points` keep about `target` occupied cells (within 2 %), never
/// below [`SPACING_FLOOR`] x the median spacing; `None` for fewer than two distinct finite
/// points. A function of the cloud's shape only: scaling the cloud scales it, translating
/// the cloud leaves it.
pub fn auto_voxel(points: &[[f32; 3]], target: usize) -> Option<f64> {
    let finite: Vec<[f32; 3]> = points.iter().copied().filter(is_finite).collect();
    let bounds = Bounds::of(&finite)?;
    let (lo, diagonal) = (bounds.min, bounds.diagonal());
    if finite.len() < 2 || !(diagonal > 0.0 && diagonal.is_finite()) {
        return None;
    }
    let spacing = median_spacing(&finite, SPACING_SAMPLES).filter(|s| *s > 0.0);
    // Duplicated points give a zero median; then the floor is a tiny fraction of the extent.
    let floor = spacing.map_or(diagonal * 1e-6, |s| SPACING_FLOOR * s);
    if occupied(&finite, lo, floor) <= target {
        return Some(floor);
    }
    // Bisection in log space between the floor (too many cells) and the diagonal (a handful),
    // to a bracket 4 % wide; then the crossing is interpolated in log-log between its ends, so
    // a cell more or less at one size (float round-off: a cloud in millimetres rather than
    // metres) moves the result by a hair, not by a step of the bisection.
    let (mut fine, mut coarse) = (floor, diagonal.max(floor));
    let (mut n_fine, mut n_coarse) = (occupied(&finite, lo, fine), occupied(&finite, lo, coarse));
    while coarse / fine > 1.04 {
        let mid = (fine * coarse).sqrt();
        let n = occupied(&finite, lo, mid);
        if n > target {
            (fine, n_fine) = (mid, n);
        } else {
            (coarse, n_coarse) = (mid, n);
        }
    }
    let (lf, lc) = ((n_fine as f64).ln(), (n_coarse.max(1) as f64).ln());
    let at = if lf > lc {
        ((lf - (target as f64).ln()) / (lf - lc)).clamp(0.0, 1.0)
    } else {
        0.5
    };
    Some(fine * (coarse / fine).powf(at))
}

/// How a pair is presented to the network: each cloud centred on its own centroid, both
/// divided by one unit (input units per grid cell).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairFrame {
    pub src_centre: [f64; 3],
    pub tgt_centre: [f64; 3],
    /// Input units per model unit.
    pub unit: f64,
}

fn centroid(points: &[[f32; 3]]) -> [f64; 3] {
    let mut s = [0.0f64; 3];
    let mut n = 0usize;
    for p in points.iter().filter(|p| is_finite(p)) {
        for k in 0..3 {
            s[k] += p[k] as f64;
        }
        n += 1;
    }
    s.map(|v| v / n.max(1) as f64)
}

impl PairFrame {
    /// The frame of a pair under the automatic grid: one unit, the geometric mean of the two
    /// clouds' [`auto_voxel`], so that the level-0 grid is one unit.
    pub fn auto(src: &[[f32; 3]], tgt: &[[f32; 3]], target: usize) -> Result<PairFrame, String> {
        let grid = |c: &[[f32; 3]], which: &str| {
            auto_voxel(c, target).ok_or_else(|| format!("the {which} cloud has fewer than two distinct finite points"))
        };
        let unit = (grid(src, "source")? * grid(tgt, "target")?).sqrt();
        Ok(PairFrame::with_unit(src, tgt, unit))
    }

    /// Each cloud centred on its centroid, with a given unit.
    pub fn with_unit(src: &[[f32; 3]], tgt: &[[f32; 3]], unit: f64) -> PairFrame {
        PairFrame {
            src_centre: centroid(src),
            tgt_centre: centroid(tgt),
            unit,
        }
    }

    fn map(points: &[[f32; 3]], c: [f64; 3], unit: f64) -> Vec<[f32; 3]> {
        points
            .iter()
            .map(|p| std::array::from_fn(|k| ((p[k] as f64 - c[k]) / unit) as f32))
            .collect()
    }

    /// The source in model units.
    pub fn src(&self, points: &[[f32; 3]]) -> Vec<[f32; 3]> {
        Self::map(points, self.src_centre, self.unit)
    }

    /// The target in model units.
    pub fn tgt(&self, points: &[[f32; 3]]) -> Vec<[f32; 3]> {
        Self::map(points, self.tgt_centre, self.unit)
    }

    /// A source point in model units back in input units.
    pub fn src_to_input(&self, p: [f32; 3]) -> [f32; 3] {
        std::array::from_fn(|k| (p[k] as f64 * self.unit + self.src_centre[k]) as f32)
    }

    /// A target point in model units back in input units.
    pub fn tgt_to_input(&self, p: [f32; 3]) -> [f32; 3] {
        std::array::from_fn(|k| (p[k] as f64 * self.unit + self.tgt_centre[k]) as f32)
    }

    /// A source-to-target pose in input units, in model units: `(R, (R c_s + t - c_t) / u)`.
    pub fn to_model(&self, pose: &Rigid) -> Rigid {
        let (cs, ct) = (Vector3::from(self.src_centre), Vector3::from(self.tgt_centre));
        Rigid::new(pose.rotation, (pose.rotation * cs + pose.translation - ct) / self.unit)
    }

    /// A pose in model units, in input units: `(R, u t' + c_t - R c_s)`.
    pub fn to_input(&self, pose: &Rigid) -> Rigid {
        let (cs, ct) = (Vector3::from(self.src_centre), Vector3::from(self.tgt_centre));
        Rigid::new(pose.rotation, pose.translation * self.unit + ct - pose.rotation * cs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A wavy sheet with `n x n` points on a `step` lattice, offset by `shift`.
    fn sheet(n: usize, step: f32, shift: [f32; 3]) -> Vec<[f32; 3]> {
        (0..n * n)
            .map(|i| {
                let (x, y) = ((i % n) as f32 * step, (i / n) as f32 * step);
                [
                    x + shift[0],
                    y + shift[1],
                    0.3 * (x * 0.7).sin() * step * n as f32 / 10.0 + shift[2],
                ]
            })
            .collect()
    }

    #[test]
    fn auto_voxel_hits_its_target_and_follows_the_units() {
        let cloud = sheet(200, 0.01, [0.0; 3]);
        let v = auto_voxel(&cloud, 2000).unwrap();
        let mut lo = [f64::INFINITY; 3];
        for p in &cloud {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k] as f64);
            }
        }
        let n = occupied(&cloud, lo, v);
        assert!((1800..=2200).contains(&n), "{n} cells at {v}");
        // In millimetres and in kilometres, and moved far away: the same grid in its units.
        for s in [1e-3f32, 1e3] {
            let scaled: Vec<[f32; 3]> = cloud.iter().map(|p| p.map(|x| x * s + 5.0 * s)).collect();
            let w = auto_voxel(&scaled, 2000).unwrap();
            assert!((w / (v * s as f64) - 1.0).abs() < 1e-3, "{w} vs {}", v * s as f64);
        }
        // A cloud with fewer points than the target keeps its own density (the floor).
        let sparse = sheet(20, 0.1, [0.0; 3]);
        let f = auto_voxel(&sparse, 2000).unwrap();
        let s = median_spacing(&sparse, 1000).unwrap();
        assert!((f - SPACING_FLOOR * s).abs() < 1e-9, "{f} vs {s}");
        assert_eq!(auto_voxel(&[[1.0, 2.0, 3.0]; 5], 10), None);
        assert_eq!(auto_voxel(&[], 10), None);
    }

    /// Poses round-trip through the frame, and a pose in model units maps model points as the
    /// input pose maps input points.
    #[test]
    fn pair_frame_maps_poses_consistently() {
        let src = sheet(30, 0.05, [3.0, -1.0, 2.0]);
        let pose = Rigid::from_translation([0.4, 0.1, -2.0]).compose(&Rigid::from_euler_xyz(0.3, -0.5, 1.2));
        let tgt: Vec<[f32; 3]> = src.iter().map(|p| pose.apply_f32(p)).collect();
        let frame = PairFrame::auto(&src, &tgt, 300).unwrap();
        let m = frame.to_model(&pose);
        let back = frame.to_input(&m);
        assert!((back.translation - pose.translation).norm() < 1e-9);
        let (ms, mt) = (frame.src(&src), frame.tgt(&tgt));
        for (a, b) in ms.iter().zip(&mt) {
            let q = m.apply_f32(a);
            assert!((0..3).all(|k| (q[k] - b[k]).abs() < 1e-4), "{q:?} vs {b:?}");
        }
        assert!((frame.src_to_input(ms[7])[0] - src[7][0]).abs() < 1e-5);
    }
}
