//! TOML configs. Plain serde structs that reject unknown keys; values are checked after
//! parsing and every error names the file and the key. A section that configures modules
//! of the network deserializes into the model crate's own configs (`[model]`: the backbone's
//! and the transformer's, read in parts by [`split`]; `[matcher]`: the head's; `[loss]`),
//! so each key is declared once, on its module.

pub mod flags;
mod optimizer;
mod preprocessing;
mod split;
mod text;
mod training;

use std::path::Path;

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Deserializer, Serialize};
use superreg_data::pyramid::PyramidConfig;
use superreg_kernels::precision::Precision;
use superreg_model::backbone::{BackboneConfig, Frames, KernelGeometry};
use superreg_model::loss::{LossConfig, Radii};
use superreg_model::transformer::TransformerConfig;
use superreg_model::{HeadConfig, ModelConfig};
use superreg_pipeline::prepare::ModelGrid;
pub use superreg_pipeline::refine::Refine;

pub use crate::datasets::DatasetSection;
use crate::datasets::SplitContext;
pub use crate::score::EvaluationSection;
pub use optimizer::{LrSchedule, OptimizerSection};
pub use preprocessing::{DEFAULT_AUTO_POINTS, FirstGrid, PreprocessingConfig};
pub use training::TrainingSection;

/// A whole config file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Drives every random choice (initialisation, sampling, augmentation).
    #[serde(default)]
    pub seed: u64,
    pub preprocessing: PreprocessingConfig,
    pub model: ModelSection,
    /// Matching and outlier filtering (the paper's defaults; the ablations by name).
    #[serde(rename = "matcher", default, deserialize_with = "matcher_section")]
    pub head: HeadConfig,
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

/// How a registration with this config ends: what `register` does with a checkpoint unless
/// told otherwise, and what the pair loop of `eval`, validation and the `train` summary do
/// (so a benchmark figure measures what `register` gives a user).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RegisterSection {
    /// Refine the network's estimate: `none` or `icp` (point-to-plane, two stages:
    /// [`superreg_pipeline::refine::icp::refine`]).
    pub refine: Refine,
}

/// The network (method-notes §1-§2): the backbone's keys, the transformer's, and the
/// precision of the matmuls. Keys left out take the model crate's defaults (the paper's
/// transformer).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModelSection {
    #[serde(flatten)]
    pub backbone: BackboneConfig,
    #[serde(flatten)]
    pub transformer: TransformerConfig,
    /// Of the backbone's and the transformer's matmuls: `f32` (default), or `f16` / `bf16`
    /// with f32 accumulation on GPU backends that have the arithmetic; on the CPU backend
    /// `bf16` where the CPU has AVX-512 BF16 (fast with AMX). An inference choice: `eval`,
    /// `register` and `bench` take `--precision`.
    pub precision: Precision,
    /// The axes the convolutions read their neighbours' offsets in.
    pub frames: FramesKey,
}

/// `model.frames`: `"global"` (KPConv's: the cloud's own axes), `"local"` (each point's local
/// reference frame: features that do not change when a view turns, and no position
/// encoding), or `"auto"` (the default): training picks `"local"` where its views turn any
/// way (a scans folder that resolves to `rotation = "any"`), else `"global"`, and the run's
/// config and checkpoints record what it picked. An `"auto"` left unresolved (a config read
/// outside training, a checkpoint older than the key) reads the cloud's axes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FramesKey {
    #[default]
    Auto,
    Global,
    Local,
}

impl<'de> Deserialize<'de> for ModelSection {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let mut s = split::Section::new(toml::Table::deserialize(d)?);
        let section = ModelSection {
            backbone: s.part()?,
            transformer: s.part()?,
            precision: s.value("precision")?,
            frames: s.value("frames")?,
        };
        s.finish()?;
        Ok(section)
    }
}

