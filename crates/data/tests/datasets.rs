//! The dataset loaders on miniature datasets written in the real layouts, and on the real
//! samples of the shared data: splits, pair lists, cached overlap masks and ICP poses.

#[path = "../../../tests/common/mod.rs"]
mod common;
#[path = "../../../tests/common/layouts.rs"]
mod layouts;

use superreg_data::PairDataset;
use superreg_data::augment::threedmatch_protocol;
use superreg_data::kitti::{self, KittiDataset};
use superreg_data::modelnet::{self, ModelNetDataset, Split};
use superreg_data::shapes::Shape;
use superreg_data::threedmatch::{Fragments, ThreeDMatchDataset, benchmark_pairs, read_pairs};
use superreg_geometry::overlap::overlap_masks;
use superreg_geometry::transform::Rigid;

fn pose_gap(a: &Rigid, b: &Rigid) -> (f64, f64) {
    (
        a.inverse().compose(b).rotation_angle().to_degrees(),
        (a.translation - b.translation).norm(),
    )
}

#[test]
fn modelnet_h5_release_splits_by_category_half() {
    let dir = common::temp_dir("modelnet-h5");
    // Labels 0 (airplane) and 3 (bench) are half1, 25 (piano) half2.
    layouts::modelnet_h5(&dir, 6, &[0, 25, 3]);
    let train = modelnet::read_h5_release(&dir, Split::Train).unwrap();
    let test = modelnet::read_h5_release(&dir, Split::Test).unwrap();
    assert_eq!(train.len(), 4);
    assert_eq!(test.len(), 2);
    assert!(test.iter().all(|s| s.category == "piano"));
    assert_eq!(modelnet::read_h5_release(&dir, Split::Val).unwrap().len(), 4);
    let d = ModelNetDataset::new(train, 0.7);
    let s = d.get(1, 9).unwrap();
    assert_eq!((s.src.len(), s.tgt.len()), (717, 717));
    assert_eq!(s.raw.as_deref(), Some(d.shapes[1].points.as_slice()));
    assert_eq!(s, d.get(1, 9).unwrap());
    // A label beyond the name list and a missing file are errors that say where.
    layouts::modelnet_h5(&dir, 2, &[45]);
    let e = modelnet::read_h5_release(&dir, Split::Train).unwrap_err().to_string();
    assert!(e.contains("ply_data_train0.h5") && e.contains("label 45"), "{e}");
    std::fs::remove_file(dir.join("ply_data_test0.h5")).unwrap();
    let e = modelnet::read_h5_release(&dir, Split::Test).unwrap_err().to_string();
    assert!(e.contains("ply_data_test0.h5"), "{e}");
}

#[test]
fn modelnet_meshes_are_sampled_once_and_cached() {
    let Some(shared) = common::shared_data() else { return };
    let cache = common::temp_dir("modelnet-off");
    let root = shared.join("modelnet/ModelNet40");
    let train = modelnet::read_off_release(&root, Split::Train, &cache).unwrap();
    let test = modelnet::read_off_release(&root, Split::Test, &cache).unwrap();
    assert_eq!(train.len(), 1);
    assert_eq!(train[0].category, "desk");
    assert_eq!(test[0].category, "monitor");
    for s in train.iter().chain(&test) {
        assert_eq!(s.points.len(), modelnet::POINTS);
        let r = s
            .points
            .iter()
            .map(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt())
            .fold(0.0, f32::max);
        assert!((r - 1.0).abs() < 1e-4, "{r}");
    }
    assert!(cache.join("desk/train").read_dir().unwrap().count() == 1);
    assert_eq!(modelnet::read_off_release(&root, Split::Train, &cache).unwrap(), train);
}

fn room() -> Vec<[f32; 3]> {
    let c = Shape::random(11).sample(8000, 11).unwrap();
    c.points.iter().map(|p| p.map(|v| v * 1.5)).collect()
}

