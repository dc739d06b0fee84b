//! `bench CONFIG SRC TGT [--precision P | --train-step] [--repeat N] [--json]` (or `--config CONFIG SRC
//! TGT`, as in the other binaries): median time of each
//! stage of one registration (preprocessing, backbone, transformer, head) and the peak memory.
//! The pair is put on its first grid as training puts it (`pipeline::first_grid`: with the
//! automatic grid, in the pair's own frame, a grid cell one unit), so it is timed at the size
//! `register` runs it at. The model
//! has the config's architecture with seeded random weights: speed does not depend on them.
//! On a GPU backend it also reports the device memory's high-water mark.
//!
//! `bench --train-step CONFIG SRC TGT` times training steps instead: the trainer's own step
//! (the batch's upload, forward, the three losses, backward, clipping and AdamW) on the pair
//! taken as registered (the identity pose, as the PyTorch peer's `--train-step`), after the
//! preprocessing of the pair and its overlap labels, which the data workers do in training.
//!
//! `bench --standin DIR` writes data to time with where no dataset can be downloaded (the GPU
//! check, `scripts/gpu-check.sh`): the 3DMatch release layout of a synthetic room and a
//! ModelNet-size pair.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Parser;
use serde_json::json;
use superreg_cli::count;
use superreg_data::shapes::Shape;
use superreg_data::standin;
use superreg_data::{PairDataset, PairSample};
use superreg_geometry::io::{Format, read_cloud, write_cloud};
use superreg_geometry::transform::Rigid;
use superreg_kernels::device_memory;
use superreg_kernels::precision::Precision;
use superreg_model::model::StageTimes;
use superreg_model::{BACKEND, inference_device};
use superreg_pipeline::prepare::{batch, beyond_first_grid, first_grid, pyramids};
use superreg_train::config::Config;
use superreg_train::config::flags::{check_precision, flag_sets};
use superreg_train::loader::prepare;
use superreg_train::trainer::Trainer;

#[derive(Parser)]
#[command(
    name = "bench",
    about = "Time the stages of one registration with a config's model",
    version = superreg_cli::VERSION
)]
struct Args {
    /// [CONFIG] SRC TGT: the config whose model is timed (or --config), and the pair.
    #[arg(value_name = "PATH", num_args = 2..=3, required_unless_present = "standin")]
    paths: Vec<PathBuf>,
    /// Write stand-in data under DIR and exit: the preprocessed 3DMatch release of a synthetic
    /// room (DIR/3dmatch, for `train configs/3dmatch.toml --set dataset.root=...`) and a
    /// ModelNet-size pair (DIR/modelnet/src.ply and tgt.ply).
    #[arg(long, value_name = "DIR", conflicts_with = "paths")]
    standin: Option<PathBuf>,
    /// Side of the stand-in room in metres (3: fragments of ~40k points, one a 2.5 cm square).
    #[arg(long, value_name = "METRES", default_value = "3", requires = "standin")]
    standin_room: f32,
    /// Fragments of each stand-in scene.
    #[arg(long, value_name = "N", default_value = "24", value_parser = count, requires = "standin")]
    standin_fragments: usize,
    /// The config, as a flag (the same as the positional CONFIG).
    #[arg(long, value_name = "CONFIG")]
    config: Option<PathBuf>,
    /// Format of both files when their extensions do not tell (ply, pcd, xyz, bin, npy, pth, off).
    #[arg(long)]
    format: Option<Format>,
    /// Arithmetic of the matmuls: f32 (default), bf16 or f16 (see `eval --help`).
    #[arg(long)]
    precision: Option<Precision>,
    /// Timed runs after one warm-up run.
    #[arg(long, value_name = "N", default_value = "5", value_parser = count)]
    repeat: usize,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
    /// Time training steps (forward, losses, backward, AdamW) rather than inference.
    #[arg(long, conflicts_with = "precision")]
    train_step: bool,
}

/// One pair as a training set: the target taken as registered to the source.
struct GivenPair {
    src: Vec<[f32; 3]>,
    tgt: Vec<[f32; 3]>,
}

impl PairDataset for GivenPair {
    fn len(&self) -> usize {
        1
    }

