//! `train` on each benchmark's loader: a miniature dataset in the real layout (and the real
//! ModelNet meshes of the shared data) trains a few steps with a tiny model and validates.

mod common;
#[path = "common/layouts.rs"]
mod layouts;

use std::path::Path;

use superreg_data::shapes::Shape;
use superreg_geometry::io::threedmatch::read_log;
use superreg_model::inference_device;
use superreg_train::checkpoint;
use superreg_train::config::Config;
use superreg_train::pair_loop::{assemble, run_pairs};
use superreg_train::threedmatch_protocol::evaluate_3dmatch;
use superreg_train::trainer::train;

/// A tiny model on a pyramid of `levels` levels at `dl`, 2 steps of batch 1, with `dataset`.
fn config(dataset: &str, dl: f64, voxelize: bool, success: (f64, f64)) -> Config {
    let toml = format!(
        r#"
seed = 1
[dataset]
{dataset}
[preprocessing]
first_subsampling_dl = {dl}
voxelize_input = {voxelize}
num_levels = 2
conv_radius = 2.5
kp_extent = 2.0
neighborhood_limits = [16, 16]
{model}[training]
epochs = 1
batch_size = 1
max_steps = 2
workers = 1
[evaluation]
success_rre_deg = {}
success_rte = {}
"#,
        success.0,
        success.1,
        model = common::TINY_MODEL,
    );
    Config::parse(&toml).unwrap()
}

/// Trains (`steps` is 2, or fewer when the split has fewer pairs) and validates once.
fn trains_and_validates(cfg: &Config, dir: &Path, steps: usize) {
    let end = train(cfg, dir, None).unwrap();
    assert_eq!(end.position.step, steps);
    let metrics = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
    let val: Vec<&str> = metrics.lines().filter(|l| l.contains("\"val\"")).collect();
    assert_eq!(val.len(), 1, "{metrics}");
    assert!(val[0].contains("rre_mean"), "{}", val[0]);
    assert!(dir.join("best.ckpt").is_file());
}

#[test]
fn modelnet_h5_and_off_train() {
    let dir = common::temp_dir("ds-modelnet");
    layouts::modelnet_h5(&dir.join("h5"), 4, &[0, 25]);
    let root = dir.join("h5").display().to_string();
    let cfg = config(
        &format!("kind = \"modelnet\"\nroot = \"{root}\"\ntest_p_keep = 0.5"),
        0.08,
        false,
        (10.0, 0.1),
    );
    let s = cfg.splits().unwrap();
    assert_eq!((s.train.len(), s.val.len(), s.test.len()), (2, 2, 2));
    trains_and_validates(&cfg, &dir.join("run-h5"), 2);
    // The real meshes of the shared data, through the OFF path.
    let Some(shared) = common::shared_data() else { return };
    let off = shared.join("modelnet/ModelNet40").display().to_string();
    let cache = dir.join("cache").display().to_string();
    let cfg = config(
        &format!("kind = \"modelnet\"\nroot = \"{off}\"\nsource = \"off\"\ncache_dir = \"{cache}\""),
        0.08,
        false,
        (10.0, 0.1),
    );
    // One desk mesh in the training split: an epoch is one step.
    trains_and_validates(&cfg, &dir.join("run-off"), 1);
}

#[test]
fn threedmatch_trains_on_the_release_layout() {
    let dir = common::temp_dir("ds-3dmatch");
    let room: Vec<[f32; 3]> = Shape::random(11)
        .sample(6000, 11)
        .unwrap()
        .points
        .iter()
        .map(|p| p.map(|v| v * 1.5))
        .collect();
    layouts::threedmatch(&dir.join("3dmatch"), &room, 4);
    let root = dir.join("3dmatch").display().to_string();
    let cfg = config(
        &format!("kind = \"3dmatch\"\nroot = \"{root}\""),
        0.05,
        false,
        (10.0, 0.1),
    );
    let s = cfg.splits().unwrap();
    assert_eq!((s.train.len(), s.val.len(), s.test.len()), (3, 5, 5));
    trains_and_validates(&cfg, &dir.join("run"), 2);
    assert!(
        dir.join("3dmatch/superreg-cache/overlap-0.0375/train/pair_000000.mask")
            .is_file()
    );
    // Evaluating the checkpoint writes each scene's est.log, and the model-free protocol on
    // those files gives the same recall.
    let device = inference_device();
    let ck = checkpoint::load(&dir.join("run/best.ckpt"), &device).unwrap();
    let records = run_pairs(&cfg, &ck.model, s.test.as_ref(), s.overlap_radius, &device, |_| {}).unwrap();
    let out = dir.join("eval");
    let report = assemble(&cfg, s.test.as_ref(), &records, &out, true, "the pair loop").unwrap();
    let log = read_log(&out.join("est/7-scenes-redkitchen/est.log")).unwrap();
    assert_eq!(log.len(), 5);
    for (e, r) in log.iter().zip(&records) {
        let (a, b) = (e.pose.to_rows4(), r.est);
        assert!((0..4).all(|i| (0..4).all(|k| (a[i][k] - b[i][k]).abs() < 1e-6)));
    }
    let again = evaluate_3dmatch(&dir.join("3dmatch/benchmarks/3DMatch"), &out.join("est")).unwrap();
    let rr = report.json["protocol"]["recall"]["mean"]["rr"].as_f64();
    assert_eq!(rr, Some(again.recall), "{}", report.json);
    assert!(report.table.contains("FMR"), "{}", report.table);
    // The validation split is not the benchmark's pair list: no est.log against gt.log (this
    // once scored validation pairs as the benchmark's pairs of the same index).
    let val = run_pairs(&cfg, &ck.model, s.val.as_ref(), s.overlap_radius, &device, |_| {}).unwrap();
    let val_out = dir.join("eval-val");
    let val_report = assemble(&cfg, s.val.as_ref(), &val, &val_out, false, "the pair loop").unwrap();
    assert!(
        !val_out.join("est").exists(),
        "validation pairs written as benchmark estimates"
    );
    assert_eq!(
        val_report.json["protocol"]["protocol"], "3dmatch-split",
        "{}",
        val_report.json
    );
    assert_eq!(val_report.json["protocol"]["pairs"], 5);
    // A missing benchmark is an error that names the folder and the README.
    let bad = config(
        &format!("kind = \"3dmatch\"\nroot = \"{root}\"\nbenchmark = \"3DLoMatch\""),
        0.05,
        false,
        (10.0, 0.1),
    );
    let e = format!("{:#}", bad.splits().err().unwrap());
    assert!(e.contains("3DLoMatch") && e.contains("datasets/README.md"), "{e}");
}

#[test]
fn kitti_trains_on_the_odometry_layout() {
    let dir = common::temp_dir("ds-kitti");
    layouts::kitti_drives(&dir, 12, 1.2, 3000);
    let root = dir.display().to_string();
    let cfg = config(&format!("kind = \"kitti\"\nroot = \"{root}\""), 0.6, true, (5.0, 2.0));
    let s = cfg.splits().unwrap();
    assert_eq!((s.train.len(), s.val.len(), s.test.len()), (6, 2, 3));
    trains_and_validates(&cfg, &dir.join("run"), 2);
    assert!(dir.join("icp/0_0_8.npy").is_file());
}
