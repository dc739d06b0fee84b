//! The dataset seam. A dataset is one file here (its `[dataset]` section, its splits and its
//! benchmark report, behind [`Benchmark`]) plus one variant of [`DatasetSection`]; the data
//! crate reads its files. Every dispatch on the dataset goes through [`DatasetSection::benchmark`],
//! so a new variant that is not wired in is a compile error, not a silent ModelNet score.
//!
//! This module sits below `config` (which holds a `DatasetSection`) and above `score`: it takes
//! what it needs of the rest of the config as [`SplitContext`], so no import cycle forms.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use superreg_data::PairDataset;

use crate::score::PairRecord;

pub mod demo;
pub mod kitti;
pub mod modelnet;
pub mod scans;
pub mod threedmatch;

/// What a dataset takes from the rest of the config.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SplitContext {
    /// The config seed (shape streams, evaluation pair seeds).
    pub seed: u64,
    /// `preprocessing.first_subsampling_dl` (the density raw fragments are voxelized to);
    /// `None` when it is `"auto"` (the loader voxelizes each pair in its own frame).
    pub first_subsampling_dl: Option<f64>,
    /// `preprocessing.auto_points` when the first grid is `"auto"`.
    pub auto_points: Option<usize>,
}

pub struct Splits {
    pub train: Box<dyn PairDataset>,
    pub val: Box<dyn PairDataset>,
    pub test: Box<dyn PairDataset>,
    /// Radius of the geometric overlap labels, where a dataset has no labels of its own.
    pub overlap_radius: f32,
    /// The pairs' relative rotations are reduced to the cube's cell (`register` searches the
    /// cube's 24 rotations of the source for the rest).
    pub cube_search: bool,
}

/// The records of one split to report with a dataset's protocol.
pub struct ReportInput<'a> {
    pub ctx: SplitContext,
    pub dataset: &'a dyn PairDataset,
    pub records: &'a [PairRecord],
    /// The eval output folder (3DMatch writes its `est.log` files there).
    pub out: &'a Path,
    /// The records are the test split (3DMatch's benchmark protocol indexes its own pairs).
    pub test_split: bool,
}

/// What every dataset provides.
pub trait Benchmark {
    /// `[dataset] kind`.
    fn name(&self) -> &'static str;
    /// Checks the section's values; errors name the key.
    fn validate(&self) -> Result<()>;
    fn splits(&self, ctx: SplitContext) -> Result<Splits>;
    /// The protocol figures of a split's records, as JSON and as lines for the screen.
    fn report(&self, input: &ReportInput) -> Result<(Value, String)>;
    /// Clouds in the unit sphere (ModelNet's normalisation): `register` normalises real
    /// clouds into it for checkpoints of such a dataset.
    fn object_scale(&self) -> bool {
        false
    }
}

/// The `[dataset]` section: one variant per dataset, tagged by `kind`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind")]
pub enum DatasetSection {
    #[serde(rename = "demo")]
    Demo(demo::DemoSection),
    #[serde(rename = "modelnet")]
    ModelNet(modelnet::ModelNetSection),
    #[serde(rename = "3dmatch")]
    ThreeDMatch(threedmatch::ThreeDMatchSection),
    #[serde(rename = "kitti")]
    Kitti(kitti::KittiSection),
    #[serde(rename = "scans")]
    Scans(scans::ScansSection),
}

impl DatasetSection {
    /// The one dispatch on the dataset.
    pub fn benchmark(&self) -> &dyn Benchmark {
        match self {
            DatasetSection::Demo(d) => d,
            DatasetSection::ModelNet(d) => d,
            DatasetSection::ThreeDMatch(d) => d,
            DatasetSection::Kitti(d) => d,
            DatasetSection::Scans(d) => d,
        }
    }

    pub fn name(&self) -> &'static str {
        self.benchmark().name()
    }

    /// The splits, with an error that says where the dataset's set-up is described.
    pub fn splits(&self, ctx: SplitContext) -> Result<Splits> {
        self.benchmark().splits(ctx).with_context(|| {
            format!(
                "dataset ({}): cannot read it (datasets/README.md tells where to get it and how to lay it out)",
                self.name()
            )
        })
    }
}

pub(crate) fn boxed(d: impl PairDataset + 'static) -> Box<dyn PairDataset> {
    Box::new(d)
}

pub(crate) fn cache_dir(root: &Path, given: &Option<PathBuf>) -> PathBuf {
    given.clone().unwrap_or_else(|| root.join("superreg-cache"))
}

pub(crate) fn fraction(v: f64, key: &str) -> Result<()> {
    if !(v > 0.0 && v <= 1.0) {
        bail!("dataset.{key}: must be in (0, 1], got {v}");
    }
    Ok(())
}

pub(crate) fn radius(v: f64) -> Result<()> {
    if !(v.is_finite() && v > 0.0) {
        bail!("dataset.overlap_radius: must be a positive number, got {v}");
    }
    Ok(())
}

pub(crate) fn p_keep() -> f64 {
    0.7
}

/// An optional figure for the screen (`-` when absent).
pub(crate) fn opt(v: Option<f64>) -> String {
    v.map_or("-".into(), |x| format!("{x:.4}"))
}
