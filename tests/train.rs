//! Training on the embedded demo with a tiny config: an interrupted and resumed run retraces
//! the uninterrupted one exactly, checkpoints from another config are refused by name, a run
//! starts from another run's weights by `training.init` (and is scored against them), and
//! non-finite steps are skipped and then stop the run.

mod common;
mod runs;

use std::path::Path;

use serde_json::Value;
use superreg_data::demo::{DemoDataset, Split};
use superreg_geometry::transform::Rigid;
use superreg_train::config::Config;
use superreg_train::loader::prepare;
use superreg_train::trainer::{Trainer, train};

/// The demo on a tiny network: 6 pairs, two epochs of batch 2.
fn tiny() -> String {
    format!(
        r#"
seed = 3
[dataset]
kind = "demo"
train_shapes = 6
val_shapes = 2
test_shapes = 2
[preprocessing]
first_subsampling_dl = 0.08
voxelize_input = false
num_levels = 2
conv_radius = 2.5
kp_extent = 2.0
neighborhood_limits = [16, 16]
{model}[optimizer]
lr = 1e-3
lr_step = 4
lr_gamma = 0.5
[training]
epochs = 2
batch_size = 2
workers = 2
queue = 2
checkpoint_every = 100
"#,
        model = common::TINY_MODEL
    )
}

#[test]
fn resumed_run_equals_the_uninterrupted_one() {
    let dir = common::temp_dir("resume");
    let cfg = Config::parse(&tiny()).unwrap();
    let full = dir.join("full");
    let end = train(&cfg, &full, None).unwrap();
    assert_eq!(end.position.step, 6);
    let part = dir.join("part");
    let stopped = Config::parse_with(&tiny(), &["training.max_steps=4".into()]).unwrap();
    assert_eq!(train(&stopped, &part, None).unwrap().position.step, 4);
    let resumed = train(&cfg, &part, Some(&part.join("last.ckpt"))).unwrap();
    assert_eq!(resumed.position.step, 6);
    let (a, b) = (runs::metrics(&full), runs::metrics(&part));
    let steps = |v: &[Value]| {
        v.iter()
            .filter(|l| l.get("loss").is_some())
            .cloned()
            .collect::<Vec<_>>()
    };
    assert_eq!(steps(&a).len(), 6);
    assert_eq!(steps(&a), steps(&b), "per-step losses of the resumed run differ");
    let vals = |v: &[Value]| v.iter().filter_map(|l| l.get("val").cloned()).collect::<Vec<_>>();
    // The interrupted run validated once more (when it stopped); the epoch validations agree.
    assert_eq!(vals(&a).last(), vals(&b).last());
    assert!(
        steps(&a).iter().any(|l| l["lr"].as_f64() == Some(5e-4)),
        "StepLR halves at step 4"
    );
    for f in ["last.ckpt", "best.ckpt", "config.toml"] {
        assert!(full.join(f).is_file(), "{f}");
    }
    // Resuming under another model is refused with the key that differs.
    let other = Config::parse_with(&tiny(), &["model.d_model=32".into(), "model.d_ff=64".into()]).unwrap();
    let e = train(&other, &dir.join("other"), Some(&full.join("last.ckpt")))
        .err()
        .unwrap();
    assert!(e.to_string().contains("model.d_ff"), "{e:#}");
    // `training.init` starts a fresh run from the checkpoint's weights (step 0, its own
    // optimizer); under another model it is refused with the key that differs, before any file.
    let init = format!("training.init={}", full.join("last.ckpt").display());
    let started = Trainer::start(Config::parse_with(&tiny(), std::slice::from_ref(&init)).unwrap()).unwrap();
    assert_eq!(started.position.step, 0);
    let weights = |t: &Trainer| t.model.feat_proj.weight.val().into_data();
    assert_eq!(
        weights(&started),
        weights(&end),
        "the run starts from the checkpoint's weights"
    );
    assert_ne!(weights(&Trainer::new(cfg.clone())), weights(&end));
    let e = train(
        &Config::parse_with(&tiny(), &["model.d_model=32".into(), "model.d_ff=64".into(), init]).unwrap(),
        &dir.join("init"),
        None,
    )
    .err()
    .unwrap();
    assert!(
        format!("{e:#}").contains("training.init") && e.to_string().contains("model.d_ff = 64 here, 32 there"),
        "{e:#}"
    );
    assert!(!dir.join("init").exists(), "refused before the run folder is made");
    // Corrupt checkpoints are errors, not panics.
    let bytes = std::fs::read(full.join("last.ckpt")).unwrap();
    std::fs::write(dir.join("cut.ckpt"), &bytes[..bytes.len() / 2]).unwrap();
    let e = Trainer::resume(cfg.clone(), &dir.join("cut.ckpt")).err().unwrap();
    assert!(e.to_string().contains("truncated"), "{e:#}");
    std::fs::write(dir.join("bad.ckpt"), b"hello").unwrap();
    assert!(
        Trainer::resume(cfg, &dir.join("bad.ckpt"))
            .err()
            .unwrap()
            .to_string()
            .contains("not a superreg checkpoint")
    );
}

