//! The checkpoint file: one self-contained, versioned file that `train --resume`, `eval` and
//! `register` load with no other input.
//!
//! Layout (integers little-endian):
//! `b"SUPERREG-CKPT\n"`, `u32` format version ([`FORMAT_VERSION`]), then three length-prefixed (`u64`) blocks:
//! the JSON header ([`Header`]: resolved config as TOML text, training position, metadata),
//! the model's burnpack record, and the optimizer's burnpack record (empty when absent).
//! Written atomically (temp file + rename), so a crash never leaves a torn checkpoint.

use std::path::Path;

use anyhow::{Context, Result, anyhow, bail};
use burn::module::Module;
use burn::optim::ModuleOptimizer;
use burn::store::ModuleRecord;
use burn::tensor::{Bytes, Device};
use serde::{Deserialize, Serialize};
use superreg_geometry::io::atomic::write_atomic;
use superreg_model::RegistrationModel;
use superreg_pipeline::calibration::Calibration;

use crate::config::Config;
use crate::loader::DataScale;

const MAGIC: &[u8] = b"SUPERREG-CKPT\n";
/// 3: the transformer's feed-forward is a module, so its record paths end in
/// `feed_forward.linear_inner` / `linear_outer` where version 2 had `ff1` / `ff2`. Version 2
/// is read by renaming those paths ([`RENAMED_IN_3`]), in the model record and in the
/// optimizer record's path table. Version 1 (KPConv blocks by a `u8` kind code, before the
/// block modules) is refused: its records do not fit.
pub const FORMAT_VERSION: u32 = 3;

/// The record path segments version 3 renamed.
const RENAMED_IN_3: [(&str, &str); 2] = [
    (".ff1.", ".feed_forward.linear_inner."),
    (".ff2.", ".feed_forward.linear_outer."),
];

/// A record written at `version` as this build names its paths (tensor names and the path
/// table of an optimizer record; the optimizer's own tensors are named by parameter id).
fn upgrade_record(bytes: &[u8], version: u32) -> std::result::Result<Bytes, burn_pack::Error> {
    let bytes = Bytes::from_bytes_vec(bytes.to_vec());
    if version == FORMAT_VERSION {
        return Ok(bytes);
    }
    let rename = |path: &str| {
        RENAMED_IN_3
            .iter()
            .fold(path.to_string(), |p, (old, new)| p.replace(old, new))
    };
    let reader = burn_pack::Reader::from_bytes(bytes)?;
    let (metadata, scalars) = (reader.metadata().clone(), reader.scalars().clone());
    let mut tensors = reader.into_tensors()?;
    for t in &mut tensors {
        t.name = rename(&t.name);
    }
    let mut writer = burn_pack::Writer::new(tensors);
    for (k, v) in &metadata {
        writer = writer.with_metadata(k, &rename(v));
    }
    for (k, v) in scalars {
        writer = writer.with_scalar(&k, v);
    }
    writer.into_bytes()
}

/// What the training pairs were like: what `register` needs to present a user's pair the same
/// way.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrainedOn {
    pub scale: DataScale,
    /// The views' relative rotations were reduced to the cube's cell (`rotation = "any"`):
    /// `register` tries the source in the cube's 24 rotations.
    #[serde(default)]
    pub cube_search: bool,
}

