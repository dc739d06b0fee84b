//! End-to-end tests of the binaries on the real samples of the shared data folder.

mod common;
mod runs;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use serde_json::Value;

fn run(bin: &str, args: &[&str]) -> Output {
    let exe = match bin {
        "inspect" => env!("CARGO_BIN_EXE_inspect"),
        "eval" => env!("CARGO_BIN_EXE_eval"),
        "bench" => env!("CARGO_BIN_EXE_bench"),
        "train" => env!("CARGO_BIN_EXE_train"),
        "register" => env!("CARGO_BIN_EXE_register"),
        "map" => env!("CARGO_BIN_EXE_map"),
        other => panic!("unknown binary {other}"),
    };
    Command::new(exe).args(args).output().unwrap()
}

fn ok(out: &Output) -> String {
    assert!(out.status.success(), "failed: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout.clone()).unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn inspect_reports_every_real_sample() {
    let Some(root) = common::shared_data() else { return };
    let files: Vec<(PathBuf, &str, usize)> = vec![
        (
            root.join("3dmatch/fragments/7-scenes-redkitchen_cloud_bin_0.pth"),
            "pth",
            18_977,
        ),
        (root.join("kitti/sequences_unknown/000000.bin"), "bin", 0),
        (root.join("kitti/sequences_unknown/000001.bin"), "bin", 0),
        (root.join("modelnet/ModelNet40/desk/test/desk_0201.off"), "off", 0),
    ];
    let mut args: Vec<&str> = files.iter().map(|(p, _, _)| s(p)).collect();
    args.extend([
        "--json",
        "--config",
        concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/3dmatch.toml"),
    ]);
    let json: Value = serde_json::from_str(&ok(&run("inspect", &args))).unwrap();
    let reports = json.as_array().unwrap();
    assert_eq!(reports.len(), files.len());
    for ((path, format, points), r) in files.iter().zip(reports) {
        let cloud = superreg_geometry::io::read_cloud(path, None).unwrap();
        assert_eq!(r["path"], s(path));
        assert_eq!(r["format"], *format);
        if *points > 0 {
            assert_eq!(r["points"], *points);
        }
        assert_eq!(r["points"].as_u64().unwrap() as usize, cloud.len());
        assert_eq!(r["non_finite"], 0);
        let extent = cloud.bounds().unwrap().extent();
        for k in 0..3 {
            assert!((r["extent"][k].as_f64().unwrap() - extent[k]).abs() < 1e-9);
        }
        let spacing = r["spacing"].as_f64().unwrap();
        assert!(spacing > 0.0 && spacing < 1.0, "{spacing}");
        assert!(r["hint"].as_str().unwrap().contains("config"));
    }
    // The fragment is at the 3DMatch config's density; the KITTI scan is denser than the
    // KITTI config's 0.2 m grid.
    assert!(reports[0]["suggested_voxel"].is_null());
    let kitti = ok(&run(
        "inspect",
        &[
            args[1],
            "--json",
            "--config",
            concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/kitti.toml"),
        ],
    ));
    let kitti: Value = serde_json::from_str(&kitti).unwrap();
    assert_eq!(kitti[0]["suggested_voxel"], 0.2);
    // Plain text output names the same numbers.
    let text = ok(&run("inspect", &[args[0]]));
    assert!(text.contains("18977 (0 non-finite)"), "{text}");
}

#[test]
fn inspect_errors_name_the_file() {
    let dir = common::temp_dir("inspect-errors");
    let bad = dir.join("broken.ply");
    std::fs::write(&bad, "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n").unwrap();
    let out = run("inspect", &[s(&bad)]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("broken.ply") && err.contains("line"), "{err}");
    let out = run("inspect", &[s(&dir.join("cloud.unknown"))]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("--format"));
    let cfg = dir.join("bad.toml");
    std::fs::write(&cfg, "[preprocessing]\nfirst_subsampling_dl = 0.025\nbogus = 1\n").unwrap();
    let out = run("inspect", &[s(&bad), "--config", s(&cfg)]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("bogus"));
}

/// Writes `<dir>/<scene>/est.log` for every scene from the ground truth, changed by `edit`
/// (which may drop a pair by returning `None`).
fn write_estimates(
    bench: &Path,
    dir: &Path,
    edit: impl Fn(usize, &superreg_geometry::io::threedmatch::LogEntry) -> Option<superreg_geometry::Rigid>,
) {
    use superreg_geometry::io::threedmatch::{LogEntry, read_log, write_log};
    for scene in common::SCENES {
        let gt = read_log(&bench.join(scene).join("gt.log")).unwrap();
        let est: Vec<LogEntry> = gt
            .iter()
            .enumerate()
            .filter_map(|(k, g)| edit(k, g).map(|pose| LogEntry { pose, ..g.clone() }))
            .collect();
        write_log(&dir.join(scene).join("est.log"), &est).unwrap();
    }
}

fn total_pairs(report: &Value) -> u64 {
    report["scenes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["pairs"].as_u64().unwrap())
        .sum()
}

/// The protocol's report, printed with `--json` and written to `--out DIR` (the same).
fn eval_json(bench: &Path, est: &Path, out: &Path) -> Value {
    let printed = ok(&run(
        "eval",
        &[
            "--protocol",
            "3dmatch",
            "--benchmark",
            s(bench),
            "--estimates",
            s(est),
            "--json",
            "--out",
            s(out),
        ],
    ));
    let written: Value = serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let printed: Value = serde_json::from_str(&printed).unwrap();
    assert_eq!(printed, written);
    printed
}

#[test]
fn eval_of_ground_truth_is_perfect() {
    let Some(root) = common::shared_data() else { return };
    let bench = root.join("3dmatch/benchmarks/3DMatch");
    let dir = common::temp_dir("eval-gt");
    write_estimates(&bench, &dir, |_, g| Some(g.pose));
    let j = eval_json(&bench, &dir, &dir.join("r"));
    assert_eq!(j["scenes"].as_array().unwrap().len(), 8);
    assert_eq!(total_pairs(&j), 1279);
    assert_eq!(j["mean"]["rr"], 1.0);
    assert!(j["mean"]["rre"].as_f64().unwrap() < 1e-3);
    assert!(j["mean"]["rte"].as_f64().unwrap() < 1e-9);
}

#[test]
fn eval_of_perturbed_estimates_matches_a_hand_count() {
    use superreg_geometry::Rigid;
    let Some(root) = common::shared_data() else { return };
    let bench = root.join("3dmatch/benchmarks/3DMatch");
    let dir = common::temp_dir("eval-perturbed");
    // In the ground-truth frame a translation d gives p = |d|^2 whatever gt.info says:
    // k % 4 == 0: 0.3 m (p = 0.09, failure); k % 4 == 1: 0.1 m (p = 0.01, success, RTE 0.1);
    // k % 4 == 2: dropped (failure); otherwise exact.
    write_estimates(&bench, &dir, |k, g| match k % 4 {
        0 => Some(g.pose.compose(&Rigid::from_translation([0.3, 0.0, 0.0]))),
        1 => Some(g.pose.compose(&Rigid::from_translation([0.1, 0.0, 0.0]))),
        2 => None,
        _ => Some(g.pose),
    });
    let j = eval_json(&bench, &dir, &dir.join("r"));
    let mut recalls = Vec::new();
    for (scene, row) in common::SCENES.iter().zip(j["scenes"].as_array().unwrap()) {
        let gt = superreg_geometry::io::threedmatch::read_log(&bench.join(scene).join("gt.log")).unwrap();
        let counted: Vec<usize> = (0..gt.len()).filter(|&k| gt[k].j > gt[k].i + 1).collect();
        let ok: Vec<usize> = counted.iter().copied().filter(|k| k % 4 == 1 || k % 4 == 3).collect();
        let want = ok.len() as f64 / counted.len() as f64;
        assert_eq!(row["pairs"].as_u64().unwrap() as usize, counted.len());
        assert!((row["rr"].as_f64().unwrap() - want).abs() < 1e-12, "{scene}");
        // Median RTE over successes: 0.1 for the k % 4 == 1 pairs, 0 for the exact ones.
        let mut rtes: Vec<f64> = ok.iter().map(|k| if k % 4 == 1 { 0.1 } else { 0.0 }).collect();
        rtes.sort_by(f64::total_cmp);
        let n = rtes.len();
        let median = if n % 2 == 1 {
            rtes[n / 2]
        } else {
            0.5 * (rtes[n / 2 - 1] + rtes[n / 2])
        };
        // gt.log rotations are orthonormal to ~1e-4, so R_gt (0.1, 0, 0) has length 0.1 +- 1e-5.
        assert!(
            (row["rte"].as_f64().unwrap() - median).abs() < 1e-4,
            "{scene}: {} vs {median}",
            row["rte"]
        );
        recalls.push(want);
    }
    let mean = recalls.iter().sum::<f64>() / 8.0;
    assert!((j["mean"]["rr"].as_f64().unwrap() - mean).abs() < 1e-12);
}

#[test]
fn lomatch_counts_the_all_zero_information_pair_as_a_failure() {
    let Some(root) = common::shared_data() else { return };
    let bench = root.join("3dmatch/benchmarks/3DLoMatch");
    let dir = common::temp_dir("eval-lomatch");
    write_estimates(&bench, &dir, |_, g| Some(g.pose));
    let j = eval_json(&bench, &dir, &dir.join("r"));
    for row in j["scenes"].as_array().unwrap() {
        let want = if row["name"] == "sun3d-home_md-home_md_scan9_2012_sep_30" {
            221.0 / 222.0
        } else {
            1.0
        };
        assert!((row["rr"].as_f64().unwrap() - want).abs() < 1e-12, "{row}");
    }
    assert_eq!(total_pairs(&j), 1726);
}

#[test]
fn eval_errors_name_the_file_and_line() {
    let Some(root) = common::shared_data() else { return };
    let bench = root.join("3dmatch/benchmarks/3DMatch");
    let dir = common::temp_dir("eval-bad");
    write_estimates(&bench, &dir, |_, g| Some(g.pose));
    let bad = dir.join(common::SCENES[0]).join("est.log");
    std::fs::write(&bad, "0 1 -1\n1 0 0 0\n0 1 0 0\n0 0 1 oops\n0 0 0 1\n").unwrap();
    let refused = |protocol: &str, est: &Path| {
        let out = run(
            "eval",
            &["--protocol", protocol, "--benchmark", s(&bench), "--estimates", s(est)],
        );
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let err = refused("3dmatch", &dir);
    assert!(
        err.contains("est.log") && err.contains("line 4") && err.contains("oops"),
        "{err}"
    );
    // A missing or empty estimates folder is an error naming it, not a table of 0 %.
    for (missing, says) in [
        (dir.join("nope"), "no such folder"),
        (dir.join(common::SCENES[0]), "none of the benchmark's 8 scenes"),
    ] {
        let err = refused("3dlomatch", &missing);
        assert!(err.contains(s(&missing)) && err.contains(says), "{err}");
    }
}

#[test]
fn bench_reports_every_stage_as_json() {
    let Some(root) = common::shared_data() else { return };
    use superreg_geometry::io::{off, ply};
    let mesh =
        off::parse(&std::fs::read(root.join("modelnet/ModelNet40/monitor/test/monitor_0466.off")).unwrap()).unwrap();
    let dir = common::temp_dir("bench");
    // A ModelNet-size pair in the unit sphere, in two formats.
    let mut paths = Vec::new();
    for (seed, name) in [(1, "src.ply"), (2, "tgt.xyz")] {
        let mut c = superreg_geometry::mesh::sample_surface(&mesh, 717, seed).unwrap();
        let centre = c.centroid().unwrap();
        let scale = c.bounds().unwrap().diagonal() / 2.0;
        for p in &mut c.points {
            *p = std::array::from_fn(|k| ((p[k] as f64 - centre[k]) / scale) as f32);
        }
        let path = dir.join(name);
        if name.ends_with(".ply") {
            ply::write(&path, &c).unwrap();
        } else {
            let text: String = c
                .points
                .iter()
                .map(|p| format!("{} {} {}\n", p[0], p[1], p[2]))
                .collect();
            std::fs::write(&path, text).unwrap();
        }
        paths.push(path);
    }
    let cfg = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/modelnet.toml");
    let out = ok(&run(
        "bench",
        &["--config", cfg, s(&paths[0]), s(&paths[1]), "--repeat", "1", "--json"],
    ));
    let j: Value = serde_json::from_str(&out).unwrap();
    for stage in ["preprocess", "backbone", "transformer", "head"] {
        assert!(j["stages"][stage].as_f64().unwrap() > 0.0, "{stage}");
    }
    assert!(j["total"].as_f64().unwrap() > 0.0);
    assert!(j["peak_rss_mb"].as_f64().unwrap() > 1.0);
    let sp = j["superpoints"].as_array().unwrap();
    assert!(sp.iter().all(|v| v.as_u64().unwrap() > 10), "{sp:?}");
}

#[test]
fn train_writes_a_summary_and_names_it_last() {
    let dir = common::temp_dir("train-cli");
    let cfg = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/demo.toml");
    let run_dir = dir.join("run");
    // The demo config, shrunk to seconds: a tiny model, a few pairs, two steps.
    let sets = [
        "dataset.train_shapes=4",
        "dataset.val_shapes=2",
        "dataset.test_shapes=3",
        "training.max_steps=2",
        "training.batch_size=2",
        "model.architecture=[\"simple\", \"resnetb_strided\"]",
        "model.first_feats_dim=8",
        "model.d_model=16",
        "model.heads=2",
        "model.d_ff=16",
        "model.transformer_layers=1",
    ];
    let mut args = vec![cfg, "--out", s(&run_dir)];
    for set in &sets {
        args.extend(["--set", set]);
    }
    let out = ok(&run("train", &args));
    let last = out.lines().last().unwrap();
    assert_eq!(Path::new(last), run_dir.join("summary.json"));
    let j: Value = serde_json::from_str(&std::fs::read_to_string(last).unwrap()).unwrap();
    for m in ["untrained", "trained"] {
        assert_eq!(j[m]["pairs"], 3, "{m}");
        let rate = j[m]["success_rate"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&rate));
        assert!(j[m]["rre_mean"].as_f64().unwrap() >= 0.0 && j[m]["rte_mean"].as_f64().unwrap() >= 0.0);
    }
    assert!(j["seconds"].as_f64().unwrap() > 0.0);
    assert_eq!(j["run_dir"], s(&run_dir));
    let resolved = superreg_train::config::Config::load(&run_dir.join("config.toml")).unwrap();
    assert_eq!(resolved.model.transformer.d_model, 16);
    eval_and_register_agree(&resolved, &run_dir, &j);
    // Unknown keys and bad values fail with the key's name.
    let bad = run(
        "train",
        &[cfg, "--out", s(&dir.join("bad")), "--set", "training.epochz=3"],
    );
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("epochz"));
    let bad = run(
        "train",
        &[cfg, "--out", s(&dir.join("bad")), "--set", "optimizer.lr=-1"],
    );
    assert!(String::from_utf8_lossy(&bad.stderr).contains("optimizer.lr"));
}

/// `eval` on the trained demo checkpoint reproduces the summary's test figures, and `register`
/// on test pair 1, written as a PLY and a NPY file, gives the transform `eval` gave that pair.
fn eval_and_register_agree(cfg: &superreg_train::config::Config, run_dir: &Path, summary: &Value) {
    use superreg_data::PairDataset;
    use superreg_data::demo::{DemoDataset, Split};
    use superreg_geometry::PointCloud;
    use superreg_geometry::io::{npy, ply};
    let ckpt = run_dir.join("best.ckpt");
    let out_dir = run_dir.join("eval");
    // The run's own resolved config: what the checkpoint is evaluated with.
    let cfg_file = run_dir.join("config.toml");
    let out = ok(&run(
        "eval",
        &[s(&cfg_file), "--checkpoint", s(&ckpt), "--out", s(&out_dir)],
    ));
    assert_eq!(
        Path::new(out.lines().last().unwrap()),
        out_dir.join("report.json"),
        "{out}"
    );
    let report: Value = serde_json::from_str(&std::fs::read_to_string(out_dir.join("report.json")).unwrap()).unwrap();
    // The pipeline's figures are register's, as the end of training scored the test pairs
    // through register; the pair loop's are the summary's own.
    for key in ["success_rate", "rre_mean", "rte_mean"] {
        assert_eq!(report["summary"][key], summary["confidence"]["register"][key], "{key}");
        assert_eq!(report["pair_loop"][key], summary["trained"][key], "{key}");
    }
    // The demo ends with ICP (`[register] refine`): the network's own figures come too.
    assert_eq!(cfg.register.refine, superreg_train::config::Refine::Icp);
    assert_eq!(report["network_summary"]["pairs"], 3, "{report}");
    assert!(report["time_per_pair"]["refine"].as_f64().unwrap() > 0.0);
    // The network alone, computed beside the pipeline (top-k on the host, in f64), equals the
    // pair loop run with the paper's inference itself (the model's own top-k Kabsch).
    let paper: Value = serde_json::from_str(&ok(&run(
        "eval",
        &[
            s(&cfg_file),
            "--checkpoint",
            s(&ckpt),
            "--filter",
            "top_k",
            "--set",
            "register.refine=\"none\"",
            "--json",
        ],
    )))
    .unwrap();
    let (alone, itself) = (&report["network_top_k"], &paper["pair_loop"]);
    assert_eq!(alone["success_rate"], itself["success_rate"], "{alone} {itself}");
    for key in ["rre_mean", "rte_mean"] {
        let (a, b) = (alone[key].as_f64().unwrap(), itself[key].as_f64().unwrap());
        assert!((a - b).abs() < 1e-3 * b.max(1.0), "{key}: {a} vs {b}");
    }
    assert_eq!(summary["trained"]["network_top_k"]["pairs"], 3);
    assert!(
        report["protocol"]["chamfer_distance"].as_f64().unwrap() >= 0.0,
        "{report}"
    );
    assert!(
        std::fs::read_to_string(out_dir.join("pairs.csv"))
            .unwrap()
            .lines()
            .count()
            == 4
    );
    let pairs: Value = serde_json::from_str(&std::fs::read_to_string(out_dir.join("pairs.json")).unwrap()).unwrap();
    let est = &pairs[1]["est"];
    let Some(superreg_train::config::DatasetSection::Demo(superreg_train::datasets::demo::DemoSection {
        test_shapes,
        p_keep,
        ..
    })) = &cfg.dataset
    else {
        panic!()
    };
    let pair = DemoDataset::new(Split::Test, *test_shapes, cfg.seed, *p_keep)
        .get(1, superreg_train::score::eval_seed(cfg.seed, 1))
        .unwrap();
    let (src, tgt) = (run_dir.join("src.ply"), run_dir.join("tgt.npy"));
    std::fs::write(&src, ply::to_bytes(&PointCloud::from_points(pair.src))).unwrap();
    std::fs::write(
        &tgt,
        npy::cloud_to_bytes(&PointCloud::from_points(pair.tgt), npy::Dtype::F32),
    )
    .unwrap();
    let aligned = run_dir.join("aligned.ply");
    let (picture, colored) = (run_dir.join("pair.png"), run_dir.join("pair.ply"));
    let args = [
        s(&src),
        s(&tgt),
        "--checkpoint",
        s(&ckpt),
        "--json",
        "--out",
        s(&aligned),
        "--picture",
        s(&picture),
        "--colored-ply",
        s(&colored),
    ];
    let r: Value = serde_json::from_str(&ok(&run("register", &args))).unwrap();
    let png = png::Decoder::new(std::io::Cursor::new(std::fs::read(&picture).unwrap()))
        .read_info()
        .unwrap();
    assert_eq!((png.info().width, png.info().height), (1280, 640));
    assert_eq!(ply::parse(&std::fs::read(&colored).unwrap()).unwrap().len(), 2 * 717);
    // The charts of eval: every correspondence of the 3 pairs in the histogram's bars.
    let svg = std::fs::read_to_string(out_dir.join("weights.svg")).unwrap();
    let total: usize = svg
        .split("<title>")
        .skip(1)
        .map(|t| {
            t.split("</title>")
                .next()
                .unwrap()
                .rsplit(": ")
                .next()
                .unwrap()
                .parse::<f64>()
                .unwrap() as usize
        })
        .sum();
    assert!(svg.contains(&format!("({total} correspondences)")), "{total}");
    assert!(total >= 3 * 3, "{total}");
    assert!(
        std::fs::read_to_string(out_dir.join("recall_overlap.svg"))
            .unwrap()
            .contains("(3 pairs)")
    );
    for i in 0..4 {
        for k in 0..4 {
            let (a, b) = (r["transform"][i][k].as_f64().unwrap(), est[i][k].as_f64().unwrap());
            assert!((a - b).abs() < 1e-4, "register {a} vs eval {b} at ({i}, {k})");
        }
    }
    assert!(r["correspondences"].as_u64().unwrap() >= 3);
    let overlap = r["predicted_overlap"][0].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&overlap));
    assert_eq!(ply::parse(&std::fs::read(&aligned).unwrap()).unwrap().len(), 717);
    // A missing checkpoint is an error naming it.
    let bad = run(
        "register",
        &[s(&src), s(&tgt), "--checkpoint", s(&run_dir.join("nope.ckpt"))],
    );
    assert!(String::from_utf8_lossy(&bad.stderr).contains("nope.ckpt"));
    register_outputs_and_options(&ckpt, &src, &tgt, run_dir);
    register_refuses_what_it_cannot_compute(&ckpt, &src, &tgt, run_dir);
    inspect_folders_checkpoints_and_colours(run_dir);
    map_writes_every_output_and_refuses_bad_folders(&ckpt, &src, &tgt, run_dir);
}

