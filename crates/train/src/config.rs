//! TOML configs. Plain serde structs that reject unknown keys; values are checked after
//! parsing and every error names the file and the key.

use std::path::Path;

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use superreg_data::pyramid::PyramidConfig;
use superreg_geometry::ransac::RansacConfig;
use superreg_model::backbone::{BackboneConfig, BlockKind};
use superreg_model::filter::Filter;
use superreg_model::matching::{MatcherConfig, MatcherKind};
use superreg_model::transformer::TransformerConfig;
use superreg_model::{HeadConfig, ModelConfig};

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
}

/// The network (method-notes §1-§2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSection {
    /// KPConv blocks: `simple`, `resnetb`, `resnetb_strided`, `unary`.
    pub architecture: Vec<String>,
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
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MatcherName {
    GlobalSoftmax,
    DualSoftmax,
    Sinkhorn,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FilterName {
    TopK,
    None,
    Ransac,
}

/// Matching and outlier filtering (the paper's defaults; the ablations by name). Keys left
/// out take the defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MatcherSection {
    pub kind: MatcherName,
    /// Multiplies `F_x F_y^T`; absent means `1 / sqrt(d_model)`.
    pub scale: Option<f64>,
    pub sinkhorn_iterations: usize,
    pub sinkhorn_released_sign: bool,
    pub filter: FilterName,
    pub top_k_fraction: f64,
    pub min_keep: usize,
    pub ransac_iterations: usize,
    pub ransac_threshold: f64,
    /// RANSAC on the top fraction only (absent: on all correspondences).
    pub ransac_top_k: Option<f64>,
}

impl Default for MatcherSection {
    fn default() -> Self {
        Self {
            kind: MatcherName::GlobalSoftmax,
            scale: None,
            sinkhorn_iterations: 3,
            sinkhorn_released_sign: false,
            filter: FilterName::TopK,
            top_k_fraction: 0.15,
            min_keep: 3,
            ransac_iterations: 1000,
            ransac_threshold: 0.1,
            ransac_top_k: None,
        }
    }
}

mod defaults {
    pub fn kernel_points() -> usize {
        15
    }
    pub fn d_model() -> usize {
        256
    }
    pub fn heads() -> usize {
        8
    }
    pub fn d_ff() -> usize {
        1024
    }
    pub fn layers() -> usize {
        6
    }
}

/// The KPConv preprocessing pyramid (method-notes §1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PreprocessingConfig {
    /// Grid size of level 0 (metres or model units); level `l` uses `dl * 2^l`.
    pub first_subsampling_dl: f64,
    /// Voxelize the input at `first_subsampling_dl` (false when the data is already at that
    /// density or, as for ModelNet, level 0 is the raw sampled points).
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

fn positive(v: f64, key: &str) -> Result<()> {
    if !(v.is_finite() && v > 0.0) {
        bail!("{key}: must be a positive number, got {v}");
    }
    Ok(())
}

impl Config {
    /// Parses and checks a config held in a string.
    pub fn parse(text: &str) -> Result<Config> {
        let cfg: Config = toml::from_str(text).map_err(|e| anyhow::anyhow!("{}", e.to_string().trim_end()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn load(path: &Path) -> Result<Config> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("{}: cannot read the config", path.display()))?;
        Self::parse(&text).with_context(|| format!("{}: invalid config", path.display()))
    }

    pub fn validate(&self) -> Result<()> {
        let p = &self.preprocessing;
        positive(p.first_subsampling_dl, "preprocessing.first_subsampling_dl")?;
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
        for name in &m.architecture {
            let kind = BlockKind::parse(name).map_err(|e| anyhow::anyhow!("model.architecture: {e}"))?;
            strided += (kind == BlockKind::ResnetBStrided) as usize;
        }
        if m.architecture.first().map(String::as_str) != Some("simple") {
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
        let x = &self.matcher;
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
        Ok(())
    }

    /// The preprocessing pyramid this config describes.
    pub fn pyramid(&self) -> PyramidConfig {
        let p = &self.preprocessing;
        PyramidConfig {
            first_subsampling_dl: p.first_subsampling_dl as f32,
            voxelize_input: p.voxelize_input,
            num_levels: p.num_levels,
            conv_radius: p.conv_radius as f32,
            neighborhood_limits: p.neighborhood_limits.clone(),
        }
    }

    /// The network this config describes (validated configs only).
    pub fn model(&self) -> ModelConfig {
        let (p, m, x) = (&self.preprocessing, &self.model, &self.matcher);
        let architecture = m
            .architecture
            .iter()
            .map(|n| BlockKind::parse(n).expect("validated"))
            .collect();
        let kind = match x.kind {
            MatcherName::GlobalSoftmax => MatcherKind::GlobalSoftmax,
            MatcherName::DualSoftmax => MatcherKind::DualSoftmax,
            MatcherName::Sinkhorn => MatcherKind::Sinkhorn,
        };
        let filter = match x.filter {
            FilterName::TopK => Filter::TopK {
                fraction: x.top_k_fraction,
                min_keep: x.min_keep,
            },
            FilterName::None => Filter::None,
            FilterName::Ransac => Filter::Ransac {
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
                architecture,
                first_feats_dim: m.first_feats_dim,
                first_subsampling_dl: p.first_subsampling_dl,
                conv_radius: p.conv_radius,
                kp_extent: p.kp_extent,
                num_kernel_points: m.num_kernel_points,
                seed: 0,
            },
            transformer: TransformerConfig {
                d_model: m.d_model,
                heads: m.heads,
                d_ff: m.d_ff,
                layers: m.transformer_layers,
            },
            head: HeadConfig {
                matcher: MatcherConfig {
                    kind,
                    scale: x.scale,
                    sinkhorn_iterations: x.sinkhorn_iterations,
                    sinkhorn_released_sign: x.sinkhorn_released_sign,
                },
                filter,
            },
            seed: self.seed,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const OK: &str = "[preprocessing]\nfirst_subsampling_dl = 0.025\nvoxelize_input = false\nnum_levels = 3\nconv_radius = 2.5\nkp_extent = 2.0\nneighborhood_limits = [40, 40, 40]\n[model]\narchitecture = [\"simple\", \"resnetb_strided\", \"resnetb_strided\"]\nfirst_feats_dim = 64\n";

    #[test]
    fn shipped_configs_parse() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
        for name in ["3dmatch", "kitti", "modelnet"] {
            Config::load(&root.join(format!("{name}.toml"))).unwrap();
        }
        assert_eq!(Config::parse(OK).unwrap().preprocessing.num_levels, 3);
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
        let e = Config::parse(&format!("{OK}[matcher]\nkind = \"mlp\"\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("mlp") && e.contains("global_softmax"), "{e}");
    }
}
