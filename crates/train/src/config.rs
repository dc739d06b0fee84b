//! TOML configs. Plain serde structs that reject unknown keys; values are checked after
//! parsing and every error names the file and the key.

use std::path::Path;

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use superreg_data::pyramid::PyramidConfig;
use superreg_geometry::ransac::RansacConfig;
use superreg_kernels::precision::Precision;
use superreg_model::backbone::{BackboneConfig, BlockKind};
use superreg_model::filter::{Filter, FilterKind};
use superreg_model::loss::{LossConfig, Radii};
use superreg_model::matching::{MatcherConfig, MatcherKind};
use superreg_model::transformer::TransformerConfig;
use superreg_model::{HeadConfig, ModelConfig};

pub use crate::datasets::DatasetSection;
use crate::datasets::SplitContext;
pub use crate::score::EvaluationSection;

/// A whole config file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Drives every random choice (initialisation, sampling, augmentation).
    #[serde(default)]
    pub seed: u64,
    pub preprocessing: PreprocessingConfig,
    pub model: ModelSection,
    #[serde(default)]
    pub matcher: MatcherSection,
    /// What to train and evaluate on; `train` and `eval` need it, `bench` does not.
    pub dataset: Option<DatasetSection>,
    #[serde(default)]
    pub loss: LossConfig,
    #[serde(default)]
    pub optimizer: OptimizerSection,
    #[serde(default)]
    pub training: TrainingSection,
    #[serde(default)]
    pub evaluation: EvaluationSection,
    #[serde(default)]
    pub register: RegisterSection,
}

/// How `register` refines the network's estimate.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Refine {
    #[default]
    None,
    Icp,
}

/// What `register` does with a checkpoint of this config unless told otherwise.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RegisterSection {
    /// Refine the network's estimate: `none` or `icp` (point-to-plane, two stages).
    pub refine: Refine,
}

/// How the learning rate moves over a run (per iteration, after the warm-up).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LrSchedule {
    /// Multiplied by `lr_gamma` every `lr_step` iterations (the released code's StepLR).
    Step,
    /// Half a cosine from `lr` down to 0 at the run's last step.
    Cosine,
}

/// AdamW with global gradient-norm clipping and a per-iteration learning-rate schedule (the
/// released step decay by default). Epsilon defaults to PyTorch's 1e-8 (burn's own default is
/// 1e-5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OptimizerSection {
    pub lr: f64,
    pub weight_decay: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub epsilon: f64,
    /// Global L2 norm the gradients are scaled down to (0 disables clipping).
    pub grad_clip_norm: f64,
    pub schedule: LrSchedule,
    /// `step`: the learning rate is multiplied by `lr_gamma` every `lr_step` iterations.
    pub lr_step: usize,
    pub lr_gamma: f64,
    /// Iterations of a linear ramp from `lr / warmup_steps` up to `lr` (0: none).
    pub warmup_steps: usize,
}

impl OptimizerSection {
    /// burn's AdamW with this section's moments, epsilon and decoupled weight decay (the
    /// learning rate and the clipping are applied per step by the trainer).
    pub fn adamw(&self) -> burn::optim::AdamWConfig {
        burn::optim::AdamWConfig::new()
            .with_beta_1(self.beta1 as f32)
            .with_beta_2(self.beta2 as f32)
            .with_epsilon(self.epsilon as f32)
            .with_weight_decay(self.weight_decay as f32)
    }

    /// The learning rate of iteration `step` (0-based) of a run of `total_steps`.
    pub fn learning_rate(&self, step: usize, total_steps: usize) -> f64 {
        if step < self.warmup_steps {
            return self.lr * (step + 1) as f64 / self.warmup_steps as f64;
        }
        match self.schedule {
            LrSchedule::Step => self.lr * self.lr_gamma.powi((step / self.lr_step) as i32),
            LrSchedule::Cosine => {
                let span = total_steps.saturating_sub(self.warmup_steps).max(1) as f64;
                let done = ((step - self.warmup_steps) as f64 / span).min(1.0);
                0.5 * self.lr * (1.0 + (std::f64::consts::PI * done).cos())
            }
        }
    }
}

impl Default for OptimizerSection {
    fn default() -> Self {
        Self {
            lr: 1e-4,
            weight_decay: 1e-4,
            beta1: 0.9,
            beta2: 0.999,
            epsilon: 1e-8,
            grad_clip_norm: 0.1,
            schedule: LrSchedule::Step,
            lr_step: 127_800,
            lr_gamma: 0.5,
            warmup_steps: 0,
        }
    }
}

