//! The training loop: seeded epochs over the train split, AdamW with global gradient-norm
//! clipping and a per-iteration step decay, non-finite steps skipped, validation with the
//! config's success criterion, metrics to `metrics.jsonl`, and `last` / `best` checkpoints
//! from which `--resume` continues exactly.

use std::io::Write;
use std::path::Path;

use anyhow::{Context, Result, bail};
use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde_json::json;
use superreg_data::mix_seed;
use superreg_model::head::poses_from_values;
use superreg_model::loss::{Targets, losses};
use superreg_model::{RegistrationModel, inference_device, training_device};
use superreg_pipeline::prepare::batch;
use superreg_pipeline::progress::Progress;

use crate::checkpoint::{self, Position, TrainedOn};
use crate::config::{Config, FramesKey};
use crate::datasets::Splits;
use crate::interrupt::{self, Interrupted};
use crate::loader::{Prepared, data_scale, prefetch, prepare};
use crate::pair_loop::evaluate;
use crate::run::RunPaths;
use crate::score::{Scores, score, summarise};
use crate::through_register::register_split;

/// The shuffled order of the train split in `epoch`.
pub fn epoch_order(cfg: &Config, n: usize, epoch: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..n).collect();
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(mix_seed(&[
        cfg.seed,
        0x0D0E,
        epoch as u64,
    ])));
    order
}

/// Global L2 norm of all gradients.
struct SquaredNorm<'a> {
    grads: &'a GradientsParams,
    parts: Vec<Tensor<1>>,
}

impl ModuleVisitor for SquaredNorm<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.get::<D>(param.id) {
            self.parts.push(g.powi_scalar(2).sum());
        }
    }
}

struct Scale<'a> {
    grads: &'a mut GradientsParams,
    factor: f64,
}

impl ModuleVisitor for Scale<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.remove::<D>(param.id) {
            self.grads.register(param.id, g.mul_scalar(self.factor));
        }
    }
}

/// The squared global L2 norm of all gradients, `[1]`, left on the device.
pub fn squared_grad_norm(model: &RegistrationModel, grads: &GradientsParams, device: &Device) -> Tensor<1> {
    let mut v = SquaredNorm {
        grads,
        parts: Vec::new(),
    };
    model.visit(&mut v);
    if v.parts.is_empty() {
        return Tensor::zeros([1], device);
    }
    Tensor::cat(v.parts, 0).sum()
}

fn scale_grads(model: &RegistrationModel, grads: &mut GradientsParams, factor: f64) {
    model.visit(&mut Scale { grads, factor });
}

/// What one optimisation step did.
#[derive(Debug, Clone)]
pub struct StepRecord {
    pub loss: f64,
    pub transform: f64,
    pub feature: f64,
    pub overlap: f64,
    pub grad_norm: f64,
    pub successes: usize,
    pub pairs: usize,
    pub skipped: bool,
    pub times: StepTimes,
}

/// Where a step's wall time went, in seconds, as the host sees it: on a GPU the queued work
/// finishes at the read after the backward pass, so only `backward` (which waits for it) and
/// the sum are device times there.
#[derive(Debug, Clone, Copy, Default)]
pub struct StepTimes {
    /// The batch's upload.
    pub batch: f64,
    pub forward: f64,
    /// The three losses.
    pub loss: f64,
    /// The backward pass, the gradient norm and the read of the logged values.
    pub backward: f64,
    /// Clipping and the AdamW update.
    pub optimizer: f64,
}

/// A model, its optimizer and where they stand.
pub struct Trainer {
    pub cfg: Config,
    pub model: RegistrationModel,
    pub optim: ModuleOptimizer,
    pub position: Position,
    /// What the training pairs are like, kept in every checkpoint.
    pub trained_on: Option<TrainedOn>,
    device: Device,
    /// When this session of the run began, and the run's seconds before it.
    started: std::time::Instant,
    seconds_before: f64,
}

impl Trainer {
    pub fn new(cfg: Config) -> Trainer {
        let device = training_device();
        Trainer {
            model: cfg.model().init(&device),
            optim: cfg.optimizer.adamw().init(),
            position: Position::start(),
            trained_on: None,
            cfg,
            device,
            started: std::time::Instant::now(),
            seconds_before: 0.0,
        }
    }

