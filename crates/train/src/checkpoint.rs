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

use crate::config::Config;
use crate::loader::DataScale;

const MAGIC: &[u8] = b"SUPERREG-CKPT\n";
/// 2: KPConv blocks are a module enum (`Block::{Simple, Unary, Resnet}`), so the record names
/// each block's kind. Version 1 (a `u8` kind code) is refused: its records do not fit.
pub const FORMAT_VERSION: u32 = 2;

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
            ..given.model.clone()
        } != cfg.model;
        if model_differs || given.preprocessing != cfg.preprocessing {
            tracing::warn!(
                "the config's [model] / [preprocessing] differ from the checkpoint's; using the checkpoint's"
            );
        }
        let sinkhorn = |k: MatcherKind| k == MatcherKind::Sinkhorn;
        if sinkhorn(given.matcher.kind) != sinkhorn(cfg.matcher.kind) {
            bail!(
                "matcher.kind = {:?}: the checkpoint was trained with another matcher family (Sinkhorn has learned parameters); use its own",
                given.matcher.kind
            );
        }
        cfg.model.precision = given.model.precision;
        cfg.dataset = given.dataset.clone();
        cfg.evaluation = given.evaluation.clone();
        cfg.matcher = given.matcher.clone();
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
    let header = Header {
        format_version: FORMAT_VERSION,
        config: cfg.to_toml(),
        position,
        dataset: cfg.dataset.as_ref().map_or("none", |d| d.name()).to_string(),
        training_voxel: cfg.preprocessing.grid(),
        trained_on,
        backend: superreg_model::BACKEND.to_string(),
        package_version: env!("CARGO_PKG_VERSION").to_string(),
        commit: env!("SUPERREG_COMMIT").to_string(),
    };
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
    let mut out = Vec::with_capacity(model_bytes.len() + optim_bytes.len() + 4096);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    block(&mut out, &serde_json::to_vec_pretty(&header)?);
    block(&mut out, &model_bytes);
    block(&mut out, &optim_bytes);
    write_atomic(path, &out).with_context(|| format!("{}: cannot write the checkpoint", path.display()))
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

/// Reads the header and config only (cheap; for messages and compatibility checks).
pub fn read_header(path: &Path) -> Result<(Header, Config, Vec<u8>)> {
    let bytes = std::fs::read(path).with_context(|| format!("{}: cannot read the checkpoint", path.display()))?;
    let mut r = Reader {
        bytes: &bytes,
        at: 0,
        path,
    };
    if r.take(MAGIC.len(), "the magic").ok() != Some(MAGIC) {
        bail!("{}: not a superreg checkpoint (bad magic)", path.display());
    }
    let version = u32::from_le_bytes(r.take(4, "the version")?.try_into().expect("4 bytes"));
    if version != FORMAT_VERSION {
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
    let at = r.at;
    Ok((header, config, bytes[at..].to_vec()))
}

/// Loads a checkpoint with its model on `device`.
pub fn load(path: &Path, device: &Device) -> Result<Checkpoint> {
    let (header, config, rest) = read_header(path)?;
    let mut r = Reader {
        bytes: &rest,
        at: 0,
        path,
    };
    let model_bytes = r.block("the model record")?;
    let optim_bytes = r.block("the optimizer record")?;
    let record = ModuleRecord::from_bytes(Bytes::from_bytes_vec(model_bytes.to_vec()))
        .map_err(|e| anyhow!("{}: the model record is unreadable: {e:?}", path.display()))?;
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
            burn::optim::OptimizerRecord::from_bytes(Bytes::from_bytes_vec(optim_bytes.to_vec()))
                .map_err(|e| anyhow!("{}: the optimizer record is unreadable: {e:?}", path.display()))?,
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
        let position = Position {
            step: 3,
            epoch: 1,
            batch_in_epoch: 3,
            nonfinite_run: 0,
            best_success: None,
            best_epoch: None,
            seconds: 0.0,
        };
        save(&path, &cfg, &model, None, position, None).unwrap();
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
}