/// `map` on a folder of three scans (the test pair and the target moved, one of them a depth
/// image) writes every output with a pose for each scan and a fate for each pair; a folder of
/// one readable scan, an output inside the scans' folder and a missing folder are refused by
/// name, an unreadable file is named and left out.
fn map_writes_every_output_and_refuses_bad_folders(ckpt: &Path, src: &Path, tgt: &Path, dir: &Path) {
    use superreg_geometry::io::{depth, read_cloud, write_cloud};
    let scans = dir.join("map-scans");
    std::fs::create_dir_all(&scans).unwrap();
    std::fs::copy(src, scans.join("a.ply")).unwrap();
    let t = read_cloud(tgt, None).unwrap();
    write_cloud(&scans.join("b.pcd"), &t).unwrap();
    // A 4 x 3 depth frame beside its camera: 12 points on a plane 1 m away.
    std::fs::write(scans.join("c.png"), depth::encode(&[1000; 12], 4, 3)).unwrap();
    std::fs::write(
        scans.join("intrinsic.json"),
        r#"{"width": 4, "height": 3, "intrinsic_matrix": [2, 0, 0, 0, 2, 0, 1.5, 1, 1], "depth_scale": 1000}"#,
    )
    .unwrap();
    std::fs::write(scans.join("broken.ply"), "ply\nnonsense").unwrap();
    let out_dir = dir.join("map-out");
    let out = run("map", &[s(&scans), "--checkpoint", s(ckpt), "--out", s(&out_dir)]);
    let text = ok(&out);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("broken.ply") && err.contains("left out"), "{err}");
    assert!(text.contains("3 scans, 3 pairs"), "{text}");
    let poses: Value = serde_json::from_str(&std::fs::read_to_string(out_dir.join("poses.json")).unwrap()).unwrap();
    let files: Vec<&str> = poses["scans"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["file"].as_str().unwrap())
        .collect();
    assert_eq!(files, ["a.ply", "b.pcd", "c.png"]);
    let edges = poses["edges"].as_array().unwrap();
    assert_eq!(edges.len(), 3);
    for e in edges {
        let status = e["status"].as_str().unwrap();
        assert!(["kept", "pruned", "failed"].contains(&status), "{e}");
    }
    assert_eq!(
        poses["scans"][0]["pose"][0][0].as_f64(),
        Some(1.0),
        "the first scan is the map frame"
    );
    let groups = poses["groups"].as_u64().unwrap() as usize;
    let in_first = poses["scans"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|s| s["group"] == 0)
        .count();
    let log = std::fs::read_to_string(out_dir.join("trajectory.log")).unwrap();
    assert_eq!(log.lines().count(), 5 * in_first, "{log}");
    assert_eq!(
        std::fs::read_to_string(out_dir.join("edges.csv"))
            .unwrap()
            .lines()
            .count(),
        4
    );
    for group in 0..groups {
        let suffix = if group == 0 {
            String::new()
        } else {
            format!("-group-{group}")
        };
        assert!(
            !read_cloud(&out_dir.join(format!("map{suffix}.ply")), None)
                .unwrap()
                .is_empty()
        );
        assert!(out_dir.join(format!("map{suffix}.png")).is_file());
    }
    // Refusals, each naming what is wrong.
    let lone = dir.join("map-lone");
    std::fs::create_dir_all(&lone).unwrap();
    std::fs::copy(src, lone.join("only.ply")).unwrap();
    for (args, expected) in [
        (
            vec![s(&lone), "--checkpoint", s(ckpt)],
            "at least two readable scans, found 1",
        ),
        (
            vec![s(&scans), "--checkpoint", s(ckpt), "--out", s(&scans.join("out"))],
            "inside the scans' folder",
        ),
        (
            vec!["/nonexistent/scans", "--checkpoint", s(ckpt)],
            "/nonexistent/scans",
        ),
        // An object-scale checkpoint frames each pair by both its clouds: no partners by score.
        (
            vec![
                s(&scans),
                "--checkpoint",
                s(ckpt),
                "--out",
                s(&dir.join("map-partners")),
                "--all-pairs-up-to",
                "2",
            ],
            "pass --sequential",
        ),
    ] {
        let out = run("map", &args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(expected), "{args:?}: {err}");
    }
    assert!(
        !lone.with_file_name("map-lone-map").exists(),
        "nothing written for a refused folder"
    );
}

