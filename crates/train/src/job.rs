//! A whole `train` run and a whole evaluation of a checkpoint as library calls: what the
//! binaries run, and what the Python package calls, so both behave alike (the run folder's
//! rules, the final test scoring, the report files).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use serde_json::{Value, json};
use superreg_kernels::precision::Precision;
use superreg_model::inference_device;
use superreg_pipeline::progress::Progress;

use crate::checkpoint;
use crate::config::Config;
use crate::fit_confidence::fit_and_judge;
use crate::interrupt::{self, Interrupted};
use crate::pair_loop::{assemble, export_pairs, pipeline_name, run_pairs, write_outputs};
use crate::run::{RunPaths, claim_new, resume_config};
use crate::through_register::register_split;
use crate::trainer::{train, validate};

/// What to train: a config (with `--set` overrides) into a new run folder, or a run to resume.
#[derive(Debug, Clone, Default)]
pub struct TrainRequest {
    /// The config file; with `resume`, left out: the run's own `config.toml`.
    pub config: Option<PathBuf>,
    pub sets: Vec<String>,
    /// The run folder of a new run (default `runs/<config name>`).
    pub out: Option<PathBuf>,
    /// Start over in a folder that holds a run.
    pub overwrite: bool,
    /// Continue the run in this folder.
    pub resume: Option<PathBuf>,
}

/// Trains, scores the network training started from (the seed's initialisation, or
/// `training.init`'s network) and the best checkpoint on the test split, and
/// writes `summary.json`; returns its path and contents. A Ctrl-C (see [`interrupt`]) ends it
/// with [`Interrupted`] after saving `last.ckpt`.
pub fn train_run(req: &TrainRequest) -> Result<(PathBuf, Value)> {
    let start = Instant::now();
    let (cfg, run_dir, resume) = match &req.resume {
        Some(dir) => {
            if let Some(out) = &req.out
                && out != dir
            {
                bail!(
                    "--out {} with --resume {}: a resumed run continues in its own folder (copy the folder first to branch a run)",
                    out.display(),
                    dir.display()
                );
            }
            let cfg = resume_config(dir, req.config.as_deref(), &req.sets)?;
            (cfg, dir.clone(), Some(RunPaths::new(dir).last()))
        }
        None => {
            let Some(path) = &req.config else {
                bail!("no config: give one (e.g. `train configs/demo.toml`), or `--resume RUN_DIR` to continue a run");
            };
            let cfg = Config::load_with(path, &req.sets)?;
            let stem = path
                .file_stem()
                .map_or("run".into(), |s| s.to_string_lossy().into_owned());
            let run_dir = req.out.clone().unwrap_or_else(|| PathBuf::from("runs").join(stem));
            claim_new(&run_dir, req.overwrite)?;
            (cfg, run_dir, None)
        }
    };
    let trainer = train(&cfg, &run_dir, resume.as_deref())?;
    let paths = RunPaths::new(&run_dir);
    let trained_seconds = trainer.seconds();
    let steps = trainer.position.step;
    // The config as the run resolved it (`model.frames = "auto"` decided by the data or the
    // init checkpoint): the starting network is built as the trained one was.
    let cfg = trainer.cfg.clone();
    drop(trainer);
    let scoring = Instant::now();
    let s = cfg.splits()?;
    let device = inference_device();
    // A resumed run may outlive its init checkpoint: then its figures are left out, not the run.
    let start_net = match &cfg.training.init {
        Some(path) => match checkpoint::load(path, &device) {
            Ok(ck) => Some(ck.model.with_precision(cfg.model.precision)),
            Err(e) => {
                tracing::warn!(
                    "training.init: {e:#}; the summary leaves out the figures of the network the run started from"
                );
                None
            }
        },
        None => Some(cfg.model().init(&device)),
    };
    let untrained = start_net
        .as_ref()
        .map(|net| validate(&cfg, net, s.test.as_ref(), s.overlap_radius, "untrained"))
        .transpose()?;
    let best = checkpoint::load(&paths.best(), &device)?;
    let trained = validate(&cfg, &best.model, s.test.as_ref(), s.overlap_radius, "test")?;
    let confidence = fit_and_judge(&paths.best(), s.val.as_ref(), s.test.as_ref(), &device)?;
    let t = &confidence.test;
    let via = &confidence.register;
    tracing::info!(
        "test split through register (its scale rule, orientation search and ICP): success {:.1} %, mean RRE {:.2} deg, mean RTE {:.4}",
        100.0 * via.success_rate,
        via.rre_mean,
        via.rte_mean
    );
    tracing::info!(
        "confidence on the test split ({} of {} right): AUROC {}, Brier {:.3}; {} flagged likely wrong, {} of them wrong ({})",
        t.right,
        t.pairs,
        t.auroc.map_or("-".into(), |a| format!("{a:.3}")),
        t.brier,
        t.flagged,
        t.flag_precision.map_or("-".into(), |p| format!("{:.0} %", 100.0 * p)),
        confidence
            .fit
            .as_ref()
            .map_or("the global fit".into(), |c| c.fit_on.clone())
    );
    if interrupt::requested() {
        return Err(Interrupted {
            run_dir: run_dir.clone(),
            step: steps,
            total_steps: steps,
        })
        .context("training had finished; the test scoring was interrupted (a resume scores it)");
    }
    let summary = json!({
        // "untrained": the network before this run's first step, which is training.init's
        // network when the config names one (then also under "init").
        "untrained": untrained,
        "init": cfg.training.init.as_ref().map(|p| p.display().to_string()),
        "trained": trained,
        "confidence": confidence,
        // The whole run's time, over every session of it, and this session's final scoring.
        "seconds": trained_seconds + scoring.elapsed().as_secs_f64(),
        "session_seconds": start.elapsed().as_secs_f64(),
        "run_dir": run_dir.display().to_string(),
        "best_epoch": best.header.position.best_epoch,
        "steps": best.header.position.step,
    });
    let path = paths.summary();
    superreg_geometry::io::atomic::write_atomic(&path, serde_json::to_string_pretty(&summary)?.as_bytes())
        .with_context(|| format!("{}: cannot write", path.display()))?;
    let before = untrained.map_or(String::new(), |u| {
        let from = if cfg.training.init.is_some() {
            "from training.init"
        } else {
            "untrained"
        };
        format!(
            "; {from}: the network alone {:.1} %, the pipeline {:.1} %",
            100.0 * u.network_top_k.success_rate,
            100.0 * u.summary.success_rate
        )
    });
    tracing::info!(
        "test split ({} pairs): {}{before}",
        trained.summary.pairs,
        trained.line()
    );
    Ok((path, summary))
}