#[test]
fn non_finite_steps_are_skipped_then_stop_the_run() {
    let cfg = Config::parse_with(&tiny(), &["training.max_nonfinite_steps=2".into()]).unwrap();
    let data = DemoDataset::new(Split::Train, 6, 3, 0.7);
    let good = prepare(&data, &[(0, 1), (1, 2)], &cfg.pyramid(), 0.04).unwrap();
    let mut bad = good.clone();
    bad.poses[0] = Rigid::from_translation([f64::NAN, 0.0, 0.0]);
    let mut t = Trainer::new(cfg);
    let before = t.model.feat_proj.weight.val().into_data();
    let r = t.step(&bad, 1e-4).unwrap();
    assert!(r.skipped && !r.loss.is_finite());
    assert_eq!(
        t.model.feat_proj.weight.val().into_data(),
        before,
        "a skipped step changes nothing"
    );
    assert!(!t.step(&good, 1e-4).unwrap().skipped, "a finite step resets the count");
    assert!(!t.step(&good, 1e-4).unwrap().skipped);
    t.step(&bad, 1e-4).unwrap();
    let e = t.step(&bad, 1e-4).err().unwrap().to_string();
    assert!(e.contains("non-finite") && e.contains("max_nonfinite_steps"), "{e}");
}

#[test]
fn the_demo_model_overfits_one_pair() {
    use superreg_geometry::metrics::pose::rotation_error_deg;
    use superreg_pipeline::prepare::batch;
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/demo.toml");
    // Scored with the paper's top-k weighted Kabsch: the demo's RANSAC inference stops at
    // the precision of its 0.1 inlier distance on superpoints.
    let sets = ["training.batch_size=1".into(), "matcher.filter=\"top_k\"".into()];
    let cfg = Config::load_with(Path::new(path), &sets).unwrap();
    let data = DemoDataset::new(Split::Train, 1, 0, 0.7);
    let pair = prepare(&data, &[(0, 5)], &cfg.pyramid(), 0.04).unwrap();
    let mut t = Trainer::new(cfg);
    let rre = |t: &Trainer| {
        let out = t
            .inference_model()
            .forward(&batch(&pair.pyramids, &superreg_model::inference_device()));
        rotation_error_deg(&out.head.host_poses()[0], &pair.poses[0])
    };
    let start = rre(&t);
    let mut best = start;
    let mut steps = 0;
    for step in 1..=400 {
        steps = step;
        t.step(&pair, t.cfg.optimizer.lr).unwrap();
        if step % 20 == 0 {
            best = rre(&t);
            if best < 2.0 {
                break;
            }
        }
    }
    eprintln!("overfit: RRE {start:.2} -> {best:.3} deg in {steps} steps");
    assert!(best < 2.0, "RRE {best:.2} deg after 400 steps (from {start:.2})");
}