/// The training loop.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainingSection {
    pub epochs: usize,
    pub batch_size: usize,
    /// Stop after this many optimisation steps in all (for short runs and benchmarks).
    pub max_steps: Option<usize>,
    /// Background threads preparing batches (samples, augmentation, pyramids).
    pub workers: usize,
    /// Prepared batches waiting for the model at most.
    pub queue: usize,
    /// Consecutive steps with a non-finite loss or gradient before training stops.
    pub max_nonfinite_steps: usize,
    /// Write the `last` checkpoint every this many steps (and at every epoch's end).
    pub checkpoint_every: usize,
    /// Validate every this many epochs.
    pub validate_every: usize,
    /// A checkpoint whose network weights this run starts from (fine-tuning, e.g. the demo
    /// model on a folder of object scans); its `[model]` must be this config's. The optimizer
    /// and the schedule start afresh.
    pub init: Option<std::path::PathBuf>,
}

impl Default for TrainingSection {
    fn default() -> Self {
        Self {
            epochs: 100,
            batch_size: 2,
            max_steps: None,
            workers: 1,
            queue: 4,
            max_nonfinite_steps: 10,
            checkpoint_every: 500,
            validate_every: 1,
            init: None,
        }
    }
}

/// The network (method-notes §1-§2). Keys left out take the model crate's defaults (the
/// paper's transformer).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSection {
    /// KPConv blocks: `simple`, `resnetb`, `resnetb_strided`, `unary`.
    pub architecture: Vec<BlockKind>,
    pub first_feats_dim: usize,
    #[serde(default = "defaults::kernel_points")]
    pub num_kernel_points: usize,
    #[serde(default = "defaults::d_model")]
    pub d_model: usize,
    #[serde(default = "defaults::heads")]
    pub heads: usize,
    #[serde(default = "defaults::d_ff")]
    pub d_ff: usize,
    #[serde(default = "defaults::layers")]
    pub transformer_layers: usize,
    /// Of the backbone's and the transformer's matmuls: `f32` (default), or `f16` / `bf16`
    /// with f32 accumulation on GPU backends that have the arithmetic; on the CPU backend
    /// `bf16` where the CPU has AVX-512 BF16 (fast with AMX). An inference choice: `eval`,
    /// `register` and `bench` take `--precision`.
    #[serde(default)]
    pub precision: Precision,
}

/// Matching and outlier filtering (the paper's defaults; the ablations by name). Keys left
/// out take the defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MatcherSection {
    pub kind: MatcherKind,
    /// Multiplies `F_x F_y^T`; absent means `1 / sqrt(d_model)`.
    pub scale: Option<f64>,
    pub sinkhorn_iterations: usize,
    pub sinkhorn_released_sign: bool,
    /// At inference (`eval`, `register`, validation).
    pub filter: FilterKind,
    /// In training: `top_k` (default; the demo trains better with it, BENCHMARKS.md) or
    /// `none` (the released code); RANSAC has no gradient.
    pub train_filter: FilterKind,
    pub top_k_fraction: f64,
    pub min_keep: usize,
    pub ransac_iterations: usize,
    pub ransac_threshold: f64,
    /// RANSAC on the top fraction only (absent: on all correspondences).
    pub ransac_top_k: Option<f64>,
}

/// The model crate's and the geometry crate's defaults (the paper's global softmax and top 15 %).
impl Default for MatcherSection {
    fn default() -> Self {
        let m = MatcherConfig::default();
        let Filter::TopK { fraction, min_keep } = Filter::default() else {
            unreachable!("the default filter is the paper's top-k")
        };
        let r = RansacConfig::default();
        Self {
            kind: m.kind,
            scale: m.scale,
            sinkhorn_iterations: m.sinkhorn_iterations,
            sinkhorn_released_sign: m.sinkhorn_released_sign,
            filter: FilterKind::TopK,
            train_filter: FilterKind::TopK,
            top_k_fraction: fraction,
            min_keep,
            ransac_iterations: r.iterations,
            ransac_threshold: r.inlier_threshold,
            ransac_top_k: None,
        }
    }
}