/// Where training stands, so `--resume` continues exactly there.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Position {
    /// Optimisation steps taken (also the learning-rate scheduler's position).
    pub step: usize,
    /// The epoch in progress and how many of its batches are done. The data order and every
    /// augmentation are functions of (seed, epoch, index), so this is the whole RNG state.
    pub epoch: usize,
    pub batch_in_epoch: usize,
    /// Consecutive skipped (non-finite) steps.
    pub nonfinite_run: usize,
    /// Best validation success so far and the epoch it was reached.
    pub best_success: Option<f64>,
    pub best_epoch: Option<usize>,
    /// The network's own success (before ICP) at that epoch, where validation measured it:
    /// how far `register`'s orientation search trusts the network's vote.
    #[serde(default)]
    pub best_network_success: Option<f64>,
    /// The network alone (the paper's top-k inference) at that epoch: among epochs whose
    /// pipeline succeeds as often, the one whose network registers more on its own is kept.
    #[serde(default)]
    pub best_network_top_k: Option<f64>,
    /// Wall time of the run so far, over all its sessions (a resume adds to it).
    #[serde(default)]
    pub seconds: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Header {
    pub format_version: u32,
    /// The resolved config, TOML.
    pub config: String,
    pub position: Position,
    /// Dataset kind and the density the model was trained at (`register` compares inputs).
    pub dataset: String,
    /// The level-0 grid in model units (1 for the automatic grid).
    pub training_voxel: f64,
    /// What the training pairs were like (`register` presents a user's pair the same way).
    #[serde(default)]
    pub trained_on: Option<TrainedOn>,
    pub backend: String,
    pub package_version: String,
    /// The git commit the writing binary was built from (`unknown` outside a checkout).
    #[serde(default)]
    pub commit: String,
    /// The confidence's own fit, made by `train` on the run's validation pairs (absent: the
    /// global fit).
    #[serde(default)]
    pub calibration: Option<Calibration>,
}

impl Position {
    /// A run's start: no step taken, no validation yet.
    pub fn start() -> Position {
        Position {
            step: 0,
            epoch: 0,
            batch_in_epoch: 0,
            nonfinite_run: 0,
            best_success: None,
            best_network_success: None,
            best_network_top_k: None,
            best_epoch: None,
            seconds: 0.0,
        }
    }
}

impl Header {
    /// The header this build writes for a model trained with `cfg`, at `position`.
    fn new(cfg: &Config, position: Position, trained_on: Option<TrainedOn>) -> Header {
        Header {
            format_version: FORMAT_VERSION,
            config: cfg.to_toml(),
            position,
            dataset: cfg.dataset.as_ref().map_or("none", |d| d.name()).to_string(),
            training_voxel: cfg.preprocessing.grid(),
            trained_on,
            backend: superreg_model::BACKEND.to_string(),
            package_version: env!("CARGO_PKG_VERSION").to_string(),
            commit: env!("SUPERREG_COMMIT").to_string(),
            calibration: None,
        }
    }
}

/// A loaded checkpoint.
pub struct Checkpoint {
    pub header: Header,
    pub config: Config,
    pub model: RegistrationModel,
    /// Present in training checkpoints.
    pub optimizer: Option<burn::optim::OptimizerRecord>,
}

impl Checkpoint {
    /// Takes the inference settings of `given` (the dataset, the matcher and filter ablation,
    /// the evaluation, `register`'s settings, the matmul precision, the worker count) and keeps
    /// the checkpoint's model and preprocessing, which its weights were trained for (a warning
    /// says so when `given` has others). The head is rebuilt from the resolved config.
    pub fn apply_settings(&mut self, given: &Config) -> Result<()> {
        use superreg_model::matching::MatcherKind;
        let cfg = &mut self.config;
        let model_differs = crate::config::ModelSection {
            precision: cfg.model.precision,
            // "auto" is what training resolved it to.
            frames: match given.model.frames {
                crate::config::FramesKey::Auto => cfg.model.frames,
                f => f,
            },
            ..given.model.clone()
        } != cfg.model;
        if model_differs || given.preprocessing != cfg.preprocessing {
            tracing::warn!(
                "the config's [model] / [preprocessing] differ from the checkpoint's; using the checkpoint's"
            );
        }
        let sinkhorn = |k: MatcherKind| k == MatcherKind::Sinkhorn;
        if sinkhorn(given.head.matcher.kind) != sinkhorn(cfg.head.matcher.kind) {
            bail!(
                "matcher.kind = {:?}: the checkpoint was trained with another matcher family (Sinkhorn has learned parameters); use its own",
                given.head.matcher.kind
            );
        }
        cfg.model.precision = given.model.precision;
        cfg.dataset = given.dataset.clone();
        cfg.evaluation = given.evaluation.clone();
        cfg.head = given.head;
        cfg.register = given.register.clone();
        cfg.training.workers = given.training.workers;
        self.model = self.model.clone().with_precision(cfg.model.precision);
        self.model.head.config = cfg.model().head;
        Ok(())
    }
}

