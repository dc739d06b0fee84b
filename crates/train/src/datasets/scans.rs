//! The user's own scans: every cloud file under a folder, no poses, no pair list; pairs are two
//! views of one scan with the pose known by construction (`superreg_data::scans`). Lengths are
//! in grid cells (the config's first grid is `"auto"`), and validation cuts its views from
//! held-out scans. Reported like ModelNet (errors over all pairs) with the success rate by
//! overlap ratio, as the views have every overlap in the configured range.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Result, anyhow, bail};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use superreg_data::scans::{Rotation, Scan, ScansDataset, ViewConfig, held_out, read_folder, upright_axis};

use super::{Benchmark, ReportInput, SplitContext, Splits, boxed, fraction};

/// How the views of a scan turn.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RotationKind {
    /// `yaw` about the axis a folder of flat scans shares (every scan under half as tall as it
    /// is wide: lidar sweeps, streets), `any` otherwise.
    #[default]
    Auto,
    /// Any rotation (objects, or when the up axis is unknown).
    Any,
    /// Mostly yaw about `up_axis` (upright scans: rooms, streets), tilted by `tilt_deg`.
    Yaw,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Axis {
    X = 0,
    Y = 1,
    #[default]
    Z = 2,
}

/// `kind = "scans"`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScansSection {
    /// The folder of scans (every cloud file under it, in any format `register` reads).
    pub root: PathBuf,
    #[serde(default)]
    pub rotation: RotationKind,
    /// The up axis of upright scans (`rotation = "yaw"`): z for lidar, -y (given as y) for a
    /// camera frame.
    #[serde(default)]
    pub up_axis: Axis,
    /// Standard deviation of the tilt of upright views (degrees).
    #[serde(default = "tilt")]
    pub tilt_deg: f64,
    /// Range of the views' overlap ratio (shared points over the smaller view).
    #[serde(default = "overlap")]
    pub overlap: [f64; 2],
    /// Per-point noise, standard deviation in grid cells.
    #[serde(default = "noise")]
    pub noise: f64,
    /// Range of the fraction of points a view keeps.
    #[serde(default = "density")]
    pub density: [f64; 2],
    /// Pairs per training epoch (each scan in turn).
    #[serde(default = "train_pairs")]
    pub train_pairs: usize,
    #[serde(default = "eval_pairs")]
    pub val_pairs: usize,
    #[serde(default = "eval_pairs")]
    pub test_pairs: usize,
    /// Scans held out of training to validate and test on (chosen by the seed); with fewer
    /// scans than this plus one, validation cuts its own views of the training scans.
    #[serde(default = "val_scans")]
    pub val_scans: usize,
}

fn tilt() -> f64 {
    5.0
}
fn overlap() -> [f64; 2] {
    [0.2, 0.9]
}
fn noise() -> f64 {
    0.1
}
fn density() -> [f64; 2] {
    [0.5, 1.0]
}
fn train_pairs() -> usize {
    1000
}
fn eval_pairs() -> usize {
    100
}
fn val_scans() -> usize {
    1
}

fn unit_axis(k: usize) -> [f64; 3] {
    std::array::from_fn(|i| (i == k) as u8 as f64)
}

impl ScansSection {
    /// The views of the folder's `scans` (`rotation = "auto"` decides from them, and says so).
    fn views(&self, scans: &[Scan]) -> ViewConfig {
        let yaw = |k: usize| Rotation::Yaw {
            up: unit_axis(k),
            tilt_deg: self.tilt_deg,
        };
        let rotation = match self.rotation {
            RotationKind::Any => Rotation::Any,
            RotationKind::Yaw => yaw(self.up_axis as usize),
            RotationKind::Auto => match upright_axis(scans) {
                Some(k) => {
                    tracing::info!(
                        "rotation = \"auto\": every scan is flat about the {} axis, so views turn about it (set dataset.rotation = \"any\" to change)",
                        ["x", "y", "z"][k]
                    );
                    yaw(k)
                }
                None => {
                    tracing::info!(
                        "rotation = \"auto\": the scans share no flat axis, so views turn anyhow (set dataset.rotation = \"yaw\" and dataset.up_axis for upright scans)"
                    );
                    Rotation::Any
                }
            },
        };
        ViewConfig {
            overlap: self.overlap,
            rotation,
            noise: self.noise,
            density: self.density,
        }
    }
}