    /// A fresh run: the network initialised from `training.init` when the config names a
    /// checkpoint (whose `[model]` must be this config's), else from the seed.
    pub fn start(cfg: Config) -> Result<Trainer> {
        let mut trainer = Trainer::new(cfg);
        let Some(path) = trainer.cfg.training.init.clone() else {
            return Ok(trainer);
        };
        let ck = checkpoint::load(&path, &trainer.device).with_context(|| "training.init".to_string())?;
        if trainer.cfg.model.frames == FramesKey::Auto {
            // The frames the checkpoint's weights were trained in (one older than the key: the
            // cloud's axes).
            trainer.cfg.model.frames = match ck.config.model.frames {
                FramesKey::Auto => FramesKey::Global,
                f => f,
            };
        }
        let mut diffs = trainer.cfg.trajectory_mismatches(&ck.config);
        diffs.retain(|d| d.starts_with("model.") && !d.starts_with("model.precision "));
        if !diffs.is_empty() {
            bail!(
                "training.init = {}: the checkpoint's network is another one; its weights fit only this [model]:\n  {}",
                path.display(),
                diffs.join("\n  ")
            );
        }
        let (a, b) = (&trainer.cfg.preprocessing, &ck.config.preprocessing);
        if (a.conv_radius, a.kp_extent, a.num_levels) != (b.conv_radius, b.kp_extent, b.num_levels) {
            tracing::warn!(
                "training.init = {}: its kernels were trained at conv_radius {}, kp_extent {}, {} levels, this run uses {}, {}, {}",
                path.display(),
                b.conv_radius,
                b.kp_extent,
                b.num_levels,
                a.conv_radius,
                a.kp_extent,
                a.num_levels
            );
        }
        tracing::info!(
            "training.init: the network starts from {} (step {} of a {} run)",
            path.display(),
            ck.header.position.step,
            ck.header.dataset
        );
        trainer.model = ck.model.with_precision(trainer.cfg.model.precision);
        Ok(trainer)
    }

    /// Continues from a checkpoint written by a run of a compatible config.
    pub fn resume(cfg: Config, path: &Path) -> Result<Trainer> {
        let device = training_device();
        let ck = checkpoint::load(path, &device)?;
        let diffs = cfg.trajectory_mismatches(&ck.config);
        if !diffs.is_empty() {
            bail!(
                "{}: the checkpoint comes from another config:\n  {}",
                path.display(),
                diffs.join("\n  ")
            );
        }
        let optim = match ck.optimizer {
            Some(r) => cfg.optimizer.adamw().init().load_record(r),
            None => bail!(
                "{}: an inference checkpoint has no optimizer state to resume from",
                path.display()
            ),
        };
        Ok(Trainer {
            model: ck.model,
            optim,
            position: ck.header.position,
            trained_on: ck.header.trained_on,
            cfg,
            device,
            started: std::time::Instant::now(),
            seconds_before: ck.header.position.seconds,
        })
    }

    /// One optimisation step on a prepared batch at learning rate `lr` (on rayon's pool: see
    /// [`superreg_kernels::host::on_pool`]).
    pub fn step(&mut self, p: &Prepared, lr: f64) -> Result<StepRecord> {
        superreg_kernels::host::on_pool(|| self.step_here(p, lr))
    }