/// A run started from `training.init` scores, as its "untrained" figures, the network it
/// started from (the init checkpoint's), not a fresh initialisation; the summary names it.
/// Without the init checkpoint any more, a resume still scores the run.
#[test]
fn a_run_from_training_init_is_scored_against_its_start() {
    use superreg_train::job::{TrainRequest, train_run};
    let dir = common::temp_dir("init-summary");
    let first = dir.join("first");
    train(&Config::parse(&tiny()).unwrap(), &first, None).unwrap();
    let config = dir.join("tiny.toml");
    std::fs::write(&config, tiny()).unwrap();
    let init = first.join("best.ckpt");
    let (_, summary) = train_run(&TrainRequest {
        config: Some(config),
        sets: vec![
            format!("training.init={}", init.display()),
            "training.max_steps=2".into(),
        ],
        out: Some(dir.join("second")),
        ..TrainRequest::default()
    })
    .unwrap();
    assert_eq!(summary["init"], init.display().to_string());
    let cfg = Config::parse(&tiny()).unwrap();
    let device = superreg_model::inference_device();
    let splits = cfg.splits().unwrap();
    let score = |model| {
        let s =
            superreg_train::trainer::validate(&cfg, &model, splits.test.as_ref(), splits.overlap_radius, "t").unwrap();
        serde_json::to_value(s).unwrap()
    };
    let start = score(superreg_train::checkpoint::load(&init, &device).unwrap().model);
    assert_eq!(summary["untrained"], start);
    assert_ne!(summary["untrained"], score(cfg.model().init(&device)));
    // Resumed once its init checkpoint is gone, the run still ends with its summary, without
    // the start's figures.
    std::fs::remove_file(&init).unwrap();
    let (_, resumed) = train_run(&TrainRequest {
        resume: Some(dir.join("second")),
        ..TrainRequest::default()
    })
    .unwrap();
    assert!(resumed["untrained"].is_null(), "{resumed}");
    assert_eq!(resumed["trained"], summary["trained"]);
}

/// The guard on the network's own registering: the demo recipe, two of its eight epochs,
/// validated on its 256 pairs. The network alone with the paper's inference (the top-15 %
/// weighted Kabsch, no RANSAC, no ICP) registered 42.2 % of them with seed 0 and 41.0 % with
/// seed 1 on an AMD EPYC Zen 5, where the untrained network registers 0-0.5 %; the floor of
/// 30 % leaves room for other CPUs' rounding, not for a change that stops the network
/// learning to register on its own. The run's confidence fit is judged on the test pairs too
/// (AUROC, Brier score, reliability). An accuracy test: nothing in it is timed.
#[test]
fn the_demo_network_registers_on_its_own_after_two_epochs() {
    let dir = common::temp_dir("demo-guard");
    let req = superreg_train::job::TrainRequest {
        config: Some(Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/demo.toml")),
        sets: vec!["training.epochs=2".into(), "training.validate_every=2".into()],
        out: Some(dir.join("run")),
        overwrite: false,
        resume: None,
    };
    let (_, summary) = superreg_train::job::train_run(&req).unwrap();
    let metrics = runs::metrics(&dir.join("run"));
    let val = metrics
        .iter()
        .rev()
        .find_map(|m| m.get("val"))
        .expect("a validation line");
    let alone = val["network_top_k"]["success_rate"].as_f64().unwrap();
    assert_eq!(val["network_top_k"]["pairs"], 256);
    assert!(
        alone >= 0.30,
        "the network alone registers {:.1} % of the validation pairs",
        100.0 * alone
    );
    let untrained = summary["untrained"]["network_top_k"]["success_rate"].as_f64().unwrap();
    assert!(untrained < 0.05, "{untrained}");
    // The run's own confidence: fit on its 256 validation pairs (registered as `register`
    // does), stored in best.ckpt, judged on the 200 test pairs no fit has seen.
    let confidence = &summary["confidence"];
    assert_eq!(confidence["fit"]["pairs"], 256, "{confidence}");
    let test = &confidence["test"];
    assert_eq!(test["pairs"], 200);
    assert!(test["auroc"].as_f64().unwrap() >= 0.9, "{test}");
    assert!(test["brier"].as_f64().unwrap() <= 0.1, "{test}");
    // The test pairs through `register` too: the user's pipeline, beside the pair loop's.
    let via = &confidence["register"];
    assert_eq!(via["pairs"], 200);
    assert_eq!(
        via["success_rate"].as_f64().unwrap(),
        test["right"].as_f64().unwrap() / 200.0
    );
    for bin in test["reliability"].as_array().unwrap() {
        if bin["pairs"].as_u64().unwrap() >= 20 {
            let gap = (bin["confidence"].as_f64().unwrap() - bin["observed"].as_f64().unwrap()).abs();
            assert!(gap <= 0.1, "{bin}");
        }
    }
    let header = superreg_train::checkpoint::read_header(&dir.join("run/best.ckpt"))
        .unwrap()
        .0;
    let stored = header.calibration.expect("best.ckpt holds the fit");
    assert_eq!(serde_json::to_value(&stored).unwrap(), confidence["fit"]);
}
