//! Every real sample in the shared data folder is read, and truncated or corrupted copies
//! of them give errors, never panics.

#[path = "../../../tests/common/mod.rs"]
mod common;

use std::path::Path;

use superreg_geometry::io::threedmatch::{parse_log, read_benchmark};
use superreg_geometry::io::{self, Format, npy, off, parse_cloud, ply};
use superreg_geometry::mesh::sample_surface;

const FRAGMENT: &str = "3dmatch/fragments/7-scenes-redkitchen_cloud_bin_0.pth";

fn off_files(root: &Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![root.join("modelnet")];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "off") {
                out.push(p);
            }
        }
    }
    out.sort();
    out
}

#[test]
fn threedmatch_fragment_has_18977_points() {
    let Some(root) = common::shared_data() else { return };
    let c = io::read_cloud(&root.join(FRAGMENT), None).unwrap();
    assert_eq!(c.len(), 18_977);
    assert_eq!(c.non_finite(), 0);
    let e = c.bounds().unwrap().extent();
    // An indoor fragment: a few metres across.
    assert!(e.iter().all(|&x| x > 1.0 && x < 5.0), "{e:?}");
    // Already unique per 2.5 cm voxel: no two points closer than a voxel diagonal apart
    // share a voxel, so a 2.5 cm grid keeps nearly all of them.
    let kept = superreg_geometry::voxel::voxel_subsample(&c.points, 0.025).len();
    assert!(kept as f64 > 0.9 * c.len() as f64, "{kept}");
}

#[test]
fn fragment_round_trips_through_ply_and_npy() {
    let Some(root) = common::shared_data() else { return };
    let c = io::read_cloud(&root.join(FRAGMENT), None).unwrap();
    assert_eq!(ply::parse(&ply::to_bytes(&c)).unwrap(), c);
    for dt in [npy::Dtype::F32, npy::Dtype::F64] {
        assert_eq!(npy::parse_cloud(&npy::cloud_to_bytes(&c, dt)).unwrap(), c);
    }
}

#[test]
fn kitti_scans_are_read() {
    let Some(root) = common::shared_data() else { return };
    for f in ["000000.bin", "000001.bin"] {
        let p = root.join("kitti/sequences_unknown").join(f);
        let c = io::read_cloud(&p, None).unwrap();
        let size = std::fs::metadata(&p).unwrap().len() as usize;
        assert_eq!(c.len(), size / 16);
        assert!((120_000..130_000).contains(&c.len()), "{}", c.len());
        assert_eq!(c.intensity.as_ref().unwrap().len(), c.len());
        // A Velodyne HDL-64 sweep reaches tens of metres.
        assert!(c.bounds().unwrap().extent()[0] > 50.0);
        let refl = c.intensity.unwrap();
        assert!(refl.iter().all(|r| (0.0..=1.0).contains(r)));
    }
}

#[test]
fn modelnet_meshes_are_read_and_sampled() {
    let Some(root) = common::shared_data() else { return };
    let files = off_files(&root);
    assert_eq!(files.len(), 8);
    for f in files {
        let mesh = off::parse(&std::fs::read(&f).unwrap()).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        assert!(!mesh.triangles.is_empty());
        let c = sample_surface(&mesh, 2048, 0).unwrap();
        assert_eq!(c.len(), 2048);
        let b = mesh_bounds(&mesh.vertices);
        for p in &c.points {
            for (k, v) in p.iter().enumerate() {
                assert!(*v >= b.0[k] - 1e-3 && *v <= b.1[k] + 1e-3);
            }
        }
        for n in c.normals.unwrap() {
            let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            assert!((len - 1.0).abs() < 1e-4 || len == 0.0);
        }
    }
}

