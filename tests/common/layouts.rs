//! Miniature datasets written by the tests in the real layouts and formats: the ModelNet HDF5
//! release, the preprocessed 3DMatch release with its pickles and a benchmark folder, and
//! KITTI odometry drives whose scans are consistent with their poses.

// Each test or bench binary uses a different part.
#![allow(dead_code)]

use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use superreg_data::kitti::standard_velo_to_cam;
use superreg_data::modelnet::CATEGORIES;
use superreg_data::shapes::Shape;
use superreg_geometry::PointCloud;
use superreg_geometry::io::kitti;
use superreg_geometry::io::threedmatch::LogEntry;
use superreg_geometry::transform::Rigid;

fn write(path: &Path, bytes: &[u8]) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, bytes).unwrap();
}

/// The `modelnet40_ply_hdf5_2048` layout with `per_file` shapes in each of one train and one
/// test file, labels cycling over `labels` (indices into [`CATEGORIES`]).
pub fn modelnet_h5(dir: &Path, per_file: usize, labels: &[u8]) {
    write(&dir.join("shape_names.txt"), (CATEGORIES.join("\n") + "\n").as_bytes());
    for (split, seed) in [("train", 100u64), ("test", 200)] {
        let name = format!("ply_data_{split}0.h5");
        write(
            &dir.join(format!("{split}_files.txt")),
            format!("data/modelnet40_ply_hdf5_2048/{name}\n").as_bytes(),
        );
        let (mut data, mut normal, mut label) = (Vec::new(), Vec::new(), Vec::new());
        for k in 0..per_file {
            let c = Shape::random(seed + k as u64).sample(2048, seed + k as u64).unwrap();
            data.extend(c.points.iter().flatten());
            normal.extend(c.normals.unwrap().iter().flatten());
            label.push(labels[k % labels.len()]);
        }
        let mut b = hdf5_pure::FileBuilder::new();
        let s = per_file as u64;
        b.create_dataset("data").with_f32_data(&data).with_shape(&[s, 2048, 3]);
        b.create_dataset("normal")
            .with_f32_data(&normal)
            .with_shape(&[s, 2048, 3]);
        b.create_dataset("label").with_u8_data(&label).with_shape(&[s, 1]);
        write(&dir.join(name), &b.finish().unwrap());
    }
}

/// The preprocessed 3DMatch release for one training scene and the benchmark scene, each with
/// `frags` fragments cut from `base` (metres): [`superreg_data::standin::threedmatch`].
pub fn threedmatch(dir: &Path, base: &[[f32; 3]], frags: usize) -> Vec<LogEntry> {
    superreg_data::standin::threedmatch(dir, base, frags).unwrap()
}

/// A synthetic street in the camera-0 world frame (x right, y down, z forward): the ground
/// 1.65 m below the camera, walls at x = +-7 m, and boxes along the road.
fn street(rng: &mut ChaCha8Rng, length: f64) -> Vec<[f64; 3]> {
    let mut pts = Vec::new();
    let z_range = -20.0..length + 20.0;
    for _ in 0..30_000 {
        pts.push([rng.random_range(-7.0..7.0), 1.65, rng.random_range(z_range.clone())]);
    }
    for side in [-7.0, 7.0] {
        for _ in 0..15_000 {
            pts.push([side, rng.random_range(-2.0..1.65), rng.random_range(z_range.clone())]);
        }
    }
    for b in 0..((length + 40.0) / 4.0) as usize {
        let (cx, cz): (f64, f64) = (if b % 2 == 0 { -4.5 } else { 4.0 }, -20.0 + 4.0 * b as f64);
        for _ in 0..800 {
            let (u, w, h) = (
                rng.random_range(-0.8..0.8),
                rng.random_range(-0.8..0.8),
                rng.random_range(0.2..1.65),
            );
            // The face towards the road, the front face, or the top.
            let p = match rng.random_range(0..3) {
                0 => [cx - 0.8 * cx.signum(), h, cz + u],
                1 => [cx + u, h, cz - 0.8],
                _ => [cx + u, 0.2, cz + w],
            };
            pts.push(p);
        }
    }
    pts
}

/// KITTI drives `0..=10`, each with `frames` scans `step` metres apart along the camera's z
/// axis, the scans seen from the velodyne through the standard calibration (each scan keeps
/// the street within 30 m, randomly thinned to about `per_scan` points). Returns the poses.
pub fn kitti_drives(dir: &Path, frames: usize, step: f64, per_scan: usize) -> Vec<Rigid> {
    let v = standard_velo_to_cam();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let world = street(&mut rng, frames as f64 * step);
    let poses: Vec<Rigid> = (0..frames)
        .map(|t| {
            Rigid::from_translation([0.05 * t as f64, 0.0, step * t as f64]).compose(&Rigid::from_euler_xyz(
                0.0,
                0.01 * t as f64,
                0.0,
            ))
        })
        .collect();
    let text: String = poses
        .iter()
        .map(|p| {
            let m = p.to_rows4();
            (0..3)
                .flat_map(|r| (0..4).map(move |c| format!("{:.9e}", m[r][c])))
                .collect::<Vec<_>>()
                .join(" ")
                + "\n"
        })
        .collect();
    for drive in 0..=10usize {
        write(&dir.join(format!("dataset/poses/{drive:02}.txt")), text.as_bytes());
        for (t, pose) in poses.iter().enumerate() {
            let to_velo = v.inverse().compose(&pose.inverse());
            let near: Vec<[f32; 3]> = world
                .iter()
                .filter(|w| (w[0] - pose.translation[0]).hypot(w[2] - pose.translation[2]) < 30.0)
                .map(|w| to_velo.apply(&(*w).into()))
                .map(|p| [p[0] as f32, p[1] as f32, p[2] as f32])
                .collect();
            let keep = per_scan as f64 / near.len() as f64;
            let cloud = PointCloud::from_points(near.into_iter().filter(|_| rng.random::<f64>() < keep).collect());
            write(
                &dir.join(format!("dataset/sequences/{drive:02}/velodyne/{t:06}.bin")),
                &kitti::to_bytes(&cloud),
            );
        }
    }
    poses
}