fn block(out: &mut Vec<u8>, bytes: &[u8]) {
    out.extend_from_slice(&(bytes.len() as u64).to_le_bytes());
    out.extend_from_slice(bytes);
}

/// Writes a checkpoint of `model` (and `optimizer`) trained with `cfg` at `position`.
pub fn save(
    path: &Path,
    cfg: &Config,
    model: &RegistrationModel,
    optimizer: Option<&ModuleOptimizer>,
    position: Position,
    trained_on: Option<TrainedOn>,
) -> Result<()> {
    let header = Header::new(cfg, position, trained_on);
    let model_bytes = model
        .clone()
        .into_record()
        .into_bytes()
        .map_err(|e| anyhow!("{}: cannot serialise the model: {e:?}", path.display()))?;
    let optim_bytes = match optimizer {
        Some(o) => o
            .into_bytes()
            .map_err(|e| anyhow!("{}: cannot serialise the optimizer: {e:?}", path.display()))?
            .to_vec(),
        None => Vec::new(),
    };
    write_atomic(path, &assemble(&header, &model_bytes, &optim_bytes))
        .with_context(|| format!("{}: cannot write the checkpoint", path.display()))
}

/// The bytes of a checkpoint: magic, version, then the header, model and optimizer blocks.
fn assemble(header: &Header, model: &[u8], optimizer: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(model.len() + optimizer.len() + 4096);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    block(
        &mut out,
        &serde_json::to_vec_pretty(header).expect("a header serialises"),
    );
    block(&mut out, model);
    block(&mut out, optimizer);
    out
}

/// Says, for a checkpoint a user registers with, when it has no confidence fit of its own.
pub fn warn_without_calibration(ck: &Checkpoint, path: &Path) {
    if ck.header.calibration.is_none() {
        tracing::warn!(
            "{}: no confidence fit of its own (written before train made one): its confidences come from the global fit, shared by every checkpoint",
            path.display()
        );
    }
}

/// Stores `calibration` in the checkpoint at `path` (atomically; the records untouched).
pub fn set_calibration(path: &Path, calibration: &Calibration) -> Result<()> {
    let bytes = std::fs::read(path).with_context(|| format!("{}: cannot read the checkpoint", path.display()))?;
    let parts = parse_parts(&bytes, path)?;
    if parts.header.format_version != FORMAT_VERSION {
        bail!(
            "{}: a version {} checkpoint; only this build's own ({FORMAT_VERSION}) take a calibration",
            path.display(),
            parts.header.format_version
        );
    }
    let header = Header {
        calibration: Some(calibration.clone()),
        ..parts.header
    };
    write_atomic(path, &assemble(&header, parts.model, parts.optimizer))
        .with_context(|| format!("{}: cannot write the checkpoint", path.display()))
}

/// A checkpoint container of `cfg` around the given record bytes, at step 0 (the fuzz seeds).
pub fn container(cfg: &Config, model: &[u8], optimizer: &[u8]) -> Vec<u8> {
    assemble(&Header::new(cfg, Position::start(), None), model, optimizer)
}

struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
    path: &'a Path,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8]> {
        if self.bytes.len() - self.at < n {
            bail!(
                "{}: truncated checkpoint: {what} needs {n} bytes at offset {}, {} remain",
                self.path.display(),
                self.at,
                self.bytes.len() - self.at
            );
        }
        self.at += n;
        Ok(&self.bytes[self.at - n..self.at])
    }

    fn block(&mut self, what: &str) -> Result<&'a [u8]> {
        let n = u64::from_le_bytes(self.take(8, what)?.try_into().expect("8 bytes"));
        self.take(usize::try_from(n).unwrap_or(usize::MAX), what)
    }
}

/// A checkpoint's parts as they lie in its bytes, every length checked against the file.
pub struct Parts<'a> {
    pub header: Header,
    pub config: Config,
    pub model: &'a [u8],
    /// Empty in an inference checkpoint.
    pub optimizer: &'a [u8],
}

/// Splits a checkpoint's bytes into its header (with the config it stores) and its two record
/// blocks; a truncated file, a lying block length or an unreadable header is an error naming
/// `path` and the part. The records themselves are not decoded (see [`load`]).
pub fn parse_parts<'a>(bytes: &'a [u8], path: &'a Path) -> Result<Parts<'a>> {
    let mut r = Reader { bytes, at: 0, path };
    if r.take(MAGIC.len(), "the magic").ok() != Some(MAGIC) {
        bail!("{}: not a superreg checkpoint (bad magic)", path.display());
    }
    let version = u32::from_le_bytes(r.take(4, "the version")?.try_into().expect("4 bytes"));
    if version != FORMAT_VERSION && version != 2 {
        let why = match version {
            1 => {
                " (version 1 stored the KPConv blocks by a kind code, from before superreg's block modules; retrain it, or evaluate it with a superreg built before the change)"
            }
            _ => "",
        };
        bail!(
            "{}: checkpoint format version {version}, this build reads {FORMAT_VERSION}{why}",
            path.display()
        );
    }
    let header: Header = serde_json::from_slice(r.block("the header")?)
        .with_context(|| format!("{}: the checkpoint header is not valid JSON", path.display()))?;
    let config = Config::parse(&header.config)
        .with_context(|| format!("{}: the config stored in the checkpoint", path.display()))?;
    let model = r.block("the model record")?;
    let optimizer = r.block("the optimizer record")?;
    if r.at != bytes.len() {
        bail!(
            "{}: {} bytes after the optimizer record; the file is not one checkpoint",
            path.display(),
            bytes.len() - r.at
        );
    }
    Ok(Parts {
        header,
        config,
        model,
        optimizer,
    })
}

/// Reads a checkpoint's header and config, checking that its blocks are whole (for messages,
/// compatibility checks and `inspect`); returns whether it holds an optimizer state.
pub fn read_header(path: &Path) -> Result<(Header, Config, bool)> {
    let bytes = std::fs::read(path).with_context(|| format!("{}: cannot read the checkpoint", path.display()))?;
    let parts = parse_parts(&bytes, path)?;
    Ok((parts.header, parts.config, !parts.optimizer.is_empty()))
}