/// The model crate's defaults, for the keys a `[model]` section leaves out.
mod defaults {
    use superreg_model::backbone::DEFAULT_KERNEL_POINTS;
    use superreg_model::transformer::TransformerConfig;

    pub fn kernel_points() -> usize {
        DEFAULT_KERNEL_POINTS
    }
    pub fn d_model() -> usize {
        TransformerConfig::default().d_model
    }
    pub fn heads() -> usize {
        TransformerConfig::default().heads
    }
    pub fn d_ff() -> usize {
        TransformerConfig::default().d_ff
    }
    pub fn layers() -> usize {
        TransformerConfig::default().layers
    }
}

/// The grid of level 0: a size in the data's units, or taken from each pair's own clouds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FirstGrid {
    Fixed(f64),
    /// `"auto"`: each pair is centred cloud by cloud and measured in grid cells, the grid being
    /// what `superreg_geometry::scale` derives from the clouds (`auto_points` voxels a cloud).
    /// Every length of the config is then in grid cells.
    Auto,
}

impl Serialize for FirstGrid {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        match self {
            FirstGrid::Fixed(v) => s.serialize_f64(*v),
            FirstGrid::Auto => s.serialize_str("auto"),
        }
    }
}

impl<'de> Deserialize<'de> for FirstGrid {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct V;
        impl serde::de::Visitor<'_> for V {
            type Value = FirstGrid;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a grid size (a positive number) or \"auto\"")
            }
            fn visit_f64<E: serde::de::Error>(self, v: f64) -> std::result::Result<FirstGrid, E> {
                Ok(FirstGrid::Fixed(v))
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> std::result::Result<FirstGrid, E> {
                Ok(FirstGrid::Fixed(v as f64))
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> std::result::Result<FirstGrid, E> {
                Ok(FirstGrid::Fixed(v as f64))
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> std::result::Result<FirstGrid, E> {
                match v {
                    "auto" => Ok(FirstGrid::Auto),
                    _ => Err(E::invalid_value(serde::de::Unexpected::Str(v), &self)),
                }
            }
        }
        d.deserialize_any(V)
    }
}

/// Voxels per cloud of the automatic grid, when the config leaves it out.
pub const DEFAULT_AUTO_POINTS: usize = 2048;

/// The KPConv preprocessing pyramid (method-notes §1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PreprocessingConfig {
    /// Grid size of level 0 (metres or model units), or `"auto"`; level `l` uses `dl * 2^l`.
    pub first_subsampling_dl: FirstGrid,
    /// With `first_subsampling_dl = "auto"`: the grid at which each cloud keeps about this
    /// many voxels (default 2048).
    pub auto_points: Option<usize>,
    /// Voxelize the input at `first_subsampling_dl` (false when the data is already at that
    /// density or, as for ModelNet, level 0 is the raw sampled points; true with `"auto"`).
    pub voxelize_input: bool,
    /// Levels of the pyramid; the last one holds the superpoints.
    pub num_levels: usize,
    /// Neighbour radius in multiples of the level's grid size.
    pub conv_radius: f64,
    /// Kernel influence extent in multiples of the level's grid size.
    pub kp_extent: f64,
    /// Cap on neighbours per point, one per level.
    pub neighborhood_limits: Vec<usize>,
}

impl PreprocessingConfig {
    /// The level-0 grid in model units (1 with `"auto"`: lengths are then in grid cells).
    pub fn grid(&self) -> f64 {
        match self.first_subsampling_dl {
            FirstGrid::Fixed(v) => v,
            FirstGrid::Auto => 1.0,
        }
    }

    /// The automatic grid's voxels per cloud, `None` for a fixed grid.
    pub fn auto_points(&self) -> Option<usize> {
        (self.first_subsampling_dl == FirstGrid::Auto).then(|| self.auto_points.unwrap_or(DEFAULT_AUTO_POINTS))
    }

    /// The grid size of level `level` in model units.
    pub fn grid_at(&self, level: usize) -> f64 {
        superreg_geometry::voxel::level_grid(self.grid(), level)
    }
}

fn flatten(prefix: &str, v: &toml::Value, out: &mut std::collections::BTreeMap<String, String>) {
    match v {
        toml::Value::Table(t) => {
            for (k, v) in t {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                flatten(&key, v, out);
            }
        }
        other => {
            out.insert(prefix.to_string(), other.to_string());
        }
    }
}

