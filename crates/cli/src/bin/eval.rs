//! `eval CONFIG --checkpoint CKPT [--split test|val] [--out DIR] [--matcher M] [--filter F]
//! [--export-pairs DIR]`: a checkpoint on the config's benchmark with its protocol; writes
//! `report.json`, `pairs.csv`, `pairs.json` (and 3DMatch's `est/<scene>/est.log`) and prints
//! the report's path last; `--export-pairs` also writes the pairs themselves, for a baseline.
//!
//! `eval --protocol 3dmatch --benchmark DIR --estimates DIR [--out DIR]`: registration
//! recall, RRE and RTE of estimates in the benchmark's own `est.log` format (no model).
//! `--json` prints the report as JSON instead of the table, in both modes.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result, bail};
use clap::{Parser, ValueEnum};
use superreg_geometry::io::atomic::write_atomic;
use superreg_kernels::precision::Precision;
use superreg_train::config::flags::{FILTERS, MATCHERS, flag_sets};
use superreg_train::job::{EvalRequest, Split, eval_run};
use superreg_train::threedmatch_protocol::{Report, evaluate_3dmatch, render};

#[derive(Clone, Copy, ValueEnum)]
enum Protocol {
    /// 3DMatch: recall from gt.info (p <= 0.04), pairs with j - i > 1.
    #[value(name = "3dmatch")]
    ThreeDMatch,
    /// 3DLoMatch: the same protocol on the low-overlap benchmark's gt.log / gt.info.
    #[value(name = "3dlomatch")]
    ThreeDLoMatch,
}

#[derive(Parser)]
#[command(
    name = "eval",
    about = "Evaluate a checkpoint on a benchmark, or estimates with a benchmark's protocol",
    version = superreg_cli::VERSION
)]
struct Args {
    /// Config naming the dataset and the evaluation settings (the model comes from the
    /// checkpoint); left out, the checkpoint's own config.
    #[arg(value_name = "CONFIG")]
    config_arg: Option<PathBuf>,
    /// The config, as a flag (the same as the positional CONFIG).
    #[arg(long = "config", value_name = "CONFIG", conflicts_with = "config_arg")]
    config_flag: Option<PathBuf>,
    /// The checkpoint to evaluate (a run folder's best.ckpt or last.ckpt).
    #[arg(long, value_name = "CKPT")]
    checkpoint: Option<PathBuf>,
    /// The split to score.
    #[arg(long, value_enum, default_value = "test")]
    split: Split,
    /// Output folder (default: `eval-<dataset>-<split>` beside the checkpoint; in protocol
    /// mode, none: only the table).
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Print the report as JSON instead of the table.
    #[arg(long)]
    json: bool,
    /// Matcher ablation (the config's `matcher.kind`).
    #[arg(long, value_parser = MATCHERS)]
    matcher: Option<String>,
    /// Outlier filter ablation (the config's `matcher.filter`).
    #[arg(long, value_parser = FILTERS)]
    filter: Option<String>,
    /// Also write the split's pairs as given to the model (`0000_src.ply`, `0000_tgt.ply`, ... by index,
    /// `pairs.json` with the ground truth) into this folder, to score another method on them.
    #[arg(long)]
    export_pairs: Option<PathBuf>,
    /// Arithmetic of the matmuls: f32 (default), bf16 (with f32 accumulation; on the CPU where
    /// it has AVX-512 BF16, fast with AMX) or f16 (GPU backends). Same as `--set model.precision=P`.
    #[arg(long)]
    precision: Option<Precision>,
    /// Config overrides, `section.key=value` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    /// Model-free mode: the protocol of the benchmark.
    #[arg(long, value_enum)]
    protocol: Option<Protocol>,
    /// Model-free mode: one folder per scene with gt.log and gt.info.
    #[arg(long, value_name = "DIR")]
    benchmark: Option<PathBuf>,
    /// Model-free mode: `<scene>/est.log` for each scene of the benchmark.
    #[arg(long, value_name = "DIR")]
    estimates: Option<PathBuf>,
}

fn protocol_only(args: &Args) -> Result<()> {
    let (Some(benchmark), Some(estimates)) = (&args.benchmark, &args.estimates) else {
        bail!("--protocol needs --benchmark DIR and --estimates DIR");
    };
    let summary = evaluate_3dmatch(benchmark, estimates)?;
    let report = Report::from(&summary);
    let json = serde_json::to_string_pretty(&report)?;
    if args.json {
        println!("{json}");
    } else {
        print!("{}", render(&report));
    }
    if let Some(dir) = &args.out {
        std::fs::create_dir_all(dir).with_context(|| format!("--out {}: cannot create", dir.display()))?;
        let path = dir.join("report.json");
        write_atomic(&path, json.as_bytes())?;
        tracing::info!("wrote {}", path.display());
    }
    Ok(())
}

fn main() -> ExitCode {
    superreg_cli::main(run)
}

fn run() -> Result<()> {
    let args = Args::parse();
    if args.protocol.is_some() {
        return protocol_only(&args);
    }
    let Some(checkpoint) = args.checkpoint.clone() else {
        bail!("eval needs --checkpoint CKPT (or --protocol 3dmatch --benchmark DIR --estimates DIR)");
    };
    let mut sets = flag_sets(args.matcher.as_deref(), args.filter.as_deref(), None);
    sets.extend(args.sets.iter().cloned());
    let e = eval_run(&EvalRequest {
        config: args.config_arg.clone().or(args.config_flag.clone()),
        checkpoint,
        sets,
        precision: args.precision,
        split: args.split,
        out: args.out.clone(),
        export_pairs: args.export_pairs.clone(),
    })?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&e.report)?);
    } else {
        print!("{}", e.table);
        println!("{}", e.files[0].display());
    }
    Ok(())
}