/// What a user's files bring that no computation can hold is refused before the work, by name:
/// coordinates past f32's range (the transform came back NaN, "not likely wrong"), a cloud of 3
/// points (confidence 1.00), an output that cannot be written (found after the work, and the
/// transform lost); `--init` reads `#` comments and `register --json`'s own output.
fn register_refuses_what_it_cannot_compute(ckpt: &Path, src: &Path, tgt: &Path, dir: &Path) {
    use superreg_geometry::PointCloud;
    use superreg_geometry::io::{read_cloud, write_cloud};
    let register = |a: &Path, b: &Path, extra: &[&str]| {
        let mut args = vec![s(a), s(b), "--checkpoint", s(ckpt)];
        args.extend(extra);
        run("register", &args)
    };
    let plain = read_cloud(src, None).unwrap();
    let huge = dir.join("huge.xyz");
    write_cloud(
        &huge,
        &PointCloud::from_points(plain.points.iter().map(|p| p.map(|v| v * 1e30)).collect()),
    )
    .unwrap();
    let out = register(&huge, tgt, &["--json"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && out.stdout.is_empty(), "{err}");
    assert!(
        err.contains("source") && err.contains("e30") && err.contains("f32"),
        "{err}"
    );
    let three = dir.join("three.xyz");
    std::fs::write(&three, "0 0 0\n0.5 0 0\n0 0.5 0\n").unwrap();
    for (a, b) in [(three.as_path(), tgt), (tgt, three.as_path())] {
        let out = register(a, b, &["--json"]);
        let err = String::from_utf8_lossy(&out.stderr);
        if out.status.success() {
            let j: Value = serde_json::from_slice(&out.stdout).unwrap();
            assert!(
                j["likely_wrong"].as_bool().unwrap() && j["confidence"].as_f64().unwrap() < 0.5,
                "{j}"
            );
        } else {
            assert!(err.contains("too few to determine a pose"), "{err}");
        }
    }
    // An output in a "folder" that is a file: refused before the work, nothing printed.
    let blocker = dir.join("a-file");
    std::fs::write(&blocker, "").unwrap();
    for flag in ["--out", "--colored-ply", "--picture"] {
        let name = if flag == "--picture" { "x.png" } else { "x.ply" };
        let target = blocker.join(name);
        let out = register(src, tgt, &[flag, s(&target)]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && out.stdout.is_empty(), "{flag}: {err}");
        assert!(err.contains(flag) && err.contains("is not a folder"), "{flag}: {err}");
    }
    // --init: a commented matrix, and the JSON `register --json` printed, give one transform.
    let json = register(src, tgt, &["--json"]);
    let printed = dir.join("printed.json");
    std::fs::write(&printed, &json.stdout).unwrap();
    let commented = dir.join("commented.txt");
    std::fs::write(&commented, "# a guess\n1 0 0 0 # row 1\n0 1 0 0\n0 0 1 0\n0 0 0 1\n").unwrap();
    let plain_json: Value = serde_json::from_slice(&json.stdout).unwrap();
    for init in [&commented, &printed] {
        let out = register(src, tgt, &["--json", "--init", s(init)]);
        assert!(
            out.status.success(),
            "{}: {}",
            init.display(),
            String::from_utf8_lossy(&out.stderr)
        );
        let j: Value = serde_json::from_slice(&out.stdout).unwrap();
        assert!(j["transform"].is_array(), "{j}");
        if init == &commented {
            assert_eq!(
                j["transform"], plain_json["transform"],
                "the identity guess changes nothing"
            );
        }
    }
}

/// `register`'s confidence, its outputs in the format their names say (normals and colours
/// kept), `--init` and the ICP options.
fn register_outputs_and_options(ckpt: &Path, src: &Path, tgt: &Path, dir: &Path) {
    use superreg_geometry::PointCloud;
    use superreg_geometry::io::{read_cloud, write_cloud};
    let plain = read_cloud(src, None).unwrap();
    let n = plain.len();
    let rich = PointCloud {
        normals: Some(
            (0..n)
                .map(|i| if i % 2 == 0 { [0.0, 0.0, 1.0] } else { [0.6, 0.8, 0.0] })
                .collect(),
        ),
        colors: Some((0..n).map(|i| [(i % 256) as u8, 7, 200]).collect()),
        ..plain.clone()
    };
    let rich_path = dir.join("rich.ply");
    write_cloud(&rich_path, &rich).unwrap();
    let register = |source: &Path, extra: &[&str]| -> Value {
        let mut args = vec![s(source), s(tgt), "--checkpoint", s(ckpt), "--json", "--scale", "none"];
        args.extend(extra);
        serde_json::from_str(&ok(&run("register", &args))).unwrap()
    };
    let json = |extra: &[&str]| -> Value { register(&rich_path, extra) };
    let base = json(&[]);
    let c = base["confidence"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&c), "{base}");
    assert_eq!(base["likely_wrong"].as_bool().unwrap(), c < 0.5);
    let warned = base["warnings"]
        .as_array()
        .unwrap()
        .iter()
        .any(|w| w.as_str().unwrap().contains("likely wrong"));
    assert_eq!(warned, c < 0.5);
    // The demo's own kind of pair is at the checkpoint's density: no resampling advice.
    assert!(
        !base["warnings"]
            .as_array()
            .unwrap()
            .iter()
            .any(|w| w.as_str().unwrap().contains("--voxel")),
        "{base}"
    );
    let e = &base["evidence"];
    for k in ["agreement", "all_agreement", "inlier_ratio"] {
        assert!((0.0..=1.0).contains(&e[k].as_f64().unwrap()), "{k}: {e}");
    }
    assert!(e["cell"].as_f64().unwrap() > 0.0 && e["residual"].as_f64().unwrap() >= 0.0);
    let transform = |v: &Value| {
        superreg_geometry::Rigid::from_rows4(&std::array::from_fn(|i| {
            std::array::from_fn(|k| v["transform"][i][k].as_f64().unwrap())
        }))
    };
    let pose = transform(&base);
    // Each output in its named format, with the input's normals and colours.
    for name in ["out.pcd", "out.xyz", "out.csv", "out.ply"] {
        let path = dir.join(name);
        json(&["--out", s(&path)]);
        let back = read_cloud(&path, None).unwrap();
        assert_eq!(back.len(), n, "{name}");
        assert_eq!(back.colors, rich.colors, "{name}: colours kept");
        let normals = back.normals.as_ref().unwrap_or_else(|| panic!("{name}: normals kept"));
        let want = rich.transformed(&pose);
        let close = |a: [f32; 3], b: [f32; 3]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-4);
        for i in [0, 1, n - 1] {
            assert!(close(back.points[i], want.points[i]), "{name}: point {i}");
            assert!(
                close(normals[i], want.normals.as_ref().unwrap()[i]),
                "{name}: normal {i}"
            );
        }
    }
    assert!(
        std::fs::read(dir.join("out.pcd")).unwrap().starts_with(b"# .PCD"),
        "a PCD header"
    );
    // --init G on the source moved by G^-1 gives the same pair to the network: T' = T G.
    let g = superreg_geometry::Rigid::from_axis_angle([0.3, -0.5, 0.8], 0.6)
        .compose(&superreg_geometry::Rigid::from_translation([0.2, 0.1, -0.3]));
    let moved = dir.join("moved.ply");
    write_cloud(&moved, &plain.transformed(&g.inverse())).unwrap();
    let init = dir.join("init.txt");
    let rows = g.to_rows4();
    std::fs::write(
        &init,
        rows.iter()
            .map(|r| r.map(|v| format!("{v:.17}")).join(" "))
            .collect::<Vec<_>>()
            .join("\n"),
    )
    .unwrap();
    let with_init = register(&moved, &["--init", s(&init)]);
    let want = pose.compose(&g).to_rows4();
    for i in 0..3 {
        for k in 0..4 {
            let got = with_init["transform"][i][k].as_f64().unwrap();
            assert!((got - want[i][k]).abs() < 1e-3, "({i}, {k}): {got} vs {}", want[i][k]);
        }
    }
    std::fs::write(&init, "1 0 0 0\n0 2 0 0\n0 0 1 0\n0 0 0 1\n").unwrap();
    let bad = run(
        "register",
        &[s(&moved), s(tgt), "--checkpoint", s(ckpt), "--init", s(&init)],
    );
    assert!(String::from_utf8_lossy(&bad.stderr).contains("not a rigid transform"));
    // ICP with its threshold in input units and its iterations.
    let icp = register(
        &moved,
        &["--refine", "icp", "--icp-threshold", "0.2", "--icp-iterations", "5"],
    );
    assert!((0.0..=1.0).contains(&icp["icp_fitness"].as_f64().unwrap()));
}

