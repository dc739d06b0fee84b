//! KITTI odometry (method-notes §3): `dataset/sequences/NN/velodyne/NNNNNN.bin` scans,
//! `dataset/poses/NN.txt` camera poses and the optional `calib.txt`; the FCGF / Predator pair
//! rule (10 m apart), the 0-5 / 6-7 / 8-10 splits, and ground truth refined by point-to-point
//! ICP on the scans, cached as `icp/<drive>_<t0>_<t1>.npy` (Predator's layout, so its shipped
//! cache files are used as they are).

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Vector3};
use superreg_geometry::icp::{IcpConfig, icp_point_to_point};
use superreg_geometry::io::atomic::write_atomic;
use superreg_geometry::io::npy::{self, Dtype};
use superreg_geometry::io::{kitti, read_bytes};
use superreg_geometry::voxel::voxel_subsample;
use superreg_geometry::{Error, ParseError, Rigid};

use crate::augment::{Augment, Working};
use crate::sample::{PairDataset, PairSample, item};

/// Drives of each split.
pub const TRAIN_DRIVES: [usize; 6] = [0, 1, 2, 3, 4, 5];
pub const VAL_DRIVES: [usize; 2] = [6, 7];
pub const TEST_DRIVES: [usize; 3] = [8, 9, 10];
/// The test pair every published list leaves out (drive 8, frames 15 and 58).
pub const BAD_TEST_PAIR: (usize, usize, usize) = (8, 15, 58);

/// Minimum camera displacement of a pair and the look-ahead window of the pair rule.
pub const PAIR_DISTANCE: f64 = 10.0;
pub const PAIR_WINDOW: usize = 100;
/// ICP refinement of the ground truth: on 5 cm voxel centres of both scans, 0.2 m
/// correspondence distance, 200 iterations (the values of the reference preprocessing).
pub const ICP_VOXEL: f32 = 0.05;

/// The standard velodyne-to-camera calibration (KITTI raw 2011_09_26), used by the reference
/// loaders for every drive and here when a sequence has no `calib.txt`.
pub fn standard_velo_to_cam() -> Rigid {
    Rigid::new(
        Matrix3::new(
            7.533745e-03,
            -9.999714e-01,
            -6.166020e-04,
            1.480249e-02,
            7.280733e-04,
            -9.998902e-01,
            9.998621e-01,
            7.523790e-03,
            1.480755e-02,
        ),
        Vector3::new(-4.069766e-03, -7.631618e-02, -2.717806e-01),
    )
}

fn rigid_3x4(v: &[f64]) -> Rigid {
    Rigid::new(
        Matrix3::from_row_slice(&[v[0], v[1], v[2], v[4], v[5], v[6], v[8], v[9], v[10]]),
        Vector3::new(v[3], v[7], v[11]),
    )
}

fn numbers(line: &str, ln: usize) -> Result<Vec<f64>, ParseError> {
    line.split_whitespace()
        .map(|t| {
            t.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| ParseError::line(ln, format!("`{t}` is not a finite number")))
        })
        .collect()
}

/// Parses `poses/NN.txt`: one camera-to-world pose per line, 12 numbers of a row-major 3x4.
pub fn parse_poses(text: &str) -> Result<Vec<Rigid>, ParseError> {
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            let v = numbers(l, i + 1)?;
            if v.len() != 12 {
                return Err(ParseError::line(
                    i + 1,
                    format!("{} numbers, expected the 12 of a 3x4 pose", v.len()),
                ));
            }
            Ok(rigid_3x4(&v))
        })
        .collect()
}

/// The `Tr:` (velodyne to camera 0) line of an odometry `calib.txt`.
pub fn parse_calib(text: &str) -> Result<Rigid, ParseError> {
    for (i, l) in text.lines().enumerate() {
        if let Some(rest) = l.trim().strip_prefix("Tr:") {
            let v = numbers(rest, i + 1)?;
            if v.len() != 12 {
                return Err(ParseError::line(
                    i + 1,
                    format!("Tr has {} numbers, expected 12", v.len()),
                ));
            }
            return Ok(rigid_3x4(&v));
        }
    }
    Err(ParseError::whole("no `Tr:` line (velodyne to camera 0)"))
}

fn text(path: &Path) -> Result<String, Error> {
    String::from_utf8(read_bytes(path)?).map_err(|_| ParseError::whole("not UTF-8 text").in_file(path))
}