fn range(v: [f64; 2], key: &str) -> Result<()> {
    fraction(v[0], key)?;
    fraction(v[1], key)?;
    if v[0] > v[1] {
        bail!("dataset.{key}: the range [{}, {}] is reversed", v[0], v[1]);
    }
    Ok(())
}

impl Benchmark for ScansSection {
    fn name(&self) -> &'static str {
        "scans"
    }

    fn validate(&self) -> Result<()> {
        range(self.overlap, "overlap")?;
        range(self.density, "density")?;
        if !(self.noise.is_finite() && self.noise >= 0.0) {
            bail!(
                "dataset.noise: must be a non-negative number of grid cells, got {}",
                self.noise
            );
        }
        if !(self.tilt_deg.is_finite() && (0.0..=90.0).contains(&self.tilt_deg)) {
            bail!("dataset.tilt_deg: must be in [0, 90] degrees, got {}", self.tilt_deg);
        }
        for (v, k) in [
            (self.train_pairs, "train_pairs"),
            (self.val_pairs, "val_pairs"),
            (self.test_pairs, "test_pairs"),
        ] {
            if v == 0 {
                bail!("dataset.{k}: must be at least 1");
            }
        }
        Ok(())
    }

    fn splits(&self, ctx: SplitContext) -> Result<Splits> {
        let Some(target) = ctx.auto_points else {
            bail!("dataset (scans): needs preprocessing.first_subsampling_dl = \"auto\" (scans come in any units)");
        };
        let folder = read_folder(&self.root, target, ctx.seed).map_err(|e| anyhow!("dataset.root: {e}"))?;
        for s in &folder.skipped {
            tracing::warn!("skipped: {s}");
        }
        if folder.repeats > 0 {
            tracing::info!(
                "{}: {} folders or files reached again through links, read once",
                self.root.display(),
                folder.repeats
            );
        }
        let n = folder.scans.len();
        let val = held_out(n, self.val_scans, ctx.seed);
        let train: Vec<usize> = (0..n).filter(|i| !val.contains(i)).collect();
        let val = if val.is_empty() { train.clone() } else { val };
        let name = |i: &usize| folder.scans[*i].path.display().to_string();
        tracing::info!(
            "scans: {n} under {} ({} skipped, {} other files); training on {}, validating on {}",
            self.root.display(),
            folder.skipped.len(),
            folder.ignored,
            train.len(),
            if val == train {
                "fresh views of the same scans".to_string()
            } else {
                val.iter().map(name).collect::<Vec<_>>().join(", ")
            }
        );
        let views = self.views(&folder.scans);
        let scans = Arc::new(folder.scans);
        let split = |members: &[usize], pairs, stream| {
            boxed(ScansDataset {
                scans: scans.clone(),
                members: members.to_vec(),
                pairs,
                views,
                stream,
            })
        };
        Ok(Splits {
            train: split(&train, self.train_pairs, 1),
            val: split(&val, self.val_pairs, 2),
            test: split(&val, self.test_pairs, 3),
            // 1.5 cells, as 3DMatch's 3.75 cm on its 2.5 cm grid.
            overlap_radius: 1.5,
            cube_search: views.rotation == Rotation::Any,
        })
    }

    fn report(&self, input: &ReportInput) -> Result<(Value, String)> {
        let (mut j, mut line) = super::modelnet::errors_report(input);
        let bins: Vec<Value> = [(0.0, 0.3), (0.3, 0.6), (0.6, 1.01)]
            .iter()
            .map(|&(lo, hi)| {
                let inside: Vec<_> = input
                    .records
                    .iter()
                    .filter(|r| r.overlap >= lo && r.overlap < hi)
                    .collect();
                let ok = inside.iter().filter(|r| r.success).count();
                json!({"overlap": [lo, hi.min(1.0)], "pairs": inside.len(),
                       "success_rate": (!inside.is_empty()).then(|| ok as f64 / inside.len() as f64)})
            })
            .collect();
        line += &format!(
            "success by overlap ratio: {}\n",
            bins.iter()
                .map(|b| format!(
                    "{}-{}: {}",
                    b["overlap"][0],
                    b["overlap"][1],
                    b["success_rate"].as_f64().map_or("-".to_string(), |s| format!(
                        "{:.1} % of {}",
                        100.0 * s,
                        b["pairs"]
                    ))
                ))
                .collect::<Vec<_>>()
                .join(", ")
        );
        j["protocol"] = json!("scans");
        j["by_overlap"] = json!(bins);
        Ok((j, line))
    }
}
