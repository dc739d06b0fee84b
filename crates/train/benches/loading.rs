//! Data-loading throughput: pairs per second through the training split's loader (reading,
//! augmentation, overlap labels, the preprocessing pyramid) for the ModelNet, 3DMatch and
//! KITTI configs, with 1 and 2 worker threads. The datasets are real-size stand-ins in the real
//! layouts, built from the shared samples: 2,048-point shapes in the HDF5 release, crops of the
//! real 3DMatch fragment (18,977 points), and the real KITTI scans (124k points). One-time
//! costs (3DMatch overlap masks, KITTI ICP refinement) are measured apart from the cached path.
//!
//! `cargo bench -p superreg-train --bench loading`

#[path = "../../../tests/common/mod.rs"]
mod common;
#[path = "../../../tests/common/layouts.rs"]
mod layouts;

use std::path::Path;
use std::time::Instant;

use superreg_data::kitti;
use superreg_data::mix_seed;
use superreg_geometry::io::atomic::write_atomic;
use superreg_geometry::io::npy::{self, Dtype};
use superreg_geometry::io::read_cloud;
use superreg_geometry::transform::Rigid;
use superreg_train::config::Config;
use superreg_train::loader::{prefetch, prepare};

fn config(name: &str, root: &Path) -> Config {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../../configs/{name}.toml"));
    Config::load_with(&path, &[format!("dataset.root=\"{}\"", root.display())]).unwrap()
}

/// Pairs per second over `batches` training batches with `workers` threads.
fn throughput(cfg: &Config, batches: usize, workers: usize) -> f64 {
    let s = cfg.splits().unwrap();
    let b = cfg.training.batch_size;
    let pcfg = cfg.pyramid();
    let clock = Instant::now();
    let make = |k: usize| {
        let items: Vec<(usize, u64)> = (0..b)
            .map(|j| {
                let i = (k * b + j) % s.train.len();
                (i, mix_seed(&[cfg.seed, 0, i as u64]))
            })
            .collect();
        prepare(s.train.as_ref(), &items, &pcfg, s.overlap_radius)
    };
    prefetch(batches, workers, 4, make, |_, _| Ok(true)).unwrap();
    (batches * b) as f64 / clock.elapsed().as_secs_f64()
}

fn report(name: &str, cfg: &Config, batches: usize) {
    for workers in [1, 2] {
        let pps = throughput(cfg, batches, workers);
        println!(
            "{name:<10} workers {workers}: {pps:8.2} pairs/s ({} pairs)",
            batches * cfg.training.batch_size
        );
    }
}

fn main() {
    let Some(shared) = common::shared_data() else { return };
    let dir = common::temp_dir("bench-loading");

    let mn = dir.join("modelnet");
    layouts::modelnet_h5(&mn, 40, &[0, 3, 25]);
    report("modelnet", &config("modelnet", &mn), 20);

    let frag = read_cloud(
        &shared.join("3dmatch/fragments/7-scenes-redkitchen_cloud_bin_0.pth"),
        None,
    )
    .unwrap();
    let tm = dir.join("3dmatch");
    layouts::threedmatch(&tm, &frag.points, 6);
    let cfg = config("3dmatch", &tm);
    let clock = Instant::now();
    let first = throughput(&cfg, 2, 1);
    println!(
        "3dmatch    first touch (overlap masks computed and cached): {first:.2} pairs/s ({:.1} s)",
        clock.elapsed().as_secs_f64()
    );
    report("3dmatch", &cfg, 10);

    // The real scans as every frame of every drive, 1.2 m apart, with the ICP cache filled.
    let kt = dir.join("kitti");
    let scans = [
        shared.join("kitti/sequences_unknown/000000.bin"),
        shared.join("kitti/sequences_unknown/000001.bin"),
    ];
    let poses: String = (0..12)
        .map(|t| format!("1 0 0 0 0 1 0 0 0 0 1 {}\n", 1.2 * t as f64))
        .collect();
    for drive in 0..=10usize {
        let seq = kt.join(format!("dataset/sequences/{drive:02}/velodyne"));
        std::fs::create_dir_all(&seq).unwrap();
        for t in 0..12 {
            std::os::unix::fs::symlink(&scans[t % 2], seq.join(format!("{t:06}.bin"))).unwrap();
        }
        write_atomic(&kt.join(format!("dataset/poses/{drive:02}.txt")), poses.as_bytes()).unwrap();
    }
    let all: Vec<usize> = (0..=10).collect();
    let pairs = kitti::list_pairs(&kt, &all).unwrap();
    let one = kitti::KittiDataset {
        root: kt.clone(),
        pairs: pairs.clone(),
        steps: Vec::new(),
        icp_cache: dir.join("icp-first"),
    };
    let src = read_cloud(&scans[0], None).unwrap().points;
    // A realistic refinement starts from odometry a few centimetres off: the real scan against
    // itself moved by 3 cm and 0.2 deg.
    let near = kitti::KittiPair {
        drive: 0,
        t0: 0,
        t1: 1,
        odometry: Rigid::from_translation([0.03, -0.02, 0.01]).compose(&Rigid::from_euler_xyz(
            0.0,
            0.0,
            0.2f64.to_radians(),
        )),
    };
    let clock = Instant::now();
    one.refined_pose(&near, &src, &src).unwrap();
    println!(
        "kitti      ICP refinement of one pair (once, then cached): {:.2} s",
        clock.elapsed().as_secs_f64()
    );
    for p in &pairs {
        let data: Vec<f64> = p.odometry.to_rows4().iter().flatten().copied().collect();
        let path = kt.join(format!("icp/{}_{}_{}.npy", p.drive, p.t0, p.t1));
        write_atomic(&path, &npy::to_bytes(&[4, 4], &data, Dtype::F64)).unwrap();
    }
    report("kitti", &config("kitti", &kt), 6);
}