    fn step_here(&mut self, p: &Prepared, lr: f64) -> Result<StepRecord> {
        let clock = std::time::Instant::now();
        let b = batch(&p.pyramids, &self.device);
        let t_batch = clock.elapsed().as_secs_f64();
        let mut st = superreg_model::model::StageTimes::default();
        // Stage times synchronise with the device three times: only when they are logged.
        let timed = tracing::enabled!(tracing::Level::DEBUG);
        let out = self.model.forward_timed(&b, timed.then_some(&mut st));
        let t_fwd = clock.elapsed().as_secs_f64();
        let targets = Targets {
            poses: p.poses.clone(),
            src_overlap: p.src_labels.clone(),
            tgt_overlap: p.tgt_labels.clone(),
        };
        let l = losses(
            &self.model.info_nce,
            &out,
            &targets,
            &self.cfg.loss,
            self.cfg.loss_radii(),
            self.model.head.config.matcher.scale_for(out.src.feats.dims()[2]),
        );
        // What the step logs, gathered on the device and read once after the backward pass
        // (on a GPU every read is a synchronisation): the loss terms, the poses, the norm.
        let logged = Tensor::cat(
            vec![
                l.total.clone(),
                l.transform,
                l.feature,
                l.overlap_src,
                l.overlap_tgt,
                out.head.pose_values(),
            ],
            0,
        )
        .detach();
        let t_loss = clock.elapsed().as_secs_f64();
        let mut grads = GradientsParams::from_grads(l.total.backward(), &self.model);
        let norm2 = squared_grad_norm(&self.model, &grads, &self.device);
        let v: Vec<f64> = superreg_kernels::host::floats_f64(Tensor::cat(vec![logged, norm2.detach()], 0));
        let (losses_v, rest) = v.split_at(5);
        let (poses_v, norm2_v) = rest.split_at(rest.len() - 1);
        let results = score(&self.cfg.evaluation, &p.indices, &poses_from_values(poses_v), &p.poses);
        let mut rec = StepRecord {
            loss: losses_v[0],
            transform: losses_v[1],
            feature: losses_v[2],
            overlap: losses_v[3] + losses_v[4],
            grad_norm: norm2_v[0].sqrt(),
            successes: results.iter().filter(|r| r.success).count(),
            pairs: results.len(),
            skipped: true,
            times: StepTimes {
                batch: t_batch,
                forward: t_fwd - t_batch,
                loss: t_loss - t_fwd,
                backward: clock.elapsed().as_secs_f64() - t_loss,
                optimizer: 0.0,
            },
        };
        tracing::debug!(
            "step times (s): batch {t_batch:.3} forward {:.3} (backbone {:.3} transformer {:.3} head {:.3}) loss {:.3} backward {:.3}; source superpoints {:?}",
            t_fwd - t_batch,
            st.backbone,
            st.transformer,
            st.head,
            t_loss - t_fwd,
            rec.times.backward,
            out.src.lengths
        );
        if rec.loss.is_finite() && rec.grad_norm.is_finite() {
            let clip = self.cfg.optimizer.grad_clip_norm;
            if clip > 0.0 && rec.grad_norm > clip {
                scale_grads(&self.model, &mut grads, clip / rec.grad_norm);
            }
            let before = clock.elapsed().as_secs_f64();
            self.model = self.optim.step(lr, self.model.clone(), grads);
            rec.skipped = false;
            rec.times.optimizer = clock.elapsed().as_secs_f64() - before;
        }
        self.position.step += 1;
        if rec.skipped {
            self.position.nonfinite_run += 1;
            tracing::warn!(
                "step {}: non-finite loss ({}) or gradient norm ({}); step skipped ({} in a row)",
                self.position.step,
                rec.loss,
                rec.grad_norm,
                self.position.nonfinite_run
            );
            if self.position.nonfinite_run >= self.cfg.training.max_nonfinite_steps {
                bail!(
                    "training stopped: {} steps in a row had a non-finite loss or gradient (training.max_nonfinite_steps = {}); lower optimizer.lr or check the data",
                    self.position.nonfinite_run,
                    self.cfg.training.max_nonfinite_steps
                );
            }
        } else {
            self.position.nonfinite_run = 0;
        }
        Ok(rec)
    }

    /// Wall time of the whole run: the sessions before this one and this one so far.
    pub fn seconds(&self) -> f64 {
        self.seconds_before + self.started.elapsed().as_secs_f64()
    }

    pub fn save(&mut self, path: &Path) -> Result<()> {
        self.position.seconds = self.seconds();
        checkpoint::save(
            path,
            &self.cfg,
            &self.model,
            Some(&self.optim),
            self.position,
            self.trained_on,
        )
    }