/// The pair rule: from frame `t`, the partner is the frame before the first one within the
/// next [`PAIR_WINDOW`] frames whose camera lies more than [`PAIR_DISTANCE`] away; the search
/// goes on from the partner's successor, or from `t + 1` when no frame is far enough. (A frame
/// more than 10 m from its own successor would pair with itself; such pairs are dropped.)
pub fn pair_rule(positions: &[[f64; 3]]) -> Vec<(usize, usize)> {
    let dist = |a: &[f64; 3], b: &[f64; 3]| (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt();
    let mut out = Vec::new();
    let mut t = 0;
    while t < positions.len() {
        let end = (t + PAIR_WINDOW).min(positions.len());
        match (t..end).find(|&k| dist(&positions[t], &positions[k]) > PAIR_DISTANCE) {
            None => t += 1,
            Some(k) => {
                if k - 1 > t {
                    out.push((t, k - 1));
                }
                t = k;
            }
        }
    }
    out
}

/// One pair: scan `t0` (source) into scan `t1` (target) of `drive`.
#[derive(Debug, Clone, PartialEq)]
pub struct KittiPair {
    pub drive: usize,
    pub t0: usize,
    pub t1: usize,
    /// The odometry pose of `t0` into `t1` in velodyne coordinates (before ICP).
    pub odometry: Rigid,
}

/// The dataset root's drive folders.
fn scan_path(root: &Path, drive: usize, t: usize) -> PathBuf {
    root.join(format!("dataset/sequences/{drive:02}/velodyne/{t:06}.bin"))
}

/// The pairs of `drives` under `root` (the folder holding `dataset/`), with the bad test pair
/// removed. Frames are the poses whose scans exist, up to the first missing scan.
pub fn list_pairs(root: &Path, drives: &[usize]) -> Result<Vec<KittiPair>, Error> {
    let mut out = Vec::new();
    for &drive in drives {
        let poses_path = root.join(format!("dataset/poses/{drive:02}.txt"));
        let poses = parse_poses(&text(&poses_path)?).map_err(|e| e.in_file(&poses_path))?;
        let calib_path = root.join(format!("dataset/sequences/{drive:02}/calib.txt"));
        let velo_to_cam = if calib_path.is_file() {
            parse_calib(&text(&calib_path)?).map_err(|e| e.in_file(&calib_path))?
        } else {
            standard_velo_to_cam()
        };
        let frames = (0..poses.len())
            .take_while(|&t| scan_path(root, drive, t).is_file())
            .count();
        if frames == 0 {
            return Err(Error::Invalid(format!(
                "{}: no scans (expected {})",
                root.display(),
                scan_path(root, drive, 0).display()
            )));
        }
        let positions: Vec<[f64; 3]> = poses[..frames].iter().map(|p| p.translation.into()).collect();
        for (t0, t1) in pair_rule(&positions) {
            if (drive, t0, t1) == BAD_TEST_PAIR {
                continue;
            }
            // velodyne t0 -> camera t0 -> world -> camera t1 -> velodyne t1.
            let odometry = velo_to_cam
                .inverse()
                .compose(&poses[t1].inverse())
                .compose(&poses[t0])
                .compose(&velo_to_cam);
            out.push(KittiPair {
                drive,
                t0,
                t1,
                odometry,
            });
        }
    }
    Ok(out)
}

/// A KITTI split: raw scans, ICP-refined ground truth, the config's augmentations.
#[derive(Debug, Clone)]
pub struct KittiDataset {
    pub root: PathBuf,
    pub pairs: Vec<KittiPair>,
    pub steps: Vec<Augment>,
    /// Where refined poses are cached (`<root>/icp` by default).
    pub icp_cache: PathBuf,
}

impl KittiDataset {
    fn scan(&self, drive: usize, t: usize) -> Result<Vec<[f32; 3]>, String> {
        let path = scan_path(&self.root, drive, t);
        let bytes = read_bytes(&path).map_err(|e| e.to_string())?;
        Ok(kitti::parse(&bytes).map_err(|e| e.in_file(&path).to_string())?.points)
    }

    /// The ICP-refined pose of pair `p` from the cache, computing and caching it when absent.
    pub fn refined_pose(&self, p: &KittiPair, src: &[[f32; 3]], tgt: &[[f32; 3]]) -> Result<Rigid, String> {
        let path = self.icp_cache.join(format!("{}_{}_{}.npy", p.drive, p.t0, p.t1));
        if let Ok(bytes) = std::fs::read(&path) {
            match npy::parse_array(&bytes) {
                Ok(a) if a.shape == [4, 4] => {
                    let rows: [[f64; 4]; 4] = std::array::from_fn(|r| std::array::from_fn(|c| a.data[r * 4 + c]));
                    return Ok(Rigid::from_rows4(&rows));
                }
                _ => tracing::warn!("{}: not a 4x4 pose, refining again", path.display()),
            }
        }
        let cfg = IcpConfig {
            max_correspondence_distance: 0.2,
            max_iterations: 200,
            ..IcpConfig::default()
        };
        let (s, t) = (voxel_subsample(src, ICP_VOXEL), voxel_subsample(tgt, ICP_VOXEL));
        let pose = icp_point_to_point(&s, &t, p.odometry, &cfg).pose;
        let data: Vec<f64> = pose.to_rows4().iter().flatten().copied().collect();
        write_atomic(&path, &npy::to_bytes(&[4, 4], &data, Dtype::F64)).map_err(|e| e.to_string())?;
        Ok(pose)
    }
}

impl PairDataset for KittiDataset {
    fn len(&self) -> usize {
        self.pairs.len()
    }

    fn get(&self, index: usize, seed: u64) -> Result<PairSample, String> {
        let p = item(&self.pairs, index, "KITTI")?;
        let (src, tgt) = (self.scan(p.drive, p.t0)?, self.scan(p.drive, p.t1)?);
        let pose = self.refined_pose(p, &src, &tgt)?;
        let sample = PairSample {
            src,
            tgt,
            pose,
            src_overlap: None,
            tgt_overlap: None,
            raw: None,
        };
        Ok(Working::from_sample(sample).run(&self.steps, seed).into_sample(None))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(speeds: &[f64]) -> Vec<[f64; 3]> {
        let mut z = 0.0;
        let mut out = vec![[0.0, 0.0, 0.0]];
        for s in speeds {
            z += s;
            out.push([0.0, 0.0, z]);
        }
        out
    }

    #[test]
    fn pair_rule_follows_the_reference_walk() {
        // 1 m per frame: frame 11 is the first more than 10 m from 0, so (0, 10), then from 11.
        let p = line(&[1.0; 40]);
        assert_eq!(pair_rule(&p), vec![(0, 10), (11, 21), (22, 32)]);
        // 10.0 m exactly is not "more than 10 m".
        assert_eq!(pair_rule(&line(&[2.5; 8]))[0], (0, 4));
        // Standing still for longer than the window: frames 0-150 stay at z = 0 and frame
        // 150 + k is at z = k. Frame 161 is the first far enough, and it is inside the window
        // only from t = 62 on; before that the walk moves on by one.
        let mut speeds = vec![0.0; 150];
        speeds.extend([1.0; 15]);
        let p = line(&speeds);
        let pairs = pair_rule(&p);
        assert_eq!(pairs, vec![(62, 160)]);
        // Partners are at most 10 m away and their successors farther.
        for &(a, b) in &pairs {
            let d = |i: usize, j: usize| (p[i][2] - p[j][2]).abs();
            assert!(d(a, b) <= 10.0 && d(a, b + 1) > 10.0);
        }
        // A jump of more than 10 m in one frame would pair a frame with itself: dropped.
        assert_eq!(pair_rule(&line(&[11.0, 1.0])), vec![]);
    }

    #[test]
    fn poses_and_calibration_parse_with_line_errors() {
        let poses = parse_poses("1 0 0 1 0 1 0 2 0 0 1 3\n\n1 0 0 4 0 1 0 5 0 0 1 6\n").unwrap();
        assert_eq!(poses.len(), 2);
        assert_eq!(poses[1].translation, Vector3::new(4.0, 5.0, 6.0));
        let e = parse_poses("1 0 0 1 0 1 0 2 0 0 1\n").unwrap_err();
        assert!(e.to_string().contains("11 numbers"), "{e}");
        let e = parse_poses("1 0 0 1\n1 0 0 x 0 1 0 2 0 0 1 3\n").unwrap_err();
        assert_eq!(e.location, superreg_geometry::Location::Line(1));
        let calib = "P0: 1 0 0 0 0 1 0 0 0 0 1 0\nTr: 0 -1 0 0.1 0 0 -1 0.2 1 0 0 0.3\n";
        let tr = parse_calib(calib).unwrap();
        assert_eq!(tr.translation, Vector3::new(0.1, 0.2, 0.3));
        assert!(parse_calib("P0: 1 0 0\n").is_err());
        // The standard calibration is a rotation (orthonormal to the printed precision).
        let r = standard_velo_to_cam().rotation;
        assert!((r.transpose() * r - Matrix3::identity()).norm() < 1e-5);
    }
}