/// Sets `a.b.c=value` in a parsed config, creating tables on the way.
fn apply_override(root: &mut toml::Value, assignment: &str) -> Result<()> {
    let Some((key, raw)) = assignment.split_once('=') else {
        bail!("--set {assignment}: expected key=value");
    };
    let (key, raw) = (key.trim(), raw.trim());
    let value: toml::Value = toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_string()));
    let parts: Vec<&str> = key.split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        bail!("--set {assignment}: empty key component");
    }
    let mut node = root;
    for p in &parts[..parts.len() - 1] {
        let table = node
            .as_table_mut()
            .ok_or_else(|| anyhow::anyhow!("--set {key}: `{p}` is not a table"))?;
        node = table
            .entry(p.to_string())
            .or_insert_with(|| toml::Value::Table(Default::default()));
    }
    node.as_table_mut()
        .ok_or_else(|| anyhow::anyhow!("--set {key}: the parent is not a table"))?
        .insert(parts[parts.len() - 1].to_string(), value);
    Ok(())
}

/// A serde error of a config value as a user reads it: the key first, the expected kind in
/// words (`training.epochs: expected a whole number >= 0, got string "abc"`).
fn plain_error(raw: &str) -> String {
    let raw = raw.trim_end();
    let (what, key) = match raw.rsplit_once("\nin `") {
        Some((w, k)) => (w.trim(), Some(k.trim_end_matches('`'))),
        None => (raw, None),
    };
    let mut what = what.to_string();
    for (rust, words) in [
        ("expected usize", "expected a whole number >= 0"),
        ("expected u64", "expected a whole number >= 0"),
        ("expected u32", "expected a whole number >= 0"),
        ("expected f64", "expected a number"),
        ("expected f32", "expected a number"),
        ("expected a boolean", "expected true or false"),
    ] {
        what = what.replace(rust, words);
    }
    if let Some(rest) = what
        .strip_prefix("invalid type: ")
        .or(what.strip_prefix("invalid value: "))
        && let Some((got, expected)) = rest.split_once(", expected ")
    {
        what = format!("expected {expected}, got {got}");
    }
    match key {
        Some(k) => format!("{k}: {what}"),
        None => what,
    }
}

fn positive(v: f64, key: &str) -> Result<()> {
    if !(v.is_finite() && v > 0.0) {
        bail!("{key}: must be a positive number, got {v}");
    }
    Ok(())
}

impl Config {
    /// Whether the dataset is object-scale (its clouds live in the unit sphere: the demo
    /// shapes, ModelNet / ModelLoNet), so a user's part in millimetres needs rescaling.
    pub fn object_scale(&self) -> bool {
        self.dataset.as_ref().is_some_and(|d| d.benchmark().object_scale())
    }

    /// Parses and checks a config held in a string.
    pub fn parse(text: &str) -> Result<Config> {
        Self::parse_with(text, &[])
    }