/// `[matcher]` into the head's two configs, the matcher's keys and the filters'.
fn matcher_section<'de, D: Deserializer<'de>>(d: D) -> std::result::Result<HeadConfig, D::Error> {
    let mut s = split::Section::new(toml::Table::deserialize(d)?);
    let head = HeadConfig {
        matcher: s.part()?,
        filters: s.part()?,
    };
    s.finish()?;
    Ok(head)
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
            text::apply_override(&mut value, o)?;
        }
        let cfg: Config = value
            .try_into()
            .map_err(|e: toml::de::Error| anyhow::anyhow!("{}", text::plain_error(&e.to_string())))?;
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

    /// `model.frames = "auto"` decided by the training views: local frames where they turn
    /// any way (`cube_search`), else the cloud's axes; says which. With `training.init` it is
    /// left to the checkpoint's frames (`Trainer::start`), which its weights fit.
    pub fn with_frames_for(&self, cube_search: bool) -> Config {
        let mut cfg = self.clone();
        if cfg.model.frames == FramesKey::Auto && cfg.training.init.is_none() {
            cfg.model.frames = if cube_search {
                tracing::info!(
                    "model.frames = \"auto\": the views turn any way, so the convolutions read each point's local frame (set model.frames = \"global\" to change)"
                );
                FramesKey::Local
            } else {
                FramesKey::Global
            };
        }
        cfg
    }

    /// This config with its run-time choices (`model.frames = "auto"`) taken as `run` resolved
    /// them: a run's checkpoint holds the resolved values, the config it was started from the
    /// unresolved ones, and the two must compare equal. A value given explicitly stays.
    pub fn resolved_as(&self, run: &Config) -> Config {
        let mut cfg = self.clone();
        if cfg.model.frames == FramesKey::Auto {
            cfg.model.frames = run.model.frames;
        }
        cfg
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
            text::flatten("", &toml::Value::try_from(c).expect("a config serialises"), &mut out);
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

    /// Every section's checks, then those between sections.
    pub fn validate(&self) -> Result<()> {
        let msg = anyhow::Error::msg;
        let (p, m) = (&self.preprocessing, &self.model);
        p.validate()?;
        m.backbone.validate().map_err(msg)?;
        m.transformer.validate().map_err(msg)?;
        if m.backbone.num_levels() != p.num_levels {
            bail!(
                "model.architecture: {} strided blocks need {} levels, but preprocessing.num_levels is {}",
                m.backbone.num_levels() - 1,
                m.backbone.num_levels(),
                p.num_levels
            );
        }
        if m.precision != Precision::F32 && !m.precision.supported_on(&superreg_model::inference_device()) {
            bail!(
                "model.precision: \"{}\" needs a backend with that arithmetic, and this build's `{}` backend on this CPU has none; use \"f32\" (on the CPU, bf16 needs AVX-512 BF16; f16 runs on GPU backends: --features wgpu or cuda)",
                m.precision.name(),
                superreg_model::BACKEND
            );
        }
        self.head.validate().map_err(msg)?;
        if let Some(d) = &self.dataset {
            d.benchmark().validate()?;
        }
        self.loss.validate().map_err(msg)?;
        self.optimizer.validate()?;
        self.training.validate()?;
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

    /// The grid a model trained with this config reads, as the pipeline takes it.
    pub fn model_grid(&self) -> ModelGrid {
        ModelGrid {
            pyramid: self.pyramid(),
            cell: self.preprocessing.grid(),
        }
    }

    /// The network this config describes (validated configs only).
    pub fn model(&self) -> ModelConfig {
        let (p, m) = (&self.preprocessing, &self.model);
        ModelConfig {
            backbone: BackboneConfig {
                frames: match m.frames {
                    FramesKey::Local => Frames::Local,
                    FramesKey::Global | FramesKey::Auto => Frames::Global,
                },
                ..m.backbone.clone()
            },
            kernels: KernelGeometry {
                first_subsampling_dl: p.grid(),
                conv_radius: p.conv_radius,
                kp_extent: p.kp_extent,
            },
            transformer: m.transformer,
            head: self.head,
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

    /// `model.frames`: "auto" by default, resolved by the training views (local frames only
    /// where they turn any way); an unresolved "auto" reads the cloud's axes; the resolved
    /// value survives the run's config file; a wrong value is named.
    #[test]
    fn frames_follow_the_views_when_auto() {
        let base = Config::parse(OK).unwrap();
        assert_eq!(base.model.frames, FramesKey::Auto);
        assert_eq!(base.model().backbone.frames, Frames::Global);
        assert_eq!(base.with_frames_for(true).model().backbone.frames, Frames::Local);
        assert_eq!(base.with_frames_for(false).model().backbone.frames, Frames::Global);
        let global = Config::parse(&format!("{OK}frames = \"global\"\n")).unwrap();
        assert_eq!(global.with_frames_for(true).model().backbone.frames, Frames::Global);
        let local = Config::parse(&format!("{OK}frames = \"local\"\n")).unwrap();
        assert_eq!(local.with_frames_for(false).model().backbone.frames, Frames::Local);
        let again = Config::parse(&base.with_frames_for(true).to_toml()).unwrap();
        assert_eq!(again.model.frames, FramesKey::Local);
        // The config a run started from compares equal to the run's resolved one; an explicit
        // other value still differs.
        assert!(base.resolved_as(&again).trajectory_mismatches(&again).is_empty());
        assert_eq!(global.resolved_as(&again).trajectory_mismatches(&again).len(), 1);
        // A run started from a checkpoint takes that checkpoint's frames (`Trainer::start`).
        let init = Config::parse_with(OK, &["training.init=\"x.ckpt\"".into()]).unwrap();
        assert_eq!(init.with_frames_for(true).model.frames, FramesKey::Auto);
        let e = Config::parse(&format!("{OK}frames = \"locale\"\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("locale") && e.contains("frames"), "{e}");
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
        // The sections read in parts keep the key of a bad value, and name an unknown one.
        for (set, want) in [
            (
                "model.d_model=\"wide\"",
                "model.d_model: expected a whole number >= 0, got string \"wide\"",
            ),
            ("model.precision=16", "model.precision: "),
            (
                "matcher.top_k_fraction=true",
                "matcher.top_k_fraction: expected a number, got boolean `true`",
            ),
            ("matcher.kind=7", "matcher.kind: "),
            (
                "model.d_modle=64",
                "model: unknown field `d_modle`, expected one of `architecture`",
            ),
            (
                "matcher.filtr=\"none\"",
                "matcher: unknown field `filtr`, expected one of `kind`",
            ),
        ] {
            let e = format!("{:#}", Config::parse_with(OK, &[set.into()]).unwrap_err());
            assert!(e.contains(want), "{set}: {e}");
        }
        let e = format!(
            "{:#}",
            Config::parse(&OK.replace("first_feats_dim = 64\n", "")).unwrap_err()
        );
        assert!(e.contains("model: missing field `first_feats_dim`"), "{e}");
        assert_eq!(Config::parse(OK).unwrap().head, HeadConfig::default());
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
        assert_eq!(c.model.transformer.d_model, 128);
        assert_eq!(c.head.matcher.kind, superreg_model::matching::MatcherKind::Sinkhorn);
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