    fn get(&self, _: usize, _: u64) -> Result<PairSample, String> {
        Ok(PairSample {
            src: self.src.clone(),
            tgt: self.tgt.clone(),
            pose: Rigid::identity(),
            src_overlap: None,
            tgt_overlap: None,
            raw: None,
        })
    }
}

/// The medians of `repeat` training steps after one warm-up step, each on a freshly prepared
/// batch of the pair (overlap labels within the loss's positive radius).
fn train_steps(cfg: &Config, pair: GivenPair, repeat: usize, json: bool) -> Result<()> {
    let radius = cfg.loss_radii().positive as f32;
    let mut trainer = Trainer::new(cfg.clone());
    let lr = cfg.optimizer.lr;
    let keys = [
        "preprocess",
        "batch",
        "forward",
        "loss",
        "backward",
        "optimizer",
        "step",
    ];
    let mut rec: Vec<Vec<f64>> = vec![Vec::new(); keys.len()];
    let mut superpoints = [0usize; 2];
    for run in 0..=repeat {
        let start = Instant::now();
        let p = prepare(&pair, &[(0, cfg.seed)], &cfg.pyramid(), radius)?;
        let prep = start.elapsed().as_secs_f64();
        let r = trainer.step(&p, lr)?;
        let step = start.elapsed().as_secs_f64() - prep;
        superpoints = [p.src_labels[0].len(), p.tgt_labels[0].len()];
        let t = r.times;
        tracing::info!("run {run}: step {step:.3} s, loss {:.4}", r.loss);
        if run > 0 {
            for (v, x) in rec
                .iter_mut()
                .zip([prep, t.batch, t.forward, t.loss, t.backward, t.optimizer, step])
            {
                v.push(x);
            }
        }
    }
    let med: Vec<f64> = rec.into_iter().map(median).collect();
    let peak = peak_rss_mb();
    let device_peak = device_memory(&inference_device()).map(|m| m.peak as f64 / (1 << 20) as f64);
    if json {
        let train: serde_json::Map<String, serde_json::Value> = keys[1..]
            .iter()
            .zip(&med[1..])
            .map(|(k, v)| (k.to_string(), json!(v)))
            .collect();
        let report = json!({
            "mode": "train_step",
            "stages": { "preprocess": med[0] },
            "train": train,
            "total": med[0] + med[6],
            "peak_rss_mb": peak,
            "device_peak_mb": device_peak,
            "superpoints": superpoints,
            "backend": BACKEND,
            "points": [pair.src.len(), pair.tgt.len()],
            "repeat": repeat,
        });
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "backend {BACKEND}, train step (forward + losses + backward + AdamW); {} and {} points -> {} and {} superpoints",
            pair.src.len(),
            pair.tgt.len(),
            superpoints[0],
            superpoints[1]
        );
        for (k, v) in keys.iter().zip(&med) {
            println!("{k:12} {:8.1} ms", v * 1e3);
        }
        println!("(median of {repeat})");
        if let Some(p) = peak {
            println!("peak RSS     {p:8.0} MiB");
        }
        if let Some(p) = device_peak {
            println!("device peak  {p:8.0} MiB");
        }
    }
    Ok(())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Peak resident memory of this process (Linux `VmHWM`), in MiB.
fn peak_rss_mb() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

fn main() -> ExitCode {
    superreg_cli::main(run)
}

/// The stand-in data of `--standin`.
fn write_standin(dir: &Path, room: f32, fragments: usize) -> Result<()> {
    if !(room.is_finite() && room >= 1.0) {
        bail!("--standin-room {room}: expected a side of at least 1 metre");
    }
    if fragments < 3 {
        bail!("--standin-fragments {fragments}: expected at least 3 (the benchmark pairs fragments two apart)");
    }
    let scene = standin::room(room, 0.025, 7);
    let tm = dir.join("3dmatch");
    standin::threedmatch(&tm, &scene, fragments)?;
    let shape = Shape::random(3);
    for (name, seed) in [("src", 1), ("tgt", 2)] {
        let cloud = shape.sample(717, seed).map_err(anyhow::Error::msg)?;
        let path = dir.join(format!("modelnet/{name}.ply"));
        std::fs::create_dir_all(path.parent().expect("a folder"))
            .with_context(|| format!("{}: cannot create", dir.display()))?;
        write_cloud(&path, &cloud)?;
    }
    let frag = |k: usize| tm.join(format!("test/{}/cloud_bin_{k}.pth", standin::TEST_SCENE));
    println!(
        "stand-ins under {}: 3DMatch release ({fragments} fragments a scene, {} points in the first), pair {} {}; ModelNet-size pair {} {}",
        dir.display(),
        read_cloud(&frag(0), None)?.points.len(),
        frag(0).display(),
        frag(1).display(),
        dir.join("modelnet/src.ply").display(),
        dir.join("modelnet/tgt.ply").display(),
    );
    Ok(())
}