    /// The model without autodiff, for evaluation.
    pub fn inference_model(&self) -> RegistrationModel {
        self.model.valid()
    }
}

fn append(path: &Path, line: serde_json::Value) -> Result<()> {
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("{}: cannot open the metrics log", path.display()))?;
    writeln!(f, "{line}").with_context(|| format!("{}: cannot write the metrics log", path.display()))
}

/// Keeps the metric lines up to `step` (a resumed run rewrites what came after).
fn truncate_metrics(path: &Path, step: usize) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let kept: String = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .and_then(|v| v["step"].as_u64())
                .is_some_and(|s| s as usize <= step)
        })
        .map(|l| format!("{l}\n"))
        .collect();
    superreg_geometry::io::atomic::write_atomic(path, kept.as_bytes())
        .with_context(|| format!("{}: cannot rewrite", path.display()))
}

/// Validation (or test) metrics of the trainer's current model.
pub fn validate(
    cfg: &Config,
    model: &RegistrationModel,
    dataset: &dyn superreg_data::PairDataset,
    overlap_radius: f32,
    label: &str,
) -> Result<Scores> {
    let bar = Progress::new(dataset.len() as u64, label);
    let scores = evaluate(cfg, model, dataset, overlap_radius, &inference_device(), |n| {
        bar.inc(n as u64)
    })?;
    bar.finish_and_clear();
    Ok(scores)
}

/// Whether a validation with the pipeline's success `pipeline` and the network alone's `alone`
/// beats the best so far: the pipeline's success decides; a tie (a pipeline that registers
/// every validation pair from early on) goes to the network that registers more on its own.
fn improves(best: &Position, pipeline: f64, alone: f64) -> bool {
    match best.best_success {
        None => true,
        Some(b) => pipeline > b || (pipeline == b && best.best_network_top_k.is_some_and(|t| alone > t)),
    }
}

/// Validates the trainer's model, logs the figures and keeps `best.ckpt` when the success
/// rate improves.
fn validate_epoch(
    trainer: &mut Trainer,
    val: &dyn superreg_data::PairDataset,
    overlap_radius: f32,
    paths: &RunPaths,
) -> Result<()> {
    let model = trainer.inference_model();
    let mut v = validate(&trainer.cfg, &model, val, overlap_radius, "validate")?;
    let vote = v.network.map(|n| n.success_rate);
    // A model whose views turn any way is registered with the orientation search, which the
    // pair loop leaves out: its pipeline's figures, and so the choice of best.ckpt, are then
    // register's (with the vote this epoch's checkpoint would record).
    let opts = trainer.cfg.register_options(trainer.trained_on.as_ref(), vote);
    let pair_loop = v.summary;
    if opts.cube_search {
        let via = register_split(
            &trainer.cfg,
            &model,
            &opts,
            val,
            &inference_device(),
            "validate through register",
        )?;
        v.summary = summarise(&via.iter().map(|r| r.result).collect::<Vec<_>>());
    }
    let p = &mut trainer.position;
    tracing::info!("epoch {}: validation: {}", p.epoch, v.line());
    if opts.cube_search {
        tracing::info!(
            "epoch {}: validation's pair loop (no orientation search): {:.1} %",
            p.epoch,
            100.0 * pair_loop.success_rate
        );
    }
    append(
        &paths.metrics(),
        json!({"step": p.step, "epoch": p.epoch, "val": v, "val_pair_loop": pair_loop}),
    )?;
    let alone = v.network_top_k.success_rate;
    let better = improves(p, v.summary.success_rate, alone);
    if better {
        p.best_success = Some(v.summary.success_rate);
        p.best_network_top_k = Some(alone);
        p.best_network_success = vote;
        p.best_epoch = Some(p.epoch);
        trainer.save(&paths.best())?;
    }
    Ok(())
}

const MIB: f64 = (1 << 20) as f64;

/// Steps of a run of `cfg` over a train split of `train_len` pairs.
pub fn total_steps(cfg: &Config, train_len: usize) -> usize {
    let t = &cfg.training;
    let per_epoch = train_len.div_ceil(t.batch_size);
    t.max_steps.unwrap_or(usize::MAX).min(per_epoch * t.epochs)
}