/// Loads a checkpoint with its model on `device`.
pub fn load(path: &Path, device: &Device) -> Result<Checkpoint> {
    let bytes = std::fs::read(path).with_context(|| format!("{}: cannot read the checkpoint", path.display()))?;
    let Parts {
        header,
        config,
        model: model_bytes,
        optimizer: optim_bytes,
    } = parse_parts(&bytes, path)?;
    let version = header.format_version;
    let unreadable =
        |what: &str, e: &dyn std::fmt::Debug| anyhow!("{}: the {what} record is unreadable: {e:?}", path.display());
    let model_bytes = upgrade_record(model_bytes, version).map_err(|e| unreadable("model", &e))?;
    let record = ModuleRecord::from_bytes(model_bytes).map_err(|e| unreadable("model", &e))?;
    let model = config.model().init(device).try_load_record(record).map_err(|e| {
        anyhow!(
            "{}: the model record does not fit the stored config: {e:?}",
            path.display()
        )
    })?;
    let optimizer = if optim_bytes.is_empty() {
        None
    } else {
        Some(
            burn::optim::OptimizerRecord::from_bytes(
                upgrade_record(optim_bytes, version).map_err(|e| unreadable("optimizer", &e))?,
            )
            .map_err(|e| unreadable("optimizer", &e))?,
        )
    };
    Ok(Checkpoint {
        header,
        config,
        model,
        optimizer,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A position `step` steps into a run, in epoch `epoch`.
    fn at_step(step: usize, epoch: usize) -> Position {
        Position {
            step,
            epoch,
            batch_in_epoch: step,
            ..Position::start()
        }
    }

    /// A checkpoint round-trips to the same parameters; one of another format version is
    /// refused by a message that names both versions.
    #[test]
    fn round_trip_and_version_refusal() {
        let cfg = Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/demo.toml")).unwrap();
        let device = superreg_model::inference_device();
        let model = cfg.model().init(&device);
        let dir = std::env::temp_dir().join(format!("superreg-ckpt-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("a.ckpt");
        save(&path, &cfg, &model, None, at_step(3, 1), None).unwrap();
        let back = load(&path, &device).unwrap();
        let flat = |m: &RegistrationModel| -> Vec<f32> {
            let mut v = Vec::new();
            for b in &m.backbone.blocks {
                if let superreg_model::backbone::Block::Resnet(r) = b {
                    v.extend(superreg_kernels::host::floats(r.unary2.weight.val().flatten::<1>(0, 1)));
                }
            }
            v
        };
        assert!(!flat(&model).is_empty());
        assert_eq!(flat(&model), flat(&back.model));
        assert_eq!(back.header.position.step, 3);
        let mut bytes = std::fs::read(&path).unwrap();
        bytes[MAGIC.len()..MAGIC.len() + 4].copy_from_slice(&1u32.to_le_bytes());
        let old = dir.join("old.ckpt");
        std::fs::write(&old, bytes).unwrap();
        let e = format!("{:#}", load(&old, &device).err().unwrap());
        assert!(
            e.contains("version 1") && e.contains(&format!("reads {FORMAT_VERSION}")),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A checkpoint cut anywhere after its header, or with bytes glued on, is refused by the
    /// header read `inspect` and `--resume` use, as by `load`, naming the part that is short.
    #[test]
    fn truncated_or_padded_checkpoints_are_refused_by_the_header_read() {
        let cfg = Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/demo.toml")).unwrap();
        let device = superreg_model::inference_device();
        let model = cfg.model().init(&device);
        let dir = std::env::temp_dir().join(format!("superreg-ckpt-cut-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("a.ckpt");
        save(&path, &cfg, &model, None, at_step(3, 1), None).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert!(read_header(&path).is_ok());
        for (cut, part) in [
            (bytes.len() / 2, "the model record"),
            (bytes.len() - 3, "the optimizer record"),
        ] {
            std::fs::write(&path, &bytes[..cut]).unwrap();
            let e = format!("{:#}", read_header(&path).err().unwrap());
            assert!(e.contains("truncated checkpoint") && e.contains(part), "{e}");
        }
        let mut padded = bytes.clone();
        padded.extend_from_slice(b"junk");
        std::fs::write(&path, &padded).unwrap();
        let e = format!("{:#}", read_header(&path).err().unwrap());
        assert!(e.contains("4 bytes after the optimizer record"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A version-2 checkpoint (the feed-forward as `ff1` / `ff2`) loads into today's
    /// modules with every weight in its place, optimizer state included.
    #[test]
    fn version_2_loads_with_its_feed_forward_renamed() {
        use burn::optim::GradientsParams;
        let cfg = Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/demo.toml")).unwrap();
        let device = superreg_model::training_device();
        let model = cfg.model().init(&device);
        // One optimizer step, so that the record holds per-parameter state and its path table.
        let mut optim = cfg.optimizer.adamw().init();
        let layer = &model.transformer.layers[0];
        let loss = layer.feed_forward.linear_inner.weight.val().sum() + layer.self_attn.query.weight.val().sum();
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        let model = optim.step(1e-3, model, grads);
        let dir = std::env::temp_dir().join(format!("superreg-ckpt2-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("v3.ckpt");
        save(&path, &cfg, &model, Some(&optim), at_step(1, 0), None).unwrap();
        // Written back as version 2 would have written it.
        let bytes = std::fs::read(&path).unwrap();
        let mut r = Reader {
            bytes: &bytes,
            at: MAGIC.len() + 4,
            path: &path,
        };
        let mut header: Header = serde_json::from_slice(r.block("header").unwrap()).unwrap();
        header.format_version = 2;
        let back_to_2 = |b: &[u8]| -> Vec<u8> {
            let old = |p: &str| {
                p.replace(".feed_forward.linear_inner.", ".ff1.")
                    .replace(".feed_forward.linear_outer.", ".ff2.")
            };
            let reader = burn_pack::Reader::from_bytes(Bytes::from_bytes_vec(b.to_vec())).unwrap();
            let (metadata, scalars) = (reader.metadata().clone(), reader.scalars().clone());
            let mut tensors = reader.into_tensors().unwrap();
            let mut renamed = 0;
            for t in &mut tensors {
                renamed += (old(&t.name) != t.name) as usize;
                t.name = old(&t.name);
            }
            let mut w = burn_pack::Writer::new(tensors);
            for (k, v) in &metadata {
                renamed += (old(v) != *v) as usize;
                w = w.with_metadata(k, &old(v));
            }
            for (k, v) in scalars {
                w = w.with_scalar(&k, v);
            }
            assert!(renamed > 0, "nothing named the feed-forward");
            w.into_bytes().unwrap().to_vec()
        };
        let (model_bytes, optim_bytes) = (
            back_to_2(r.block("model").unwrap()),
            back_to_2(r.block("optim").unwrap()),
        );
        let mut v2 = MAGIC.to_vec();
        v2.extend_from_slice(&2u32.to_le_bytes());
        block(&mut v2, &serde_json::to_vec(&header).unwrap());
        block(&mut v2, &model_bytes);
        block(&mut v2, &optim_bytes);
        let old = dir.join("v2.ckpt");
        std::fs::write(&old, v2).unwrap();
        assert!(
            ModuleRecord::from_bytes(Bytes::from_bytes_vec(model_bytes.clone()))
                .and_then(|rec| cfg.model().init(&device).try_load_record(rec))
                .is_err(),
            "a version-2 record must not fit without the renaming"
        );
        let loaded = load(&old, &device).unwrap();
        let host = |m: &RegistrationModel| -> Vec<f32> {
            let l = &m.transformer.layers[0];
            let mut v = superreg_kernels::host::floats(l.feed_forward.linear_inner.weight.val().flatten::<1>(0, 1));
            v.extend(superreg_kernels::host::floats(
                l.feed_forward.linear_outer.bias.as_ref().unwrap().val(),
            ));
            v.extend(superreg_kernels::host::floats(
                l.self_attn.query.weight.val().flatten::<1>(0, 1),
            ));
            v
        };
        assert_eq!(host(&loaded.model), host(&model));
        // The optimizer state continues: the same next step from the loaded pair as from the original.
        let step = |m: RegistrationModel, mut o: burn::optim::ModuleOptimizer| {
            let l = &m.transformer.layers[0];
            let loss = l.feed_forward.linear_inner.weight.val().sum();
            let grads = GradientsParams::from_grads(loss.backward(), &m);
            host(&o.step(1e-3, m, grads))
        };
        let resumed = cfg
            .optimizer
            .adamw()
            .init()
            .load_record(loaded.optimizer.expect("a training checkpoint"));
        assert_eq!(step(loaded.model, resumed), step(model, optim));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
