//! Training on a folder of the user's own scans (`configs/scans.toml`) with the real samples of
//! the shared data: several formats in one folder, a broken file skipped by name, a short run,
//! `register` in the scans' own units whatever they are, and the folder errors.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use serde_json::Value;
use superreg_geometry::PointCloud;
use superreg_geometry::io::{ply, read_cloud};
use superreg_geometry::transform::Rigid;

const CONFIG: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/scans.toml");

fn run(bin: &str, args: &[&str]) -> Output {
    let exe = match bin {
        "train" => env!("CARGO_BIN_EXE_train"),
        "register" => env!("CARGO_BIN_EXE_register"),
        "bench" => env!("CARGO_BIN_EXE_bench"),
        "eval" => env!("CARGO_BIN_EXE_eval"),
        "map" => env!("CARGO_BIN_EXE_map"),
        other => panic!("unknown binary {other}"),
    };
    Command::new(exe).args(args).env_remove("RUST_LOG").output().unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The scans config shrunk to seconds: a tiny network, a few pairs, three steps.
fn train_args<'a>(root: &'a Path, out: &'a Path) -> Vec<String> {
    let mut a: Vec<String> = vec![CONFIG.into(), "--out".into(), s(out).into()];
    for set in [
        format!("dataset.root=\"{}\"", s(root)),
        "dataset.train_pairs=3".into(),
        "dataset.val_pairs=2".into(),
        "dataset.test_pairs=2".into(),
        "training.epochs=1".into(),
        "preprocessing.auto_points=512".into(),
        "model.architecture=[\"simple\", \"resnetb_strided\", \"resnetb_strided\"]".into(),
        "model.first_feats_dim=8".into(),
        "model.d_model=16".into(),
        "model.heads=2".into(),
        "model.d_ff=16".into(),
        "model.transformer_layers=1".into(),
    ] {
        a.extend(["--set".into(), set]);
    }
    a
}

fn moved(points: &[[f32; 3]], m: &Rigid, scale: f32) -> Vec<[f32; 3]> {
    points.iter().map(|p| m.apply_f32(p).map(|v| v * scale)).collect()
}

fn write_xyz(path: &Path, points: &[[f32; 3]]) {
    let text: String = points.iter().map(|p| format!("{} {} {}\n", p[0], p[1], p[2])).collect();
    std::fs::write(path, text).unwrap();
}

