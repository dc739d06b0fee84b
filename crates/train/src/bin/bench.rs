//! `bench CONFIG SRC TGT [--precision P] [--repeat N] [--json]` (or `--config CONFIG SRC
//! TGT`, as in the other binaries): median time of each
//! stage of one registration (preprocessing, backbone, transformer, head) and the peak memory. The model
//! has the config's architecture with seeded random weights: speed does not depend on them.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Result, bail};
use clap::Parser;
use serde_json::json;
use superreg_geometry::io::{Format, read_cloud};
use superreg_kernels::precision::Precision;
use superreg_model::model::StageTimes;
use superreg_model::{BACKEND, inference_device};
use superreg_train::cli::{check_precision, count, flag_sets};
use superreg_train::config::Config;
use superreg_train::pipeline::{batch, pyramids};

#[derive(Parser)]
#[command(
    name = "bench",
    about = "Time the stages of one registration with a config's model",
    version = superreg_train::cli::VERSION
)]
struct Args {
    /// [CONFIG] SRC TGT: the config whose model is timed (or --config), and the pair.
    #[arg(value_name = "PATH", num_args = 2..=3, required = true)]
    paths: Vec<PathBuf>,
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
    superreg_train::cli::main(run)
}

fn run() -> Result<()> {
    let args = Args::parse();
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
    let model = cfg.model().init(&device);
    let pcfg = cfg.pyramid();
    let (mut pre, mut bb, mut tr, mut hd, mut total) = (vec![], vec![], vec![], vec![], vec![]);
    let mut hm = vec![];
    let mut superpoints = [0usize; 2];
    for run in 0..=args.repeat {
        let start = Instant::now();
        let pyr = pyramids(&[(&src, &tgt)], &pcfg)?;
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
    if args.json {
        let report = json!({
            "stages": { "preprocess": pre, "backbone": bb, "transformer": tr, "head": hd },
            "head_matching": median(hm),
            "total": total,
            "peak_rss_mb": peak,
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
    }
    Ok(())
}