/// `inspect` on a folder (every cloud and checkpoint under it), colours, an OFF mesh sampled,
/// and a bad file reported while the others still are.
fn inspect_folders_checkpoints_and_colours(run_dir: &Path) {
    let folder = run_dir.join("inspect");
    std::fs::create_dir_all(folder.join("sub")).unwrap();
    std::fs::copy(run_dir.join("rich.ply"), folder.join("sub/rich.ply")).unwrap();
    std::fs::copy(run_dir.join("best.ckpt"), folder.join("best.ckpt")).unwrap();
    std::fs::write(folder.join("broken.pcd"), "# .PCD v0.7\nFIELDS x y z\n").unwrap();
    std::fs::write(folder.join("notes.md"), "not a cloud").unwrap();
    let mesh = folder.join("tri.off");
    std::fs::write(&mesh, "OFF\n4 2 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n3 0 1 2\n3 0 2 3\n").unwrap();
    let out = run("inspect", &[s(&folder), "--json"]);
    assert_eq!(out.status.code(), Some(1), "one file failed");
    assert!(String::from_utf8_lossy(&out.stderr).contains("broken.pcd"));
    let j: Value = serde_json::from_slice(&out.stdout).unwrap();
    let all = j.as_array().unwrap();
    assert_eq!(all.len(), 4, "the cloud files and the checkpoint, not notes.md: {j}");
    let by = |end: &str| all.iter().find(|r| r["path"].as_str().unwrap().ends_with(end)).unwrap();
    assert!(by("broken.pcd")["error"].as_str().is_some());
    assert_eq!(by("rich.ply")["has_colors"], true);
    assert_eq!(by("rich.ply")["has_normals"], true);
    let off = by("tri.off");
    assert_eq!(off["points"], 100_000);
    assert!(off["spacing"].as_f64().unwrap() > 0.0, "{off}");
    let ck = by("best.ckpt");
    assert_eq!(ck["format"], "checkpoint");
    assert_eq!(ck["header"]["position"]["step"], 2);
    assert!(ck["has_optimizer"].as_bool().unwrap());
    let text = ok(&run("inspect", &[s(&folder.join("best.ckpt"))]));
    assert!(text.contains("step 2") && text.contains("[model]"), "{text}");
    // The run's own confidence fit, on its two validation pairs.
    assert!(text.contains("confidence  its own fit on 2 validation pairs"), "{text}");
}