fn run() -> Result<()> {
    let args = Args::parse();
    if let Some(dir) = &args.standin {
        return write_standin(dir, args.standin_room, args.standin_fragments);
    }
    let (config, src_path, tgt_path) = match (&args.config, args.paths.as_slice()) {
        (Some(c), [s, t]) => (c, s, t),
        (None, [c, s, t]) => (c, s, t),
        (Some(_), [_, _, _]) => bail!("the config twice: give it positionally or with --config, not both"),
        _ => bail!("which config? `bench CONFIG SRC TGT` (or `--config CONFIG SRC TGT`)"),
    };
    let device = inference_device();
    check_precision(args.precision, &device)?;
    let cfg = Config::load_with(config, &flag_sets(None, None, args.precision))?;
    let src = read_cloud(src_path, args.format)?.finite_only().points;
    let tgt = read_cloud(tgt_path, args.format)?.finite_only().points;
    if args.train_step {
        return train_steps(&cfg, GivenPair { src, tgt }, args.repeat, args.json);
    }
    let model = cfg.model().init(&device);
    let pcfg = cfg.pyramid();
    let levels = beyond_first_grid(&pcfg);
    let (mut pre, mut bb, mut tr, mut hd, mut total) = (vec![], vec![], vec![], vec![], vec![]);
    let mut hm = vec![];
    let mut superpoints = [0usize; 2];
    for run in 0..=args.repeat {
        let start = Instant::now();
        let (_, s, t) = first_grid(&pcfg, &src, &tgt)?;
        let pyr = pyramids(&[(&s, &t)], &levels)?;
        let b = batch(&pyr, &device);
        let prep = start.elapsed().as_secs_f64();
        let mut st = StageTimes::default();
        let out = model.forward_timed(&b, Some(&mut st));
        let all = start.elapsed().as_secs_f64();
        superpoints = [out.src.lengths[0], out.tgt.lengths[0]];
        if run > 0 {
            pre.push(prep);
            bb.push(st.backbone);
            tr.push(st.transformer);
            hd.push(st.head);
            hm.push(st.matching);
            total.push(all);
        }
        tracing::info!("run {run}: {all:.3} s");
    }
    let (pre, bb, tr, hd, total) = (median(pre), median(bb), median(tr), median(hd), median(total));
    let peak = peak_rss_mb();
    let device_peak = device_memory(&device).map(|m| m.peak as f64 / (1 << 20) as f64);
    if args.json {
        let report = json!({
            "stages": { "preprocess": pre, "backbone": bb, "transformer": tr, "head": hd },
            "head_matching": median(hm),
            "total": total,
            "peak_rss_mb": peak,
            "device_peak_mb": device_peak,
            "superpoints": superpoints,
            "backend": BACKEND,
            "points": [src.len(), tgt.len()],
        });
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "backend {BACKEND}; {} and {} points -> {} and {} superpoints",
            src.len(),
            tgt.len(),
            superpoints[0],
            superpoints[1]
        );
        println!("preprocess   {:8.1} ms", pre * 1e3);
        println!("backbone     {:8.1} ms", bb * 1e3);
        println!("transformer  {:8.1} ms", tr * 1e3);
        println!("head         {:8.1} ms", hd * 1e3);
        println!("total        {:8.1} ms (median of {})", total * 1e3, args.repeat);
        if let Some(p) = peak {
            println!("peak RSS     {p:8.0} MiB");
        }
        if let Some(p) = device_peak {
            println!("device peak  {p:8.0} MiB");
        }
    }
    Ok(())
}