/// Which split an evaluation scores.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum Split {
    #[default]
    Test,
    Val,
}

/// What to evaluate: a checkpoint on a config's benchmark (the checkpoint's own config when
/// none is given), with `--set` overrides.
#[derive(Debug, Clone, Default)]
pub struct EvalRequest {
    pub config: Option<PathBuf>,
    pub checkpoint: PathBuf,
    pub sets: Vec<String>,
    pub precision: Option<Precision>,
    pub split: Split,
    /// Output folder (default: `eval-<dataset>-<split>` beside the checkpoint).
    pub out: Option<PathBuf>,
    /// Also write the split's pairs here.
    pub export_pairs: Option<PathBuf>,
}

/// What an evaluation produced: the report (as written to `report.json`), its table, the files.
pub struct Evaluation {
    pub report: Value,
    pub table: String,
    /// `report.json` first, then the other files written.
    pub files: Vec<PathBuf>,
}

/// Registers every pair of the split with the checkpoint and writes the report files.
pub fn eval_run(req: &EvalRequest) -> Result<Evaluation> {
    let device = inference_device();
    crate::config::flags::check_precision(req.precision, &device)?;
    let mut ck = checkpoint::load(&req.checkpoint, &device)?;
    let mut sets = crate::config::flags::flag_sets(None, None, req.precision);
    sets.extend(req.sets.iter().cloned());
    let given = match &req.config {
        Some(p) => Config::load_with(p, &sets)?,
        None => Config::parse_with(&ck.config.to_toml(), &sets).context("invalid --set value")?,
    };
    // The model and its preprocessing are the checkpoint's; the dataset, the matcher ablation
    // and the evaluation settings are the given config's.
    ck.apply_settings(&given)?;
    let cfg = ck.config.clone();
    let s = cfg.splits()?;
    let (dataset, label) = match req.split {
        Split::Test => (s.test.as_ref(), "test"),
        Split::Val => (s.val.as_ref(), "val"),
    };
    let name = cfg.dataset.as_ref().map_or("none", |d| d.name());
    let out = req.out.clone().unwrap_or_else(|| {
        req.checkpoint
            .parent()
            .unwrap_or(Path::new("."))
            .join(format!("eval-{name}-{label}"))
    });
    std::fs::create_dir_all(&out).with_context(|| format!("{}: cannot create", out.display()))?;
    if let Some(dir) = &req.export_pairs {
        let list = export_pairs(&cfg, dataset, dir)?;
        tracing::info!("wrote the {} {label} pairs and {}", dataset.len(), list.display());
    }
    let progress = Progress::new(dataset.len() as u64, label);
    let mut records = run_pairs(&cfg, &ck.model, dataset, s.overlap_radius, &device, |n| {
        progress.inc(n as u64)
    })?;
    progress.finish_and_clear();
    // The pipeline's figures are what `register` gives the user for each pair: its scale
    // rule, orientation search and ICP; the network alone stays the pair loop's (the paper's
    // inference on the pairs as given).
    let opts = ck.register_options();
    let via = register_split(
        &cfg,
        &ck.model,
        &opts,
        dataset,
        &device,
        &format!("{label} through register"),
    )?;
    for (r, v) in records.iter_mut().zip(&via) {
        r.through_register(v);
    }
    let pipeline = format!(
        "register: scale rule {}, {}{}",
        opts.scale.name(),
        if opts.cube_search { "the 24 cube turns, " } else { "" },
        pipeline_name(&cfg)
    );
    let report = assemble(&cfg, dataset, &records, &out, req.split == Split::Test, &pipeline)?;
    let files = write_outputs(&out, &report, &records, &format!("{name} {label}"))?;
    let text = std::fs::read_to_string(&files[0]).with_context(|| format!("{}: cannot read", files[0].display()))?;
    Ok(Evaluation {
        report: serde_json::from_str(&text).with_context(|| format!("{}: not JSON", files[0].display()))?,
        table: report.table.clone(),
        files,
    })
}

#[cfg(test)]
mod tests {
    /// The report comes back from `report.json` as the file holds it: serde_json parses floats
    /// exactly (its `float_roundtrip` feature; by default this value came back one ulp off,
    /// so the Python package's report differed from the file in the last digit).
    #[test]
    fn reports_read_back_bit_for_bit() {
        for v in [0.002464995333333334f64, 0.1 + 0.2, 1.0 / 3.0, 6.02214076e23, 5e-324] {
            let back: f64 = serde_json::from_str(&serde_json::to_string(&v).unwrap()).unwrap();
            assert_eq!(back.to_bits(), v.to_bits(), "{v:e}");
        }
    }
}