/// The tiny demo run of these tests, `steps` pairs for two epochs of batch 2.
fn tiny_sets(train_pairs: usize) -> Vec<String> {
    [
        format!("dataset.train_shapes={train_pairs}"),
        "dataset.val_shapes=2".into(),
        "dataset.test_shapes=3".into(),
        "training.epochs=2".into(),
        "training.batch_size=2".into(),
        "model.architecture=[\"simple\", \"resnetb_strided\"]".into(),
        "model.first_feats_dim=8".into(),
        "model.d_model=16".into(),
        "model.heads=2".into(),
        "model.d_ff=16".into(),
        "model.transformer_layers=1".into(),
    ]
    .into_iter()
    .collect()
}

fn with_sets<'a>(mut args: Vec<&'a str>, sets: &'a [String]) -> Vec<&'a str> {
    for set in sets {
        args.extend(["--set", set.as_str()]);
    }
    args
}

/// A run is never lost: an existing run folder is refused unless --overwrite; a refused
/// --resume writes nothing and names every differing key that changes training; Ctrl-C writes
/// the step reached, says how to resume, exits 130; the resumed run ends with the
/// uninterrupted run's metrics; resuming a finished run says so.
#[test]
fn train_never_loses_a_run_and_resumes_after_ctrl_c() {
    let dir = common::temp_dir("train-safety");
    let cfg = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/demo.toml");
    let sets = tiny_sets(200);
    let (full, int) = (dir.join("full"), dir.join("int"));
    ok(&run("train", &with_sets(vec![cfg, "--out", s(&full)], &sets)));
    // Interrupted a few steps in.
    let child = Command::new(env!("CARGO_BIN_EXE_train"))
        .args(with_sets(vec![cfg, "--out", s(&int)], &sets))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let start = std::time::Instant::now();
    while std::fs::read_to_string(int.join("metrics.jsonl")).map_or(0, |t| t.lines().count()) < 3 {
        assert!(start.elapsed().as_secs() < 120, "the run never started");
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    let killed = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(130), "{err}");
    assert!(err.contains(&format!("train --resume {}", int.display())), "{err}");
    let done = runs::metrics(&int).len();
    assert!((3..200).contains(&done), "interrupted after {done} steps");
    assert!(int.join("last.ckpt").is_file());
    // The same command again: refused, nothing touched.
    let config_before = std::fs::read(int.join("config.toml")).unwrap();
    let again = run("train", &with_sets(vec![cfg, "--out", s(&int)], &sets));
    assert!(!again.status.success());
    let err = String::from_utf8_lossy(&again.stderr);
    assert!(
        err.contains("already holds a run") && err.contains("--overwrite"),
        "{err}"
    );
    assert_eq!(runs::metrics(&int).len(), done);
    // A resume with other training settings: refused, every key named, nothing written.
    let other = [
        "model.d_model=32".to_string(),
        "training.batch_size=4".to_string(),
        "dataset.test_shapes=5".to_string(),
    ];
    let refused = run("train", &with_sets(vec!["--resume", s(&int)], &other));
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success());
    assert!(
        err.contains("2 settings")
            && err.contains("model.d_model = 32 here, 16 there")
            && err.contains("training.batch_size"),
        "{err}"
    );
    assert!(
        !err.contains("test_shapes"),
        "the test split does not change training: {err}"
    );
    assert_eq!(std::fs::read(int.join("config.toml")).unwrap(), config_before);
    // A folder that is not a run: refused, not created.
    let missing = dir.join("missing");
    assert!(!run("train", &["--resume", s(&missing)]).status.success());
    assert!(!missing.exists());
    // The resume as documented, from the config the run was started with (its `model.frames =
    // "auto"` against the checkpoint's resolved value), with settings that do not change
    // training.
    let mut keep = sets.clone();
    keep.extend(["training.workers=1".to_string(), "dataset.test_shapes=4".to_string()]);
    ok(&run("train", &with_sets(vec![cfg, "--resume", s(&int)], &keep)));
    assert_eq!(
        runs::metrics(&int),
        runs::metrics(&full),
        "the resumed run retraces the uninterrupted one"
    );
    let summary: Value = serde_json::from_str(&std::fs::read_to_string(int.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["trained"]["pairs"], 4);
    assert!(summary["seconds"].as_f64().unwrap() > summary["session_seconds"].as_f64().unwrap());
    // Resuming the finished run says so.
    let finished = run("train", &["--resume", s(&int)]);
    assert!(String::from_utf8_lossy(&finished.stderr).contains("the run has finished"));
    // --overwrite starts over.
    let small = tiny_sets(6);
    ok(&run(
        "train",
        &with_sets(vec![cfg, "--out", s(&int), "--overwrite"], &small),
    ));
    assert_eq!(runs::metrics(&int).len(), 6 + 1, "6 steps and one validation line");
}