#[test]
fn threedmatch_release_layout_with_cached_overlap_masks() {
    let dir = common::temp_dir("3dmatch");
    let log = layouts::threedmatch(&dir, &room(), 4);
    let pairs = read_pairs(&dir.join("metadata/train_info.pkl")).unwrap();
    assert_eq!(pairs.len(), 3);
    let cache = dir.join("cache");
    let d = ThreeDMatchDataset {
        root: dir.clone(),
        pairs,
        steps: Vec::new(),
        overlap_radius: 0.0375,
        cache: cache.clone(),
        voxel: None,
    };
    let s = d.get(1, 0).unwrap();
    let (so, to) = overlap_masks(&s.src, &s.tgt, &s.pose, 0.0375);
    assert_eq!(s.src_overlap.as_ref(), Some(&so));
    assert_eq!(s.tgt_overlap.as_ref(), Some(&to));
    let frac = so.iter().filter(|&&b| b).count() as f64 / so.len() as f64;
    assert!(frac > 0.3, "the written pose must overlap the fragments: {frac}");
    assert!(cache.join("pair_000001.mask").is_file());
    assert_eq!(d.get(1, 0).unwrap(), s, "the cached masks are the computed ones");
    // Training augmentations keep the labels with their points.
    let aug = ThreeDMatchDataset {
        steps: threedmatch_protocol(),
        ..d.clone()
    };
    let a = aug.get(1, 4).unwrap();
    assert_eq!(
        a.src_overlap.as_ref().unwrap().iter().filter(|&&b| b).count()
            + a.tgt_overlap.as_ref().unwrap().iter().filter(|&&b| b).count(),
        so.iter().chain(&to).filter(|&&b| b).count()
    );
    // The benchmark's gt.log pairs: fragment j into i, over the test fragments.
    let bench = benchmark_pairs(&dir.join("benchmarks/3DMatch"), Fragments::Pth).unwrap();
    assert_eq!(bench.len(), log.len());
    assert_eq!(bench[0].src, "test/7-scenes-redkitchen/cloud_bin_0.pth");
    assert_eq!(bench[0].tgt, "test/7-scenes-redkitchen/cloud_bin_1.pth");
    let val = read_pairs(&dir.join("metadata/val_info.pkl")).unwrap();
    let (rot, trans) = pose_gap(&bench[2].pose, &val[2].pose);
    assert!(rot < 1e-4 && trans < 1e-6, "{rot} {trans}");
    // A broken fragment names its file.
    std::fs::write(dir.join("train/7-scenes-chess/cloud_bin_2.pth"), b"junk").unwrap();
    let e = d.get(2, 0).unwrap_err();
    assert!(e.contains("cloud_bin_2.pth"), "{e}");
}

#[test]
fn real_3dmatch_benchmarks_and_fragment_load() {
    let Some(shared) = common::shared_data() else { return };
    for (name, all, far) in [("3DMatch", 1623, 1279), ("3DLoMatch", 1781, 1726)] {
        let pairs = benchmark_pairs(&shared.join("3dmatch/benchmarks").join(name), Fragments::Pth).unwrap();
        assert_eq!(pairs.len(), all, "{name}");
        let index = |p: &str| {
            p.rsplit('_')
                .next()
                .unwrap()
                .trim_end_matches(".pth")
                .parse::<usize>()
                .unwrap()
        };
        let non_consecutive = pairs.iter().filter(|p| index(&p.src) > index(&p.tgt) + 1).count();
        assert_eq!(non_consecutive, far, "{name}");
    }
    // The real fragment, placed in the release layout, loads through the dataset.
    let dir = common::temp_dir("3dmatch-real");
    let frag = dir.join("test/7-scenes-redkitchen/cloud_bin_0.pth");
    std::fs::create_dir_all(frag.parent().unwrap()).unwrap();
    std::fs::copy(
        shared.join("3dmatch/fragments/7-scenes-redkitchen_cloud_bin_0.pth"),
        &frag,
    )
    .unwrap();
    let d = ThreeDMatchDataset {
        root: dir.clone(),
        pairs: Vec::new(),
        steps: Vec::new(),
        overlap_radius: 0.0375,
        cache: dir.join("cache"),
        voxel: None,
    };
    assert_eq!(
        d.read("test/7-scenes-redkitchen/cloud_bin_0.pth").unwrap().len(),
        18_977
    );
}