fn mesh_bounds(v: &[[f32; 3]]) -> ([f32; 3], [f32; 3]) {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for p in v {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    (lo, hi)
}

#[test]
fn benchmarks_have_their_published_pair_counts() {
    let Some(root) = common::shared_data() else { return };
    for (name, total, counted) in [("3DMatch", 1623, 1279), ("3DLoMatch", 1781, 1726)] {
        let scenes = read_benchmark(&root.join("3dmatch/benchmarks").join(name)).unwrap();
        assert_eq!(scenes.len(), 8);
        let names: Vec<&str> = scenes.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, common::SCENES);
        assert_eq!(scenes.iter().map(|s| s.gt.len()).sum::<usize>(), total);
        assert_eq!(
            scenes.iter().flat_map(|s| &s.gt).filter(|g| g.j > g.i + 1).count(),
            counted
        );
        let mut worst = 0.0f64;
        for s in &scenes {
            assert_eq!(s.info.len(), s.gt.len(), "{}", s.name);
            // gt_overlap.log lists every fragment pair; each ground-truth pair is among them.
            let overlap = s.overlap.as_ref().unwrap();
            assert!(
                s.gt.iter().all(|g| overlap.iter().any(|o| (o.i, o.j) == (g.i, g.j))),
                "{}",
                s.name
            );
            for (g, i) in s.gt.iter().zip(&s.info) {
                assert_eq!((g.i, g.j), (i.i, i.j));
                worst = worst.max((g.pose.rotation.determinant() - 1.0).abs());
            }
        }
        eprintln!("{name}: worst |det R - 1| = {worst:e}");
        // Rotations in gt.log are proper only to about 7e-4 (measured; see the log line).
        assert!(worst < 1e-3, "{worst}");
    }
}

/// Cuts a file at several points and flips bytes: the reader must return, not panic.
fn must_not_panic(bytes: &[u8], parse: impl Fn(&[u8]) -> bool) {
    let n = bytes.len();
    for cut in [0, 1, 7, 16, 100, n / 3, n / 2, n.saturating_sub(40)] {
        if cut < n {
            assert!(
                !parse(&bytes[..cut]),
                "a copy truncated to {cut} of {n} bytes was accepted"
            );
        }
    }
    let mut s = 0x9e3779b9u32;
    for _ in 0..60 {
        let mut copy = bytes.to_vec();
        for _ in 0..4 {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            let at = (s as usize) % n.clamp(1, 4096);
            copy[at] ^= (s >> 24) as u8 | 1;
        }
        let _ = parse(&copy);
    }
}

#[test]
fn truncated_and_corrupted_copies_are_errors() {
    let Some(root) = common::shared_data() else { return };
    let read = |p: &str| std::fs::read(root.join(p)).unwrap();
    must_not_panic(&read(FRAGMENT), |b| parse_cloud(b, Format::Pth).is_ok());
    let kitti = read("kitti/sequences_unknown/000000.bin");
    assert!(parse_cloud(&kitti[..kitti.len() - 3], Format::KittiBin).is_err());
    let off_path = off_files(&root)[0].clone();
    must_not_panic(&std::fs::read(off_path).unwrap(), |b| off::parse(b).is_ok());
    must_not_panic(
        &read("3dmatch/benchmarks/3DMatch/sun3d-hotel_umd-maryland_hotel3/gt.log"),
        |b| parse_log(b).is_ok_and(|l| l.len() == 54),
    );
    let c = io::read_cloud(&root.join(FRAGMENT), None).unwrap();
    must_not_panic(&ply::to_bytes(&c), |b| ply::parse(b).is_ok());
    must_not_panic(&npy::cloud_to_bytes(&c, npy::Dtype::F64), |b| {
        npy::parse_cloud(b).is_ok()
    });
    // The error names the file and the offset.
    let dir = common::temp_dir("truncated");
    let p = dir.join("cut.pth");
    std::fs::write(&p, &read(FRAGMENT)[..5000]).unwrap();
    let e = io::read_cloud(&p, None).unwrap_err().to_string();
    assert!(e.contains("cut.pth") && e.contains("offset"), "{e}");
}