/// Every binary: `--version`, help on every argument, bad numbers and values refused by the
/// flag's name, a user error as one line with each cause once and no backtrace.
#[test]
fn every_binary_has_one_command_line_shape() {
    for bin in ["train", "eval", "register", "inspect", "bench", "map"] {
        let v = ok(&run(bin, &["--version"]));
        assert!(v.starts_with(&format!("{bin} 0.")), "{v}");
        let help = ok(&run(bin, &["-h"]));
        for line in help.lines().filter(|l| l.starts_with("  ")) {
            let spec = line.trim_start();
            let described = spec.split("  ").filter(|p| !p.trim().is_empty()).count() >= 2;
            assert!(described, "{bin}: no help for `{spec}`");
        }
    }
    let demo = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/demo.toml");
    let a = "a.ply";
    for (args, flag) in [
        (vec![a, a, "--checkpoint", "x.ckpt", "--voxel", "nan"], "--voxel"),
        (vec![a, a, "--checkpoint", "x.ckpt", "--voxel", "0"], "--voxel"),
        (
            vec![a, a, "--checkpoint", "x.ckpt", "--icp-threshold", "-1"],
            "--icp-threshold",
        ),
        (vec![a, a, "--checkpoint", "x.ckpt", "--matcher", "bogus"], "--matcher"),
        (vec![a, a, "--checkpoint", "x.ckpt", "--picture", "x.jpg"], "--picture"),
        (vec![a, a, "--checkpoint", "x.ckpt", "--out", "x.las"], "--out"),
    ] {
        let out = run("register", &args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(flag), "{args:?}: {err}");
        assert!(!err.contains("demo.toml"), "{err}");
    }
    if !superreg_kernels::precision::Precision::Bf16.supported_on(&superreg_model::inference_device()) {
        for (bin, args) in [
            ("eval", vec![demo, "--checkpoint", "x.ckpt", "--precision", "bf16"]),
            ("bench", vec![demo, a, a, "--precision", "bf16"]),
        ] {
            let out = run(bin, &args);
            let err = String::from_utf8_lossy(&out.stderr);
            assert!(
                err.contains("--precision bf16") && !err.contains("invalid config"),
                "{bin}: {err}"
            );
        }
    }
    let out = run("eval", &[demo, "--checkpoint", "x.ckpt", "--filter", "bogus"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--filter") && !err.contains("invalid config"), "{err}");
    let out = run("train", &[demo, "--set", "training.epochs=abc"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--set") && err.contains("training.epochs: expected a whole number") && !err.contains("demo.toml"),
        "{err}"
    );
    // A missing file: one line, its cause once, no backtrace even when asked for one.
    let out = Command::new(env!("CARGO_BIN_EXE_register"))
        .args([
            "/nonexistent/a.ply",
            "/nonexistent/b.ply",
            "--checkpoint",
            "/nonexistent/c.ckpt",
        ])
        .env("RUST_BACKTRACE", "1")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.starts_with("error: /nonexistent/c.ckpt"), "{err}");
    assert_eq!(err.matches("No such file").count(), 1, "{err}");
}
