//! TOML configs. Plain serde structs that reject unknown keys; values are checked after
//! parsing and every error names the file and the key.

use std::path::Path;

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};

/// A whole config file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub preprocessing: PreprocessingConfig,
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
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const OK: &str = "[preprocessing]\nfirst_subsampling_dl = 0.025\nvoxelize_input = false\nnum_levels = 3\nconv_radius = 2.5\nkp_extent = 2.0\nneighborhood_limits = [40, 40, 40]\n";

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
    }
}