#[test]
fn kitti_layout_pairs_and_icp_refined_ground_truth() {
    let dir = common::temp_dir("kitti");
    layouts::kitti_drives(&dir, 12, 1.2, 4000);
    // 1.2 m a frame: frame 9 is the first beyond 10 m from frame 0, so the pair is (0, 8).
    let pairs = kitti::list_pairs(&dir, &[0]).unwrap();
    assert_eq!(pairs.iter().map(|p| (p.t0, p.t1)).collect::<Vec<_>>(), vec![(0, 8)]);
    assert_eq!(kitti::list_pairs(&dir, &kitti::TEST_DRIVES).unwrap().len(), 3);
    let d = KittiDataset {
        root: dir.clone(),
        pairs: pairs.clone(),
        steps: Vec::new(),
        icp_cache: dir.join("icp"),
    };
    let s = d.get(0, 0).unwrap();
    // The scans were made from the poses, so ICP keeps the odometry pose.
    let (rot, trans) = pose_gap(&s.pose, &pairs[0].odometry);
    assert!(rot < 0.2 && trans < 0.05, "{rot} deg {trans} m");
    assert!((pairs[0].odometry.translation.norm() - 9.6).abs() < 0.1);
    assert!(dir.join("icp/0_0_8.npy").is_file());
    assert_eq!(d.get(0, 0).unwrap(), s, "the cached pose is the refined one");
    // A calib.txt replaces the standard calibration; a malformed one is an error naming it.
    std::fs::write(dir.join("dataset/sequences/00/calib.txt"), "Tr: 1 0 0\n").unwrap();
    let e = kitti::list_pairs(&dir, &[0]).unwrap_err().to_string();
    assert!(e.contains("calib.txt") && e.contains("3 numbers"), "{e}");
    std::fs::remove_file(dir.join("dataset/poses/01.txt")).unwrap();
    let e = kitti::list_pairs(&dir, &[1]).unwrap_err().to_string();
    assert!(e.contains("01.txt"), "{e}");
}

#[test]
fn real_kitti_scans_load_through_the_drive_layout() {
    let Some(shared) = common::shared_data() else { return };
    // The two real scans as the frames of drive 00, 1.2 m apart, refined poses cached as
    // Predator ships them: the loader reads the real files through the layout.
    let dir = common::temp_dir("kitti-real");
    let seq = dir.join("dataset/sequences/00/velodyne");
    std::fs::create_dir_all(&seq).unwrap();
    let scans = ["000000.bin", "000001.bin"].map(|f| shared.join("kitti/sequences_unknown").join(f));
    for t in 0..12 {
        std::fs::copy(&scans[t % 2], seq.join(format!("{t:06}.bin"))).unwrap();
    }
    let poses: String = (0..12)
        .map(|t| format!("1 0 0 0 0 1 0 0 0 0 1 {}\n", 1.2 * t as f64))
        .collect();
    std::fs::create_dir_all(dir.join("dataset/poses")).unwrap();
    std::fs::write(dir.join("dataset/poses/00.txt"), poses).unwrap();
    let pairs = kitti::list_pairs(&dir, &[0]).unwrap();
    assert_eq!((pairs[0].t0, pairs[0].t1), (0, 8));
    let cached = Rigid::from_translation([0.1, 0.2, 9.6]);
    let m = cached.to_rows4();
    let data: Vec<f64> = m.iter().flatten().copied().collect();
    std::fs::create_dir_all(dir.join("icp")).unwrap();
    std::fs::write(
        dir.join("icp/0_0_8.npy"),
        superreg_geometry::io::npy::to_bytes(&[4, 4], &data, superreg_geometry::io::npy::Dtype::F64),
    )
    .unwrap();
    let d = KittiDataset {
        root: dir.clone(),
        pairs,
        steps: Vec::new(),
        icp_cache: dir.join("icp"),
    };
    let s = d.get(0, 0).unwrap();
    assert!(
        s.src.len() > 100_000 && s.tgt.len() > 100_000,
        "{} {}",
        s.src.len(),
        s.tgt.len()
    );
    assert_eq!(s.pose.to_rows4(), m);
}
