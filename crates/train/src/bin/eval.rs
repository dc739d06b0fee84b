//! `eval CONFIG --checkpoint CKPT [--split test|val] [--out DIR] [--matcher M] [--filter F]
//! [--export-pairs DIR]`: a checkpoint on the config's benchmark with its protocol; writes
//! `report.json`, `pairs.csv`, `pairs.json` (and 3DMatch's `est/<scene>/est.log`) and prints
//! the report's path last; `--export-pairs` also writes the pairs themselves, for a baseline.
//!
//! `eval --protocol 3dmatch --benchmark DIR --estimates DIR [--json FILE]`: registration
//! recall, RRE and RTE of estimates in the benchmark's own `est.log` format (no model).

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Parser, ValueEnum};
use superreg_geometry::io::atomic::write_atomic;
use superreg_model::inference_device;
use superreg_model::matching::MatcherKind;
use superreg_model::precision::Precision;
use superreg_train::benchmark::{assemble, export_pairs, run_pairs, write_outputs};
use superreg_train::checkpoint;
use superreg_train::config::Config;
use superreg_train::progress::Progress;
use superreg_train::threedmatch_protocol::{Report, evaluate_3dmatch, render};

#[derive(Clone, Copy, ValueEnum)]
enum Protocol {
    /// 3DMatch / 3DLoMatch: recall from gt.info (p <= 0.04), pairs with j - i > 1.
    #[value(name = "3dmatch", alias = "3dlomatch")]
    ThreeDMatch,
}

#[derive(Clone, Copy, PartialEq, ValueEnum)]
enum Split {
    Test,
    Val,
}

#[derive(Parser)]
#[command(about = "Evaluate a checkpoint on a benchmark, or estimates with a benchmark's protocol")]
struct Args {
    /// Config naming the dataset and the evaluation settings (the model comes from the
    /// checkpoint); left out, the checkpoint's own config.
    config: Option<PathBuf>,
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    #[arg(long, value_enum, default_value = "test")]
    split: Split,
    /// Output folder (default: `eval-<dataset>-<split>` beside the checkpoint).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Matcher ablation: global_softmax, dual_softmax or sinkhorn.
    #[arg(long)]
    matcher: Option<String>,
    /// Outlier filter ablation: top_k, none or ransac.
    #[arg(long)]
    filter: Option<String>,
    /// Also write the split's pairs as given to the model (`<index>_src.ply`, `<index>_tgt.ply`,
    /// `pairs.json` with the ground truth) into this folder, to score another method on them.
    #[arg(long)]
    export_pairs: Option<PathBuf>,
    /// Arithmetic of the matmuls: f32 (default), bf16 (with f32 accumulation; on the CPU where
    /// it has AVX-512 BF16, fast with AMX) or f16 (GPU backends). Same as `--set model.precision=P`.
    #[arg(long)]
    precision: Option<Precision>,
    /// Config overrides, `section.key=value`.
    #[arg(long = "set")]
    sets: Vec<String>,
    /// Model-free mode: the protocol of the benchmark.
    #[arg(long, value_enum)]
    protocol: Option<Protocol>,
    /// Model-free mode: one folder per scene with gt.log and gt.info.
    #[arg(long)]
    benchmark: Option<PathBuf>,
    /// Model-free mode: `<scene>/est.log` for each scene of the benchmark.
    #[arg(long)]
    estimates: Option<PathBuf>,
    /// Model-free mode: also write the results as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
}

fn protocol_only(args: &Args) -> Result<()> {
    let (Some(benchmark), Some(estimates)) = (&args.benchmark, &args.estimates) else {
        bail!("--protocol needs --benchmark DIR and --estimates DIR");
    };
    let summary = evaluate_3dmatch(benchmark, estimates)?;
    let report = Report::from(&summary);
    print!("{}", render(&report));
    if let Some(path) = &args.json {
        write_atomic(path, serde_json::to_string_pretty(&report)?.as_bytes())?;
        tracing::info!("wrote {}", path.display());
    }
    Ok(())
}

fn main() -> Result<()> {
    superreg_train::keep_freed_memory();
    superreg_train::logging::init();
    let args = Args::parse();
    if args.protocol.is_some() {
        return protocol_only(&args);
    }
    let Some(ckpt_path) = &args.checkpoint else {
        bail!("eval needs --checkpoint CKPT (or --protocol 3dmatch --benchmark DIR --estimates DIR)");
    };
    let device = inference_device();
    let mut ck = checkpoint::load(ckpt_path, &device)?;
    let mut sets = args.sets.clone();
    sets.extend(args.matcher.iter().map(|m| format!("matcher.kind=\"{m}\"")));
    sets.extend(args.filter.iter().map(|f| format!("matcher.filter=\"{f}\"")));
    sets.extend(
        args.precision
            .iter()
            .map(|p| format!("model.precision=\"{}\"", p.name())),
    );
    let given = match &args.config {
        Some(p) => Config::load_with(p, &sets)?,
        None => Config::parse_with(&ck.config.to_toml(), &sets)?,
    };
    // The model and its preprocessing are the checkpoint's; the dataset, the matcher ablation
    // and the evaluation settings are the given config's.
    let mut cfg = ck.config.clone();
    // The matmul precision is an inference choice: the given config's (`--precision bf16`).
    let precision = given.model.precision;
    let model_differs = superreg_train::config::ModelSection {
        precision: cfg.model.precision,
        ..given.model.clone()
    } != cfg.model;
    if model_differs || given.preprocessing != cfg.preprocessing {
        tracing::warn!("the config's [model] / [preprocessing] differ from the checkpoint's; using the checkpoint's");
    }
    cfg.model.precision = precision;
    ck.model = ck.model.with_precision(precision);
    cfg.dataset = given.dataset.clone();
    cfg.evaluation = given.evaluation.clone();
    cfg.matcher = given.matcher.clone();
    cfg.training.workers = given.training.workers;
    let head = cfg.model().head;
    let sinkhorn = |k: MatcherKind| k == MatcherKind::Sinkhorn;
    if sinkhorn(head.matcher.kind) != sinkhorn(ck.model.head.config.matcher.kind) {
        bail!(
            "matcher.kind: the checkpoint was trained with another matcher family (Sinkhorn has learned parameters); evaluate it with its own"
        );
    }
    ck.model.head.config = head;
    let s = cfg.splits()?;
    let (dataset, label) = match args.split {
        Split::Test => (s.test.as_ref(), "test"),
        Split::Val => (s.val.as_ref(), "val"),
    };
    let name = cfg.dataset.as_ref().map_or("none", |d| d.name());
    let out = args.out.clone().unwrap_or_else(|| {
        ckpt_path
            .parent()
            .unwrap_or(std::path::Path::new("."))
            .join(format!("eval-{name}-{label}"))
    });
    std::fs::create_dir_all(&out).with_context(|| format!("{}: cannot create", out.display()))?;
    if let Some(dir) = &args.export_pairs {
        let list = export_pairs(&cfg, dataset, dir)?;
        tracing::info!("wrote the {} {label} pairs and {}", dataset.len(), list.display());
    }
    let progress = Progress::new(dataset.len() as u64, label);
    let records = run_pairs(&cfg, &ck.model, dataset, s.overlap_radius, &device, |n| {
        progress.inc(n as u64)
    })?;
    progress.finish_and_clear();
    let report = assemble(&cfg, dataset, &records, &out, matches!(args.split, Split::Test))?;
    let files = write_outputs(&out, &report, &records, &format!("{name} {label}"))?;
    print!("{}", report.table);
    println!("{}", files[0].display());
    Ok(())
}