/// Saves `last.ckpt` and stops with [`Interrupted`] when a stop was asked for (Ctrl-C).
fn stop_if_asked(trainer: &mut Trainer, paths: &RunPaths, total_steps: usize) -> Result<()> {
    if !interrupt::requested() {
        return Ok(());
    }
    trainer.save(&paths.last())?;
    Err(Interrupted {
        run_dir: paths.dir.clone(),
        step: trainer.position.step,
        total_steps,
    }
    .into())
}

/// Trains `cfg` in `run_dir` (from the start, or from the checkpoint `resume`); the checks
/// (config, dataset, checkpoint) come before anything is written. Returns the trainer at the
/// end, or an [`Interrupted`] error after saving `last.ckpt` when Ctrl-C asked for a stop.
pub fn train(cfg: &Config, run_dir: &Path, resume: Option<&Path>) -> Result<Trainer> {
    let paths = RunPaths::new(run_dir);
    let Splits {
        train: train_set,
        val,
        overlap_radius,
        cube_search,
        ..
    } = cfg.splits()?;
    let cfg = &cfg.with_frames_for(cube_search);
    let mut trainer = match resume {
        Some(p) => Trainer::resume(cfg.clone(), p)?,
        None => Trainer::start(cfg.clone())?,
    };
    std::fs::create_dir_all(run_dir).with_context(|| format!("{}: cannot create the run folder", run_dir.display()))?;
    superreg_geometry::io::atomic::write_atomic(&paths.config(), trainer.cfg.to_toml().as_bytes())
        .with_context(|| format!("{}: cannot write", paths.config().display()))?;
    let t = &cfg.training;
    let bs = t.batch_size;
    let per_epoch = train_set.len().div_ceil(bs);
    let total_steps = total_steps(cfg, train_set.len());
    match resume {
        Some(p) if trainer.position.step >= total_steps || trainer.position.epoch >= t.epochs => {
            tracing::info!(
                "{}: the run has finished (step {} of {}); nothing left to train (raise training.epochs to train on)",
                p.display(),
                trainer.position.step,
                total_steps
            );
            return Ok(trainer);
        }
        Some(p) => {
            tracing::info!(
                "resuming {} at step {} of {} (epoch {}, batch {})",
                p.display(),
                trainer.position.step,
                total_steps,
                trainer.position.epoch + 1,
                trainer.position.batch_in_epoch
            );
            truncate_metrics(&paths.metrics(), trainer.position.step)?;
        }
        None => {
            let _ = std::fs::remove_file(paths.metrics());
        }
    }
    if trainer.trained_on.is_none() {
        let s = data_scale(train_set.as_ref(), &cfg.pyramid(), overlap_radius, cfg.seed)?;
        tracing::info!(
            "training pairs: {} level-0 points a cloud, spacing {:.3} model units{}",
            s.points,
            s.spacing,
            s.unit
                .map_or(String::new(), |u| format!(", {u:.4} input units a grid cell"))
        );
        trainer.trained_on = Some(TrainedOn { scale: s, cube_search });
    }
    tracing::info!(
        "training on {} ({} train pairs, {} val) for {} steps, batch {}",
        cfg.dataset.as_ref().map_or("?", |d| d.name()),
        train_set.len(),
        val.len(),
        total_steps,
        bs
    );
    let progress = Progress::starting_at(total_steps as u64, "train", trainer.position.step as u64);
    let pcfg = cfg.pyramid();
    let mut window: std::collections::VecDeque<(usize, usize)> = Default::default();
    while trainer.position.epoch < t.epochs && trainer.position.step < total_steps {
        let epoch = trainer.position.epoch;
        let order = epoch_order(cfg, train_set.len(), epoch);
        let first = trainer.position.batch_in_epoch;
        let jobs = per_epoch - first;
        let make = |j: usize| {
            let b = first + j;
            let items: Vec<(usize, u64)> = order[b * bs..((b + 1) * bs).min(order.len())]
                .iter()
                .map(|&i| (i, mix_seed(&[cfg.seed, epoch as u64, i as u64])))
                .collect();
            prepare(train_set.as_ref(), &items, &pcfg, overlap_radius)
        };
        prefetch(jobs, t.workers, t.queue, make, |_, prepared| {
            let lr = cfg.optimizer.learning_rate(trainer.position.step, total_steps);
            let clock = std::time::Instant::now();
            let rec = trainer.step(&prepared, lr)?;
            let seconds = clock.elapsed().as_secs_f64();
            trainer.position.batch_in_epoch += 1;
            let step = trainer.position.step;
            window.push_back((rec.successes, rec.pairs));
            if window.len() > 50 {
                window.pop_front();
            }
            let (s, n) = window.iter().fold((0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
            append(
                &paths.metrics(),
                json!({"step": step, "epoch": epoch + 1, "loss": rec.loss, "transform": rec.transform,
                       "feature": rec.feature, "overlap": rec.overlap, "grad_norm": rec.grad_norm,
                       "lr": lr, "success": rec.successes as f64 / rec.pairs.max(1) as f64,
                       "skipped": rec.skipped, "seconds": seconds}),
            )?;
            progress.set_position(step as u64);
            progress.set_message(format!(
                "loss {:.4} success {:.0}%",
                rec.loss,
                100.0 * s as f64 / n.max(1) as f64
            ));
            if step.is_multiple_of(t.checkpoint_every) {
                trainer.save(&paths.last())?;
            }
            tracing::debug!(
                "step {step}: loss {:.5} transform {:.5} feature {:.4} overlap {:.4} |g| {:.3}",
                rec.loss,
                rec.transform,
                rec.feature,
                rec.overlap,
                rec.grad_norm
            );
            // The last step of an epoch stops after its validation, below.
            if trainer.position.batch_in_epoch < per_epoch {
                stop_if_asked(&mut trainer, &paths, total_steps)?;
            }
            Ok(step < total_steps)
        })?;
        if trainer.position.batch_in_epoch < per_epoch {
            break; // stopped by max_steps inside the epoch
        }
        if interrupt::requested() {
            // Saved before the epoch's validation: a resume validates it.
            progress.finish_and_clear();
            stop_if_asked(&mut trainer, &paths, total_steps)?;
        }
        trainer.position.epoch += 1;
        trainer.position.batch_in_epoch = 0;
        if trainer.position.epoch.is_multiple_of(t.validate_every) || trainer.position.epoch == t.epochs {
            validate_epoch(&mut trainer, val.as_ref(), overlap_radius, &paths)?;
        }
        trainer.save(&paths.last())?;
        stop_if_asked(&mut trainer, &paths, total_steps)?;
    }
    progress.finish_and_clear();
    if let Some(m) = superreg_kernels::device_memory(&training_device()) {
        tracing::info!(
            "device memory: high-water mark {:.0} MiB, {:.0} MiB reserved, {:.0} MiB in use",
            m.peak as f64 / MIB,
            m.reserved as f64 / MIB,
            m.in_use as f64 / MIB
        );
    }
    if trainer.position.best_success.is_none() {
        // Stopped before any validation (max_steps): the final model is the best one known.
        validate_epoch(&mut trainer, val.as_ref(), overlap_radius, &paths)?;
    }
    trainer.save(&paths.last())?;
    Ok(trainer)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tie_of_the_pipeline_goes_to_the_network_that_registers_more_alone() {
        let mut best = Position::start();
        assert!(improves(&best, 0.0, 0.0), "the first validation is the best so far");
        best.best_success = Some(1.0);
        best.best_network_top_k = Some(0.67);
        assert!(improves(&best, 1.0, 0.91));
        assert!(!improves(&best, 1.0, 0.67), "an equal network keeps the earlier epoch");
        assert!(!improves(&best, 0.99, 1.0), "the pipeline's success comes first");
        best.best_success = Some(0.5);
        assert!(improves(&best, 0.6, 0.0));
        // A checkpoint from before the network alone was recorded: ties keep it.
        best.best_network_top_k = None;
        assert!(!improves(&best, 0.5, 1.0));
    }
}