    /// Parses a config and applies `key.path=value` overrides (values in TOML syntax; a bare
    /// word is taken as a string) before checking it.
    pub fn parse_with(text: &str, overrides: &[String]) -> Result<Config> {
        let mut value: toml::Value =
            toml::from_str(text).map_err(|e| anyhow::anyhow!("{}", e.to_string().trim_end()))?;
        for o in overrides {
            apply_override(&mut value, o)?;
        }
        let cfg: Config = value
            .try_into()
            .map_err(|e: toml::de::Error| anyhow::anyhow!("{}", plain_error(&e.to_string())))?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn load(path: &Path) -> Result<Config> {
        Self::load_with(path, &[])
    }

    /// Loads a config file and applies `overrides`; an error is blamed on the file when the
    /// file alone is wrong, and on the command line's `--set` values when they are.
    pub fn load_with(path: &Path, overrides: &[String]) -> Result<Config> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("{}: cannot read the config", path.display()))?;
        let base = Self::parse(&text).with_context(|| format!("{}: invalid config", path.display()))?;
        if overrides.is_empty() {
            return Ok(base);
        }
        Self::parse_with(&text, overrides).context("invalid --set value")
    }

    /// The config as TOML (what a run folder and a checkpoint keep).
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("a config serialises")
    }

    /// What the dataset takes from the rest of the config.
    pub fn split_context(&self) -> SplitContext {
        let p = &self.preprocessing;
        SplitContext {
            seed: self.seed,
            first_subsampling_dl: match p.first_subsampling_dl {
                FirstGrid::Fixed(v) => Some(v),
                FirstGrid::Auto => None,
            },
            auto_points: p.auto_points(),
        }
    }

    /// The config's splits (a `[dataset]` section is needed).
    pub fn splits(&self) -> Result<crate::datasets::Splits> {
        match &self.dataset {
            Some(d) => d.splits(self.split_context()),
            None => bail!("dataset: this command needs a [dataset] section in the config"),
        }
    }

    /// The model crate's loss settings: `[loss]` with its radii resolved.
    /// InfoNCE radii on the superpoint grid (the coarsest level's).
    pub fn loss_radii(&self) -> Radii {
        self.loss
            .radii(self.preprocessing.grid_at(self.preprocessing.num_levels - 1))
    }

    /// Every key whose value differs between `self` and `other` among those that shape a
    /// training run, as `key = here, there` (not the run length, the checkpoint and validation
    /// cadence, the worker counts, the test split or `register`'s settings: a resumed run may
    /// change those).
    pub fn trajectory_mismatches(&self, other: &Config) -> Vec<String> {
        let flat = |c: &Config| {
            let mut out = std::collections::BTreeMap::new();
            flatten("", &toml::Value::try_from(c).expect("a config serialises"), &mut out);
            out.retain(|k, _| {
                ![
                    "training.epochs",
                    "training.max_steps",
                    "training.checkpoint_every",
                    "training.workers",
                    "training.queue",
                    "training.validate_every",
                ]
                .contains(&k.as_str())
                    && !k.starts_with("register.")
                    && !k.starts_with("dataset.test_")
            });
            out
        };
        let (a, b) = (flat(self), flat(other));
        let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
        let show = |m: &std::collections::BTreeMap<String, String>, k: &String| {
            m.get(k).cloned().unwrap_or_else(|| "(absent)".into())
        };
        keys.into_iter()
            .filter(|k| a.get(*k) != b.get(*k))
            .map(|k| format!("{k} = {} here, {} there", show(&a, k), show(&b, k)))
            .collect()
    }

    pub fn validate(&self) -> Result<()> {
        let p = &self.preprocessing;
        positive(p.grid(), "preprocessing.first_subsampling_dl")?;
        match (p.first_subsampling_dl, p.auto_points) {
            (FirstGrid::Auto, _) if !p.voxelize_input => {
                bail!(
                    "preprocessing.voxelize_input: must be true with first_subsampling_dl = \"auto\" (each pair is voxelized in its own frame)"
                )
            }
            (FirstGrid::Auto, Some(n)) if n < 16 => bail!("preprocessing.auto_points: must be at least 16, got {n}"),
            (FirstGrid::Fixed(_), Some(_)) => {
                bail!("preprocessing.auto_points: only with first_subsampling_dl = \"auto\"")
            }
            _ => {}
        }
        positive(p.conv_radius, "preprocessing.conv_radius")?;
        positive(p.kp_extent, "preprocessing.kp_extent")?;
        if p.num_levels == 0 {
            bail!("preprocessing.num_levels: must be at least 1");
        }
        if p.neighborhood_limits.len() < p.num_levels {
            bail!(
                "preprocessing.neighborhood_limits: {} limits for {} levels",
                p.neighborhood_limits.len(),
                p.num_levels
            );
        }
        if p.neighborhood_limits.contains(&0) {
            bail!("preprocessing.neighborhood_limits: every limit must be at least 1");
        }
        let m = &self.model;
        let mut strided = 0;
        for &kind in &m.architecture {
            strided += (kind == BlockKind::ResnetBStrided) as usize;
        }
        if m.architecture.first() != Some(&BlockKind::Simple) {
            bail!("model.architecture: must start with `simple` (the first block convolves the input)");
        }
        if strided + 1 != p.num_levels {
            bail!(
                "model.architecture: {strided} strided blocks need {} levels, but preprocessing.num_levels is {}",
                strided + 1,
                p.num_levels
            );
        }
        if m.first_feats_dim < 8 || !m.first_feats_dim.is_multiple_of(8) {
            bail!(
                "model.first_feats_dim: must be a positive multiple of 8, got {}",
                m.first_feats_dim
            );
        }
        if m.d_model == 0 || m.heads == 0 || !m.d_model.is_multiple_of(m.heads) {
            bail!(
                "model.d_model: {} must be a positive multiple of model.heads ({})",
                m.d_model,
                m.heads
            );
        }
        if m.num_kernel_points == 0 {
            bail!("model.num_kernel_points: must be at least 1");
        }
        if m.precision != Precision::F32 && !m.precision.supported_on(&superreg_model::inference_device()) {
            bail!(
                "model.precision: \"{}\" needs a backend with that arithmetic, and this build's `{}` backend on this CPU has none; use \"f32\" (on the CPU, bf16 needs AVX-512 BF16; f16 runs on GPU backends: --features wgpu or cuda)",
                m.precision.name(),
                superreg_model::BACKEND
            );
        }
        let x = &self.matcher;
        if x.train_filter == FilterKind::Ransac {
            bail!("matcher.train_filter: \"ransac\" has no gradient; use \"top_k\" or \"none\" in training");
        }
        if !(x.top_k_fraction > 0.0 && x.top_k_fraction <= 1.0) {
            bail!("matcher.top_k_fraction: must be in (0, 1], got {}", x.top_k_fraction);
        }
        if let Some(f) = x.ransac_top_k.filter(|f| !(*f > 0.0 && *f <= 1.0)) {
            bail!("matcher.ransac_top_k: must be in (0, 1], got {f}");
        }
        if x.scale.is_some_and(|s| !(s.is_finite() && s > 0.0)) {
            bail!("matcher.scale: must be a positive number");
        }
        positive(x.ransac_threshold, "matcher.ransac_threshold")?;
        if let Some(d) = &self.dataset {
            d.benchmark().validate()?;
        }
        self.loss.validate().map_err(anyhow::Error::msg)?;
        let o = &self.optimizer;
        positive(o.lr, "optimizer.lr")?;
        positive(o.epsilon, "optimizer.epsilon")?;
        for (v, k) in [(o.beta1, "beta1"), (o.beta2, "beta2")] {
            if !(0.0..1.0).contains(&v) {
                bail!("optimizer.{k}: must be in [0, 1), got {v}");
            }
        }
        if !(o.weight_decay.is_finite() && o.weight_decay >= 0.0) {
            bail!(
                "optimizer.weight_decay: must be a non-negative number, got {}",
                o.weight_decay
            );
        }
        if !(o.grad_clip_norm.is_finite() && o.grad_clip_norm >= 0.0) {
            bail!(
                "optimizer.grad_clip_norm: must be a non-negative number (0 disables), got {}",
                o.grad_clip_norm
            );
        }
        if o.lr_step == 0 {
            bail!("optimizer.lr_step: must be at least 1");
        }
        if !(o.lr_gamma > 0.0 && o.lr_gamma <= 1.0) {
            bail!("optimizer.lr_gamma: must be in (0, 1], got {}", o.lr_gamma);
        }
        let t = &self.training;
        for (v, k) in [
            (t.epochs, "epochs"),
            (t.batch_size, "batch_size"),
            (t.workers, "workers"),
            (t.queue, "queue"),
            (t.max_nonfinite_steps, "max_nonfinite_steps"),
            (t.checkpoint_every, "checkpoint_every"),
            (t.validate_every, "validate_every"),
        ] {
            if v == 0 {
                bail!("training.{k}: must be at least 1");
            }
        }
        positive(self.evaluation.success_rre_deg, "evaluation.success_rre_deg")?;
        positive(self.evaluation.success_rte, "evaluation.success_rte")?;
        Ok(())
    }

    /// The preprocessing pyramid this config describes.
    pub fn pyramid(&self) -> PyramidConfig {
        let p = &self.preprocessing;
        PyramidConfig {
            first_subsampling_dl: p.grid() as f32,
            auto_points: p.auto_points(),
            voxelize_input: p.voxelize_input,
            num_levels: p.num_levels,
            conv_radius: p.conv_radius as f32,
            neighborhood_limits: p.neighborhood_limits.clone(),
        }
    }

    /// The network this config describes (validated configs only).
    pub fn model(&self) -> ModelConfig {
        let (p, m, x) = (&self.preprocessing, &self.model, &self.matcher);
        let filter = |kind: FilterKind| match kind {
            FilterKind::TopK => Filter::TopK {
                fraction: x.top_k_fraction,
                min_keep: x.min_keep,
            },
            FilterKind::None => Filter::None,
            FilterKind::Ransac => Filter::Ransac {
                ransac: RansacConfig {
                    iterations: x.ransac_iterations,
                    inlier_threshold: x.ransac_threshold,
                    seed: self.seed,
                },
                top_k: x.ransac_top_k,
            },
        };
        ModelConfig {
            backbone: BackboneConfig {
                architecture: m.architecture.clone(),
                first_feats_dim: m.first_feats_dim,
                first_subsampling_dl: p.grid(),
                conv_radius: p.conv_radius,
                kp_extent: p.kp_extent,
                num_kernel_points: m.num_kernel_points,
            },
            transformer: TransformerConfig {
                d_model: m.d_model,
                heads: m.heads,
                d_ff: m.d_ff,
                layers: m.transformer_layers,
            },
            head: HeadConfig {
                matcher: MatcherConfig {
                    kind: x.kind,
                    scale: x.scale,
                    sinkhorn_iterations: x.sinkhorn_iterations,
                    sinkhorn_released_sign: x.sinkhorn_released_sign,
                },
                filter: filter(x.filter),
                train_filter: filter(x.train_filter),
            },
            seed: self.seed,
            precision: m.precision,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const OK: &str = "[preprocessing]\nfirst_subsampling_dl = 0.025\nvoxelize_input = false\nnum_levels = 3\nconv_radius = 2.5\nkp_extent = 2.0\nneighborhood_limits = [40, 40, 40]\n[model]\narchitecture = [\"simple\", \"resnetb_strided\", \"resnetb_strided\"]\nfirst_feats_dim = 64\n";

    /// Every file in `configs/` parses and validates (a new one is covered by being there).
    #[test]
    fn shipped_configs_parse() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
        let mut names = Vec::new();
        for entry in std::fs::read_dir(&root).unwrap() {
            let path = entry.unwrap().path();
            assert_eq!(
                path.extension().and_then(|e| e.to_str()),
                Some("toml"),
                "{}",
                path.display()
            );
            Config::load(&path).unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
            names.push(path.file_stem().unwrap().to_string_lossy().into_owned());
        }
        names.sort();
        assert_eq!(names, ["3dmatch", "demo", "kitti", "modellonet", "modelnet", "scans"]);
        assert_eq!(Config::parse(OK).unwrap().preprocessing.num_levels, 3);
    }

    /// The released StepLR by default; warm-up ramps linearly; the cosine reaches lr / 2 half
    /// way through what follows the warm-up and 0 at the last step.
    #[test]
    fn learning_rate_schedules() {
        let step = OptimizerSection {
            lr: 1e-3,
            lr_step: 10,
            lr_gamma: 0.5,
            ..Default::default()
        };
        assert_eq!(step.learning_rate(9, 100), 1e-3);
        assert_eq!(step.learning_rate(10, 100), 5e-4);
        assert_eq!(step.learning_rate(25, 100), 2.5e-4);
        let cos = OptimizerSection {
            schedule: LrSchedule::Cosine,
            warmup_steps: 4,
            ..step
        };
        assert_eq!(cos.learning_rate(0, 104), 2.5e-4);
        assert_eq!(cos.learning_rate(3, 104), 1e-3);
        assert_eq!(cos.learning_rate(4, 104), 1e-3);
        assert!((cos.learning_rate(54, 104) - 5e-4).abs() < 1e-15);
        assert!((cos.learning_rate(29, 104) - 0.5e-3 * (1.0 + (0.25 * std::f64::consts::PI).cos())).abs() < 1e-15);
        assert_eq!(cos.learning_rate(104, 104), 0.0);
        let parsed = Config::parse(&format!("{OK}[optimizer]\nschedule = \"cosine\"\nwarmup_steps = 4\n")).unwrap();
        assert_eq!(parsed.optimizer.schedule, LrSchedule::Cosine);
        let e = Config::parse(&format!("{OK}[optimizer]\nschedule = \"cosin\"\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("cosin"), "{e}");
    }

    /// Half precision on a backend without it is refused by name; an unknown precision too.
    #[test]
    fn precision_is_checked_against_the_backend() {
        let with = |p: &str| Config::parse(&format!("{OK}precision = \"{p}\"\n"));
        assert_eq!(with("f32").unwrap().model().precision, Precision::F32);
        let e = with("f16x").unwrap_err().to_string();
        assert!(e.contains("f16x"), "{e}");
        if superreg_kernels::backend::uses_host_kernels(&superreg_model::inference_device()) {
            let e = with("f16").unwrap_err().to_string();
            assert!(e.contains("model.precision") && e.contains("ndarray"), "{e}");
        }
    }

    #[test]
    fn unknown_keys_and_bad_values_name_the_key() {
        let e = Config::parse(&OK.replace("num_levels", "num_levls"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("num_levls"), "{e}");
        let e = Config::parse(&OK.replace("0.025", "-1.0")).unwrap_err().to_string();
        assert!(e.contains("preprocessing.first_subsampling_dl"), "{e}");
        let e = Config::parse(&OK.replace("[40, 40, 40]", "[40]"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("neighborhood_limits"), "{e}");
        let e = Config::parse(&format!("{OK}[extra]\n")).unwrap_err().to_string();
        assert!(e.contains("extra"), "{e}");
        let e = Config::parse(&OK.replace("\"resnetb_strided\", \"resnetb_strided\"", "\"resnetb_strided\""))
            .unwrap_err()
            .to_string();
        assert!(e.contains("model.architecture") && e.contains("num_levels"), "{e}");
        let e = Config::parse(&OK.replace("\"simple\"", "\"deformable\""))
            .unwrap_err()
            .to_string();
        assert!(e.contains("deformable"), "{e}");
        let e = Config::parse(&format!("{OK}[optimizer]\nlr_gama = 0.5\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("lr_gama"), "{e}");
        let e = Config::parse(&format!("{OK}[optimizer]\nlr = 0.0\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("optimizer.lr"), "{e}");
        let e = Config::parse(&format!("{OK}[training]\nbatch_size = 0\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("training.batch_size"), "{e}");
        let demo = "[dataset]\nkind = \"demo\"\ntrain_shapes = 4\nval_shapes = 2\ntest_shapes = 2\n";
        let e = Config::parse(&format!("{OK}{demo}p_kep = 0.5\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("p_kep"), "{e}");
        let e = Config::parse(&format!("{OK}{demo}p_keep = 1.5\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("dataset.p_keep"), "{e}");
        let e = Config::parse(&format!("{OK}[dataset]\nkind = \"shapenet\"\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("shapenet"), "{e}");
        let e = Config::parse(&format!("{OK}[matcher]\nkind = \"mlp\"\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("mlp") && e.contains("global_softmax"), "{e}");
    }

    #[test]
    fn value_errors_name_the_key_and_the_kind_in_words() {
        let e = format!(
            "{:#}",
            Config::parse_with(OK, &["training.epochs=abc".into()]).unwrap_err()
        );
        assert!(
            e.contains("training.epochs: expected a whole number >= 0, got string \"abc\""),
            "{e}"
        );
        let e = format!(
            "{:#}",
            Config::parse_with(OK, &["training.epochs=-3".into()]).unwrap_err()
        );
        assert!(
            e.contains("training.epochs: expected a whole number >= 0, got integer `-3`"),
            "{e}"
        );
    }

    #[test]
    fn overrides_apply_and_mismatches_name_the_key() {
        let sets = [
            "training.batch_size=3".to_string(),
            "model.d_model = 128".to_string(),
            "matcher.kind=sinkhorn".to_string(),
        ];
        let c = Config::parse_with(OK, &sets).unwrap();
        assert_eq!(c.training.batch_size, 3);
        assert_eq!(c.model.d_model, 128);
        assert_eq!(c.matcher.kind, MatcherKind::Sinkhorn);
        let e = Config::parse_with(OK, &["training.bach=1".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("bach"), "{e}");
        assert!(Config::parse_with(OK, &["novalue".into()]).is_err());
        let base = Config::parse(OK).unwrap();
        assert_eq!(Config::parse(&base.to_toml()).unwrap(), base);
        let longer = Config::parse_with(OK, &["training.epochs=7".into()]).unwrap();
        assert_eq!(base.trajectory_mismatches(&longer), Vec::<String>::new());
        let m = base.trajectory_mismatches(&c);
        assert_eq!(m.len(), 3, "{m:?}");
        for (line, key) in m.iter().zip(["matcher.kind", "model.d_model", "training.batch_size"]) {
            assert!(line.starts_with(key), "{m:?}");
        }
        assert_eq!(
            base.loss_radii(),
            Radii {
                positive: 2.0 * 0.1,
                negative: 4.0 * 0.1
            }
        );
    }
}
