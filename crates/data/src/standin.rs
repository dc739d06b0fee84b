//! Stand-ins for a benchmark release, written in its real layout and formats, for what must run
//! without the download: the loader tests, the data-loading bench and the GPU check
//! (`scripts/gpu-check.sh`, which times `train configs/3dmatch.toml` on a machine with no
//! network). The geometry is synthetic; the files, names and pickles are those of the release.

use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use superreg_geometry::Error;
use superreg_geometry::io::atomic::write_atomic;
use superreg_geometry::io::npy::Array;
use superreg_geometry::io::pickle::Value;
use superreg_geometry::io::pickler;
use superreg_geometry::io::threedmatch::{LogEntry, format_log};
use superreg_geometry::transform::Rigid;

/// The benchmark scene of [`threedmatch`] (its gt.log lies under `benchmarks/3DMatch/`).
pub const TEST_SCENE: &str = "7-scenes-redkitchen";

/// A cloud as a legacy `torch.save` of a float64 `(N, 3)` array (a 3DMatch fragment).
pub fn pth(points: &[[f32; 3]]) -> Vec<u8> {
    pickler::torch_legacy(&Value::Array(Array {
        shape: vec![points.len(), 3],
        data: points.iter().flatten().map(|&v| v as f64).collect(),
    }))
}

/// A room-like scene in metres, one point per `spacing`-sized cell on average: a floor of
/// `size` x `size` metres, two walls 2.4 m high along its x = 0 and y = 0 edges, and boxes
/// of furniture on the floor, each surface sampled uniformly at random (seeded).
pub fn room(size: f32, spacing: f32, seed: u64) -> Vec<[f32; 3]> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let per_area = 1.0 / (spacing * spacing);
    let mut pts = Vec::new();
    let mut plane = |rng: &mut ChaCha8Rng, origin: [f32; 3], u: [f32; 3], v: [f32; 3]| {
        let area = (u.iter().map(|x| x * x).sum::<f32>() * v.iter().map(|x| x * x).sum::<f32>()).sqrt();
        for _ in 0..(area * per_area) as usize {
            let (a, b): (f32, f32) = (rng.random(), rng.random());
            pts.push(std::array::from_fn(|i| origin[i] + a * u[i] + b * v[i]));
        }
    };
    let h = 2.4;
    plane(&mut rng, [0.0; 3], [size, 0.0, 0.0], [0.0, size, 0.0]);
    plane(&mut rng, [0.0; 3], [size, 0.0, 0.0], [0.0, 0.0, h]);
    plane(&mut rng, [0.0; 3], [0.0, size, 0.0], [0.0, 0.0, h]);
    for _ in 0..(size * size / 2.0).ceil() as usize {
        let (w, d, t): (f32, f32, f32) = (
            rng.random_range(0.3..0.9),
            rng.random_range(0.3..0.9),
            rng.random_range(0.4..1.0),
        );
        let (x, y) = (
            rng.random_range(0.2..(size - w).max(0.3)),
            rng.random_range(0.2..(size - d).max(0.3)),
        );
        plane(&mut rng, [x, y, t], [w, 0.0, 0.0], [0.0, d, 0.0]);
        plane(&mut rng, [x, y, 0.0], [w, 0.0, 0.0], [0.0, 0.0, t]);
        plane(&mut rng, [x, y + d, 0.0], [w, 0.0, 0.0], [0.0, 0.0, t]);
        plane(&mut rng, [x, y, 0.0], [0.0, d, 0.0], [0.0, 0.0, t]);
        plane(&mut rng, [x + w, y, 0.0], [0.0, d, 0.0], [0.0, 0.0, t]);
    }
    pts
}

/// Fragment `k` of a scene: the part of `base` in a window over 70 % of its x extent, slid by
/// 8 % a fragment, in its own frame (`world_from` maps it to the scene).
fn fragment(base: &[[f32; 3]], k: usize, world_from: &Rigid) -> Vec<[f32; 3]> {
    let (min, max) = base
        .iter()
        .fold((f32::MAX, f32::MIN), |(a, b), p| (a.min(p[0]), b.max(p[0])));
    let lo = min + 0.08 * (k % 4) as f32 * (max - min);
    let hi = lo + 0.7 * (max - min);
    let to_frag = world_from.inverse();
    base.iter()
        .filter(|p| p[0] >= lo && p[0] <= hi)
        .map(|p| to_frag.apply_f32(p))
        .collect()
}

