//! The 3DMatch pair lists of the shared data: counts and overlaps as published, and poses
//! that agree with the official benchmark's gt.log (an independent source).

#[path = "../../../tests/common/mod.rs"]
mod common;

use superreg_data::threedmatch::read_pairs;
use superreg_geometry::io::threedmatch::read_log;

fn stats(v: &[f64]) -> (f64, f64, f64) {
    let min = v.iter().cloned().fold(f64::INFINITY, f64::min);
    let max = v.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    (min, v.iter().sum::<f64>() / v.len() as f64, max)
}

#[test]
fn pair_lists_have_published_counts_and_overlaps() {
    let Some(root) = common::shared_data() else { return };
    for (file, n, (lo, mean, hi)) in [
        ("val_info.pkl", 1331, (0.10, 0.33, 0.89)),
        ("test_3DMatch_info.pkl", 1623, (0.028, 0.32, 0.83)),
        ("test_3DLoMatch_info.pkl", 1781, (0.10, 0.19, 0.30)),
    ] {
        let pairs = read_pairs(&root.join("3dmatch/metadata").join(file)).unwrap();
        assert_eq!(pairs.len(), n, "{file}");
        let (a, b, c) = stats(&pairs.iter().map(|p| p.overlap).collect::<Vec<_>>());
        assert!(
            (a - lo).abs() < 0.006 && (b - mean).abs() < 0.006 && (c - hi).abs() < 0.006,
            "{file}: {a} {b} {c}"
        );
        let mut worst = 0.0f64;
        for p in &pairs {
            let r = p.pose.rotation;
            let dev = (r.transpose() * r - nalgebra::Matrix3::identity()).abs().max();
            worst = worst.max(dev);
            // Rotations in the release are orthonormal only to ~1.3e-3 (measured).
            assert!(dev < 2e-3, "{file}: {} deviates by {dev}", p.src);
            assert!(p.src.ends_with(".pth") && p.tgt.ends_with(".pth"));
        }
        eprintln!("{file}: worst orthonormality deviation {worst:e}");
    }
    let test = read_pairs(&root.join("3dmatch/metadata/test_3DMatch_info.pkl")).unwrap();
    assert_eq!(test[0].src, "test/7-scenes-redkitchen/cloud_bin_1.pth");
    assert_eq!(test[0].tgt, "test/7-scenes-redkitchen/cloud_bin_0.pth");
}

fn fragment_index(path: &str) -> usize {
    let stem = path.rsplit('/').next().unwrap().trim_end_matches(".pth");
    stem.trim_start_matches("cloud_bin_").parse().unwrap()
}

#[test]
fn test_poses_agree_with_the_benchmark_gt_log() {
    let Some(root) = common::shared_data() else { return };
    for (file, bench) in [
        ("test_3DMatch_info.pkl", "3DMatch"),
        ("test_3DLoMatch_info.pkl", "3DLoMatch"),
    ] {
        let pairs = read_pairs(&root.join("3dmatch/metadata").join(file)).unwrap();
        let mut matched = 0;
        let mut worst = 0.0f64;
        for scene in common::SCENES {
            let gt = read_log(&root.join("3dmatch/benchmarks").join(bench).join(scene).join("gt.log")).unwrap();
            for p in pairs.iter().filter(|p| p.src.contains(&format!("/{scene}/"))) {
                // gt.log (i, j) maps fragment j into i: j is the source, i the target.
                let (s, t) = (fragment_index(&p.src), fragment_index(&p.tgt));
                let g = gt
                    .iter()
                    .find(|g| g.i == t && g.j == s)
                    .unwrap_or_else(|| panic!("{scene} {s} {t}"));
                // The release's rotations are orthonormal only to ~1e-4 (so RRE, whose arccos
                // is steep near zero, is the wrong yardstick): compare entries.
                let diff = (g.pose.to_matrix4() - p.pose.to_matrix4()).abs().max();
                worst = worst.max(diff);
                assert!(diff < 2e-3, "{scene} {s} {t}: entries differ by {diff}");
                matched += 1;
            }
        }
        assert_eq!(matched, pairs.len(), "{file}");
        eprintln!("{file}: worst disagreement with gt.log {worst:e}");
    }
}