fn register_json(src: &Path, tgt: &Path, ckpt: &Path) -> Value {
    let out = run("register", &[s(src), s(tgt), "--checkpoint", s(ckpt), "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn a_folder_of_real_scans_in_several_formats_trains_and_registers_in_its_own_units() {
    let Some(data) = common::shared_data() else { return };
    let dir = common::temp_dir("scans");
    let root = dir.join("scans");
    std::fs::create_dir_all(root.join("more")).unwrap();
    let fragment = data.join("3dmatch/fragments/7-scenes-redkitchen_cloud_bin_0.pth");
    std::fs::copy(&fragment, root.join("fragment.pth")).unwrap();
    std::fs::copy(data.join("kitti/sequences_unknown/000000.bin"), root.join("sweep.bin")).unwrap();
    std::fs::copy(
        data.join("modelnet/ModelNet40/desk/test/desk_0201.off"),
        root.join("more/desk.off"),
    )
    .unwrap();
    let frag = read_cloud(&fragment, None).unwrap().points;
    let turn = Rigid::from_translation([0.3, -0.2, 1.0]).compose(&Rigid::from_euler_xyz(0.2, -0.1, 0.9));
    write_xyz(&root.join("more/fragment_moved.xyz"), &moved(&frag, &turn, 1.0));
    std::fs::write(root.join("README.md"), "not a cloud").unwrap();
    // A real depth frame as the camera wrote it, beside its camera file a folder up.
    std::fs::create_dir_all(root.join("rgbd/depth")).unwrap();
    let frame = root.join("rgbd/depth/00000.png");
    std::fs::copy(data.join("rgbd/depth/00000.png"), &frame).unwrap();
    std::fs::write(
        root.join("rgbd/camera_intrinsic.json"),
        r#"{"width": 640, "height": 480, "intrinsic_matrix": [525, 0, 0, 0, 525, 0, 319.5, 239.5, 1]}"#,
    )
    .unwrap();
    // A truncated PLY among good files: skipped, and named.
    std::fs::write(root.join("broken.ply"), "ply\nformat ascii 1.0\nelement vertex 9\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n").unwrap();

    let run_dir = dir.join("run");
    let args = train_args(&root, &run_dir);
    let out = run("train", &args.iter().map(String::as_str).collect::<Vec<_>>());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("broken.ply") && err.contains("skipped"), "{err}");
    assert!(err.contains("5 under"), "five scans are read: {err}");
    let summary: Value = serde_json::from_str(&std::fs::read_to_string(run_dir.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["trained"]["pairs"], 2);
    let ckpt = run_dir.join("best.ckpt");
    let header = superreg_train::checkpoint::read_header(&ckpt).unwrap().0;
    let unit = header.trained_on.unwrap().scale.unit.unwrap();
    assert!(unit > 0.0 && unit.is_finite(), "{unit}");
    // The network's own validation success, the weight of its vote in the orientation search.
    let vote = header.position.best_network_success;
    assert!(vote.is_some_and(|v| (0.0..=1.0).contains(&v)), "{vote:?}");
    // The scans share no flat axis: the views turn any way, so `model.frames = "auto"` gave
    // the convolutions local frames, and the checkpoint says so.
    let config = superreg_train::checkpoint::read_header(&ckpt).unwrap().1;
    assert_eq!(config.model.frames, superreg_train::config::FramesKey::Local);
    assert!(err.contains("model.frames = \"auto\""), "{err}");

    // eval scores its pipeline by register itself: each test pair, written out by eval and
    // registered by the command line, comes back with the transform eval reported for it.
    let (exported, eval_out) = (dir.join("exported"), dir.join("eval"));
    let out = run(
        "eval",
        &[
            s(&run_dir.join("config.toml")),
            "--checkpoint",
            s(&ckpt),
            "--out",
            s(&eval_out),
            "--export-pairs",
            s(&exported),
        ],
    );
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let table = String::from_utf8_lossy(&out.stdout);
    assert!(
        table.contains("register: scale rule auto, the 24 cube turns"),
        "{table}"
    );
    let listed: Value = serde_json::from_str(&std::fs::read_to_string(exported.join("pairs.json")).unwrap()).unwrap();
    let scored: Value = serde_json::from_str(&std::fs::read_to_string(eval_out.join("pairs.json")).unwrap()).unwrap();
    assert_eq!(listed.as_array().unwrap().len(), 2);
    for (pair, record) in listed.as_array().unwrap().iter().zip(scored.as_array().unwrap()) {
        let file = |k: &str| exported.join(pair[k].as_str().unwrap());
        let r = register_json(&file("src"), &file("tgt"), &ckpt);
        for i in 0..4 {
            for k in 0..4 {
                let (a, b) = (
                    r["transform"][i][k].as_f64().unwrap(),
                    record["est"][i][k].as_f64().unwrap(),
                );
                assert!(
                    (a - b).abs() < 1e-6,
                    "pair {}: register {a} vs eval {b} at ({i}, {k})",
                    pair["index"]
                );
            }
        }
        assert_eq!(record["gt"], pair["gt"]);
    }

    // register reads the depth frame as train did.
    let r = register_json(&frame, &frame, &ckpt);
    assert!(r["superpoints"][0].as_u64().unwrap() > 10, "{r}");

    // The fragment and its moved copy, in metres, millimetres and kilometres: the same
    // superpoints and rotation, the translation in each one's units.
    let mut results = Vec::new();
    for scale in [1.0f32, 1e3, 1e-3] {
        let (a, b) = (dir.join(format!("a{scale}.ply")), dir.join(format!("b{scale}.ply")));
        std::fs::write(
            &a,
            ply::to_bytes(&PointCloud::from_points(moved(&frag, &Rigid::identity(), scale))),
        )
        .unwrap();
        std::fs::write(&b, ply::to_bytes(&PointCloud::from_points(moved(&frag, &turn, scale)))).unwrap();
        results.push((scale as f64, register_json(&a, &b, &ckpt)));
    }
    let (_, base) = &results[0];
    assert_eq!(base["frame"]["rule"], "auto");
    // bench times the pair on the grid register runs it on: the same superpoints (not a grid
    // of one input unit, a metre here).
    let out = run(
        "bench",
        &[
            s(&run_dir.join("config.toml")),
            s(&dir.join("a1.ply")),
            s(&dir.join("b1.ply")),
            "--repeat",
            "1",
            "--json",
        ],
    );
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let timed: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(timed["superpoints"], base["superpoints"]);
    for (scale, r) in &results[1..] {
        assert_eq!(r["superpoints"], base["superpoints"], "scale {scale}");
        for i in 0..3 {
            for k in 0..3 {
                let (x, y) = (
                    r["transform"][i][k].as_f64().unwrap(),
                    base["transform"][i][k].as_f64().unwrap(),
                );
                assert!((x - y).abs() < 1e-3, "scale {scale}: R[{i}][{k}] {x} vs {y}");
            }
            let (x, y) = (
                r["transform"][i][3].as_f64().unwrap(),
                base["transform"][i][3].as_f64().unwrap(),
            );
            assert!(
                (x / scale - y).abs() < 1e-3,
                "scale {scale}: t[{i}] {x} vs {y} x {scale}"
            );
        }
        let u = r["frame"]["unit"].as_f64().unwrap() / base["frame"]["unit"].as_f64().unwrap();
        assert!((u / scale - 1.0).abs() < 1e-3, "unit ratio {u} at scale {scale}");
    }
    map_prepares_each_scan_once_as_register_would(&dir, &frame, &ckpt);
}

/// `map` with a checkpoint of the automatic grid prepares each scan once, in one frame for the
/// whole folder (poses.json says its unit), and registers every pair from those features:
/// each edge is what `register --voxel UNIT` gives for that pair, to the last bit.
fn map_prepares_each_scan_once_as_register_would(dir: &Path, depth_frame: &Path, ckpt: &Path) {
    let scans = dir.join("map-scans");
    std::fs::create_dir_all(&scans).unwrap();
    std::fs::copy(dir.join("a1.ply"), scans.join("a.ply")).unwrap();
    std::fs::copy(dir.join("b1.ply"), scans.join("b.ply")).unwrap();
    std::fs::copy(depth_frame, scans.join("c.png")).unwrap();
    std::fs::copy(
        depth_frame
            .parent()
            .unwrap()
            .parent()
            .unwrap()
            .join("camera_intrinsic.json"),
        scans.join("camera_intrinsic.json"),
    )
    .unwrap();
    let out_dir = dir.join("map-out");
    let out = run("map", &[s(&scans), "--checkpoint", s(ckpt), "--out", s(&out_dir)]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let poses: Value = serde_json::from_str(&std::fs::read_to_string(out_dir.join("poses.json")).unwrap()).unwrap();
    assert_eq!(poses["frame"]["centred"], true, "{}", poses["frame"]);
    let unit = poses["frame"]["unit"].as_f64().unwrap();
    let files: Vec<&str> = poses["scans"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["file"].as_str().unwrap())
        .collect();
    let mut compared = 0;
    for e in poses["edges"].as_array().unwrap() {
        let (from, to) = (e["from"].as_u64().unwrap() as usize, e["to"].as_u64().unwrap() as usize);
        let voxel = format!("{unit:?}");
        let (a, b) = (scans.join(files[from]), scans.join(files[to]));
        let args = [s(&a), s(&b), "--checkpoint", s(ckpt), "--voxel", &voxel, "--json"];
        let out = run("register", &args);
        if e["status"] == "failed" {
            assert!(!out.status.success(), "{e}");
            continue;
        }
        let r: Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(r["transform"], e["transform"], "{} -> {}", files[from], files[to]);
        assert_eq!(r["confidence"], e["confidence"]);
        compared += 1;
    }
    assert!(compared >= 2, "{compared} edges compared");
    // Past --all-pairs-up-to the folder is paired by the network's overlap score: each scan
    // with its best partner, every scan in a pair, fewer pairs than all of them.
    let out_dir = dir.join("map-partners");
    let args = [
        s(&scans),
        "--checkpoint",
        s(ckpt),
        "--out",
        s(&out_dir),
        "--all-pairs-up-to",
        "2",
        "--partners",
        "1",
    ];
    let out = run("map", &args);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("best partners by the network's overlap score"), "{err}");
    let poses: Value = serde_json::from_str(&std::fs::read_to_string(out_dir.join("poses.json")).unwrap()).unwrap();
    let edges = poses["edges"].as_array().unwrap();
    assert!((2..=3).contains(&edges.len()), "{} pairs", edges.len());
    for k in 0..3u64 {
        assert!(
            edges.iter().any(|e| e["from"] == k || e["to"] == k),
            "scan {k} in no pair"
        );
    }
}

#[test]
fn folders_without_usable_scans_are_refused_by_name() {
    let dir = common::temp_dir("scans-bad");
    let empty = dir.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let args = train_args(&empty, &dir.join("run"));
    let out = run("train", &args.iter().map(String::as_str).collect::<Vec<_>>());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("dataset.root") && err.contains(s(&empty)) && err.contains("no usable scan"),
        "{err}"
    );
    // A scan too small to cut into two views is named.
    let small: PathBuf = dir.join("small");
    std::fs::create_dir_all(&small).unwrap();
    write_xyz(
        &small.join("tiny.xyz"),
        &[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.5, 0.5, 1.0]],
    );
    let args = train_args(&small, &dir.join("run2"));
    let out = run("train", &args.iter().map(String::as_str).collect::<Vec<_>>());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("tiny.xyz") && err.contains("too few"), "{err}");
    let missing = dir.join("missing");
    let args = train_args(&missing, &dir.join("run3"));
    let out = run("train", &args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(String::from_utf8_lossy(&out.stderr).contains("not a folder"));
}