fn write(path: &Path, bytes: &[u8]) -> Result<(), Error> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    write_atomic(path, bytes)
}

/// The preprocessed 3DMatch release (`train/`, `test/`, `metadata/{train,val}_info.pkl`,
/// `benchmarks/3DMatch/<scene>/gt.{log,info}`) for one training scene and the benchmark scene
/// [`TEST_SCENE`], each with `frags` fragments cut from `base` (metres) under distinct poses:
/// windows sliding over the scene in a cycle of four, so that the windows of the pairs share
/// two thirds or more of their width. Returns the benchmark's gt.log entries.
pub fn threedmatch(dir: &Path, base: &[[f32; 3]], frags: usize) -> Result<Vec<LogEntry>, Error> {
    let poses: Vec<Rigid> = (0..frags)
        .map(|k| {
            Rigid::from_translation([0.3 * k as f64, -0.2, 0.1]).compose(&Rigid::from_euler_xyz(
                0.2 * k as f64,
                -0.1,
                0.3,
            ))
        })
        .collect();
    let mut log = Vec::new();
    for (split, scene) in [("train", "7-scenes-chess"), ("test", TEST_SCENE)] {
        let (mut src, mut tgt, mut rot, mut trans, mut overlap) = (vec![], vec![], vec![], vec![], vec![]);
        for (k, pose) in poses.iter().enumerate() {
            write(
                &dir.join(format!("{split}/{scene}/cloud_bin_{k}.pth")),
                &pth(&fragment(base, k, pose)),
            )?;
        }
        // Consecutive fragments; the test scene also pairs every other one (the benchmark
        // protocol only counts pairs with j - i > 1).
        let gap = if split == "test" { 2 } else { 1 };
        let links: Vec<(usize, usize)> = (1..=gap)
            .flat_map(|g| (0..frags.saturating_sub(g)).map(move |k| (k, k + g)))
            .collect();
        for (k, l) in links {
            let rel = poses[l].inverse().compose(&poses[k]);
            src.push(Value::Str(format!("{split}/{scene}/cloud_bin_{k}.pth")));
            tgt.push(Value::Str(format!("{split}/{scene}/cloud_bin_{l}.pth")));
            let r = rel.rotation;
            rot.push(Value::Array(Array {
                shape: vec![3, 3],
                data: (0..9).map(|i| r[(i / 3, i % 3)]).collect(),
            }));
            trans.push(Value::Array(Array {
                shape: vec![3, 1],
                data: rel.translation.iter().copied().collect(),
            }));
            overlap.push(Value::Float(0.5));
            if split == "test" {
                log.push(LogEntry {
                    i: l,
                    j: k,
                    n_frames: frags,
                    pose: rel,
                });
            }
        }
        let list = Value::Dict(vec![
            (Value::Str("src".into()), Value::List(src)),
            (Value::Str("tgt".into()), Value::List(tgt)),
            (Value::Str("rot".into()), Value::List(rot)),
            (Value::Str("trans".into()), Value::List(trans)),
            (Value::Str("overlap".into()), Value::List(overlap)),
        ]);
        let file = if split == "train" {
            "train_info.pkl"
        } else {
            "val_info.pkl"
        };
        write(&dir.join("metadata").join(file), &pickler::to_bytes(&list))?;
    }
    let bench = dir.join(format!("benchmarks/3DMatch/{TEST_SCENE}"));
    write(&bench.join("gt.log"), format_log(&log).as_bytes())?;
    let eye: String = (0..6)
        .map(|r| {
            (0..6)
                .map(|c| if r == c { "1" } else { "0" })
                .collect::<Vec<_>>()
                .join(" ")
                + "\n"
        })
        .collect();
    let info: String = log
        .iter()
        .map(|e| format!("{} {} {}\n{eye}", e.i, e.j, e.n_frames))
        .collect();
    write(&bench.join("gt.info"), info.as_bytes())?;
    Ok(log)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn room_density_follows_the_spacing() {
        let (size, spacing) = (3.0f32, 0.025f32);
        let pts = room(size, spacing, 1);
        // The floor and two walls alone: 9 + 2 * 7.2 m2 at 1,600 points a square metre.
        let planes = ((size * size + 2.0 * size * 2.4) / (spacing * spacing)) as usize;
        assert!(pts.len() > planes && pts.len() < 2 * planes, "{} points", pts.len());
        assert!(pts.iter().all(|p| p.iter().all(|v| (-0.01..=size + 0.01).contains(v))));
        assert_eq!(pts, room(size, spacing, 1));
    }
}
